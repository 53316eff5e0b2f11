"""The painting-adapted prior and the reflectance's sd: kernels on tiny inputs, then the archive of a run."""

import numpy as np
import pytest
import xarray as xr

from paintscan_dask.errors import PaintscanError
from paintscan_dask.kernels.adaptation import (_posterior_sd_numpy, coverage_scale, leave_one_out_shifts, mean_shift,
                                               null_space_projector, posterior_sd)
from paintscan_dask.model.priors import default_prior


@pytest.fixture(scope="module")
def H():
    wl = np.arange(400, 701, 5.0)
    return np.stack([np.exp(-0.5 * ((wl - c) / 30.0) ** 2) for c in (450, 490, 530, 570, 610, 640)])


def test_shift_is_what_the_bands_do_not_see(H):
    S = default_prior().covariance
    b = np.random.default_rng(1).normal(0, 0.02, 61)
    shift = null_space_projector(H, S, np.zeros(6)) @ b
    # noise-free: the shifted estimate predicts the same band values (H (I - K H) = 0)
    assert np.abs(H @ shift).max() < 1e-9 * np.abs(H @ b).max()
    assert np.abs(shift).max() > 0.1 * np.abs(b).max()
    # with noise the bands keep less of b: the shift grows toward b
    noisy = null_space_projector(H, S, np.full(6, 1.0)) @ b
    assert np.linalg.norm(noisy - b) < np.linalg.norm(shift - b)


def test_held_out_shift_ignores_its_own_point():
    rng = np.random.default_rng(2)
    residuals = rng.normal(0.01, 0.01, (7, 61))
    shifts = leave_one_out_shifts(residuals, np.eye(61))
    changed = residuals.copy()
    changed[3] += 5.0
    again = leave_one_out_shifts(changed, np.eye(61))
    np.testing.assert_array_equal(again[3], shifts[3])
    assert not np.allclose(again[0], shifts[0])  # the others do see it
    np.testing.assert_allclose(shifts[3], np.median(np.delete(residuals, 3, axis=0), axis=0))


def test_shift_needs_points():
    with pytest.raises(PaintscanError, match="at least"):
        mean_shift(np.full((1, 61), 0.1), np.eye(61))


def test_posterior_sd_against_the_full_covariance(H):
    S = default_prior().covariance
    noise = np.array([[1e-4] * 6, [1e-2] * 6, [1e-4, 1e-4, 1e-4, np.inf, np.inf, np.inf]])
    sd = posterior_sd(H, S, noise)
    for row, n in zip(sd, noise):
        observed = np.isfinite(n)
        Ho = H[observed]
        post = S - S @ Ho.T @ np.linalg.solve(Ho @ S @ Ho.T + np.diag(n[observed]), Ho @ S)
        np.testing.assert_allclose(row, np.sqrt(np.maximum(np.diag(post), 0)), rtol=1e-5, atol=1e-7)
    assert np.all(sd[0] <= sd[1] + 1e-12)  # less noise, smaller sd
    many = np.random.default_rng(6).uniform(1e-5, 1e-2, (300, 6))
    many[::7, 3:] = np.inf
    np.testing.assert_allclose(posterior_sd(H, S, many), _posterior_sd_numpy(H, S, many), rtol=1e-6, atol=1e-9)
    prior_sd = np.sqrt(np.diag(S))
    np.testing.assert_allclose(posterior_sd(H, S, np.full((1, 6), np.inf))[0], prior_sd, rtol=1e-6)
    # the bands see 450-650 nm: the sd there is far below the ends'
    assert sd[0][10:50].mean() < 0.5 * sd[0][[0, 1, -2, -1]].mean()


def test_coverage_scale_gives_68_percent():
    rng = np.random.default_rng(3)
    predicted = rng.uniform(0.5, 2.0, (5000, 3))
    errors = rng.normal(0, 3.0 * predicted)
    scale = coverage_scale(errors, predicted)
    assert scale == pytest.approx(3.0, rel=0.05)
    fresh = rng.normal(0, 3.0 * predicted)  # errors the scale was not fitted on
    assert np.mean(np.abs(fresh) <= scale * predicted) == pytest.approx(0.6827, abs=0.02)
    heavy = rng.standard_t(2, predicted.shape) * predicted  # not normal: still 68 % of them within
    assert np.mean(np.abs(heavy) <= coverage_scale(heavy, predicted) * predicted) == pytest.approx(0.6827, abs=0.01)


