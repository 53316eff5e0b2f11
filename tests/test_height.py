"""Integration of slopes, seamless tiling and laser fusion (kernels.integration, kernels.laser_fusion,
stages.height) on known surfaces."""

from __future__ import annotations

import dask
import dask.array as da
import numpy as np
import pytest
from scipy import ndimage

from paintscan_dask.model.conventions import UM_PER_MM, normals_from_gradients, normals_from_height
from paintscan_dask.evaluation.metrics import height_error_um
from paintscan_dask.kernels.integration import (block_mean, dct_poisson, gradients_from_normals, residual_scale_um,
                                                robust_poisson)
from paintscan_dask.kernels.laser_fusion import (_gaussian_filter_fft, _least_squares_plane, fit_relief_gain,
                                                 laser_cutoff_mm)
from paintscan_dask.stages.height import height_dask, height_global

from reliefs import synthetic_relief

PITCH = 0.05  # mm


def bumps(shape, pitch=PITCH):
    """Gaussian bumps plus a tilt (um) and their exact analytic slopes."""
    y, x = np.mgrid[0:shape[0], 0:shape[1]] * pitch  # mm
    z = 2.0 * UM_PER_MM * 0.01 * x - 5.0 * y  # 20 um/mm up toward +x, 5 um/mm down toward +y
    dzdx = np.full(shape, 20.0 / UM_PER_MM)
    dzdy = np.full(shape, -5.0 / UM_PER_MM)
    for cx, cy, s, a in [(1.0, 1.2, 0.4, 150.0), (2.2, 0.8, 0.3, -80.0), (1.8, 2.0, 0.5, 120.0)]:
        g = a * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s * s))
        z = z + g
        dzdx += g * -(x - cx) / s**2 / UM_PER_MM
        dzdy += g * -(y - cy) / s**2 / UM_PER_MM
    return z, dzdx, dzdy


def test_height_rises_toward_plus_x_from_positive_p_and_normals_lean_back():
    z = dct_poisson(np.full((8, 10), 0.02), np.zeros((8, 10)), pitch_mm=PITCH)
    assert np.all(np.diff(z, axis=1) > 0) and np.allclose(np.diff(z, axis=0), 0)
    np.testing.assert_allclose(np.diff(z, axis=1), 0.02 * PITCH * UM_PER_MM)
    n = normals_from_height(z, PITCH)
    assert np.all(n[0] < 0)  # a surface rising toward +x has nx < 0
    p, q = gradients_from_normals(n)
    np.testing.assert_allclose(p, 0.02, rtol=1e-9)
    np.testing.assert_allclose(q, 0.0, atol=1e-12)


def test_analytic_surface_is_recovered_up_to_a_constant():
    z, p, q = bumps((64, 72))
    got = dct_poisson(p, q, pitch_mm=PITCH)
    assert abs(got.mean()) < 1e-9
    err = height_error_um(got, z, remove_mean=True)
    assert err["rms"] < 0.1 and err["max"] < 0.5, err  # ~150 um of relief


def test_discretely_integrable_slopes_are_exact():
    z = np.random.default_rng(0).normal(0, 50, (20, 30))
    h = PITCH * UM_PER_MM
    # slopes whose link averages are exactly z's differences do not exist in general; check the
    # least-squares property instead: the residual is orthogonal to every height change
    p = np.gradient(z, h, axis=1)
    q = np.gradient(z, h, axis=0)
    got = dct_poisson(p, q, pitch_mm=PITCH)
    gx = 0.5 * h * (p[:, 1:] + p[:, :-1]) - np.diff(got, axis=1)
    gy = 0.5 * h * (q[1:] + q[:-1]) - np.diff(got, axis=0)
    grad = np.zeros_like(z)  # D^T r = 0 at the optimum
    grad[:, :-1] -= gx
    grad[:, 1:] += gx
    grad[:-1] -= gy
    grad[1:] += gy
    assert np.abs(grad).max() < 1e-8 * np.abs(z).max()


