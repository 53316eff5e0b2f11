"""Reflectance estimation: combining observations, noise, estimators, dask layer, report helpers."""

from __future__ import annotations

import dask.array as da
import numpy as np
import pytest

from paintscan_dask.kernels import estimation, shading
from paintscan_dask.kernels import local_wiener as local
from paintscan_dask.kernels._local_wiener_compiled import _expm1_positive
from paintscan_dask.stages import reflectance as stage
from paintscan_dask.evaluation import spectro
from paintscan_dask.model.colour import delta_e2000, rmse
from paintscan_dask.model.conventions import WAVELENGTHS, painting_light_vector
from paintscan_dask.errors import PaintscanError
from paintscan_dask.model.instrument import response_matrix, responses_from_parts
from paintscan_dask.model.priors import DEFAULT_PRIOR_SETS, Prior, default_prior, km_mix, km_mixtures
from paintscan_dask.model.spectra import camera_sensitivities, illuminant_spd, reflectance_set

DIRECTIONS = np.arange(0, 360, 45)
N_WL = WAVELENGTHS.size


def blue_filter():
    return 0.12 + 0.88 / (1.0 + np.exp((WAVELENGTHS - 500.0) / 30.0))


@pytest.fixture(scope="module")
def H():
    lamps = [illuminant_spd("FL11"), illuminant_spd("FL3.15") * blue_filter()]
    return response_matrix(responses_from_parts(lamps, camera_sensitivities()))


@pytest.fixture(scope="module")
def small_prior():
    """A small prior (fast for the adaptive method): one measured set and its KM mixtures."""
    measured = reflectance_set("cie1995-tcs")
    return Prior(np.vstack([measured, km_mixtures(measured, concentrations=(0.5,))]), name="test")


def lights(incidence=45.0, lamp_azimuths=(0.0, 0.0)):
    return painting_light_vector(np.asarray(lamp_azimuths)[None, :], incidence, DIRECTIONS[:, None])


def stack_from_rho(rho, normal=None, incidence=45.0):
    """Lambertian observations (D, 2, 3, y, x) of band values rho (6, y, x) under the 8 directions."""
    light = lights(incidence)
    shade = shading.shading_factors(normal, light, incidence)  # (D, 2, y, x) or (D, 2, 1, 1)
    obs = rho.reshape(2, 3, *rho.shape[1:])[None] * shade[:, :, None]
    obs = np.broadcast_to(obs, (len(DIRECTIONS), 2, 3, *rho.shape[1:])).copy()
    valid = np.broadcast_to(shade > 0, (len(DIRECTIONS), 2, *rho.shape[1:])).copy()
    return obs, valid, light


# ------------------------------------------------------------------ combine_observations

def test_flat_surface_is_the_plain_direction_average():
    rng = np.random.default_rng(0)
    aligned = rng.uniform(0.5, 1.5, (8, 2, 3, 4, 5))
    valid = np.ones((8, 2, 4, 5), bool)
    rho, count = shading.combine_observations(aligned, valid, None, lights(), 45.0)
    assert rho.shape == (6, 4, 5) and count.shape == (2, 4, 5)
    np.testing.assert_allclose(rho, aligned.mean(axis=0).reshape(6, 4, 5))
    np.testing.assert_array_equal(count, 8)


@pytest.mark.parametrize("tilt", [(0.3, -0.2), (-0.5, 0.4), (0.0, 0.7)])
def test_shading_correction_makes_a_tilted_surface_read_as_the_flat_one(tilt):
    rho = np.linspace(0.5, 3.0, 6).reshape(6, 1, 1)
    n = np.array([-tilt[0], -tilt[1], 1.0])
    normal = (n / np.linalg.norm(n)).reshape(3, 1, 1)
    aligned, valid, light = stack_from_rho(rho, normal)
    assert not np.allclose(aligned.mean(axis=0).reshape(6, 1, 1), rho)  # the paper's average is off
    combined, count = shading.combine_observations(aligned, valid, normal, light, 45.0)
    np.testing.assert_allclose(combined, rho, rtol=1e-12)
    assert np.all(count < 8)


def test_weakly_lit_and_invalid_and_uncovered_observations_are_dropped():
    aligned = np.full((8, 2, 3, 1, 3), 1.0)
    valid = np.ones((8, 2, 1, 3), bool)
    aligned[0, 0, :, 0, 0] = 50.0  # a highlight that data selection dropped
    valid[0, 0, 0, 0] = False
    aligned[1, 0, 1, 0, 1] = np.nan  # uncovered, though marked valid
    valid[:, 1, 0, 2] = False  # no blue observation at all
    rho, count = shading.combine_observations(aligned, valid, None, lights(), 45.0)
    np.testing.assert_allclose(rho[:3, 0, :2], 1.0)
    assert count[0, 0, 0] == 7 and count[0, 0, 1] == 7
    assert np.all(np.isnan(rho[3:, 0, 2])) and count[1, 0, 2] == 0
    # a normal tilted so far from a lamp that n.l / cos i < MIN_SHADING: those observations go
    n = np.array([0.9, 0.0, 0.436])
    normal = np.broadcast_to((n / np.linalg.norm(n))[:, None, None], (3, 1, 3))
    shade = shading.shading_factors(normal, lights(), 45.0)
    _, count = shading.combine_observations(np.ones((8, 2, 3, 1, 3)), np.ones((8, 2, 1, 3), bool), normal, lights(), 45.0)
    np.testing.assert_allclose(count[0, 0, 0], np.sum(np.where(shade[:, 0, 0, 0] >= shading.MIN_SHADING,
                                                               shade[:, 0, 0, 0], 0) ** 2))


