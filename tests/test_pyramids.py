"""Stage pyramids: OME-Zarr (NGFF 0.5) images inside the archive, validated by ome-zarr-models and ngff-zarr's
JSON schemas, read back level by level by ngff-zarr, checked against the archive and an area mean in numpy."""

from __future__ import annotations

import doctest
import shutil
import signal
import subprocess
import sys
import warnings
from pathlib import Path

import ngff_zarr
import numpy as np
import pytest
import xarray as xr
import zarr
from ome_zarr_models.v05 import Image

from paintscan_dask import products
from paintscan_dask.errors import ArchiveError, PaintscanError
from paintscan_dask.io import ngff
from paintscan_dask.io.verify import verify_archive
from paintscan_dask.pipeline import load_workflow, run
from paintscan_dask.stages import pyramids

from conftest import CHUNK, RUN_OPTIONS, assert_same_pyramids
from test_resume import KILL_BEFORE_WRITE

ROOT = Path(__file__).resolve().parents[1]
PYRAMID_CHUNK = 128
"""Levels of 263 x 300, 132 x 150 and 66 x 75 px in chunks of 128 px: ragged last chunks on the first two levels
(7 x 44 and 4 x 22 px)."""
OVERRIDES = [f"ingest.chunk={CHUNK}", f"estimate.chunk={CHUNK}", f"pyramids.chunk={PYRAMID_CHUNK}"]
CHANNELS = {"colour": 3, "albedo": None, "normal_map": 3, "height": None}


@pytest.fixture(scope="module")
def archive(full_run, tmp_path_factory):
    """A copy of the whole run's archive with its pyramids rewritten in 128 px chunks (the run's own are
    512 px: one level)."""
    target = tmp_path_factory.mktemp("pyramids") / "a.zarr"
    shutil.copytree(full_run.archive, target)
    run(full_run.scanset, target, workflow=load_workflow(overrides=OVERRIDES))
    return target


def _levels(archive, name):
    """Every level of image ``name`` as ngff-zarr reads it: (data, scale, translation) per level."""
    multiscales = ngff_zarr.from_ngff_zarr(str(archive / "ome" / name))
    return [(np.asarray(image.data), image.scale, image.translation) for image in multiscales.images]


def _decoded(codes, packing):
    """Codes -> values, NaN for the fill code, by a CF packing (a group's ``paintscan.encoding``)."""
    assert packing["dtype"] == codes.dtype.name
    values = codes * packing["scale_factor"] + packing["add_offset"]
    return np.where(codes == packing["_FillValue"], np.nan, values)


def _attrs(archive, name):
    return zarr.open_group(str(archive / "ome" / name), mode="r").attrs["paintscan"]


