"""Data selection: registry, NaN / saturation, shadows and highlights under either lamp geometry."""

from __future__ import annotations

import dask.array as da
import numpy as np
import pytest

from paintscan_dask.model.conventions import light_vector
from paintscan_dask.errors import PaintscanError
from paintscan_dask.kernels.selection import (METHODS, estimate_noise, lambertian_select, median_over_directions,
                                              ratio_select, select_observations)
from paintscan_dask.stages.select import valid_cube

DIRECTIONS = np.arange(0, 360, 45.0)


def lights(lamp_azimuths):
    """(8, L, 3) light vectors in the painting frame for lamps at ``lamp_azimuths`` in the scanner."""
    return np.stack([light_vector(np.asarray(lamp_azimuths) - d) for d in DIRECTIONS])


def scene(light, *, shape=(40, 50), seed=0, noise=0.005):
    """Lambertian pixels with random normals (<= 30 degrees tilt) and colours, plus known spoilers.

    Returns aligned (8, L, 3, *shape), and the masks of injected shadows and highlights (8, L, *shape).
    """
    rng = np.random.default_rng(seed)
    tilt = np.deg2rad(rng.uniform(0, 30, shape))
    azimuth = rng.uniform(0, 2 * np.pi, shape)
    normal = np.stack([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), np.cos(tilt)])
    colour = rng.uniform(0.2, 1.0, (light.shape[1], 3) + shape)
    shade = np.clip(np.einsum("dlc,c...->dl...", light, normal), 0, None) / np.cos(np.pi / 4)
    aligned = colour[None] * shade[:, :, None]
    aligned *= 1 + noise * rng.standard_normal(aligned.shape)
    shadow = np.zeros(shade.shape, bool)
    highlight = np.zeros(shade.shape, bool)
    # one cast shadow and one highlight per pixel, in random directions, shared by the lamps
    # that light from the same side (same light vector)
    j_shadow = rng.integers(0, 8, shape)
    j_high = (j_shadow + rng.integers(2, 7, shape)) % 8
    rows, cols = np.indices(shape)
    for k in range(light.shape[1]):
        shadow[j_shadow, k, rows, cols] = True
        highlight[j_high, k, rows, cols] = True
    aligned = np.where(shadow[:, :, None], 0.02 * aligned, aligned)
    aligned = np.where(highlight[:, :, None], aligned + 0.4 * aligned.mean(axis=2, keepdims=True), aligned)
    return aligned.astype(np.float32), shadow, highlight


@pytest.mark.parametrize("geometry", [(0.0, 0.0), (0.0, 180.0)], ids=["same", "opposite"])
def test_lambertian_finds_shadows_and_highlights_in_both_geometries(geometry):
    light = lights(geometry)
    aligned, shadow, highlight = scene(light)
    noise = estimate_noise(aligned, light)
    assert 0.002 < noise < 0.02  # the injected 0.5 % noise, seen through the fit
    valid = lambertian_select(aligned, light, noise=noise, halo=None)  # spoilers here have no spatial halo
    assert (~valid[shadow]).mean() > 0.99
    assert (~valid[highlight]).mean() > 0.95
    assert (~valid[~shadow & ~highlight]).mean() < 0.05


def test_ratio_sees_opposite_lamps_only():
    light = lights((0.0, 180.0))
    clean, shadow, _ = scene(light, noise=0.002)
    # undo the injected spoilers: rebuild the clean scene, then shadow one lamp only
    clean = np.where(shadow[:, :, None], clean / 0.02, clean)
    one = shadow.copy()
    one[:, 1] = False
    valid = ratio_select(np.where(one[:, :, None], 0.02 * clean, clean), light, threshold=1.5)
    assert (~valid[one]).mean() > 0.9
    # both lamps from one side: a shadow they share leaves the ratio unchanged
    same = lights((0.0, 0.0))
    shared, shadow, _ = scene(same, noise=0.002)
    valid = ratio_select(shared, same, threshold=1.5)
    assert (~valid[shadow]).mean() < 0.2


def test_nan_and_saturated_are_dropped():
    light = lights((0.0, 0.0))
    aligned, _, _ = scene(light, shape=(6, 7))
    aligned[3, 1, 0, 2, 2] = np.nan
    saturated = np.zeros((8, 2, 6, 7), bool)
    saturated[5, 0, 1, 1] = True
    for method in METHODS:
        valid = select_observations(aligned, light, saturated, method=method)
        assert not valid[3, 1, 2, 2] and not valid[5, 0, 1, 1]


