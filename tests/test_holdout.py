"""The held-out-direction check (``evaluation.holdout``): its model, its scan set, its scores."""

import os

import numpy as np
import pytest
import yaml

from paintscan_dask.errors import PaintscanError
from paintscan_dask.evaluation import holdout
from paintscan_dask.io.scanset import load_scanset
from paintscan_dask.model.conventions import light_vector


def test_a_flat_grey_surface_is_predicted_as_grey_times_its_shading():
    H = np.random.default_rng(1).uniform(0.0, 0.01, (6, 61))
    reflectance = np.full((61, 2, 3), 0.4)
    tilt = np.deg2rad(10.0)
    normal = np.broadcast_to(np.array([np.sin(tilt), 0.0, np.cos(tilt)])[:, None, None], (3, 2, 3))
    light = np.stack([light_vector(0.0, 45.0), light_vector(180.0, 30.0)])
    predicted = holdout.predicted_observations(reflectance, normal, H, light, np.array([45.0, 30.0]))
    assert predicted.shape == (2, 3, 2, 3)
    for k, (azimuth, incidence) in enumerate(((0.0, 45.0), (180.0, 30.0))):
        shading = normal[:, 0, 0] @ light_vector(azimuth, incidence) / np.cos(np.deg2rad(incidence))
        np.testing.assert_allclose(predicted[k, :, 1, 2], 0.4 * H[3 * k:3 * k + 3].sum(axis=1) * shading)


def test_medians_read_from_the_histograms_are_within_a_bin():
    values = np.random.default_rng(2).lognormal(np.log(0.05), 0.7, 100_000)
    counts = np.histogram(values, holdout.ERROR_BINS)[0]
    assert holdout._quantile(counts, 0.5) == pytest.approx(np.median(values), rel=0.025)
    signed = np.random.default_rng(3).normal(-0.01, 0.05, 100_000)
    over = np.histogram(signed[signed >= 0], holdout.ERROR_BINS)[0]
    under = np.histogram(-signed[signed < 0], holdout.ERROR_BINS)[0]
    assert holdout._signed_median(over, under) == pytest.approx(np.median(signed), rel=0.05)


def test_the_held_out_scan_set_lacks_one_direction_and_shares_the_files(full_run, tmp_path):
    out = holdout.holdout_scanset(full_run.scanset, 90.0, tmp_path / "held")
    scanset = load_scanset(out)
    original = load_scanset(full_run.scanset)
    assert list(scanset.directions_deg) == [d for d in original.directions_deg if d != 90.0]
    tif = next((full_run.scanset / "scans").glob("*.tif"))
    assert os.path.samefile(tif, out / "scans" / tif.name)
    with pytest.raises(PaintscanError, match="is the reference"):
        holdout.holdout_scanset(full_run.scanset, original.reference_direction, tmp_path / "ref")
    with pytest.raises(PaintscanError, match="no direction 10"):
        holdout.holdout_scanset(full_run.scanset, 10.0, tmp_path / "none")


def test_estimates_that_saw_the_direction_predict_it_closely(full_run, tmp_path):
    """The archive against itself: the model that fitted these scans must reproduce them (1.8-1.9 % median
    on this painting, against 6.1 % for direction 45 held out), the floor under the held-out comparison."""
    import xarray as xr
    import zarr

    from paintscan_dask import products

    scores = holdout.compare(full_run.archive, full_run.archive, 45.0, error_map=tmp_path / "errors.zarr")
    errors = zarr.open_array(str(tmp_path / "errors.zarr"), mode="r")[...]
    ds = xr.open_zarr(full_run.archive)
    x0, y0, x1, y1 = products.painting_extent(ds)
    inside = (ds.x.values[None, :] >= x0 - 1e-9) & (ds.x.values[None, :] <= x1 + 1e-9) \
        & (ds.y.values[:, None] >= y0 - 1e-9) & (ds.y.values[:, None] <= y1 + 1e-9)
    assert errors.shape == inside.shape and not np.isfinite(errors[~inside]).any()
    assert 0.5 < np.isfinite(errors[inside]).mean() <= 1  # selection keeps most observations
    assert 0.5 < np.nanmedian(errors) / np.mean([s.median_relative_error for s in scores]) < 2
    assert [s.lamp for s in scores] == ["white", "blue"]
    for score in scores:
        assert score.observations > 30_000
        assert score.median_relative_error < 0.04
        assert abs(score.median_signed_error) < 0.01
