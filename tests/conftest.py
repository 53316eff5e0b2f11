"""Scan sets written by plain tifffile, as another tool would write them; one simulated painting run end to end."""

from __future__ import annotations

import fcntl
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import tifffile
import yaml

from paintscan_dask.model.conventions import WAVELENGTHS, band_names
from paintscan_dask.model.instrument import responses_from_parts
from paintscan_dask.model.spectra import camera_sensitivities, illuminant_spd

DIRECTIONS = [0, 90, 180, 270]
LAMPS = ("white", "blue")

TIFF_LAYOUTS = {
    "strips": {},
    "one-row-strips": {"rowsperstrip": 1},
    "tiled": {"tile": (64, 64)},
    "deflate": {"compression": "zlib"},
    "lzw": {"compression": "lzw"},
    "bigtiff": {"bigtiff": True, "tile": (32, 32), "compression": "zlib"},
    "planar": {"planarconfig": "separate"},
}


def write_rgb(path, pixels, **layout):
    path.parent.mkdir(parents=True, exist_ok=True)
    if layout.get("planarconfig") == "separate":
        pixels = np.moveaxis(pixels, -1, 0)
    tifffile.imwrite(path, pixels, photometric="rgb", **layout)


def write_csv(path, header, rows):
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [",".join(header)] + [",".join(f"{v:.6g}" for v in row) for row in rows]
    path.write_text("\n".join(lines) + "\n")