# ---- the archive of a run -------------------------------------------------------------------


@pytest.fixture(scope="module")
def archive(full_run):
    return xr.open_zarr(full_run.archive)


def test_archive_has_sd_and_held_out_points(archive):
    sd = archive.reflectance_sd
    assert sd.dims == ("sd_wavelength", "y", "x")
    assert sd.sd_wavelength.values.tolist() == list(range(400, 701, 25))
    assert sd.dtype == np.float16
    values = sd.values
    painting = np.isfinite(archive.reflectance.isel(wavelength=30).values)
    assert np.all(np.isfinite(values[:, painting]))
    middle, ends = np.nanmedian(values[2:11], axis=(1, 2)), np.nanmedian(values[[0, -1]], axis=(1, 2))
    assert ends.min() > np.median(middle) and ends.mean() > 1.5 * middle.mean()  # 450-650 nm against 400, 700
    assert "spectro points" in sd.attrs["calibrated_on"] and sd.attrs["calibration_scale"] > 0
    n = archive.sizes["spectro_point"]
    assert archive.spectro_held_out.shape == (n, 61)
    assert archive.reflectance.attrs["adapted_to_points"] == n
    assert np.any(archive.prior_shift.values != 0)


def test_held_out_estimates_are_scored(archive):
    from paintscan_dask.evaluation.metrics import spectro_errors

    scored = spectro_errors(archive)
    assert scored.held_out
    np.testing.assert_allclose(scored.estimate, archive.spectro_held_out.values)
    assert scored.sd.shape == (archive.sizes["spectro_point"], 61)
    # the held-out estimates differ from the archive's own, which used every point
    plain = spectro_errors(archive.drop_vars("spectro_held_out"))
    assert not plain.held_out and not np.allclose(plain.estimate, scored.estimate)


def test_reflectance_is_the_library_estimate_shifted(full_run, archive):
    from paintscan_dask.kernels.shading import reflectance_kernel
    from paintscan_dask.stages.observations import observations, stored
    import zarr

    obs = observations(full_run.archive, dtype="float32")
    normal = stored(zarr.open_group(str(full_run.archive), mode="r"), "normal")
    ys, xs = slice(100, 140), slice(120, 170)
    attrs = archive.reflectance.attrs
    noise = np.asarray(attrs["noise_variance"])
    dof = np.array([np.inf if v == "inf" else v for v in attrs["noise_dof"]], dtype=np.float64)
    plain = reflectance_kernel(obs.aligned[..., ys, xs].compute(), obs.valid[..., ys, xs].compute(),
                               normal[:, ys, xs].compute(), obs.light, obs.H, incidence_deg=obs.incidence_deg,
                               noise=noise, noise_dof=dof, metric_noise=noise / obs.aligned.shape[0])
    stored_values = archive.reflectance.isel(y=ys, x=xs).values
    expected = np.clip(plain + archive.prior_shift.values[:, None, None], 0, 1)
    assert np.nanmax(np.abs(stored_values - expected)) < 1e-4
    assert np.nanmax(np.abs(stored_values - plain)) > 1e-3


def test_sd_coverage_can_fail(archive, full_run):
    from paintscan_dask.evaluation.metrics import painting_mask, sd_coverage

    truth = xr.open_zarr(full_run.scanset / "truth.zarr")
    mask = painting_mask(truth, edge_px=8)
    cover = sd_coverage(archive, truth, mask)
    assert 0.3 < cover["all"] < 0.95
    narrow = archive.assign(reflectance_sd=archive.reflectance_sd * 1e-3)
    assert sd_coverage(narrow, truth, mask)["all"] < 0.1 * cover["all"]
    wide = archive.assign(reflectance_sd=archive.reflectance_sd * 1e3)
    assert sd_coverage(wide, truth, mask)["all"] > 0.99


def test_accessor_spectrum_sd(archive):
    import paintscan_dask  # noqa: F401  (registers ds.paintscan)

    pitch = archive.paintscan.pitch_mm
    row, col = 131, 157
    sd = archive.paintscan.spectrum_sd(col * pitch, row * pitch)
    assert sd.dims == ("wavelength",) and sd.sizes["wavelength"] == 61
    pixel = archive.reflectance_sd.isel(y=row, x=col).values
    assert sd.sel(wavelength=500).item() == pytest.approx(pixel[4], rel=1e-6)
    assert sd.sel(wavelength=510).item() == pytest.approx(0.6 * pixel[4] + 0.4 * pixel[5], rel=1e-6)