def test_unknown_method_and_parameter_refused():
    light = lights((0.0, 0.0))
    aligned = np.ones((8, 2, 3, 2, 2))
    with pytest.raises(PaintscanError, match="selection method 'median': choose one of 'ratio', 'lambertian'"):
        select_observations(aligned, light, method="median")
    with pytest.raises(PaintscanError, match="no parameter.*thresh.*it takes: threshold"):
        select_observations(aligned, light, method="ratio", thresh=2)


def test_chunked_equals_unchunked():
    light = lights((0.0, 180.0))
    aligned, _, _ = scene(light, shape=(45, 37), seed=3)
    saturated = np.zeros((8, 2, 45, 37), bool)
    saturated[2, 0, 10:12, 20] = True
    expected = select_observations(aligned, light, saturated, noise=0.01)
    lazy = valid_cube(da.from_array(aligned, chunks=(8, 2, 3, 16, 13)), light,
                      da.from_array(saturated, chunks=(8, 2, 20, 20)), noise=0.01)
    assert lazy.chunksize == (8, 2, 16, 13)
    np.testing.assert_array_equal(lazy.compute(), expected)


def test_local_scatter_spares_clean_observations_on_rough_paint():
    """Where clean observations scatter 5 x more (a rough half), one global sigma drops them; the
    local scatter keeps them, and still finds the highlights of the smooth half."""
    light = lights((0.0, 0.0))
    aligned, shadow, highlight = scene(light, shape=(40, 60), noise=0.005)
    rng = np.random.default_rng(1)
    rough = np.zeros(aligned.shape[-2:], bool)
    rough[:, 30:] = True
    aligned = np.where(rough, aligned * (1 + 0.03 * rng.standard_normal(aligned.shape)), aligned).astype(np.float32)
    noise = estimate_noise(aligned[..., :30], light)
    clean_rough = ~shadow & ~highlight & rough
    global_sigma = lambertian_select(aligned, light, noise=noise, halo=None, scatter_px=None)
    local = lambertian_select(aligned, light, noise=noise, halo=None)
    dropped_global, dropped_local = (~global_sigma[clean_rough]).mean(), (~local[clean_rough]).mean()
    assert dropped_global > 3 * dropped_local  # measured 0.12 and 0.004
    assert dropped_local < 0.05
    assert (~local[highlight & ~rough]).mean() > 0.95
    assert (~local[shadow]).mean() > 0.95


def test_stored_with_halo_reads_what_overlap_would(tmp_path):
    import zarr

    from paintscan_dask.io.blockstore import PROGRESS_GROUP
    from paintscan_dask.stages.observations import stored_with_halo

    data = np.random.default_rng(0).random((2, 3, 70, 90)).astype(np.float32)
    root = zarr.open_group(str(tmp_path / "a.zarr"), mode="w")
    root.create_array("x", shape=data.shape, chunks=(2, 3, 32, 40), dtype=data.dtype)[...] = data
    root.require_group(PROGRESS_GROUP).create_array("x", shape=(1, 1, 3, 3), dtype=bool, fill_value=True)
    haloed = stored_with_halo(tmp_path / "a.zarr", "x", 3)
    expected = da.overlap.overlap(da.from_array(data, chunks=(2, 3, 32, 40)), depth={2: 3, 3: 3}, boundary="none")
    assert haloed.chunks == expected.chunks
    np.testing.assert_array_equal(haloed.compute(), expected.compute())
    np.testing.assert_array_equal(da.overlap.trim_internal(haloed, {2: 3, 3: 3}, boundary="none").compute(), data)


def test_consensus_keeps_the_clean_observations_where_two_highlights_pull_the_first_fit():
    # one lamp, a pixel tilted 14 degrees, highlights of 5x and 1.7x its diffuse level in the two
    # directions facing the lamp (the case measured on a 2048 px painting, seed 8513)
    light = lights([0.0])
    normal = np.array([0.245, -0.092, 0.965])
    diffuse = 0.3 * light[:, 0] @ normal
    peak = np.argmax(diffuse)
    spoiled = np.zeros(8, bool)
    spoiled[[peak, (peak + 1) % 8]] = True
    intensity = diffuse * np.where(np.arange(8) == peak, 5.0, 1.0) * np.where(np.arange(8) == (peak + 1) % 8, 1.7, 1.0)
    aligned = np.repeat((intensity / 3)[:, None, None, None, None], 3, axis=2).astype(np.float32)
    kept = {fit: lambertian_select(aligned, light, noise=0.01, halo=None, scatter_px=None, fit=fit)[:, 0, 0, 0]
            for fit in ("consensus", "backward")}
    np.testing.assert_array_equal(kept["consensus"], ~spoiled)
    assert kept["backward"][spoiled].any()  # the failure the consensus exists for


