"""The one-pass stage ``estimate`` against the stages it fuses, run one after the other."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import xarray as xr

from paintscan_dask.io import archive as archive_io
from paintscan_dask.io.blockstore import PROGRESS_GROUP
from paintscan_dask.pipeline import load_workflow, run
from paintscan_dask.simulate import simulate_scanset
from paintscan_dask.stages.observations import observations

SHAPE = (157, 190)
CHUNK = 64
"""Blocks of 64 px: 3 x 3 blocks, the last row 29 px tall and the last column 62 px wide."""
PER_PIXEL = ("valid", "normal", "albedo", "reflectance", "rgb")


@pytest.fixture(scope="module")
def painting(tmp_path_factory):
    return simulate_scanset(tmp_path_factory.mktemp("estimate") / "scanset", size=SHAPE, seed=23,
                            geometry="opposite")


@pytest.fixture(scope="module")
def registered(painting, tmp_path_factory):
    """The painting ingested and registered: what both ways of estimating start from."""
    workflow = load_workflow("archive", overrides=["ingest.chunk=128"])
    for stage in ("estimate", "height", "pyramids"):
        workflow.stages.pop(stage)
    return run(painting, tmp_path_factory.mktemp("registered") / "archive.zarr", workflow=workflow)


def _run(painting, registered, archive, workflow):
    shutil.copytree(registered, archive)
    for stage in ("height", "pyramids"):
        workflow.stages.pop(stage)
    return xr.open_zarr(run(painting, archive, workflow=workflow))


@pytest.fixture(scope="module")
def stepwise(painting, registered, tmp_path_factory):
    """warp (float32: the one pass keeps float32 observations), select, normals and reflectance in turn."""
    workflow = load_workflow("stepwise", overrides=[f"warp.chunk={CHUNK}", "warp.dtype=float32", "ingest.chunk=128"])
    return _run(painting, registered, tmp_path_factory.mktemp("stepwise") / "archive.zarr", workflow)


def _one_pass(painting, registered, archive, *overrides):
    return _run(painting, registered, archive,
                load_workflow("archive", overrides=[f"estimate.chunk={CHUNK}", "ingest.chunk=128", *overrides]))


def test_one_pass_equals_the_stages_one_after_the_other(painting, registered, stepwise, tmp_path):
    """Bit for bit, with the observations it keeps (store_aligned) equal to those the warp stores."""
    fused = _one_pass(painting, registered, tmp_path / "fused.zarr", "estimate.store_aligned=true",
                      "estimate.aligned_dtype=float32")
    for name in PER_PIXEL + ("aligned", "saturated"):
        assert fused[name].dims == stepwise[name].dims and fused[name].dtype == stepwise[name].dtype, name
        assert fused[name].attrs == stepwise[name].attrs, name
        np.testing.assert_array_equal(fused[name].values, stepwise[name].values, err_msg=name)
    assert np.isfinite(fused.reflectance.values).mean() > 0.3  # the painting's pixels, not only fill values


@pytest.fixture(scope="module")
def one_pass(painting, registered, tmp_path_factory):
    """The default: estimate without storing aligned."""
    archive = tmp_path_factory.mktemp("one_pass") / "archive.zarr"
    assert "aligned" not in _one_pass(painting, registered, archive)
    return archive


def test_readers_recompute_the_observations_it_did_not_store(one_pass, stepwise):
    obs = observations(one_pass)
    assert obs.aligned.dtype == np.float16  # the warp's default dtype
    lazy = observations(one_pass, dtype="float32").aligned
    np.testing.assert_array_equal(lazy.compute(), stepwise.aligned.values)
    np.testing.assert_array_equal(obs.valid.compute(), stepwise.valid.values)


def test_an_interrupted_pass_goes_on_from_its_finished_blocks(painting, one_pass, stepwise, tmp_path):
    """A rerun computes only the blocks not marked written: here every block's data is wiped and one
    block's markers are cleared, so only that block comes back."""
    import zarr

    archive = tmp_path / "fused.zarr"
    shutil.copytree(one_pass, archive)
    group = zarr.open_group(str(archive), mode="r+")
    for name in PER_PIXEL:
        y = stepwise[name].dims.index("y")
        group[name][...] = group[name].fill_value
        group[f"{PROGRESS_GROUP}/{name}"][(slice(None),) * y + (1, 2)] = False
    records = dict(group.attrs["paintscan_stages"])
    records["estimate"] = {**records["estimate"], "status": "running"}  # as if killed during the stage
    group.attrs["paintscan_stages"] = records
    again = xr.open_zarr(run(painting, archive, workflow=load_workflow(
        "archive", overrides=[f"estimate.chunk={CHUNK}", "ingest.chunk=128"]), stages=["estimate"]))
    for name in PER_PIXEL:
        y = stepwise[name].dims.index("y")
        block = (slice(None),) * y + (slice(CHUNK, 2 * CHUNK), slice(2 * CHUNK, None))
        np.testing.assert_array_equal(again[name].values[block], stepwise[name].values[block], err_msg=name)
        first = (slice(None),) * y + (slice(0, CHUNK), slice(0, CHUNK))
        wiped = np.asarray(group[name][...])[first]
        np.testing.assert_array_equal(wiped, np.full_like(wiped, group[name].fill_value), err_msg=name)


def test_reflectance_is_stored_to_within_half_a_code_and_plain_xarray_decodes_it(one_pass):
    import zarr

    rng = np.random.default_rng(5)
    values = np.concatenate([rng.uniform(-0.5, 1.4999, 10000), [-0.7, 2.0, np.nan]])
    back = archive_io.unpack_reflectance(archive_io.pack_reflectance(values))
    step = archive_io.REFLECTANCE_PACKING["scale_factor"]
    assert np.max(np.abs(back[:-3] - values[:-3])) <= step / 2
    assert back[-3] == -0.5 and back[-2] == np.float32(65534 * step - 0.5) and np.isnan(back[-1])  # clipped, NaN kept
    codes = zarr.open_array(str(one_pass), path="reflectance", mode="r")[...]
    decoded = xr.open_zarr(one_pass).reflectance
    assert codes.dtype == np.uint16 and decoded.attrs["units"] == "1"
    np.testing.assert_array_equal(decoded.values, archive_io.unpack_reflectance(codes))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_the_compiled_packing_equals_its_numpy_reference(dtype):
    """Every code, on values around each rounding boundary (half-way between codes), out of range, NaN, +-inf,
    in a non-contiguous array of any shape."""
    step = archive_io.REFLECTANCE_PACKING["scale_factor"]
    rng = np.random.default_rng(6)
    halves = (rng.integers(0, 65535, 20000) + 0.5) * step - 0.5
    values = np.concatenate([rng.uniform(-0.6, 1.6, 20000), halves, np.nextafter(halves, 2), np.nextafter(halves, -2),
                             [np.nan, np.inf, -np.inf, -0.5, 1.5, 0.0]]).astype(dtype)
    cube = values[: 3 * 7 * 2857].reshape(3, 7, 2857)[:, ::2, 1:]
    for v in (values, cube):
        np.testing.assert_array_equal(archive_io.pack_reflectance(v), archive_io._pack_reflectance_numpy(v))