def test_adapt_to_points_recovers_a_common_bias(H):
    from paintscan_dask.stages.spectro_points import SD_WAVELENGTH_INDEX, SpectroPoints, adapt_to_points

    rng = np.random.default_rng(4)
    prior = default_prior()
    measured = prior.samples[rng.choice(len(prior), 9, replace=False)]
    pitch = 0.1
    xy = np.column_stack([np.arange(9) * 2.0 + 1.0, np.full(9, 3.0)])  # one point every 20 px
    points = SpectroPoints(xy, measured, 0.15, pitch)
    projector = null_space_projector(H, prior.covariance, np.full(6, 1e-4 / 8))
    bias = projector @ (0.03 * np.linspace(-1, 1, 61) ** 3)  # what the prior gets wrong where the bands are blind
    sd = np.full(len(SD_WAVELENGTH_INDEX), 0.01)

    def window(ys, xs):
        i = int(round(xs.start * pitch / 2.0))  # the point whose disc this window holds
        h, w = ys.stop - ys.start, xs.stop - xs.start
        noise = rng.normal(0, 0.0005, 61)
        return (np.broadcast_to((measured[i] - bias + noise)[:, None, None], (61, h, w)),
                np.broadcast_to(sd[:, None, None], (len(sd), h, w)))

    kwargs = {"shape": (60, 200), "H": H, "covariance": prior.covariance, "noise": np.full(6, 1e-4),
              "n_directions": 8, "bounded": False}
    adapted = adapt_to_points(points, window, adapt=True, **kwargs)
    np.testing.assert_allclose(adapted.shift, projector @ bias, atol=0.003)
    assert adapted.points_used == 9 and adapted.adapted
    # each held-out estimate moves by the others' shift, which removes the bias
    np.testing.assert_allclose(adapted.held_out, measured - bias + projector @ bias, atol=0.003)
    assert np.sqrt(((adapted.held_out - measured) ** 2).mean()) < 0.2 * np.sqrt((bias ** 2).mean())
    plain = adapt_to_points(points, window, adapt=False, **kwargs)
    assert not plain.adapted and np.all(plain.shift == 0)
    assert plain.sd_scale > adapted.sd_scale  # the library estimate's errors are larger
    assert adapt_to_points(None, window, adapt=True, **kwargs).points_used == 0
    off = SpectroPoints(xy + 100.0, measured, 0.15, pitch)  # every point off the painting
    assert not adapt_to_points(off, window, adapt=True, **kwargs).adapted


def test_one_fit_for_reflectance_and_sd(H):
    from paintscan_dask.kernels.shading import reflectance_and_sd_kernel, reflectance_kernel, reflectance_sd_kernel

    rng = np.random.default_rng(5)
    d, lamps, rows, cols = 4, 2, 5, 7
    az = np.deg2rad(np.arange(d) * 90.0)
    light = np.zeros((d, lamps, 3))
    light[..., 0], light[..., 1] = np.sin(np.pi / 4) * np.cos(az)[:, None], np.sin(np.pi / 4) * np.sin(az)[:, None]
    light[..., 2] = np.cos(np.pi / 4)
    aligned = rng.uniform(0.2, 0.8, (d, lamps, 3, rows, cols)).astype(np.float32)
    valid = np.ones((d, lamps, rows, cols), bool)
    valid[1:, 1, 0, 0] = False  # a pixel with one direction of lamp 2
    normal = np.zeros((3, rows, cols))
    normal[2] = 1.0
    Hb = np.vstack([H[:3], H[3:]])
    common = {"noise": np.full(6, 1e-4), "noise_dof": np.full(6, 3.0)}
    prior = default_prior()
    s, sd = reflectance_and_sd_kernel(aligned, valid, normal, light, Hb, covariance=prior.covariance,
                                      scale=0.5, shift=np.full(61, 0.01), **common)
    np.testing.assert_array_equal(s, reflectance_kernel(aligned, valid, normal, light, Hb, shift=np.full(61, 0.01),
                                                        **common))
    np.testing.assert_array_equal(sd, reflectance_sd_kernel(aligned, valid, normal, light, Hb,
                                                            covariance=prior.covariance, scale=0.5, **common))
    assert sd.shape == (61, rows, cols) and np.all(np.isfinite(sd))