def test_fit_must_be_known():
    light = lights([0.0])
    aligned, _, _ = scene(light, shape=(4, 4))
    with pytest.raises(ValueError, match="fit 'median': choose one of 'consensus', 'backward'"):
        lambertian_select(aligned, light, fit="median")


def test_median_over_directions_is_nanmedian():
    rng = np.random.default_rng(3)
    values = rng.normal(size=(16, 40, 30))
    valid = rng.random(values.shape) < 0.6
    valid[:, 0, 0] = False  # nothing valid: NaN
    valid[:, 0, 1] = np.arange(16) == 5  # one value
    with pytest.warns(RuntimeWarning, match="All-NaN"):
        expected = np.nanmedian(np.where(valid, values, np.nan), axis=0)
    np.testing.assert_array_equal(median_over_directions(values, valid), expected)
    assert np.isnan(expected[0, 0]) and expected[0, 1] == values[5, 0, 1]


def _fit_inputs(shape=(23, 37), seed=5):
    """One lamp's intensity (8, P), light (8, 3), usable (8, P) and limit (P,) of a spoiled scene."""
    from paintscan_dask.kernels._selection_compiled import lamp_observations

    light = lights((0.0, 180.0))
    aligned, _, _ = scene(light, shape=shape, seed=seed)
    aligned[3, 1, :, 2:6, 4:9] = np.nan  # uncovered: fewer usable observations, fewer trios
    intensity, valid = lamp_observations(aligned, dark=0.0)
    limit = 8.0 * np.random.default_rng(seed).uniform(0.004, 0.03, intensity.shape[-1])
    return intensity[1], light[:, 1], valid[1], limit


def test_compiled_consensus_fit_equals_numpy():
    from paintscan_dask.kernels.lambertian_fit import consensus_fit, consensus_fit_numba

    intensity, light, valid, limit = _fit_inputs()
    expected_valid, got_valid = valid.copy(), valid.copy()
    rel, bright = consensus_fit(intensity, light, expected_valid, limit, min_kept=4)
    got_rel, got_bright = consensus_fit_numba(intensity, light, got_valid, limit, min_kept=4)
    assert (expected_valid != valid).any() and bright.any()
    np.testing.assert_array_equal(got_valid, expected_valid)
    np.testing.assert_array_equal(got_bright, bright)
    np.testing.assert_allclose(got_rel, rel, rtol=1e-9, atol=1e-12)


def test_compiled_fits_redo_in_numpy_what_rounding_could_decide(monkeypatch):
    from paintscan_dask.kernels import lambertian_fit

    intensity, light, valid, limit = _fit_inputs(shape=(9, 14), seed=6)
    monkeypatch.setattr(lambertian_fit, "UNSURE", 10.0)  # every decision is "near": every pixel is redone
    expected_valid, got_valid = valid.copy(), valid.copy()
    rel, bright = lambertian_fit.consensus_fit(intensity, light, expected_valid, limit, min_kept=4)
    got_rel, got_bright = lambertian_fit.consensus_fit_numba(intensity, light, got_valid, limit, min_kept=4)
    np.testing.assert_array_equal(got_valid, expected_valid)
    np.testing.assert_array_equal(got_rel, rel)
    residual, kept = lambertian_fit.trimmed_residuals(intensity, light, valid, trim=2)
    got_residual, got_kept = lambertian_fit.trimmed_residuals_numba(intensity, light, valid, trim=2)
    np.testing.assert_array_equal(got_kept, kept)
    np.testing.assert_array_equal(got_residual, residual)


def test_compiled_trimmed_residuals_equal_numpy():
    from paintscan_dask.kernels.lambertian_fit import trimmed_residuals, trimmed_residuals_numba

    intensity, light, valid, _ = _fit_inputs(shape=(31, 17), seed=7)
    residual, kept = trimmed_residuals(intensity, light, valid, trim=2)
    got_residual, got_kept = trimmed_residuals_numba(intensity, light, valid, trim=2)
    assert (kept != valid).any()
    np.testing.assert_array_equal(got_kept, kept)
    np.testing.assert_allclose(got_residual, residual, rtol=1e-9, atol=1e-12)


