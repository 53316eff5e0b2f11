"""Registration: known rotations and shifts under different shading; one small simulated scan set end to end."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import xarray as xr
import zarr
from scipy import ndimage

from paintscan_dask.evaluation.metrics import reprojection_error
from paintscan_dask.kernels.registration import (LK_LINEAR_STEPS, central_gradient, chromaticity, fit_affine,
                                                 lk_translation, normal_equations, prepare_features, warp_window)
from paintscan_dask.model.conventions import affine_rotation_deg, placement_affine
from paintscan_dask.stages.register import register_archive


def colour_field(size, seed):
    """A smooth RGB painting (3, size, size): random colour cells, blurred to a band-limited image."""
    rng = np.random.default_rng(seed)
    cells = rng.uniform(0.1, 1.0, (3, size // 12, size // 12))
    field = np.stack([ndimage.zoom(c, 12, order=0) for c in cells])
    return np.stack([ndimage.gaussian_filter(c, 1.5) for c in field])


def shading(shape, seed):
    """A smooth multiplicative shading field (0.4..1.4), different per scan: lighting from another side."""
    rng = np.random.default_rng(seed)
    r, c = np.mgrid[0:shape[0], 0:shape[1]] / shape[0]
    a, b = rng.uniform(-1, 1, 2)
    return 0.9 + 0.5 * np.sin(2 * np.pi * (a * c + b * r) * 3 + rng.uniform(0, 6))


def scan_of(colour, affine, shape, seed):
    """Counts (2 lamps, 3, rows, cols) uint16 of the painting seen through ``affine`` (ref -> scan), shaded."""
    inverse = np.linalg.inv(np.vstack([affine, [0, 0, 1]]))[:2]
    r, c = np.mgrid[0:shape[0], 0:shape[1]].astype(float)
    x = inverse[0, 0] * c + inverse[0, 1] * r + inverse[0, 2]
    y = inverse[1, 0] * c + inverse[1, 1] * r + inverse[1, 2]
    rgb = np.stack([ndimage.map_coordinates(ch, [y, x], order=3, mode="constant", cval=0.3) for ch in colour])
    lamps = []
    for lamp, tint in enumerate(((1.0, 1.0, 1.0), (0.5, 0.7, 1.2))):
        shade = shading(shape, seed + 10 * lamp)
        lamps.append(rgb * np.asarray(tint)[:, None, None] * shade)
    rng = np.random.default_rng(seed)
    counts = np.stack(lamps) * 30000 * (1 + 0.003 * rng.standard_normal((2, 3) + shape))
    return np.clip(counts, 0, 65535).astype(np.uint16)


def synthetic_archive(path, affines, size=320):
    colour = colour_field(size + 64, 7)[:, 32:32 + size, 32:32 + size]
    raw = np.stack([scan_of(colour, a, (size, size), seed=j) for j, a in enumerate(affines)])
    group = zarr.open_group(str(path), mode="w", zarr_format=3)
    group.create_array("raw", shape=raw.shape, chunks=(1, 1, 3, 128, 128), dtype=np.uint16)[...] = raw
    white = np.full((2, 3, size, size), 40000, np.uint16)
    group.create_array("white_raw", shape=white.shape, chunks=(1, 3, 128, 128), dtype=np.uint16)[...] = white
    return str(path)


@pytest.mark.parametrize("theta", [30.0, 45.0, 180.0 + 2.3])
def test_known_rotation_and_shift_under_different_shading(tmp_path, theta):
    size = 320
    centre = ((size - 1) / 2,) * 2
    affines = np.stack([placement_affine(0, (0, 0), centre), placement_affine(theta, (3.37, -2.71), centre)])
    archive = synthetic_archive(tmp_path / "a.zarr", affines, size)
    result = register_archive(archive, tile_px=64, max_tiles_per_side=8)
    r, c = np.mgrid[80:240:4, 80:240:4]
    points = np.column_stack([c.ravel(), r.ravel()]).astype(float)
    error = reprojection_error(result["affine"][1], affines[1], points)
    assert error.max() < 0.1, error.max()
    np.testing.assert_array_equal(result["affine"][0], np.eye(2, 3))
    assert abs(result["rotation_deg"][1] - affine_rotation_deg(affines[1])) < 0.02
    assert result["residual_px"][1] < 0.1


def test_chromaticity_cancels_shading_and_masks_dark():
    rng = np.random.default_rng(0)
    bands = rng.uniform(0.2, 1.0, (2, 3, 8, 8))
    shade = rng.uniform(0.3, 1.5, (8, 8))
    a, wa = chromaticity(bands)
    b, wb = chromaticity(bands * shade)
    np.testing.assert_allclose(a, b, rtol=1e-5)
    dark = bands.copy()
    dark[:, :, 2, 3] = 0.001
    _, w = chromaticity(dark)
    assert w[2, 3] == 0 and w.sum() == 63


def test_lk_recovers_a_subpixel_shift():
    colour = colour_field(200, 3)
    bands = np.stack([colour, colour[::-1]])  # two "lamps"
    ref, ref_w = prepare_features(bands[..., 60:124, 60:124], None)
    scan, scan_w = prepare_features(bands[..., 40:150, 40:150], None)
    # tile pixel (x, y) sits at window pixel (x + 20, y + 20); start 0.6, -0.35 px off
    matrix = np.array([[1.0, 0, 20 + 0.6], [0, 1.0, 20 - 0.35]])
    shift, quality = lk_translation(ref, ref_w, scan, scan_w, matrix)
    assert quality["converged"]
    np.testing.assert_allclose(shift, [-0.6, 0.35], atol=0.02)


def test_fit_affine_rejects_outliers():
    rng = np.random.default_rng(1)
    truth = placement_affine(37.0, (4.0, -2.0), (100.0, 100.0))
    src = rng.uniform(0, 200, (60, 2))
    dst = src @ truth[:, :2].T + truth[:, 2] + 0.02 * rng.standard_normal((60, 2))
    dst[:6] += 5.0
    dst[7] = np.nan
    for model in ("affine", "similarity", "rigid"):
        affine, inliers, _ = fit_affine(src, dst, model=model)
        expected = np.ones(60, bool)
        expected[:6] = expected[7] = False
        np.testing.assert_array_equal(inliers, expected)
        assert reprojection_error(affine, truth, src).max() < 0.03
    with pytest.raises(ValueError, match="choose one of 'rigid', 'similarity', 'affine'"):
        fit_affine(src, dst, model="projective")


def test_simulated_scan_set_end_to_end(tmp_path):
    """N = 384, both lamps opposite, +-3 degrees and +-2 mm: registration, warp and selection.

    The bounds (mean <= 0.15 px, max <= 0.5 px) hold at small N too: the painting (238 px)
    holds fewer tiles (tile_px=64 here), which still suffices.
    """
    from paintscan_dask.pipeline import Workflow, run
    from paintscan_dask.io.scanset import load_scanset
    from paintscan_dask.simulate import simulate_scanset
    from paintscan_dask.stages import register, select, warp

    scans = simulate_scanset(tmp_path / "s", size=384, seed=5, geometry="opposite")
    archive = run(scans, tmp_path / "a.zarr", workflow=Workflow(name="ingest", stages={"ingest": {}}))
    scanset = load_scanset(scans)
    register.run(scanset, archive, tile_px=64, max_tiles_per_side=8)
    ds = xr.open_zarr(archive)
    truth = xr.open_zarr(scans / "truth.zarr")
    rows, cols = np.nonzero(truth["paint"].values[::2, ::2] > 0)
    points = np.column_stack([cols * 2, rows * 2]).astype(float)
    for est, true in zip(ds["affine"].values, truth["affine"].values):
        error = reprojection_error(est, true, points)
        assert error.mean() <= 0.15 and error.max() <= 0.5
    for name in ("affine", "rotation_deg", "light", "registration_residual_px"):
        assert {"units", "long_name"} <= set(ds[name].attrs)
    np.testing.assert_allclose(np.linalg.norm(ds["light"].values, axis=-1), 1.0)
    warp.run(scanset, archive, chunk=128)
    select.run(scanset, archive)
    ds = xr.open_zarr(archive)
    assert ds["aligned"].dims == ("direction", "lamp", "channel", "y", "x")
    assert ds["aligned"].encoding["chunks"] == (8, 2, 3, 128, 128)
    valid = ds["valid"].values
    assert valid.dtype == bool and valid.shape == (8, 2, 384, 384)
    painting = truth["paint"].values > 0
    assert np.isfinite(ds["aligned"].values[..., painting]).all()
    assert 0.3 < valid[..., painting].mean() < 0.95  # the small painting is mostly stroke edges


def test_default_tiles_grow_with_the_scan():
    from paintscan_dask.stages.register import MIN_TILE_PX, default_tile_px

    assert default_tile_px(1024, 1024, 16) == MIN_TILE_PX
    assert default_tile_px(8192, 8192, 16) == 256
    assert default_tile_px(16384, 12000, 16) == 512
    assert default_tile_px(512, 600, 16) == MIN_TILE_PX  # unchanged down to 512 px
    assert default_tile_px(384, 384, 16) == 96  # smaller scans (quicklooks): a quarter of the side
    assert default_tile_px(256, 300, 8) == 64
    assert default_tile_px(100, 100, 16) == 32


def test_windows_read_chunk_by_chunk_equal_single_windows(tmp_path):
    """``ScanSource.windows`` gives what ``window`` gives, for boxes across chunk edges and past the scan."""
    from paintscan_dask.stages.register import ScanSource

    rng = np.random.default_rng(3)
    rows, cols = 301, 257  # not multiples of the 128 px chunks
    raw = rng.integers(0, 65536, (2, 2, 3, rows, cols)).astype(np.uint16)
    group = zarr.open_group(str(tmp_path / "a.zarr"), mode="w", zarr_format=3)
    group.create_array("raw", shape=raw.shape, chunks=(1, 1, 3, 128, 128), dtype=np.uint16)[...] = raw
    group.create_array("white_raw", shape=(2, 3, rows, cols), chunks=(1, 3, 128, 128),
                       dtype=np.uint16)[...] = 40000
    src = ScanSource(tmp_path / "a.zarr")
    boxes = [(-5, 40, 100, 140), (120, 260, -3, 300), (250, 330, 200, 257), (0, 301, 0, 257), (127, 129, 127, 129)]
    got = {i: (bands, sat, origin) for i, bands, sat, origin in src.windows(1, boxes)}
    assert sorted(got) == list(range(len(boxes)))
    for i, box in enumerate(boxes):
        bands, sat, origin = src.window(1, *box)
        assert got[i][2] == origin
        np.testing.assert_array_equal(got[i][0], bands)
        np.testing.assert_array_equal(got[i][1], sat)


@pytest.mark.parametrize("factor", [1, 2, 4])
def test_downsampled_is_the_block_mean(tmp_path, factor):
    from paintscan_dask.model.conventions import FULL_SCALE
    from paintscan_dask.stages.register import ScanSource

    rng = np.random.default_rng(4)
    rows, cols = 203, 150
    raw = rng.integers(0, 65536, (1, 2, 3, rows, cols)).astype(np.uint16)
    raw[0, 1, 2, 17, 33] = FULL_SCALE
    group = zarr.open_group(str(tmp_path / "a.zarr"), mode="w", zarr_format=3)
    group.create_array("raw", shape=raw.shape, chunks=(1, 1, 3, 64, 64), dtype=np.uint16)[...] = raw
    group.create_array("white_raw", shape=(2, 3, rows, cols), chunks=(1, 3, 64, 64), dtype=np.uint16)[...] = 40000
    src = ScanSource(tmp_path / "a.zarr")
    means, sat = src.downsampled(0, factor)
    r, c = rows // factor * factor, cols // factor * factor
    blocks = raw[0, ..., :r, :c].reshape(2, 3, r // factor, factor, c // factor, factor)
    expected = blocks.astype(np.float64).mean(axis=(3, 5)) / src.white_gain[0][:, :, None, None]
    np.testing.assert_allclose(means, expected, rtol=1e-6)
    np.testing.assert_array_equal(sat, (blocks >= FULL_SCALE).any(axis=(0, 1, 3, 5)))
    assert sat[17 // factor, 33 // factor]


def test_warp_channels_equals_one_plane_at_a_time():
    rng = np.random.default_rng(5)
    planes = rng.random((7, 41, 53)).astype(np.float32)  # 7 planes: two cv2 calls of 4 and 3 channels
    matrix = np.array([[0.8, -0.6, 12.3], [0.6, 0.8, -4.7]])
    out = warp_window(planes, matrix, (29, 31))
    for plane, got in zip(planes, out):
        one = cv2.warpAffine(plane, matrix, (31, 29), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_REPLICATE)
        np.testing.assert_array_equal(got, one)


@pytest.mark.parametrize("robust", [False, True])
def test_normal_equations_are_the_weighted_sums(robust):
    rng = np.random.default_rng(6)
    shape = (19, 23, 3)
    error, gx, gy, gx_scan, gy_scan = (rng.standard_normal(shape).astype(np.float32) for _ in range(5))
    weight = (rng.random(shape) > 0.3).astype(np.float32)
    inv_scale = np.float32([0.7, 0.4, 0.9]) if robust else None
    dv = (0.13, -0.21)
    got = normal_equations(error, gx, gy, weight, inv_scale, gx_scan=gx_scan, gy_scan=gy_scan, dv=dv)
    e = error.astype(np.float64) - gx_scan * dv[0] - gy_scan * dv[1]
    w = weight.astype(np.float64)
    if robust:
        u = e * inv_scale
        w = w * np.where(np.abs(u) < 1, (1 - u**2) ** 2, 0.0)
        assert np.sum(w == 0) > np.sum(weight == 0)  # some values are rejected
    expected = [np.sum(w * gx * gx), np.sum(w * gx * gy), np.sum(w * gy * gy), np.sum(w * gx * e), np.sum(w * gy * e),
                np.sum(w * e * e), np.sum(w)]
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-4)


def test_lk_linear_steps_find_the_one_step_answer(monkeypatch):
    """Robust steps between warps end where one step per warp ends (the same fixed point); with a strong
    outlier, where one step per warp keeps oscillating, they converge in a few warps."""
    from paintscan_dask.kernels import registration

    warps = []
    warp = registration.warp_channels
    monkeypatch.setattr(registration, "warp_channels", lambda *a, **k: warps.append(1) or warp(*a, **k))
    colour = colour_field(200, 8)
    bands = np.stack([colour, colour[::-1]])
    ref, ref_w = prepare_features(bands[..., 60:124, 60:124], None)
    scan, scan_w = prepare_features(bands[..., 40:150, 40:150], None)
    matrix = np.array([[1.0, 0, 20 + 0.7], [0, 1.0, 20 - 0.45]])
    spot = scan.copy()
    spot[:, 30:40, 30:40] += 0.3  # a local outlier (a highlight) that the Tukey weights drop
    one, q1 = lk_translation(ref, ref_w, spot, scan_w, matrix, linear_steps=1, tol_px=1e-4, iterations=200)
    many, q10 = lk_translation(ref, ref_w, spot, scan_w, matrix, tol_px=1e-4, iterations=200)
    assert q1["converged"] and q10["converged"]
    np.testing.assert_allclose(many, one, atol=2e-3)
    np.testing.assert_allclose(many, [-0.7, 0.45], atol=0.02)
    spot[:, 30:40, 30:40] += 0.7
    _, q1 = lk_translation(ref, ref_w, spot, scan_w, matrix, linear_steps=1)
    warps.clear()
    many, q10 = lk_translation(ref, ref_w, spot, scan_w, matrix)
    assert q10["converged"] and not q1["converged"]
    assert len(warps) <= 12
    np.testing.assert_allclose(many, [-0.7, 0.45], atol=0.005)


def test_central_gradient_is_numpys():
    values = np.random.default_rng(7).random((5, 9, 3)).astype(np.float32)
    for got, expected in zip(central_gradient(values), np.gradient(values, axis=(0, 1))):
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, expected)


def odd_warp_inputs(seed, shape=(37, 53, 3)):
    """A reference tile, its gradients, a warped scan and weights of an odd shape, the scan a shifted ref."""
    rng = np.random.default_rng(seed)
    ref = ndimage.gaussian_filter(rng.random(shape), (2, 2, 0)).astype(np.float32)
    features = (np.roll(ref, (1, -1), axis=(0, 1)) + 0.01 * rng.standard_normal(shape)).astype(np.float32)
    features[5:9, 10:16] += 0.2  # an outlier for the Tukey weights
    weight = (rng.random(shape[:2]) > 0.2).astype(np.float32)
    gy_ref, gx_ref = central_gradient(ref)
    return ref, gx_ref, gy_ref, features, weight


@pytest.mark.parametrize("robust, steps", [(False, 1), (True, 1), (True, 7)])
def test_compiled_warp_steps_equal_numpy_to_float32_rounding(robust, steps):
    """The compiled steps of one warp against their NumPy reference; the residual and gradients bit for bit."""
    from paintscan_dask.kernels._lucas_kanade_compiled import _residual_and_gradients
    from paintscan_dask.kernels.registration import _warp_steps_compiled, _warp_steps_numpy

    ref, gx_ref, gy_ref, features, weight = odd_warp_inputs(9)
    work = np.full((11, *ref.shape), np.nan, np.float32)
    reference = _warp_steps_numpy(ref, gx_ref, gy_ref, features, weight, robust, None, steps, 0.0)
    compiled = _warp_steps_compiled(ref, gx_ref, gy_ref, features, weight, robust, None, steps, 0.0, work=work)
    for got, expected in zip(compiled[:3], reference[:3]):
        np.testing.assert_allclose(got, expected, rtol=2e-6, atol=1e-9)
    assert np.abs(reference[0]).max() > 0.1  # the steps moved the tile
    if robust:
        np.testing.assert_array_equal(compiled[3], reference[3])  # 1 / (4.685 sigma), the medians exact
    else:
        assert compiled[3] is None and reference[3] is None
    assert _residual_and_gradients(ref, gx_ref, gy_ref, features, weight, work[:6]) == np.sum(weight > 0)
    gy_scan, gx_scan = central_gradient(features)
    expected = [ref - features, 0.5 * (gx_scan + gx_ref), 0.5 * (gy_scan + gy_ref), gx_scan, gy_scan,
                np.repeat(weight[..., None], 3, axis=-1)]
    for got, want in zip(work[:6], expected):
        np.testing.assert_array_equal(got, want)


def test_compiled_warp_steps_fail_as_numpy_does():
    """Under 10 % weighted pixels, and a tile without structure (singular H): None from both."""
    from paintscan_dask.kernels.registration import _warp_steps_compiled, _warp_steps_numpy

    ref, gx_ref, gy_ref, features, weight = odd_warp_inputs(10)
    sparse = np.zeros_like(weight)
    sparse[:3] = 1  # 3 of 37 rows
    flat = [np.zeros_like(a) for a in (ref, gx_ref, gy_ref, features)]
    work = np.empty((11, *ref.shape), np.float32)
    for case in ((ref, gx_ref, gy_ref, features, sparse), (*flat, weight)):
        assert _warp_steps_numpy(*case, True, None, 3, 5e-3) is None
        assert _warp_steps_compiled(*case, True, None, 3, 5e-3, work=work) is None


def test_compiled_lk_translation_equals_numpy_on_an_odd_tile():
    """A rotated, partly masked odd-shaped tile: the same shift to float32 rounding, the same convergence."""
    colour = colour_field(200, 11)
    bands = np.stack([colour, colour[::-1]])
    ref, ref_w = prepare_features(bands[..., 61:106, 58:119], None)  # 45 x 61 px
    scan, scan_w = prepare_features(bands[..., 40:131, 37:140], None)
    scan_w[30:34, 40:47] = 0
    angle = np.deg2rad(0.8)
    matrix = np.array([[np.cos(angle), -np.sin(angle), 21 + 0.4], [np.sin(angle), np.cos(angle), 21 - 0.3]])
    for linear_steps in (1, LK_LINEAR_STEPS):
        compiled, q_compiled = lk_translation(ref, ref_w, scan, scan_w, matrix, linear_steps=linear_steps)
        reference, q_reference = lk_translation(ref, ref_w, scan, scan_w, matrix, linear_steps=linear_steps,
                                                compiled=False)
        assert q_reference["converged"] and q_compiled["converged"]
        np.testing.assert_allclose(compiled, reference, rtol=0, atol=1e-6)
        np.testing.assert_allclose(q_compiled["min_eig"], q_reference["min_eig"], rtol=1e-5)
        np.testing.assert_allclose(q_compiled["rms"], q_reference["rms"], rtol=1e-5)


@pytest.mark.parametrize("n", [1, 2, 7, 64, 1001, 4096])
def test_radix_median_is_numpys(n):
    from paintscan_dask.kernels._lucas_kanade_compiled import _median_of_nonnegative

    rng = np.random.default_rng(n)
    for values in (rng.random(n), np.abs(rng.standard_normal(n)) * 1e-4, rng.integers(0, 3, n),
                   rng.random(n) ** 12, np.full(n, 0.25)):
        values = np.asarray(values, np.float32)
        got = _median_of_nonnegative(values)
        assert np.float32(got) == np.median(values), (values, got)