def test_shape_errors_name_the_argument():
    with pytest.raises(PaintscanError, match="valid"):
        shading.combine_observations(np.ones((8, 2, 3, 2, 2)), np.ones((8, 2, 2, 3), bool), None, lights())
    with pytest.raises(PaintscanError, match="light"):
        shading.combine_observations(np.ones((8, 2, 3, 2, 2)), np.ones((8, 2, 2, 2), bool), None, lights()[:4])


# ------------------------------------------------------------------ noise_variance

def test_noise_variance_recovers_the_simulated_noise():
    rng = np.random.default_rng(1)
    sigma = np.array([0.01, 0.02, 0.03, 0.015, 0.025, 0.005])
    rho = rng.uniform(1, 3, (6, 60, 60))
    n = np.array([0.2, -0.1, 1.0])
    normal = np.broadcast_to((n / np.linalg.norm(n))[:, None, None], (3, 60, 60))
    aligned, valid, light = stack_from_rho(rho, normal)
    aligned += sigma.reshape(1, 2, 3, 1, 1) * rng.standard_normal(aligned.shape)
    valid[rng.uniform(size=valid.shape) < 0.3] = False  # a mix of counts per pixel
    est = shading.noise_variance(aligned, valid, normal, light, 45.0)
    np.testing.assert_allclose(np.sqrt(est), sigma, rtol=0.05)


def test_noise_variance_without_repeats_is_nan():
    aligned = np.ones((8, 2, 3, 2, 2))
    valid = np.zeros((8, 2, 2, 2), bool)
    valid[0] = True
    assert np.all(np.isnan(shading.noise_variance(aligned, valid, None, lights())))


def test_prior_dof_recovers_the_spread_of_pixel_variances():
    """Pixel variances drawn from a scaled inverse chi^2 with d0 = 4, each seen through chi^2 with
    its own dof: the moment estimator finds d0; pixels that all share one variance give inf."""
    rng = np.random.default_rng(5)
    dof = rng.integers(1, 16, (2, 40000)).astype(float)
    true_var = 0.01 * 4.0 / rng.chisquare(4.0, dof.shape)
    s2 = true_var * rng.chisquare(dof) / dof
    np.testing.assert_allclose(shading.prior_dof_of(s2, dof), 4.0, rtol=0.15)
    alike = 0.01 * rng.chisquare(dof) / dof
    assert np.all(shading.prior_dof_of(alike, dof) > 50)


def test_noise_moments_evaluate_the_special_functions_once_per_distinct_dof_with_the_same_values():
    from scipy.special import digamma, polygamma
    from scipy.stats import chi2

    rng = np.random.default_rng(7)
    dof = rng.integers(1, 16, (2, 5000)).astype(float)
    s2 = 0.01 * rng.chisquare(dof) / dof
    s2[0, :7] = np.nan
    keep = np.isfinite(s2[0])
    expected = np.median(s2[0, keep] / (chi2.median(dof[0, keep]) / dof[0, keep]))
    assert shading.noise_variance_of(s2, dof)[0] == expected
    half = dof / 2.0
    np.testing.assert_array_equal(shading._per_value(digamma, half), digamma(half))
    np.testing.assert_array_equal(shading._per_value(lambda x: polygamma(1, x), half), polygamma(1, half))


def test_noise_dof_refuses_what_is_not_a_positive_number(H, small_prior):
    _, aligned, valid, normal, light = scene(H)
    for bad in ("many", 0.0, [1.0, 2.0]):
        with pytest.raises(PaintscanError, match="noise_dof"):
            stage.reflectance(aligned, valid, normal, light, H, prior=small_prior, noise=1e-4, noise_dof=bad)


def test_moderated_count_lowers_only_the_pixels_whose_observations_disagree():
    rng = np.random.default_rng(6)
    sigma = 0.01
    rho = np.full((6, 1, 2), 0.5)
    aligned, valid, light = stack_from_rho(rho)
    aligned += sigma * rng.standard_normal(aligned.shape)
    aligned[0, 0, :, 0, 1] *= 1.5  # one observation of lamp 0 off by half, at pixel (0, 1)
    obs, use, fit, count = shading._shading_fit(aligned, valid, None, light, 45.0, shading.MIN_SHADING)
    ss, dof = shading._residual_sums(obs, use, fit, count)
    moderated = shading.moderated_count(count, ss, dof, np.full(6, sigma**2), np.full(6, 2.0))
    assert moderated[0, 0, 1] < 0.05 * count[0, 0, 1]  # the spoiled lamp counts for little there
    np.testing.assert_allclose(moderated[1], count[1], rtol=0.6)  # lamp 1 and the clean pixel:
    np.testing.assert_allclose(moderated[0, 0, 0], count[0, 0, 0], rtol=0.6)  # noise-sized spread
    unchanged = shading.moderated_count(count, ss, dof, np.full(6, sigma**2), np.full(6, np.inf))
    np.testing.assert_array_equal(unchanged, count)