def test_compiled_trimmed_residuals_of_black_pixels_equal_numpy():
    """A pixel dark in every valid observation (a black paint seen from 4 directions): the fit predicts 0
    against a floor of 0, and 0 / 0 and x / 0 are NumPy's nan and inf (then ``nan_to_num``), not an error."""
    from paintscan_dask.kernels.lambertian_fit import trimmed_residuals, trimmed_residuals_numba

    intensity, light, valid, _ = _fit_inputs(shape=(4, 6), seed=8)
    intensity[:, :4] = 0.0
    intensity[0, 3], valid[0, 3] = 0.7, False  # dark where valid, lit where not: x / 0
    residual, kept = trimmed_residuals(intensity, light, valid, trim=2)
    got_residual, got_kept = trimmed_residuals_numba(intensity, light, valid, trim=2)
    np.testing.assert_array_equal(got_kept, kept)
    np.testing.assert_allclose(got_residual, residual, rtol=1e-9, atol=1e-12)
    assert residual[0, 3] > 1e300


def _block(shape, dtype=np.float32, seed=2):
    """A spoiled two-lamp block (8, 2, 3, *shape) with uncovered (NaN, inf), saturated and black pixels."""
    light = lights((0.0, 180.0))
    aligned, _, _ = scene(light, shape=shape, seed=seed)
    rng = np.random.default_rng(seed)
    aligned[rng.random(aligned.shape) < 0.03] = np.nan
    aligned[0, 1, 2, 0, 0] = np.inf
    aligned[:, :, :, -1, -1] = 0.0  # black paint
    aligned[:3, :, :, 0, -1] = np.nan  # uncovered in 3 directions
    saturated = rng.random((8, 2) + shape) > 0.95
    return aligned.astype(dtype), light, saturated


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
@pytest.mark.parametrize("shape", [(13, 19), (1, 1), (3, 7)])
def test_lamp_observations_equal_numpy(dtype, shape):
    from paintscan_dask.kernels._selection_compiled import lamp_observations, observations_reference

    aligned, _, saturated = _block(shape, dtype)
    for sat in (None, saturated):
        intensity, valid = lamp_observations(aligned, sat, dark=0.25)
        expected_intensity, expected_valid = observations_reference(aligned, sat, dark=0.25)
        np.testing.assert_array_equal(intensity, expected_intensity)
        np.testing.assert_array_equal(valid, expected_valid)
        assert not valid[1, 0, 0]  # inf
    if shape == (13, 19):  # the dark test and the saturated ones drop observations
        assert (lamp_observations(aligned, dark=0.25)[1] != lamp_observations(aligned, dark=0.0)[1]).any()
        assert (lamp_observations(aligned, saturated, dark=0.0)[1] != lamp_observations(aligned, dark=0.0)[1]).any()


@pytest.mark.parametrize("shape", [(13, 19), (1, 1), (3, 7), (17, 300)])
def test_scatter_residuals_equal_trimmed_residuals_and_median(shape):
    """Bit for bit the per-lamp ``trimmed_residuals_numba`` (its compiled residuals where it keeps them), then
    the median over directions and lamps, and ``least_squares_numba`` over everything usable; with the
    NumPy redo, ``local_scatter`` is that median's, filtered."""
    from paintscan_dask.kernels import lambertian_fit
    from paintscan_dask.kernels._selection_compiled import lamp_observations, scatter_residuals
    from paintscan_dask.kernels.selection import local_scatter, median_filter_numba

    aligned, light, saturated = _block(shape)
    intensity, valid = lamp_observations(aligned, saturated, dark=0.25)
    per_pixel, residual, unsure = scatter_residuals(intensity, light, valid, trim=2, tol=lambertian_fit.UNSURE)
    trimmed = [lambertian_fit.trimmed_residuals_numba(intensity[k], light[:, k], valid[k], trim=2) for k in range(2)]
    expected = 1.4826 * median_over_directions(*map(np.concatenate, zip(*trimmed)))
    np.testing.assert_array_equal(per_pixel[~unsure], expected[~unsure])
    assert unsure.sum() <= 1  # the black pixel: an exact tie
    floor = 0.004
    scale, _ = local_scatter(intensity, light, valid, shape, floor=floor, size=5)
    filled = np.where(np.isfinite(expected), expected, floor).reshape(shape)
    np.testing.assert_array_equal(scale, np.maximum(median_filter_numba(filled, 5), floor).reshape(-1))
    for k in range(2):
        np.testing.assert_array_equal(residual[k], lambertian_fit.least_squares_numba(intensity[k], light[:, k], valid[k]))
    assert np.isnan(per_pixel).any() == (valid.sum(axis=(0, 1)) == 0).any()
    near = scatter_residuals(intensity, light, valid, trim=2, tol=0.05)[2]
    assert near.any() and (near.size == 1 or not near.all())