def make_scanset(root, *, shape=(150, 170), layout="strips", seed=0, white_per_direction=False):
    """A small but complete scan set of random 16-bit scans; returns (root, {(d, lamp): pixels})."""
    rng = np.random.default_rng(seed)
    layout_kw = TIFF_LAYOUTS[layout]
    pixels = {}
    for d in DIRECTIONS:
        for lamp in LAMPS:
            pixels[(d, lamp)] = rng.integers(0, 65536, (*shape, 3), dtype=np.uint16)
            write_rgb(root / "scans" / f"d{d:03d}_{lamp}.tif", pixels[(d, lamp)], **layout_kw)
    for d in DIRECTIONS if white_per_direction else [None]:
        for lamp in LAMPS:
            name = f"{lamp}_{d:03d}.tif" if d is not None else f"{lamp}.tif"
            write_rgb(root / "white" / name, rng.integers(40000, 50000, (*shape, 3), dtype=np.uint16), **layout_kw)
    responses = responses_from_parts([illuminant_spd("FL2"), illuminant_spd("FL7")], camera_sensitivities())
    write_csv(root / "calibration" / "responses.csv", ["wavelength_nm", *band_names(LAMPS)],
              np.column_stack([WAVELENGTHS, responses.T]))
    pitch = 25.4 / 600
    write_csv(root / "measurements" / "laser.csv", ["x_mm", "y_mm", "height_um"],
              [[1.0, 1.0, 12.5], [2.0, 3.0, -4.0], [3.5, 2.5, 30.0]])
    wl = np.arange(380, 781, 10)
    write_csv(root / "measurements" / "spectro.csv", ["x_mm", "y_mm", *[f"{w:g}" for w in wl]],
              [[1.5, 2.0, *np.linspace(0.1, 0.6, wl.size)], [3.0, 1.0, *np.full(wl.size, 0.4)]])
    config = {
        "painting": "test-painting",
        "pixel_pitch_mm": pitch,
        "directions_deg": DIRECTIONS,
        "reference_direction": 0,
        "lamps": {"white": {"azimuth_deg": 0, "incidence_deg": 45}, "blue": {"azimuth_deg": 180}},
        "scans": "scans/d{direction:03d}_{lamp}.tif",
        "white": "white/{lamp}_{direction:03d}.tif" if white_per_direction else "white/{lamp}.tif",
        "white_reflectance": 0.9,
        "responses": "calibration/responses.csv",
        "laser_heights": "measurements/laser.csv",
        "spectro_points": "measurements/spectro.csv",
    }
    (root / "scanset.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    return root, pixels


@pytest.fixture
def scanset_dir(tmp_path):
    root, _ = make_scanset(tmp_path / "scanset")
    return root


def pytest_collection_modifyitems(config, items):
    """The units of work of pytest-xdist (``--dist=loadgroup`` in pyproject.toml): the tests of a file that
    use a fixture of module, class or package scope are one group, on one worker, so that the fixture is
    made once; every other test is a unit of its own, so the slow ones (whole runs of the pipeline) spread
    over the workers instead of queuing behind the rest of their file."""
    if not config.pluginmanager.hasplugin("xdist"):  # run without it (-p no:xdist): no groups to form
        return
    for item in items:
        if item.get_closest_marker("xdist_group"):
            continue
        scopes = {definitions[-1].scope for definitions in item._fixtureinfo.name2fixturedefs.values()}
        if scopes & {"module", "class", "package"}:
            item.add_marker(pytest.mark.xdist_group(Path(item.nodeid.split("::")[0]).stem))


# ---- one simulated painting and its uninterrupted full-resolution run, shared by the whole-run tests ----
PAINTING_SHAPE = (263, 300)
PAINTING_SEED = 11
CHUNK = 131
RUN_OPTIONS = tuple(arg for stage in ("ingest", "estimate") for arg in ("--set", f"{stage}.chunk={CHUNK}"))
"""The default workflow with 131 px chunks: every stage of the 263 x 300 px painting writes several blocks,
the last row of them 1 px tall and the last column 38 px wide."""


def paintscan_command(*args) -> list[str]:
    return [sys.executable, "-m", "paintscan_dask.cli", *map(str, args)]


@dataclass(frozen=True)
class FullRun:
    scanset: Path
    archive: Path
    seconds: float  # wall time of the uninterrupted `paintscan run` subprocess, start to exit

    def command(self, archive, *extra) -> list[str]:
        return paintscan_command("-q", "run", self.scanset, "-o", archive, *RUN_OPTIONS, *extra)


@pytest.fixture(scope="session")
def full_run(tmp_path_factory) -> FullRun:
    """A simulated 263 x 300 px painting and the archive of `paintscan run` (default workflow, threads) on it.

    One per test session, also with worker processes (pytest-xdist): the first worker to need it makes it
    in the session's common temporary folder while holding a lock (fcntl) that the other workers wait on,
    and they all read the same files (a run per worker cost each of them the run's time again)."""
    if "PYTEST_XDIST_WORKER" not in os.environ:
        return _make_full_run(tmp_path_factory.mktemp("full_run"))
    shared = tmp_path_factory.getbasetemp().parent / "full_run"
    shared.mkdir(exist_ok=True)
    record = shared / "run.json"
    with open(shared / "lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, also if this worker dies
        if not record.is_file():
            made = _make_full_run(Path(tempfile.mkdtemp(dir=shared)))  # a failed attempt's folder stays aside
            record.write_text(json.dumps({"scanset": str(made.scanset), "archive": str(made.archive),
                                          "seconds": made.seconds}))
    fields = json.loads(record.read_text())
    return FullRun(Path(fields["scanset"]), Path(fields["archive"]), fields["seconds"])


def _make_full_run(folder: Path) -> FullRun:
    from paintscan_dask.simulate import simulate_scanset

    scanset = simulate_scanset(folder / "scanset", size=PAINTING_SHAPE, seed=PAINTING_SEED)
    archive = folder / "archive.zarr"
    run = FullRun(scanset, archive, 0.0)
    start = time.monotonic()
    subprocess.run(run.command(archive), check=True)
    return FullRun(scanset, archive, time.monotonic() - start)


def assert_same_archive(expected, actual) -> None:
    """Every variable (data and coordinates) of two archives: names, dims, dtype, attrs and values, bit for bit
    (NaN equal to NaN); the root attributes that describe the content; and the OME-Zarr pyramids, every
    array and attribute."""
    import xarray as xr

    a, b = xr.open_zarr(expected), xr.open_zarr(actual)
    assert sorted(a.variables) == sorted(b.variables)
    for name in a.variables:
        x, y = a[name], b[name]
        assert x.dims == y.dims and x.dtype == y.dtype, name
        assert x.attrs == y.attrs, name
        values_x, values_y = x.values, y.values
        assert np.array_equal(values_x, values_y, equal_nan=values_x.dtype.kind in "fc"), \
            f"{name} differs at {np.count_nonzero(values_x != values_y)} of {values_x.size} values"
    for key in ("paintscan_format", "paintscan_status", "scanset_digest", "pixel_pitch_mm", "workflow", "bin"):
        assert a.attrs.get(key) == b.attrs.get(key), key
    params = {s: r.get("params") for s, r in a.attrs["paintscan_stages"].items()}
    assert params == {s: r.get("params") for s, r in b.attrs["paintscan_stages"].items()}
    assert_same_pyramids(expected, actual)


def assert_same_pyramids(expected, actual) -> None:
    """The OME-Zarr images of two archives (stage pyramids): every group's attributes and every array, bit for
    bit."""
    ome_a, ome_b = _ome_nodes(expected), _ome_nodes(actual)
    assert sorted(ome_a) == sorted(ome_b)
    for name, node in ome_a.items():
        other = ome_b[name]
        assert dict(node.attrs) == dict(other.attrs), name
        if hasattr(node, "dtype"):
            assert node.dtype == other.dtype, name
            assert np.array_equal(node[...], other[...], equal_nan=node.dtype.kind == "f"), name


def _ome_nodes(archive) -> dict:
    """The OME-Zarr images of an archive (stage pyramids): every group and array under ``ome/``, by path."""
    import zarr

    root = zarr.open_group(str(archive), mode="r", use_consolidated=False)
    return {name: node for name, node in root.members(max_depth=None) if name.startswith("ome/")}