# ------------------------------------------------------------------ estimators

def test_wiener_without_noise_reproduces_rho_exactly(H, small_prior):
    rng = np.random.default_rng(2)
    rho = rng.uniform(0.2, 1.0, (6, 5)) * H.sum(axis=1)[:, None]
    s = estimation.estimate_reflectance(rho, H, method="wiener", prior=small_prior, noise=0.0)
    np.testing.assert_allclose(H @ s, rho, rtol=1e-9)


@pytest.mark.parametrize("method", list(estimation.METHODS))
def test_a_spectrum_in_the_span_of_the_prior_is_recovered(H, method):
    basis = reflectance_set("cie1995-tcs")[:4]
    prior = Prior(basis, name="four")
    s_true = np.array([0.3, 0.2, 0.3, 0.2]) @ basis  # convex: in the span and the affine hull
    s = estimation.estimate_reflectance(H @ s_true, H, method=method, prior=prior, noise=1e-10)
    np.testing.assert_allclose(s, s_true, atol=1e-4)


@pytest.mark.parametrize("method", list(estimation.METHODS))
def test_measured_spectra_are_estimated_closely_through_the_scanner(H, small_prior, method):
    truth = reflectance_set("nist-cqs")  # not in the prior
    s = estimation.estimate_reflectance((truth @ H.T).T, H, method=method, prior=small_prior, noise=1e-6)
    assert np.sqrt(np.mean((s.T - truth) ** 2, axis=1)).mean() < 0.06


@pytest.mark.parametrize("method", list(estimation.METHODS))
def test_nan_in_nan_out_dtype_and_dims_kept(H, small_prior, method):
    rho = np.tile((reflectance_set("nist-cqs")[:6] @ H.T).T[:, :, None], (1, 1, 2)).astype(np.float32)
    rho[:, 1, 1] = np.nan
    s = estimation.estimate_reflectance(rho, H, method=method, prior=small_prior, noise=1e-4)
    assert s.shape == (N_WL, 6, 2) and s.dtype == np.float32
    assert np.all(np.isnan(s[:, 1, 1]))
    assert np.isfinite(np.delete(s.reshape(N_WL, -1), 3, axis=1)).all()
    s64 = estimation.estimate_reflectance(rho.astype(np.float64), H, method=method, prior=small_prior, noise=1e-4)
    assert s64.dtype == np.float64


@pytest.mark.parametrize("method", ["wiener", "centred-wiener", "adaptive-wiener", "local-wiener"])
def test_lamp_fallback_uses_the_other_lamps_three_bands(H, small_prior, method):
    truth = reflectance_set("nist-cqs")[:3]
    rho = (truth @ H.T).T  # (6, 3)
    partial = rho.copy()
    partial[3:, 0] = np.nan  # no blue observation
    partial[:3, 1] = np.nan  # no white observation
    s = estimation.estimate_reflectance(partial, H, method=method, prior=small_prior, noise=1e-4)
    for pixel, bands in ((0, slice(0, 3)), (1, slice(3, 6))):
        alone = estimation.estimate_reflectance(rho[bands, pixel], H[bands], method=method, prior=small_prior,
                                        noise=1e-4)
        np.testing.assert_allclose(s[:, pixel], alone, rtol=1e-7, atol=1e-9)
    full = estimation.estimate_reflectance(rho[:, 2], H, method=method, prior=small_prior, noise=1e-4)
    np.testing.assert_allclose(s[:, 2], full, rtol=1e-7, atol=1e-9)


def test_plain_wiener_matches_eq6_written_out(H, small_prior):
    rho = H @ reflectance_set("nist-cqs")[0]
    sigma2 = np.array([1e-3, 2e-3, 1e-3, 5e-4, 1e-3, 3e-3])
    C = small_prior.correlation
    expected = C @ H.T @ np.linalg.solve(H @ C @ H.T + np.diag(sigma2), rho)
    s = estimation.estimate_reflectance(rho, H, method="wiener", prior=small_prior, noise=sigma2)
    np.testing.assert_allclose(s, expected, rtol=1e-10)