def _numpy_halve(values):
    """The NaN-aware mean of 2 x 2 px blocks over the last two axes, a partial block at the far edges the mean
    of what it has (NaN padding), in float64."""
    h, w = values.shape[-2:]
    padded = np.full(values.shape[:-2] + (h + h % 2, w + w % 2), np.nan)
    padded[..., :h, :w] = values
    blocks = padded.reshape(values.shape[:-2] + (padded.shape[-2] // 2, 2, padded.shape[-1] // 2, 2))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN blocks: NaN
        return np.nanmean(blocks, axis=(-3, -1))


def test_every_image_validates_as_ngff_05_with_axes_in_mm(archive):
    for name, channels in CHANNELS.items():
        group = zarr.open_group(str(archive / "ome" / name), mode="r")
        Image.from_zarr(group)  # arrays exist, dims and dimension_names match the axes
        ngff_zarr.validate(dict(group.attrs), version="0.5", model="image", strict=True)
        axes = group.attrs["ome"]["multiscales"][0]["axes"]
        assert [a["name"] for a in axes] == (["c"] if channels else []) + ["y", "x"]
        assert [a.get("unit") for a in axes if a["type"] == "space"] == ["millimeter", "millimeter"]
        assert len(group.attrs["ome"]["multiscales"][0]["datasets"]) == 3


def test_level_zero_is_the_archive_product(archive):
    ds = xr.open_zarr(archive)
    colour = _levels(archive, "colour")[0][0]
    expected = products.colour(ds).transpose("colour_channel", "y", "x").values
    assert colour.dtype == np.uint8 and colour.shape == expected.shape
    assert np.array_equal(colour == 0, np.isnan(expected))
    decoded = _decoded(colour, _attrs(archive, "colour")["encoding"])
    assert np.nanmax(np.abs(decoded - expected)) <= 0.5 / 254 + 1e-7  # half a code, float32 product
    # the archive's own 8-bit sRGB (from the unpacked reflectance): within both roundings, 1/255 together,
    # plus the reflectance packing (2^-16, times the sRGB slope 12.92 at most: 0.05 of a code)
    rgb = ds.rgb.transpose("rgb_channel", "y", "x").values.astype(np.float64)
    covered = colour != 0
    assert np.max(np.abs(decoded * 255 - rgb)[covered]) <= 1.05
    normal_map = _levels(archive, "normal_map")[0][0]
    normal = ds.normal.transpose("component", "y", "x").values
    assert np.array_equal(normal_map == 0, np.isnan(normal))
    assert _attrs(archive, "normal_map")["y_axis"] == "down"
    assert np.nanmax(np.abs(2 * _decoded(normal_map, _attrs(archive, "normal_map")["encoding"]) - 1 - normal)) \
        <= 1 / 254 + 1e-6  # half a code of (n + 1) / 2, twice
    assert _attrs(archive, "height")["units"] == "um"
    for name in ("albedo", "height"):
        level0 = _levels(archive, name)[0][0]
        assert level0.dtype == np.float32
        assert np.array_equal(level0, ds[name].values, equal_nan=True), name


@pytest.mark.parametrize("name", CHANNELS)
def test_each_level_is_the_area_mean_of_the_one_before_and_its_pixel_centres_lie_where_they_average(
        archive, name, full_run):
    ds = xr.open_zarr(full_run.archive)
    levels = _levels(archive, name)
    assert [data.shape[-2:] for data, _, _ in levels] == [(263, 300), (132, 150), (66, 75)]
    for (before, _, _), (data, _, _) in zip(levels, levels[1:]):
        if data.dtype.kind == "u":
            mean = _numpy_halve(np.where(before == 0, np.nan, before.astype(np.float64)))
            expected = np.where(np.isnan(mean), 0, np.rint(mean)).astype(data.dtype)
        else:
            expected = _numpy_halve(before.astype(np.float64)).astype(np.float32)
        assert np.array_equal(data, expected, equal_nan=True)
    for k, (data, scale, translation) in enumerate(levels):
        factor = 2 ** k
        for axis in ("y", "x"):
            centres = ds[axis].values  # level-0 pixel centres, mm
            whole = centres.size // factor
            averaged = centres[:whole * factor].reshape(whole, factor).mean(axis=1)
            assert np.allclose(translation[axis] + scale[axis] * np.arange(whole), averaged, rtol=0, atol=1e-12)


def test_plain_xarray_opens_the_root_dataset_as_without_the_pyramids(archive, tmp_path):
    without = tmp_path / "without.zarr"
    shutil.copytree(archive, without)
    shutil.rmtree(without / "ome")
    shutil.rmtree(without / "paintscan_progress" / "ome")
    zarr.consolidate_metadata(str(without))
    a, b = xr.open_zarr(archive), xr.open_zarr(without)
    assert sorted(a.variables) == sorted(b.variables) and not any(n.startswith("ome") for n in a.variables)
    for name in a.variables:
        assert (a[name].dims, a[name].dtype, a[name].attrs) == (b[name].dims, b[name].dtype, b[name].attrs), name


def test_verify_reads_the_pyramids_and_names_a_missing_chunk_or_level(archive, tmp_path):
    """One chunk deleted, one level removed: verify names both, and nothing else (every other chunk of the
    pyramids is read and found intact)."""
    damaged = tmp_path / "a.zarr"
    shutil.copytree(archive, damaged)
    (damaged / "ome" / "colour" / "1" / "c" / "0" / "1" / "0").unlink()
    shutil.rmtree(damaged / "ome" / "height" / "2")
    report = verify_archive(damaged)
    assert report.damaged == [("ome/colour/1", (0, 1, 0), "missing (would read as fill value)")]
    assert report.problems == ["stage pyramids is recorded complete but ome/height/2 is missing"]


def test_a_stage_killed_while_writing_a_level_resumes_to_the_same_store(archive, full_run, tmp_path):
    """Killed (SIGKILL) just before a chunk of the normal map's level 1 is written, after other products and
    levels finished; the rerun gives the pyramids of the uninterrupted stage, every array and attribute bit
    for bit (the stage writes nothing else)."""
    victim = tmp_path / "a.zarr"
    shutil.copytree(full_run.archive, victim)
    args = ["-q", "run", str(full_run.scanset), "-o", str(victim), *RUN_OPTIONS, "--set", OVERRIDES[-1]]
    killed = subprocess.run([sys.executable, "-c", KILL_BEFORE_WRITE, "a.zarr/ome/normal_map/1/c/0/1/1", "1", *args])
    assert killed.returncode == -signal.SIGKILL, "the kill point was never reached"
    assert zarr.open_group(str(victim), mode="r").attrs["paintscan_stages"]["pyramids"]["status"] == "running"
    run(full_run.scanset, victim, workflow=load_workflow(overrides=OVERRIDES))
    assert_same_pyramids(archive, victim)


def test_bad_parameters_and_missing_inputs_are_refused_in_one_line(tmp_path):
    with pytest.raises(PaintscanError, match=r"^stage pyramids: parameter chunk=8 is not allowed; give a whole "
                                             r"number from 16 to 4096$"):
        load_workflow(overrides=["pyramids.chunk=8"])
    with pytest.raises(PaintscanError, match="parameter colour_dtype='float32' is not allowed"):
        load_workflow(overrides=["pyramids.colour_dtype=float32"])
    empty = tmp_path / "a.zarr"
    zarr.open_group(str(empty), mode="w", attributes={"pixel_pitch_mm": 0.1})
    with pytest.raises(ArchiveError, match="reflectance, albedo, normal, height missing or unfinished"):
        pyramids.run(None, empty)


def test_the_kernels_on_tiny_arrays_with_holes_and_odd_sides():
    rng = np.random.default_rng(5)
    values = rng.uniform(-0.1, 1.1, (3, 5, 7))
    values[:, :2, :2] = np.nan  # a block without data
    values[1, 4, 3] = np.nan
    codes = pyramids.encode(values, "uint16")
    assert np.array_equal(codes == 0, np.isnan(values))
    assert np.nanmax(np.abs(_decoded(codes, pyramids.packing("uint16")) - np.clip(values, 0, 1))) <= 0.5 / 65534
    halved = pyramids.halve(codes)
    mean = _numpy_halve(np.where(codes == 0, np.nan, codes.astype(np.float64)))
    assert halved.shape == (3, 3, 4) and halved[0, 0, 0] == 0
    assert np.array_equal(halved, np.where(np.isnan(mean), 0, np.rint(mean)).astype(np.uint16))
    floats = values[0].astype(np.float32)
    assert np.array_equal(pyramids.halve(floats), _numpy_halve(floats.astype(np.float64)).astype(np.float32),
                          equal_nan=True)
    assert ngff.level_shapes((263, 300), 64) == [(263, 300), (132, 150), (66, 75), (33, 38)]
    assert ngff.level_shapes((64, 64), 64) == [(64, 64)]
    for module in (pyramids, ngff):
        assert doctest.testmod(module).failed == 0


def test_every_example_of_the_viewers_page_runs(archive, tmp_path, monkeypatch):
    """docs/viewers.md's Python examples, as doctests, on the archive placed where the page says."""
    (tmp_path / "demo").mkdir()
    (tmp_path / "demo" / "archive.zarr").symlink_to(archive)
    monkeypatch.chdir(tmp_path)
    result = doctest.testfile(str(ROOT / "docs" / "viewers.md"), module_relative=False, report=True)
    assert result.attempted >= 20 and result.failed == 0
