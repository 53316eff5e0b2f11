"""Ingest: TIFF pixels into the archive, bit for bit, resumably, readable by plain xarray."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import xarray as xr

from paintscan_dask.io import archive as archive_io
from paintscan_dask import open_archive
from paintscan_dask.errors import ArchiveError
from paintscan_dask.pipeline import load_workflow, run

INGEST = load_workflow("ingest")

from conftest import DIRECTIONS, LAMPS, TIFF_LAYOUTS, make_scanset


def _assert_raw_equals(ds, pixels):
    for (d, lamp), expected in pixels.items():
        got = ds.raw.sel(direction=d, lamp=lamp).transpose("row", "col", "channel").values
        assert got.dtype == np.uint16
        np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("layout", list(TIFF_LAYOUTS))
def test_raw_equals_tiff_pixels(tmp_path, layout):
    root, pixels = make_scanset(tmp_path / "scanset", layout=layout, seed=3)
    archive = run(root, tmp_path / "a.zarr", workflow=INGEST)
    _assert_raw_equals(xr.open_zarr(archive), pixels)


@pytest.mark.parametrize("layout", ["strips", "planar", "tiled", "lzw"])
def test_windows_of_small_chunks_cover_ragged_edges(tmp_path, layout):
    # chunk 16: tasks read windows of 16 x 64 px, so 97 columns take two windows, the last one ragged
    root, pixels = make_scanset(tmp_path / "scanset", shape=(130, 97), layout=layout, seed=4)
    workflow = load_workflow("ingest", overrides=["ingest.chunk=16"])
    archive = run(root, tmp_path / "a.zarr", workflow=workflow)
    ds = xr.open_zarr(archive)
    assert ds.raw.encoding["chunks"] == (1, 1, 3, 16, 16)
    _assert_raw_equals(ds, pixels)


PLAIN_READER = textwrap.dedent("""
    import json, sys
    import xarray as xr
    ds = xr.open_zarr(sys.argv[1])
    out = {
        "project_imported": any(m.startswith("paintscan") for m in sys.modules),
        "dims": {k: list(v.dims) for k, v in ds.variables.items()},
        "dtypes": {k: str(v.dtype) for k, v in ds.variables.items()},
        "attrs": {k: dict(v.attrs) for k, v in ds.variables.items()},
        "root": {k: v for k, v in ds.attrs.items() if isinstance(v, str)},
        "lamps": [str(v) for v in ds.lamp.values],
        "channels": [str(v) for v in ds.channel.values],
        "directions": ds.direction.values.tolist(),
        "x1": float(ds.x[1]),
        "pixel": int(ds.raw.sel(direction=90, lamp="blue", channel="G", row=7, col=11)),
    }
    print(json.dumps(out))