def test_count_divides_the_noise(H, small_prior):
    rho = (reflectance_set("nist-cqs")[:2] @ H.T).T
    sigma2 = np.full(6, 0.05)
    count = np.array([[8.0, 3.0], [5.0, 1.0]])
    s = estimation.estimate_reflectance(rho, H, method="wiener", prior=small_prior, noise=sigma2, count=count)
    for p in range(2):
        per_band = sigma2 / np.repeat(count[:, p], 3)
        alone = estimation.estimate_reflectance(rho[:, p], H, method="wiener", prior=small_prior, noise=per_band)
        np.testing.assert_allclose(s[:, p], alone, rtol=1e-10)
    # count 0 for a lamp is the fallback to the other lamp
    s0 = estimation.estimate_reflectance(rho, H, method="wiener", prior=small_prior, noise=sigma2,
                                 count=np.array([[8.0, 8.0], [0.0, 8.0]]))
    alone = estimation.estimate_reflectance(rho[:3, 0], H[:3], method="wiener", prior=small_prior, noise=sigma2[:3] / 8)
    np.testing.assert_allclose(s0[:, 0], alone, rtol=1e-10)


def test_bounded_methods_stay_in_0_1(H, small_prior):
    rho = np.array([[3.0, 0.01, 2.0, 0.0, 4.0, 0.2]]).T * H.sum(axis=1)[:, None] / 3
    for method in ("wiener-bounded", "centred-wiener-bounded", "adaptive-wiener-bounded", "local-wiener-bounded"):
        s = estimation.estimate_reflectance(rho, H, method=method, prior=small_prior, noise=1e-4)
        assert s.min() >= 0 and s.max() <= 1


def test_registry_refuses_an_unknown_method_listing_the_valid_ones(H):
    with pytest.raises(PaintscanError,
                       match="reflectance method 'wienner': choose one of 'wiener'.*'adaptive-wiener'"):
        estimation.estimate_reflectance(np.ones(6), H, method="wienner", noise=0.0)


def test_bad_noise_and_shapes_are_refused(H):
    with pytest.raises(PaintscanError, match="noise"):
        estimation.estimate_reflectance(np.ones(6), H, noise=None)
    with pytest.raises(PaintscanError, match="noise"):
        estimation.estimate_reflectance(np.ones(6), H, noise=-1.0)
    with pytest.raises(PaintscanError, match="noise"):
        estimation.estimate_reflectance(np.ones(6), H, noise=np.ones(4))
    with pytest.raises(PaintscanError, match="H must be"):
        estimation.estimate_reflectance(np.ones(5), H, noise=0.0)
    with pytest.raises(TypeError):
        estimation.estimate_reflectance(np.ones(6), H, noise=0.0, sigma=3)


# ------------------------------------------------------------------ priors

def test_default_prior_never_contains_the_simulators_paints():
    prior = default_prior()
    assert "colorchecker" not in prior.name and set(DEFAULT_PRIOR_SETS) <= set(prior.name.split("+"))
    for name in ("colorchecker", "colorchecker-ohta"):
        paints = reflectance_set(name)
        d = np.sqrt(((paints[:, None, :] - prior.samples[None]) ** 2).mean(-1)).min(axis=1)
        assert np.all(d > 1e-3)


def test_prior_moments_and_km_mixtures():
    samples = np.array([np.full(N_WL, 0.2), np.full(N_WL, 0.6)])
    prior = Prior(samples)
    np.testing.assert_allclose(prior.correlation, np.full((N_WL, N_WL), (0.04 + 0.36) / 2))
    np.testing.assert_allclose(prior.mean, 0.4)
    np.testing.assert_allclose(prior.covariance, 0.04, atol=1e-12)
    mixes = km_mixtures(samples, concentrations=(0.25, 0.75))
    assert mixes.shape == (2, N_WL)
    np.testing.assert_allclose(mixes[0], km_mix(0.2, 0.6, 0.25))
    assert 0.2 < mixes[0, 0] < mixes[1, 0] < 0.6 or 0.2 < mixes[1, 0] < mixes[0, 0] < 0.6
    with pytest.raises(PaintscanError, match="samples"):
        Prior(np.ones((3, 10)))


# ------------------------------------------------------------------ dask layer

def assert_equal_to_rounding(a, b):
    """The same missing values, and estimates within float32 rounding (measured: at most 5e-6)."""
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
    assert np.nanmax(np.abs(a - b)) < 1e-4


def scene(H, rows=13, cols=11, seed=3):
    rng = np.random.default_rng(seed)
    paints = reflectance_set("nist-cqs")
    truth = paints[rng.integers(0, len(paints), rows * cols)].T.reshape(N_WL, rows, cols)
    rho = np.einsum("bl,lyx->byx", H, truth)
    tx, ty = rng.uniform(-0.3, 0.3, (2, rows, cols))
    normal = np.stack([-tx, -ty, np.ones_like(tx)])
    normal /= np.linalg.norm(normal, axis=0)
    aligned, valid, light = stack_from_rho(rho, normal)
    aligned *= 1 + 0.003 * rng.standard_normal(aligned.shape)
    valid &= rng.uniform(size=valid.shape) > 0.1
    valid[:, 1, 0, 0] = False  # lamp fallback at one pixel
    valid[:, :, 1, 1] = False  # nothing at another
    aligned[:, :, :, 1, 1] = np.nan
    return truth, aligned, valid, normal, light