def _sequential_trio_consensus(intensity, usable, limit, light, trios, inverses, tol):
    """The trio consensus tested one residual at a time, in plain Python: ``_trio_consensus``'s reference."""
    from paintscan_dask.kernels.lambertian_fit import _dot3, _near

    d, n_pixels = intensity.shape
    keep, unsure = usable.copy(), np.zeros(n_pixels, bool)
    for p in range(n_pixels):
        index = [j for j in range(d) if usable[j, p]]
        floor = 0.3 * sum(intensity[j, p] for j in index) / max(len(index), 1)
        best_count, best_cost = -1, np.inf
        for t, trio in enumerate(trios):
            if not usable[trio, p].all():
                continue
            v = intensity[trio, p]
            m = [_dot3(*inverses[t, i], *v) for i in range(3)]
            if m[2] <= 0:
                continue
            inliers, count, cost = np.zeros(d, bool), 0, 0.0
            for q, j in enumerate(index):
                if count + len(index) - q < best_count:
                    break
                pred = _dot3(*light[j], *m)
                e = (intensity[j, p] - pred) / np.maximum(pred, floor)
                unsure[p] |= _near(abs(e), limit[p], tol)
                if abs(e) <= limit[p]:
                    inliers[j], count, cost = True, count + 1, cost + e * e
            if count > best_count or (count == best_count and cost < best_cost):
                best_count, best_cost, keep[:, p] = count, cost, inliers
        keep[:, p] = keep[:, p] if best_count >= 3 else usable[:, p]
    return keep, unsure


def test_trio_consensus_flags_what_a_one_by_one_test_reads():
    """Residuals near the limit in the part of a fit that a one-at-a-time test would skip flag nothing."""
    import itertools

    from paintscan_dask.kernels import lambertian_fit

    intensity, light, valid, limit = _fit_inputs(shape=(9, 14), seed=9)
    trios = np.array(list(itertools.combinations(range(8), 3)))
    inverses = np.array([np.linalg.inv(light[t]) for t in trios])
    for tol in (0.0, 0.05, 0.3):
        keep, unsure = np.empty(valid.shape, bool), np.zeros(valid.shape[1], bool)
        lambertian_fit._trio_consensus(intensity, valid, limit, light, trios, inverses, tol, keep, unsure)
        expected_keep, expected_unsure = _sequential_trio_consensus(intensity, valid, limit, light, trios, inverses, tol)
        np.testing.assert_array_equal(keep, expected_keep)
        np.testing.assert_array_equal(unsure, expected_unsure)
        assert tol == 0.0 or 0 < unsure.sum() < unsure.size
    assert (keep != valid).any()


@pytest.mark.parametrize("shape", [(13, 19), (1, 1), (3, 7)])
def test_compiled_halo_equals_numpy(shape):
    from paintscan_dask.kernels._selection_compiled import grow_halo, halo_reference

    rng = np.random.default_rng(sum(shape))
    valid = rng.random((2, 8) + shape) > 0.1
    bright = rng.random(valid.shape) > 0.97
    saturated = rng.random((8, 2) + shape) > 0.98
    rel, limit = rng.normal(0, 1, valid.shape), rng.uniform(0.5, 1.5, shape)
    for sat in (None, saturated):
        for rounds in (0, 1, 2, 3):
            got, expected = valid.copy(), valid.copy()
            grow_halo(got, bright, sat, rel, limit, rounds)
            halo_reference(expected, bright, sat, rel, limit, rounds)
            np.testing.assert_array_equal(got, expected)
            assert shape == (1, 1) or rounds == 0 or (got != valid).any()