def test_holes_are_nan_slopes_and_integrate():
    n = normals_from_gradients(np.full((6, 6), 0.1), np.zeros((6, 6)))
    n[:, 2:4, 2:4] = np.nan
    n[2, 0, 0] = -0.1  # facing away: a hole too
    n[:, 5, 0] = [-np.sin(np.deg2rad(81)), 0, np.cos(np.deg2rad(81))]  # steeper than the 80 deg limit
    n[:, 5, 1] = [-np.sin(np.deg2rad(79)), 0, np.cos(np.deg2rad(79))]
    p, q = gradients_from_normals(n)
    assert np.isnan(p[2, 2]) and np.isnan(q[0, 0]) and np.isnan(p[5, 0])
    assert p[5, 1] == pytest.approx(np.tan(np.deg2rad(79))) and p[5, 5] == pytest.approx(0.1)
    assert np.isfinite(dct_poisson(p, q, pitch_mm=PITCH)).all()


def test_robust_round_bridges_a_hole_instead_of_flattening_it():
    rows, cols = np.mgrid[:32, :32]
    h = PITCH * UM_PER_MM
    truth = h * (0.3 * cols + 0.1 * rows)
    p, q = np.full(truth.shape, 0.3), np.full(truth.shape, 0.1)
    p[12:18, 12:18] = q[12:18, 12:18] = np.nan
    rise = 6 * 0.3 * h  # across the hole

    def error(z):
        return np.abs((z - z.mean()) - (truth - truth.mean())).max()

    bridged = error(robust_poisson(p, q, pitch_mm=PITCH, scale_um=1.0, iterations=1))
    flat = error(robust_poisson(np.nan_to_num(p), np.nan_to_num(q), pitch_mm=PITCH, scale_um=1.0, iterations=1))
    assert bridged < 0.1 * rise and bridged < 0.5 * flat


def noisy_relief(n=1024, seed=0):
    """A relief of several hundred um and its slopes, with smooth non-integrable errors."""
    z = synthetic_relief((n, n), pitch_mm=PITCH, seed=seed)
    q, p = np.gradient(z, PITCH * UM_PER_MM)
    err = ndimage.gaussian_filter(np.random.default_rng(seed).normal(0, 1, z.shape), 6)
    return z, p + 0.2 * err, q


@pytest.mark.parametrize("robust_iterations, chunk, overlap, band_limit, holes",
                         [(0, 256, 64, 1.0, 0.0), (1, 512, 128, 2.0, 0.0), (1, 512, 128, 2.0, 0.005)],
                         ids=["least-squares", "robust", "robust-with-holes"])