@pytest.mark.parametrize("method", ["wiener", "adaptive-wiener-bounded", "local-wiener-bounded"])
def test_chunked_equals_unchunked_and_dims(H, small_prior, method):
    truth, aligned, valid, normal, light = scene(H)
    noise = shading.noise_variance(aligned, valid, normal, light, 45.0)
    dof = shading.prior_dof_of(*shading.residual_variances(aligned, valid, normal, light, 45.0))
    # the dask layer builds local-wiener's metric for a pixel seen in all 8 directions, whatever the tile
    whole = shading.reflectance_kernel(aligned, valid, normal, light, H, method=method, prior=small_prior, noise=noise,
                                  noise_dof=dof, metric_noise=noise / 8)
    cube = da.from_array(aligned, chunks=(8, 2, 3, (5, 8), (4, 4, 3)))
    valid_lazy = da.from_array(valid, chunks=(8, 2, 7, 6))  # other chunks: rechunked to the cube's
    lazy = stage.reflectance(cube, valid_lazy, normal, light, H, method=method, prior=small_prior, noise=noise,
                          noise_dof=dof)
    assert lazy.dtype == np.float32 and lazy.shape == (N_WL, 13, 11)
    assert lazy.chunks == ((N_WL,), (5, 8), (4, 4, 3))
    out = lazy.compute(scheduler="threads")
    np.testing.assert_array_equal(out, whole)
    assert np.all(np.isnan(out[:, 1, 1])) and np.isfinite(out[:, 0, 0]).all()
    err = np.sqrt(np.mean((out - truth) ** 2, axis=0))
    assert np.nanmean(err) < 0.06
    again = stage.reflectance(cube, valid_lazy, normal, light, H, method=method, prior=small_prior, noise=noise,
                           noise_dof=dof)
    assert again.name == lazy.name


def test_dask_layer_measures_the_noise_when_not_given(H, small_prior):
    _, aligned, valid, normal, light = scene(H)
    cube = da.from_array(aligned, chunks=(8, 2, 3, 7, 6))
    lazy = stage.reflectance(cube, valid, normal, light, H, method="wiener", prior=small_prior)
    direct = stage.noise_model_dask(cube, valid, normal, light, 45.0).variance  # one window: the whole 13 x 11
    np.testing.assert_allclose(direct, shading.noise_variance(aligned, valid, normal, light, 45.0), rtol=1e-12)
    assert lazy.compute().shape == (N_WL, 13, 11)


def test_dask_layer_refuses_split_stacks_and_unknown_methods(H):
    _, aligned, valid, normal, light = scene(H)
    with pytest.raises(PaintscanError, match="one chunk"):
        stage.reflectance(da.from_array(aligned, chunks=(4, 2, 3, 7, 6)), valid, normal, light, H, noise=0.0)
    with pytest.raises(PaintscanError, match="choose one of"):
        stage.reflectance(aligned, valid, normal, light, H, noise=0.0, method="best")


def test_rgb_preview_chunked_equals_kernel():
    rng = np.random.default_rng(4)
    refl = rng.uniform(0, 1, (N_WL, 9, 10)).astype(np.float32)
    refl[:, 2, 3] = np.nan
    lazy = stage.rgb_preview(da.from_array(refl, chunks=(N_WL, (4, 5), (6, 4))))
    assert lazy.dtype == np.uint8 and lazy.shape == (9, 10, 3) and lazy.chunks == ((4, 5), (6, 4), (3,))
    from paintscan_dask.model.colour import srgb_preview_kernel

    np.testing.assert_array_equal(lazy.compute(), srgb_preview_kernel(refl))
    white = stage.rgb_preview(da.ones((N_WL, 2, 2), chunks=(N_WL, 1, 2))).compute()
    assert np.all(white == 255)


# ------------------------------------------------------------------ report helpers

def test_spectro_point_errors_sample_discs_in_the_painting_frame():
    pitch = 0.1
    left, right = reflectance_set("nist-cqs")[:2]
    refl = np.empty((N_WL, 40, 60))
    refl[:, :, :30] = left[:, None, None]  # x < 3 mm
    refl[:, :, 30:] = right[:, None, None]
    refl[:, 30:, 45:] = np.nan  # an uncovered corner
    xy = np.array([[1.0, 2.0], [4.5, 1.0], [5.5, 3.5], [100.0, 100.0]])  # (x_mm, y_mm)
    measured = np.stack([left, right, right, right])
    result = spectro.spectro_point_errors(da.from_array(refl, chunks=(N_WL, 20, 20)), xy, measured,
                                     pitch_mm=pitch, radius_mm=0.5)
    np.testing.assert_allclose(result.rmse[:2], 0.0, atol=1e-12)
    np.testing.assert_allclose(result.de2000[:2], 0.0, atol=1e-9)
    assert np.isnan(result.rmse[2]) and np.isnan(result.rmse[3])  # uncovered, off the painting
    assert result.mean_rmse == pytest.approx(0.0, abs=1e-12)
    # a disc straddling the edge averages both paints
    mixed = spectro.sample_discs(refl, [[3.0, 1.0]], pitch_mm=pitch, radius_mm=0.5)[0]
    assert np.all(mixed >= np.minimum(left, right) - 1e-12) and np.all(mixed <= np.maximum(left, right) + 1e-12)