""")


def test_plain_xarray_sees_the_contract(tmp_path):
    root, pixels = make_scanset(tmp_path / "scanset", seed=5)
    archive = run(root, tmp_path / "a.zarr", workflow=INGEST)
    result = subprocess.run([sys.executable, "-c", PLAIN_READER, str(archive)], capture_output=True, text=True,
                            check=True, cwd=tmp_path)
    seen = json.loads(result.stdout)
    assert not seen["project_imported"]
    assert seen["dims"]["raw"] == ["direction", "lamp", "channel", "row", "col"]
    assert seen["dtypes"]["raw"] == "uint16"
    assert seen["dims"]["white_raw"] == ["lamp", "channel", "row", "col"]
    assert seen["lamps"] == list(LAMPS) and seen["channels"] == ["R", "G", "B"]
    assert seen["directions"] == DIRECTIONS
    assert seen["x1"] == pytest.approx(25.4 / 600)
    assert seen["pixel"] == pixels[(90, "blue")][7, 11, 1]
    for name, attrs in seen["attrs"].items():
        assert attrs.get("long_name"), f"{name} has no long_name"
        if seen["dtypes"][name] not in ("StringDType()", "object"):
            assert "units" in attrs, f"{name} has no units"
    assert seen["attrs"]["x"]["units"] == "mm" and seen["attrs"]["raw"]["units"] == "DN"
    assert seen["root"]["paintscan_status"] == "complete"
    assert "painting: test-painting" in seen["root"]["scanset_yaml"]


def test_white_per_direction(tmp_path):
    root, _ = make_scanset(tmp_path / "scanset", white_per_direction=True)
    ds = xr.open_zarr(run(root, tmp_path / "a.zarr", workflow=INGEST))
    assert ds.white_raw.dims == ("direction", "lamp", "channel", "row", "col")


def _markers(archive):
    folder = archive / "paintscan_progress" / "raw" / "c"
    return [p for p in folder.rglob("*") if p.is_file()] if folder.exists() else []


@pytest.fixture(scope="module")
def large_scanset(tmp_path_factory):
    """Large enough that an ingest takes seconds, so that it can be caught mid-run."""
    return make_scanset(tmp_path_factory.mktemp("large") / "scanset", shape=(2048, 2048), seed=6)


def _start_run(root, archive):
    command = [sys.executable, "-m", "paintscan_dask.cli", "-q", "ingest", str(root), "-o", str(archive)]
    process = subprocess.Popen(command, env={**os.environ, "DASK_NUM_WORKERS": "1"})
    deadline = time.monotonic() + 60
    while not _markers(archive) and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    return command, process


def test_a_run_in_progress_refuses_a_second_one(tmp_path, large_scanset):
    root, _ = large_scanset
    archive = tmp_path / "a.zarr"
    _, first = _start_run(root, archive)
    assert first.poll() is None, "the first run should still be writing"
    with pytest.raises(ArchiveError, match="another paintscan run"):
        run(root, archive, workflow=INGEST)
    first.kill()
    first.wait()


def test_kill_minus_nine_then_rerun_gives_the_same_archive(tmp_path, large_scanset):
    root, pixels = large_scanset
    archive = tmp_path / "a.zarr"
    command, victim = _start_run(root, archive)
    victim.send_signal(signal.SIGKILL)
    victim.wait()
    total = len(DIRECTIONS) * len(LAMPS) * 2
    assert 0 < len(_markers(archive)) < total, "the kill should land mid-ingest"
    assert archive_io.read_attrs(archive)["paintscan_status"] == "incomplete"
    with pytest.raises(ArchiveError, match="has not finished"):
        open_archive(archive)

    subprocess.run(command, check=True)
    ds = open_archive(archive)
    assert ds.attrs["paintscan_status"] == "complete"
    _assert_raw_equals(ds, pixels)


def test_second_run_on_a_locked_archive_is_refused(tmp_path):
    root, _ = make_scanset(tmp_path / "scanset")
    archive = tmp_path / "a.zarr"
    with archive_io.locked(archive):
        with pytest.raises(ArchiveError, match="another paintscan run"):
            run(root, archive, workflow=INGEST)
    run(root, archive, workflow=INGEST)  # the lock is gone with its holder


def test_archive_of_another_scanset_is_refused(tmp_path):
    first, _ = make_scanset(tmp_path / "one", seed=1)
    second, _ = make_scanset(tmp_path / "two", seed=2, shape=(120, 120))
    archive = run(first, tmp_path / "a.zarr", workflow=INGEST)
    with pytest.raises(ArchiveError, match="another scan set"):
        run(second, archive, workflow=INGEST)


def test_rerun_of_a_finished_archive_skips_everything(tmp_path, caplog):
    root, _ = make_scanset(tmp_path / "scanset")
    archive = run(root, tmp_path / "a.zarr", workflow=INGEST)
    stamp = archive_io.read_attrs(archive)["paintscan_stages"]["ingest"]["finished"]
    with caplog.at_level("INFO", logger="paintscan"):
        run(root, archive, workflow=INGEST)
    assert "ingest: finished earlier, skipped" in caplog.text
    assert archive_io.read_attrs(archive)["paintscan_stages"]["ingest"]["finished"] == stamp


def test_open_archive_by_catalog_name(tmp_path, monkeypatch):
    root, pixels = make_scanset(tmp_path / "scanset")
    run(root, tmp_path / "store" / "a.zarr", workflow=INGEST)
    (tmp_path / "catalog.yaml").write_text("mine:\n  scanset: scanset\n  archive: store/a.zarr\n")
    monkeypatch.chdir(tmp_path)
    _assert_raw_equals(open_archive("mine"), pixels)
    with pytest.raises(ArchiveError, match="no entry named 'other'"):
        open_archive("other")


def test_store_parts_writes_pieces_of_each_block_once(tmp_path):
    import dask.array as da
    import zarr

    from paintscan_dask.io.blockstore import store_parts

    archive = tmp_path / "parts.zarr"
    zarr.open_group(str(archive), mode="w")
    zarr.create_array(str(archive), name="vector", shape=(3, 50, 40), chunks=(3, 16, 16), dtype="f4")
    zarr.create_array(str(archive), name="scalar", shape=(50, 40), chunks=(16, 16), dtype="f4")
    values = np.random.default_rng(0).random((4, 50, 40)).astype("f4")
    source = da.from_array(values, chunks=(4, 16, 32))
    assert store_parts(source, archive, {"vector": slice(0, 3), "scalar": 3}) == 4 * 2
    np.testing.assert_array_equal(zarr.open_array(str(archive), path="vector")[...], values[:3])
    np.testing.assert_array_equal(zarr.open_array(str(archive), path="scalar")[...], values[3])
    assert store_parts(source, archive, {"vector": slice(0, 3), "scalar": 3}) == 0
    with pytest.raises(ValueError, match="do not align"):
        store_parts(da.from_array(values, chunks=(4, 10, 40)), archive, {"vector": slice(0, 3), "scalar": 3})


def test_store_parts_index_tuples_cut_inner_axes_and_resume_per_block(tmp_path):
    import dask.array as da
    import zarr

    from paintscan_dask.io.blockstore import store_parts

    archive = tmp_path / "tuples.zarr"
    zarr.open_group(str(archive), mode="w")
    zarr.create_array(str(archive), name="cube", shape=(2, 3, 50, 40), chunks=(2, 3, 16, 16), dtype="f4")
    zarr.create_array(str(archive), name="flag", shape=(2, 50, 40), chunks=(2, 16, 16), dtype=bool)
    values = np.random.default_rng(1).random((2, 4, 50, 40)).astype("f4")
    values[:, 3] = values[:, 3] > 0.5  # a flag carried as 0 / 1 in the float cube
    source = da.from_array(values, chunks=(2, 4, 16, 32))  # axis 0 whole, axis 1 whole, 4 x 2 spatial blocks
    parts = {"cube": (slice(None), slice(0, 3)), "flag": (slice(None), 3)}
    assert store_parts(source, archive, parts) == 4 * 2
    np.testing.assert_array_equal(zarr.open_array(str(archive), path="cube")[...], values[:, :3])
    flag = zarr.open_array(str(archive), path="flag")
    assert flag.dtype == bool
    np.testing.assert_array_equal(flag[...], values[:, 3] > 0.5)
    # each variable's markers follow its own block grid (the int-indexed axis dropped)
    progress = zarr.open_group(str(archive), mode="r")["paintscan_progress"]
    assert progress["cube"].shape == (1, 1, 4, 2) and progress["flag"].shape == (1, 4, 2)
    assert store_parts(source, archive, parts) == 0
    # a block unfinished in one variable only is recomputed, and both variables get it again
    zarr.open_array(str(archive), path="paintscan_progress/flag", mode="r+")[0, 2, 1] = False
    zarr.open_array(str(archive), path="cube", mode="r+")[:, :, 32:48, 32:40] = -1
    flag[:, 32:48, 32:40] = False
    assert store_parts(source, archive, parts) == 1
    np.testing.assert_array_equal(zarr.open_array(str(archive), path="cube")[...], values[:, :3])
    np.testing.assert_array_equal(flag[...], values[:, 3] > 0.5)
    # an indexed axis must lie whole in one chunk of the source; slice(None) may be chunked
    with pytest.raises(ValueError, match="must lie whole in one chunk"):
        store_parts(source.rechunk({1: 2}), archive, parts)
    with pytest.raises(IndexError, match="out of range"):
        store_parts(source, archive, {"flag": (slice(None), 4)})