def test_tiled_equals_global_within_half_a_micrometre(robust_iterations, chunk, overlap, band_limit, holes):
    # the robust tiles weight their links by their own window's residuals, which near a window's
    # border differ from the global ones: measured with the pipeline's chunks and overlap
    z, p, q = noisy_relief(1024)
    assert np.ptp(z) > 300
    hole = np.random.default_rng(1).random(z.shape) < holes
    p[hole] = q[hole] = np.nan
    with dask.config.set(scheduler="threads"):
        tiled = height_dask(gradients=(da.from_array(p, chunks=chunk), da.from_array(q, chunks=chunk)), pitch_mm=PITCH,
                            overlap=overlap, coarse_factor=8, robust_iterations=robust_iterations).compute()
    ref, _ = height_global(p, q, pitch_mm=PITCH, coarse_factor=8, robust_iterations=robust_iterations)
    d = tiled - ref
    d -= d.mean()
    band = np.zeros(d.shape, bool)
    for edge in range(chunk, 1024, chunk):
        band[edge - overlap // 2:edge + overlap // 2] = band[:, edge - overlap // 2:edge + overlap // 2] = True
    rms, band_max = np.sqrt(np.mean(d * d)), np.abs(d[band]).max()
    assert rms < 0.5 and band_max < band_limit, (rms, band_max)
    # no seam: the step across a chunk border is no larger than the reference's own
    step = np.abs(np.diff(tiled, axis=1)[:, chunk - 1])
    assert np.all(step <= np.abs(np.diff(ref, axis=1)[:, chunk - 1]) + 0.5)


def test_chunked_equals_unchunked_with_ragged_chunks():
    z, p, q = noisy_relief(360, seed=2)
    one = height_dask(gradients=(da.from_array(p, chunks=-1), da.from_array(q, chunks=-1)), pitch_mm=PITCH,
                      overlap=32, coarse_factor=4, robust_iterations=0).compute()
    ragged = height_dask(gradients=(da.from_array(p, chunks=(128, 96)), da.from_array(q, chunks=(128, 96))),
                         pitch_mm=PITCH, overlap=32, coarse_factor=4, robust_iterations=0)
    assert ragged.chunks == ((128, 128, 104), (96, 96, 96, 72)) and ragged.dtype == np.float32
    d = ragged.compute() - one
    assert np.sqrt(np.mean((d - d.mean()) ** 2)) < 0.1 and abs(d.mean()) < 0.1


def test_robust_tiles_with_ragged_chunks_agree_with_one_robust_solve():
    z, p, q = noisy_relief(640, seed=2)
    p, q = p[:, :600], q[:, :600]
    one = height_dask(gradients=(da.from_array(p, chunks=-1), da.from_array(q, chunks=-1)), pitch_mm=PITCH,
                      coarse_factor=4).compute()
    ragged = height_dask(gradients=(da.from_array(p, chunks=(256, 200)), da.from_array(q, chunks=(256, 200))),
                         pitch_mm=PITCH, coarse_factor=4)
    assert ragged.chunks == ((256, 256, 128), (200, 200, 200))
    d = ragged.compute() - one
    assert np.sqrt(np.mean((d - d.mean()) ** 2)) < 0.5  # the bound of tiled against global (above)


def test_laser_points_pin_the_absolute_height_and_the_low_frequencies():
    n = 512
    z = synthetic_relief((n, n), pitch_mm=PITCH, seed=4) + 1000.0  # absolute level only the laser knows
    q, p_true = np.gradient(z, PITCH * UM_PER_MM)
    y, x = np.mgrid[0:n, 0:n] * PITCH
    p = p_true + 0.004  # a slope bias: a tilt the normals get wrong (0.23 deg)
    g = np.linspace(2, 23, 5)
    laser = np.array([[gx, gy, 0.0] for gx in g for gy in g])
    laser[:, 2] = ndimage.map_coordinates(z, [laser[:, 1] / PITCH, laser[:, 0] / PITCH], order=1)
    assert laser_cutoff_mm(laser[:, :2]) == pytest.approx(2 * 21 / 4)
    plain = height_dask(gradients=(da.from_array(p, chunks=256), da.from_array(q, chunks=256)), pitch_mm=PITCH,
                        overlap=64, coarse_factor=4).compute()
    means = {}
    for fusion in ("residual", "direct"):
        fused, info = height_dask(gradients=(da.from_array(p, chunks=256), da.from_array(q, chunks=256)),
                                  pitch_mm=PITCH, overlap=64, coarse_factor=4, laser=laser, laser_fusion=fusion,
                                  return_info=True)
        fused = fused.compute()
        inner = (x > 2) & (x < 23) & (y > 2) & (y < 23)
        err = height_error_um(fused, z, inner)
        # the best possible is the discretisation error of integrating the unbiased slopes; the laser
        # misfits carry that error at the points too, and the spline spreads it over ~lambda_c
        ideal = height_error_um(height_global(p_true, q, pitch_mm=PITCH)[0], z, inner, remove_mean=True)
        means[fusion] = err["mean"]
        assert info["cutoff_mm"] == pytest.approx(10.5)
    assert means["residual"] < ideal["mean"] + 2.0, (means, ideal)
    # the paper's direct spline of the heights aliases the strokes hit by the points into the low band
    assert means["direct"] > 3 * means["residual"]
    tilt = height_error_um(plain, z, inner, remove_mean=True)
    assert tilt["mean"] > 10  # the uncorrected tilt


def test_relief_gain_is_fitted_with_a_tilt_and_needs_enough_points():
    rng = np.random.default_rng(5)
    xy = rng.uniform(0, 50, (21, 2))
    relief = rng.normal(0, 80, 21)
    misfit = 3.0 + 0.4 * xy[:, 0] - 0.2 * xy[:, 1] + 0.12 * relief + rng.normal(0, 1.0, 21)
    gain, se = fit_relief_gain(misfit, relief, xy)
    assert 0 < se < 0.01 and abs(gain - 1.12) < 3 * se
    assert fit_relief_gain(misfit[:7], relief[:7], xy[:7]) == (1.0, pytest.approx(np.nan, nan_ok=True))


def test_laser_points_restore_a_relief_that_the_slopes_flatten():
    n = 512
    canvas = synthetic_relief((n, n), pitch_mm=PITCH, seed=4, n_strokes=0) + 1000.0  # sag and tilt
    strokes = synthetic_relief((n, n), pitch_mm=PITCH, seed=4) + 1000.0 - canvas
    z = canvas + strokes
    g = np.linspace(2, 23, 5)
    laser = np.array([[gx, gy, 0.0] for gx in g for gy in g])
    laser[:, 2] = ndimage.map_coordinates(z, [laser[:, 1] / PITCH, laser[:, 0] / PITCH], order=1)
    flattened = canvas + strokes / 1.15  # what blurred walls do to the strokes
    y, x = np.mgrid[0:n, 0:n] * PITCH
    inner = (x > 2) & (x < 23) & (y > 2) & (y < 23)
    errors, gains = {}, {}
    for case, slopes, relief_gain in [("flattened", flattened, None), ("flattened", flattened, 1.0),
                                      ("exact", z, None), ("exact", z, 1.0)]:
        q, p = np.gradient(slopes, PITCH * UM_PER_MM)
        fused, info = height_dask(gradients=(da.from_array(p, chunks=256), da.from_array(q, chunks=256)),
                                  pitch_mm=PITCH, overlap=64, coarse_factor=4, laser=laser, relief_gain=relief_gain,
                                  return_info=True)
        fused = fused.compute()
        errors[case, relief_gain] = height_error_um(fused, z, inner)["mean"]
        gains[case, relief_gain] = info["relief_gain"]
        if (case, relief_gain) == ("flattened", None):  # the tiles agree with one global solve, gain included
            reference, global_info = height_global(p, q, pitch_mm=PITCH, laser=laser, coarse_factor=4)
            assert abs(global_info["relief_gain"] - info["relief_gain"]) < 1e-3
            assert np.sqrt(np.mean((fused - reference) ** 2)) < 0.5
    assert gains["flattened", 1.0] == 1.0 and gains["flattened", None] > 1.1, gains
    assert errors["flattened", None] < 0.5 * errors["flattened", 1.0], errors
    # the exact slopes' own integration flattens narrow strokes a little (measured gain ~1.07); the gain
    # found there must cost little
    assert abs(gains["exact", None] - 1.0) < 0.1 and errors["exact", None] < 1.1 * errors["exact", 1.0], \
        (gains, errors)
    q, p = np.gradient(canvas, PITCH * UM_PER_MM)  # no strokes: no gain
    laser[:, 2] = ndimage.map_coordinates(canvas, [laser[:, 1] / PITCH, laser[:, 0] / PITCH], order=1)
    _, info = height_global(p, q, pitch_mm=PITCH, laser=laser, coarse_factor=4)
    assert info["relief_gain"] == pytest.approx(1.0, abs=0.01)


def test_height_from_normals_and_parameter_checks():
    z, p, q = bumps((128, 128))
    normal = da.from_array(normals_from_gradients(p, q).astype(np.float32), chunks=(3, 64, 64))
    got = height_dask(normal, pitch_mm=PITCH, overlap=32, coarse_factor=4).compute()
    assert height_error_um(got, z, remove_mean=True)["rms"] < 0.5
    with pytest.raises(ValueError, match="either"):
        height_dask(normal, gradients=(p, q), pitch_mm=PITCH)
    _, info = height_dask(normal, pitch_mm=PITCH, overlap=30, coarse_factor=4, return_info=True)
    assert info["overlap"] == 32  # rounded up to an even number of coarse cells
    with pytest.raises(ValueError, match="negative"):
        height_dask(normal, pitch_mm=PITCH, overlap=-2, coarse_factor=4)
    with pytest.raises(ValueError, match="laser_fusion"):
        height_dask(normal, pitch_mm=PITCH, laser_fusion="fft")
    assert block_mean(np.arange(12.0).reshape(3, 4), 2).shape == (2, 2)


def test_robust_integration_bridges_wrong_slopes_and_keeps_a_steep_wall():
    z, p, q = bumps((96, 96))
    yy, xx = np.mgrid[0:96, 0:96]
    box = (1 + np.tanh(xx - 50.5)) * (1 + np.tanh(75.5 - xx)) * (1 + np.tanh(yy - 30.5)) * (1 + np.tanh(70.5 - yy))
    wall = 200.0 * box / box.max()  # a 200 um plateau, walls ~2 px wide, up to 55 degrees
    wq, wp = np.gradient(wall, PITCH * UM_PER_MM)
    rng = np.random.default_rng(0)
    bad_p = p + wp + 0.02 * rng.standard_normal(p.shape)
    bad_q = q + wq + 0.02 * rng.standard_normal(q.shape)
    bad_p[40:42, 48], bad_q[40:42, 48] = 9.0, -4.0  # two wrong normals, 84 degrees off, beside the wall
    z = z + wall
    scale = residual_scale_um(bad_p, bad_q, pitch_mm=PITCH)
    inside = (xx > 55) & (xx < 71) & (yy > 35) & (yy < 66)
    outside = ((xx > 80) | (xx < 30)) & (yy > 35) & (yy < 66)
    err, step = {}, {}
    for name, h in [("plain", dct_poisson(bad_p, bad_q, pitch_mm=PITCH)),
                    ("robust", robust_poisson(bad_p, bad_q, pitch_mm=PITCH, scale_um=scale, iterations=1))]:
        err[name] = np.abs((h - h.mean()) - (z - z.mean()))
        step[name] = (h[inside].mean() - h[outside].mean()) - (z[inside].mean() - z[outside].mean())
    assert err["plain"].max() > 100  # least squares spreads the two into a bump
    assert err["robust"].mean() < 0.4 * err["plain"].mean()
    assert abs(step["robust"]) < 5.0, step  # the wall keeps its 200 um


def test_compiled_conjugate_gradients_agree_with_scipy_on_an_odd_shape():
    from paintscan_dask.kernels.integration import _adjoint_difference, _differences, _weighted_laplacian

    z, p, q = noisy_relief(160, seed=3)
    p, q = p[:97, :131].copy(), q[:97, :131].copy()
    rng = np.random.default_rng(3)
    p[rng.random(p.shape) < 0.01] = np.nan
    bad = rng.random(p.shape) < 0.01
    p[bad] += 2.0  # wrong slopes that the robust round bridges
    scale = residual_scale_um(p, q, pitch_mm=PITCH)
    compiled = robust_poisson(p, q, pitch_mm=PITCH, scale_um=scale, iterations=2)
    reference = robust_poisson(p, q, pitch_mm=PITCH, scale_um=scale, iterations=2, compiled=False)
    assert np.abs(compiled - reference).max() <= 1e-6 * np.abs(reference).max()
    assert np.abs(compiled - dct_poisson(p, q, pitch_mm=PITCH)).max() > 10  # the round did something
    v = rng.normal(size=(97, 131))
    wx, wy = rng.random((97, 130)), rng.random((96, 131))
    out = np.empty_like(v)
    vx, vy = _differences(v)
    expected = _adjoint_difference(wx * vx, wy * vy)
    assert _weighted_laplacian(v, wx, wy, out) == pytest.approx(float(np.sum(v * expected)), rel=1e-12)
    np.testing.assert_allclose(out, expected, rtol=1e-12, atol=1e-12)


def test_laser_points_read_the_tiled_solution_and_no_tile_is_solved_twice(monkeypatch):
    import paintscan_dask.stages.height as stage

    z, p, q = noisy_relief(360, seed=5)
    p, q = p[:, :330], q[:, :330]
    chunks = (128, 96)
    # points in blend bands, on a corner of four tiles, on the painting's last row and column
    rc = np.array([[127.5, 95.2], [100.0, 200.0], [250.3, 191.7], [359.0, 329.0], [0.0, 40.4], [300.2, 10.0],
                   [140.0, 120.0], [30.0, 300.0], [200.0, 250.0]])
    laser = np.column_stack([rc[:, 1] * PITCH, rc[:, 0] * PITCH, np.full(len(rc), 50.0)])
    seen, calls = {}, []
    coarse_target = stage.coarse_target
    window_fine_part = stage.window_fine_part

    def capture(*args, fine_heights_at, **kwargs):
        def at(points):
            seen["points"], seen["values"] = points, fine_heights_at(points)
            return seen["values"]
        return coarse_target(*args, fine_heights_at=at, **kwargs)

    def counted(p, *args, **kwargs):
        calls.append(p.shape)
        return window_fine_part(p, *args, **kwargs)
    monkeypatch.setattr(stage, "coarse_target", capture)
    monkeypatch.setattr(stage, "window_fine_part", counted)

    def tiled(**kwargs):
        return height_dask(gradients=(da.from_array(p, chunks=chunks), da.from_array(q, chunks=chunks)),
                           pitch_mm=PITCH, overlap=32, coarse_factor=4, scale_um=0.5, **kwargs)
    with dask.config.set(scheduler="threads"):
        fused = tiled(laser=laser)
        assert 0 < len(calls) < fused.numblocks[0] * fused.numblocks[1]  # only the tiles the points need
        fused.compute()
        solved = [shape for shape in calls if min(shape) > 1]  # dask probes with tiny blocks
        assert len(solved) == fused.numblocks[0] * fused.numblocks[1], calls
        plain = tiled().compute()
    np.testing.assert_allclose(seen["points"], rc)
    expected = ndimage.map_coordinates(plain.astype(np.float64), [rc[:, 0], rc[:, 1]], order=1, mode="nearest")
    np.testing.assert_allclose(seen["values"], expected, atol=1e-3)


def test_tiles_without_overlap_are_the_pinned_windows_of_their_blocks():
    from paintscan_dask.kernels.integration import coarse_height, pinned_window

    z, p, q = noisy_relief(200, seed=6)
    p, q = p[:, :179], q[:, :179]
    got = height_dask(gradients=(da.from_array(p, chunks=(64, 50)), da.from_array(q, chunks=(64, 50))),
                      pitch_mm=PITCH, overlap=0, coarse_factor=2, robust_iterations=0)
    target = coarse_height(p, q, pitch_mm=PITCH, factor=2)
    got = got.compute()
    for r0 in range(0, 200, 64):
        for c0 in range(0, 179, 50):
            block = np.s_[r0:r0 + 64, c0:c0 + 50]
            cells = np.s_[r0 // 2:-(-min(r0 + 64, 200) // 2), c0 // 2:-(-min(c0 + 50, 179) // 2)]
            expected = pinned_window(p[block], q[block], target[cells], pitch_mm=PITCH, coarse_factor=2)
            np.testing.assert_allclose(got[block], expected, atol=1e-3)


@pytest.mark.parametrize("shape, sigma", [((97, 131), 0.6), ((97, 131), 6.4), ((13, 7), 5.0), ((13, 7), 30.0)])
def test_fft_gaussian_is_scipys_direct_gaussian_with_reflected_edges(shape, sigma):
    """Kernels narrower and wider than the grid (30 px: reflected several times), ragged shapes."""
    field = np.random.default_rng(11).normal(size=shape) + np.arange(shape[1]) * 0.3
    expected = ndimage.gaussian_filter(field, sigma, mode="reflect", truncate=4.0)
    got = _gaussian_filter_fft(field, sigma)
    assert np.abs(got - field).max() > 0.1  # it filtered
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12 * np.abs(field).max())


def test_separable_plane_is_the_least_squares_plane_of_every_cell():
    rows, cols = 37, 52
    yy, xx = np.meshgrid(np.linspace(-1, 1, rows), np.linspace(-1, 1, cols), indexing="ij")
    field = 3.0 - 2.0 * xx + 0.5 * yy + np.random.default_rng(12).normal(size=(rows, cols))
    design = np.column_stack([np.ones(field.size), xx.ravel(), yy.ravel()])
    expected = (design @ np.linalg.lstsq(design, field.ravel(), rcond=None)[0]).reshape(field.shape)
    np.testing.assert_allclose(_least_squares_plane(field), expected, rtol=0, atol=1e-12)
    one_row = field[:1]  # x and the constant only: y is the same everywhere
    np.testing.assert_allclose(_least_squares_plane(one_row), np.polyval(np.polyfit(xx[0], one_row[0], 1), xx[0])[None],
                               rtol=0, atol=1e-12)