def test_plot_spectro_points_draws_a_panel_per_point():
    s = reflectance_set("nist-cqs")[:7]
    comparison = spectro.SpectroComparison(np.zeros((7, 2)), s * 0.95, s, np.full(7, 0.01), np.full(7, 0.5))
    fig = spectro.plot_spectro_points(comparison, columns=4)
    panels = [ax for ax in fig.axes if ax.axison]
    assert len(panels) == 7 and len(fig.axes) == 8
    assert len(panels[0].lines) == 2


def test_noise_variance_with_lamps_of_different_coverage():
    rng = np.random.default_rng(5)
    rho = rng.uniform(1, 2, (6, 30, 30))
    aligned, valid, light = stack_from_rho(rho)
    aligned += 0.01 * rng.standard_normal(aligned.shape)
    valid[:, 1, :20] = False  # the blue lamp covers a third of the tile
    est = shading.noise_variance(aligned, valid, None, light)
    np.testing.assert_allclose(np.sqrt(est), 0.01, rtol=0.1)


# ------------------------------------------------------------------ held-out accuracy of the default

@pytest.fixture(scope="module")
def held_out(H):
    """The simulator's paints (never in the default prior) and KM mixtures of them, through the
    scanner's H with 8 noisy observations each (0.3 % of white per observation), averaged."""
    rng = np.random.default_rng(0)
    cc = reflectance_set("colorchecker")
    pairs = np.array([rng.choice(len(cc), 2, replace=False) for _ in range(200)])
    mixes = km_mix(cc[pairs[:, 0]], cc[pairs[:, 1]], rng.uniform(0.25, 0.75, 200)[:, None])
    sigma = 0.003 * 0.9 * H.sum(axis=1)
    sets = {}
    for name, truth in (("measured", np.vstack([cc, reflectance_set("colorchecker-ohta")])), ("km", mixes)):
        rho = (truth @ H.T).T
        rho = (rho[None] + sigma[None, :, None] * rng.standard_normal((8,) + rho.shape)).mean(axis=0)
        sets[name] = (rho, truth)
    return sets, sigma**2 / 8


def _scores(H, held_out, method):
    sets, noise = held_out
    out = {}
    for name, (rho, truth) in sets.items():
        s = estimation.estimate_reflectance(rho, H, method=method, noise=noise).T
        out[name] = (rmse(s, truth).mean(), delta_e2000(s, truth).mean())
    return out


# thresholds that adaptive-wiener-bounded (0.0242 / 0.667 and 0.0194 / 0.680)
# also meets and the paper's plain Wiener estimate (0.0301 / 0.897 and 0.0235 / 0.840) does not
HELD_OUT_LIMITS = {"measured": (0.0255, 0.72), "km": (0.0205, 0.72)}


@pytest.mark.parametrize("method", [estimation.DEFAULT_METHOD, "adaptive-wiener-bounded"])
def test_default_accuracy_on_paints_the_prior_never_saw(H, held_out, method):
    for name, (e, de) in _scores(H, held_out, method).items():
        limit_rmse, limit_de = HELD_OUT_LIMITS[name]
        assert e < limit_rmse and de < limit_de, (name, e, de)


def test_default_is_no_less_accurate_than_adaptive_wiener(H, held_out):
    new = _scores(H, held_out, estimation.DEFAULT_METHOD)
    old = _scores(H, held_out, "adaptive-wiener-bounded")
    for name in new:
        assert new[name][0] <= old[name][0] + 2e-4 and new[name][1] <= old[name][1] + 0.01, (name, new, old)


def test_plain_wiener_misses_the_held_out_limits(H, held_out):
    scores = _scores(H, held_out, "wiener-bounded")
    assert all(scores[n][0] > HELD_OUT_LIMITS[n][0] for n in scores)  # the limits can fail


# ------------------------------------------------------------------ local-wiener

def _local_reference(rho, H, prior, noise):
    """local-wiener written out per pixel in float64 from the index's cells (no batching, no float32)."""
    observed = np.ones(H.shape[0], bool)
    ix = local._local_index(prior, H, observed, np.median(noise, axis=0))
    Z = (prior.samples @ H.T) @ ix.L
    C = prior.correlation
    out = []
    for r, nz in zip(rho, noise):
        z = r @ ix.L
        c = np.argmin(((ix.centres - z) ** 2).sum(axis=1))
        cand = ix.candidates[c]
        d2 = ((Z[cand] - z) ** 2).sum(axis=1)
        w = np.maximum(np.expm1((ix.radius2[c] + ((z - ix.centres[c]) ** 2).sum() - d2) / (2 * ix.width2[c])), 0)
        S = prior.samples[cand]
        M = local.LOCAL_BLEND * (S.T * w) @ S / w.sum() + (1 - local.LOCAL_BLEND) * C
        out.append(M @ H.T @ np.linalg.solve(H @ M @ H.T + np.diag(nz), r))
    return np.array(out)