@pytest.mark.parametrize("shape", [(23, 31), (1, 9), (7, 1)])
def test_compiled_median_filter_is_ndimage(shape):
    from scipy import ndimage

    from paintscan_dask.kernels.selection import median_filter_numba

    rng = np.random.default_rng(sum(shape))
    image = rng.random(shape)
    image[: shape[0] // 2] = np.round(image[: shape[0] // 2], 1)  # ties
    for size in (3, 4, 5):  # an even window: ndimage's origin
        np.testing.assert_array_equal(median_filter_numba(image, size),
                                      ndimage.median_filter(image, size=size, mode="nearest"))


@pytest.mark.parametrize("shape", [(13, 19), (1, 1), (3, 7), (17, 300)])
@pytest.mark.parametrize("unsure", [None, 0.05])
def test_backward_fit_numba_keeps_what_backward_fit_keeps(shape, unsure, monkeypatch):
    """The same ``valid`` and bright mask as the NumPy fit, residuals to float64 rounding where the fit is
    over-determined, as ``estimate_noise`` calls it (a limit of 0 and one drop, then 3 sigma and five); ``unsure`` widens the margin of the NumPy redo."""
    from paintscan_dask.kernels import _selection_compiled as compiled
    from paintscan_dask.kernels.lambertian_fit import backward_fit

    if unsure is not None:
        monkeypatch.setattr(compiled, "UNSURE", unsure)
    aligned, light, saturated = _block(shape)
    intensity, valid = compiled.lamp_observations(aligned, saturated, dark=0.25)
    dropped = 0
    for limit, max_drop in ((0.0, 1), (0.015, 5)):
        for k in range(2):
            expected_valid, got_valid = valid[k].copy(), valid[k].copy()
            limits = np.full(intensity.shape[-1], limit)
            rel, bright = backward_fit(intensity[k], light[:, k], expected_valid, limits, min_kept=4, max_drop=max_drop)
            got_rel, got_bright = compiled.backward_fit_numba(intensity[k], light[:, k], got_valid, limits, min_kept=4,
                                                              max_drop=max_drop)
            np.testing.assert_array_equal(got_valid, expected_valid)
            np.testing.assert_array_equal(got_bright, bright)
            posed = got_valid.sum(axis=0) >= 4  # with 3 or fewer the fit is exact and its residuals rounding
            np.testing.assert_allclose(got_rel[:, posed], rel[:, posed], rtol=1e-9, atol=1e-12)
            dropped += int((valid[k] & ~got_valid).sum())
    assert dropped > 0 or shape == (1, 1)


def _numpy_estimate_noise(aligned, light, saturated, *, dark=0.25, iterations=10):
    """``estimate_noise`` from its definition: ``lambertian_select`` rounds with the NumPy backward fit, the MAD
    of NumPy's least-squares residuals (``relative_residual``) at pixels keeping >= 5 observations."""
    from paintscan_dask.kernels.lambertian_fit import relative_residual

    intensity = np.nansum(np.asarray(aligned, np.float64), axis=2)

    def mad(valid):
        values = []
        for k in range(valid.shape[1]):
            kept = valid[:, k].reshape(8, -1)
            rel = relative_residual(intensity[:, k].reshape(8, -1), light[:, k], kept)
            values.append(np.abs(rel[kept & (kept.sum(axis=0) >= 5)]))
        values = np.concatenate(values)
        return float(1.4826 * np.median(values)) if values.size else 0.05

    select = dict(dark=dark, halo=None, scatter_px=None, fit="backward")
    sigma = mad(lambertian_select(aligned, light, saturated, threshold=0.0, noise=1.0, max_drop=1, **select))
    for _ in range(iterations):
        new = mad(lambertian_select(aligned, light, saturated, threshold=3.0, noise=sigma, **select))
        if abs(new - sigma) < 0.02 * sigma:
            return new
        sigma = new
    return sigma


@pytest.mark.parametrize("seed", [2, 5])
def test_estimate_noise_is_the_numpy_fits_sigma(seed, monkeypatch):
    """The compiled backward fit and residuals give the NumPy path's sigma, to float64 rounding."""
    from paintscan_dask.kernels import _selection_compiled, selection
    from paintscan_dask.kernels.lambertian_fit import backward_fit

    aligned, light, saturated = _block((40, 50), seed=seed)
    compiled = estimate_noise(aligned, light, saturated)
    monkeypatch.setattr(selection, "backward_fit_numba", backward_fit)
    expected = _numpy_estimate_noise(aligned, light, saturated)
    assert compiled == pytest.approx(expected, rel=1e-12)
    assert 0.001 < compiled < 0.05  # the scene's 0.5 % noise, spoiled
    assert estimate_noise(aligned, light, saturated, dark=0.9) != pytest.approx(compiled, rel=1e-3)