def test_local_wiener_matches_its_definition_written_out(H):
    rng = np.random.default_rng(7)
    prior = default_prior()
    truth = km_mix(*reflectance_set("colorchecker")[rng.integers(0, 24, (2, 40))], rng.uniform(0, 1, (40, 1)))
    sigma2 = (0.003 * 0.9 * H.sum(axis=1)) ** 2 / rng.uniform(2, 8, (40, 1))  # per-pixel noise, as from counts
    rho = truth @ H.T + np.sqrt(sigma2) * rng.standard_normal((40, 6))
    fast = local.local_wiener(rho, H, prior, sigma2)
    np.testing.assert_allclose(fast, _local_reference(rho, H, prior, sigma2), atol=2e-5)


def test_local_wiener_is_per_pixel_whatever_the_batch(H, small_prior):
    """Row order and the other rows (other cells) leave a pixel's estimate unchanged: the compiled kernel
    takes one pixel at a time and its cell search is exact."""
    rng = np.random.default_rng(8)
    truth = km_mix(*reflectance_set("nist-cqs")[rng.integers(0, 15, (2, 3000))], rng.uniform(0, 1, (3000, 1)))
    rho = truth @ H.T
    noise = np.full_like(rho, 1e-4)
    whole = local.local_wiener(rho, H, small_prior, noise)
    perm = rng.permutation(len(rho))
    np.testing.assert_array_equal(local.local_wiener(rho[perm], H, small_prior, noise), whole[perm])
    for rows in (slice(0, 7), slice(5, 6)):  # a few pixels, one pixel
        np.testing.assert_array_equal(local.local_wiener(rho[rows], H, small_prior, noise[rows]), whole[rows])


def test_numpy_local_rows_change_by_float32_rounding_with_the_batch(H, small_prior, monkeypatch):
    """The NumPy reference: BLAS rounds a row by its place in the block, far below the estimation error (~0.01)."""
    rng = np.random.default_rng(8)
    truth = km_mix(*reflectance_set("nist-cqs")[rng.integers(0, 15, (2, 3000))], rng.uniform(0, 1, (3000, 1)))
    rho = truth @ H.T
    noise = np.full_like(rho, 1e-4)
    ix = local._local_index(small_prior, H, np.ones(6, bool), np.median(noise, axis=0))
    whole = local._local_rows(rho, noise, ix)
    perm = rng.permutation(len(rho))
    assert_equal_to_rounding(local._local_rows(rho[perm], noise, ix), whole[perm])
    monkeypatch.setattr(local, "_CHUNK", 256)  # cells split across chunks
    assert_equal_to_rounding(local._local_rows(rho, noise, ix), whole)


def test_compiled_local_rows_run_in_one_memory_layout(H, small_prior):
    """Fortran-ordered rows (a transposed block) reach the compiled kernel C-ordered: numba compiles one version."""
    rng = np.random.default_rng(3)
    rho = (reflectance_set("nist-cqs")[rng.integers(0, 15, 50)] @ H.T).T.copy().T  # (P, 6), Fortran order
    noise = np.asfortranarray(np.full_like(rho, 1e-4))
    assert rho.flags.f_contiguous and not rho.flags.c_contiguous
    estimate = local.local_wiener(rho, H, small_prior, noise)
    np.testing.assert_array_equal(estimate, local.local_wiener(np.ascontiguousarray(rho), H, small_prior,
                                                               np.ascontiguousarray(noise)))
    from paintscan_dask.kernels._local_wiener_compiled import _local_rows_kernel

    assert {signature[0].layout for signature in _local_rows_kernel.signatures} == {"C"}


def test_local_wiener_far_from_the_prior_stays_finite(H):
    prior = default_prior()
    rho = reflectance_set("colorchecker")[:4] @ H.T
    odd = np.vstack([rho, rho[0] * [300, 0.01, 5, 0.2, 400, 1], -30 * rho[1]])  # far from every sample
    noise = np.full_like(odd, 1e-4)
    s = local.local_wiener(odd, H, prior, noise)
    assert np.isfinite(s).all()
    assert_equal_to_rounding(s[:4], local.local_wiener(rho, H, prior, noise[:4]))


def test_dask_layer_shares_local_wiener_cells_between_tiles(H, small_prior):
    """One set of cells per band pattern for the whole painting, not one per tile's noise statistics."""
    _, aligned, valid, normal, light = scene(H)
    noise = shading.noise_variance(aligned, valid, normal, light, 45.0)
    prior = Prior(small_prior.samples, name="fresh")  # an empty cache
    cube = da.from_array(aligned, chunks=(8, 2, 3, 3, 3))  # 5 x 4 tiles with different mixes of counts
    stage.reflectance(cube, valid, normal, light, H, method="local-wiener-bounded", prior=prior,
                   noise=noise).compute(scheduler="threads")
    patterns = {k[2] for k in prior._cache if k[0] == "local"}
    assert len(patterns) == 2  # all six bands, and the white lamp's alone (pixel 0, 0)
    assert sum(1 for k in prior._cache if k[0] == "local") == 2


# ------------------------------------------------------------------ compiled kernels against their NumPy references

def _odd_rows(H, rows=37, cols=23, seed=11):
    """rho (P, 6) and per-pixel noise of an odd, non-square patch of KM mixtures, some far from the prior."""
    rng = np.random.default_rng(seed)
    cc = reflectance_set("colorchecker")
    truth = km_mix(*cc[rng.integers(0, 24, (2, rows * cols))], rng.uniform(0, 1, (rows * cols, 1)))
    sigma2 = (0.003 * 0.9 * H.sum(axis=1)) ** 2 / rng.integers(1, 9, (rows * cols, 1))
    rho = truth @ H.T + np.sqrt(sigma2) * rng.standard_normal((rows * cols, 6))
    rho[::97] *= rng.uniform(0.2, 3.0, (len(rho[::97]), 6))  # off the paints' manifold
    return rho, sigma2


@pytest.mark.parametrize("observed", [slice(None), slice(0, 3), slice(3, 6)])
def test_compiled_local_rows_equal_the_numpy_ones_to_float32_rounding(H, observed):
    prior = default_prior()
    rho, sigma2 = _odd_rows(H)
    mask = np.zeros(6, bool)
    mask[observed] = True
    ix = local._local_index(prior, H, mask, np.median(sigma2, axis=0))
    rho, sigma2 = rho[:, observed], sigma2[:, observed]
    fast = local._local_rows_compiled(rho, sigma2, ix)
    reference = local._local_rows(rho, sigma2, ix)
    assert fast.dtype == np.float32 and fast.shape == reference.shape
    diff = np.abs(fast - reference).max(axis=1)
    # both round in float32 (weights, moments, estimates): measured 1.5e-5 at worst here, 3.1e-5 over the
    # 512 x 512 block of the 2048 px run (99.9 % of its pixels within 1.4e-6)
    assert diff.max() < 5e-5 and np.quantile(diff, 0.99) < 2e-6


def test_compiled_local_rows_hand_singular_systems_to_the_pseudo_inverse(H):
    prior = Prior(np.vstack([np.full(N_WL, 0.5), np.linspace(0.2, 0.8, N_WL)]), name="rank two")
    rho = np.array([[0.5, 0.5, 0.5, 0.5, 0.5, 0.5]]) * H.sum(axis=1)
    noise = np.zeros_like(rho)
    ix = local._local_index(prior, H, np.ones(6, bool), np.full(6, 1e-8))
    fast = local._local_rows_compiled(rho, noise, ix)
    assert np.isfinite(fast).all()
    np.testing.assert_array_equal(fast, local._local_rows(rho, noise, ix))


def test_nearest_cells_equal_the_kd_tree(H):
    prior = default_prior()
    rho, sigma2 = _odd_rows(H, seed=12)
    ix = local._local_index(prior, H, np.ones(6, bool), np.median(sigma2, axis=0))
    z = np.vstack([rho, 40 * rho[:5], -rho[:5]]) @ ix.L  # the last ten beyond every cell's neighbour list
    cell, delta = local._nearest_cells(z, ix)
    tree_delta, tree_cell = ix.tree.query(z)
    np.testing.assert_array_equal(cell, tree_cell)
    np.testing.assert_allclose(delta, tree_delta, rtol=1e-12)


def test_compiled_expm1_within_float32_rounding():
    x = np.concatenate([np.geomspace(1e-30, 0.35, 500), np.linspace(0.35, 88.0, 5000)]).astype(np.float32)
    out = np.empty(len(x), np.float32)
    _expm1_positive(x, len(x), np.empty(len(x), np.int32), out)
    exact = np.expm1(x.astype(np.float64))
    assert np.abs(out / exact - 1).max() < 5e-7  # 4 float32 roundings


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
@pytest.mark.parametrize("moderate", [True, False])
def test_compiled_combine_equals_the_numpy_fit(H, dtype, moderate):
    _, aligned, valid, normal, light = scene(H, rows=13, cols=11)
    aligned = aligned.astype(dtype)
    noise = shading.noise_variance(aligned, valid, normal, light, 45.0)
    dof = shading.prior_dof_of(*shading.residual_variances(aligned, valid, normal, light, 45.0)) if moderate else None
    for n in (normal, None):
        rho, count = shading._combined_moderated(aligned, valid, n, light, 45.0, noise=noise, noise_dof=dof)
        expected_rho, raw = shading.combine_observations(aligned, valid, n, light, 45.0)
        obs, use, fit, den = shading._shading_fit(aligned, valid, n, light, 45.0, shading.MIN_SHADING)
        expected = shading.moderated_count(den, *shading._residual_sums(obs, use, fit, den), noise, dof) if moderate \
            else den
        assert rho.dtype == expected_rho.dtype
        np.testing.assert_allclose(rho, expected_rho, rtol=1e-6)  # float32 rounding of sums in another order
        np.testing.assert_array_equal(np.isnan(rho), np.isnan(expected_rho))
        np.testing.assert_allclose(count, expected, rtol=1e-12)
