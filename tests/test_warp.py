"""Warp: white normalisation in the scanner frame, resampling by output chunk, coverage, saturation."""

from __future__ import annotations

import numpy as np
import pytest
import zarr

from paintscan_dask.model.conventions import WAVELENGTHS, placement_affine
from paintscan_dask.model.instrument import response_matrix, white_signal
from paintscan_dask.kernels.resampling import coverage, source_window, warp_block, white_normalise
from paintscan_dask.stages.warp import aligned_cube, saturated_cube

RESPONSES = np.vstack([np.full(WAVELENGTHS.size, v) for v in (0.01, 0.02, 0.03, 0.015, 0.025, 0.035)])
WHITE_REFLECTANCE = np.full(WAVELENGTHS.size, 0.9)


def smooth_image(shape, seed, scale=8.0):
    """A band-limited positive test image (sum of a few random low-frequency sinusoids)."""
    rng = np.random.default_rng(seed)
    r, c = np.mgrid[0:shape[0], 0:shape[1]].astype(float)
    out = np.full(shape, 2.0)
    for _ in range(6):
        k = rng.uniform(-1, 1, 2) / scale
        out += 0.15 * np.sin(2 * np.pi * (k[0] * c + k[1] * r) + rng.uniform(0, 2 * np.pi))
    return out


def make_archive(path, raw, white, affines):
    """A minimal archive: what the warp reads (raw, white_raw, responses, white_reflectance, affine)."""
    group = zarr.open_group(str(path), mode="w", zarr_format=3)
    for name, data in (("raw", raw), ("white_raw", white)):
        group.create_array(name, shape=data.shape, chunks=data.shape[:-2] + (64, 64), dtype=np.uint16)[...] = data
    group.create_array("responses", shape=RESPONSES.shape, dtype=float)[...] = RESPONSES
    group.create_array("white_reflectance", shape=WHITE_REFLECTANCE.shape, dtype=float)[...] = WHITE_REFLECTANCE
    group.create_array("affine", shape=np.shape(affines), dtype=float)[...] = affines
    return str(path)


def signal():
    return white_signal(response_matrix(RESPONSES), WHITE_REFLECTANCE).reshape(2, 3)


def test_white_normalise_values_and_zero_white():
    raw = np.full((2, 3, 2, 2), 1000.0)
    white = np.full((2, 3, 2, 2), 2000.0)
    white[0, 0, 0, 0] = 0
    rho = white_normalise(raw, white, signal())
    assert rho.dtype == np.float32
    np.testing.assert_allclose(rho[1, 2, 1, 1], 0.5 * signal()[1, 2], rtol=1e-6)
    assert np.isnan(rho[0, 0, 0, 0])


def test_source_window_is_the_rotated_footprint():
    affine = placement_affine(45.0, (0.0, 0.0), (500.0, 500.0))
    window = source_window(affine, slice(450, 550), slice(450, 550), (1000, 1000), 3)
    r0, r1, c0, c1 = window
    assert r1 - r0 < 150 and c1 - c0 < 150  # a rotated 100 px block's box, not whole rows
    corners = np.array([[450, 450], [549, 450], [450, 549], [549, 549]], float) @ affine[:, :2].T + affine[:, 2]
    assert c0 <= corners[:, 0].min() and corners[:, 0].max() < c1
    assert r0 <= corners[:, 1].min() and corners[:, 1].max() < r1


@pytest.fixture
def rotated_archive(tmp_path):
    rows, cols = 200, 170
    base = smooth_image((rows, cols), 1, scale=20.0)
    raw = np.stack([np.stack([np.stack([base * 8000 * (1 + 0.1 * ch + 0.05 * lamp) for ch in range(3)])
                              for lamp in range(2)])] * 2).astype(np.uint16)
    raw[1, 0, 1, 50, 60] = 65535  # one saturated pixel in direction 1
    white = np.full((2, 3, rows, cols), 40000, np.uint16)
    affines = np.stack([placement_affine(0.0, (0, 0), (0, 0)),
                        placement_affine(12.0, (7.3, -4.6), ((cols - 1) / 2, (rows - 1) / 2))])
    return make_archive(tmp_path / "a.zarr", raw, white, affines), raw, affines


def test_chunked_equals_unchunked_and_nan_outside(rotated_archive):
    archive, raw, affines = rotated_archive
    whole = aligned_cube(archive, chunk=256, dtype="float32").compute()
    small = aligned_cube(archive, chunk=48, dtype="float32")  # ragged: 200 = 4 x 48 + 8, 170 = 3 x 48 + 26
    assert small.chunksize == (2, 2, 3, 48, 48)
    np.testing.assert_allclose(small.compute(), whole, rtol=2e-6)
    inside = coverage(affines[1], slice(0, 200), slice(0, 170), (200, 170))
    assert not inside.all() and inside.mean() > 0.5
    assert np.isnan(whole[1][:, :, ~inside]).all()
    assert np.isfinite(whole[1][:, :, inside]).all()
    np.testing.assert_array_equal(saturated_cube(archive, chunk=48).compute(), saturated_cube(archive, chunk=256).compute())


def test_reference_direction_is_white_normalised_raw(rotated_archive):
    archive, raw, _ = rotated_archive
    got = aligned_cube(archive, chunk=64, dtype="float32").compute()[0]  # the arithmetic, before storage rounding
    expected = raw[0] / 40000.0 * signal()[:, :, None, None]
    np.testing.assert_allclose(got, expected, rtol=1e-5)


def test_default_dtype_only_rounds_to_float16(rotated_archive):
    archive, _, _ = rotated_archive
    stored = aligned_cube(archive, chunk=64).compute()
    exact = aligned_cube(archive, chunk=64, dtype="float32").compute()
    assert stored.dtype == np.float16
    np.testing.assert_array_equal(np.isnan(stored), np.isnan(exact))
    np.testing.assert_allclose(stored.astype(np.float32), exact, rtol=2.0**-11)  # half a float16 ulp


def test_rotated_direction_matches_the_mapped_image(rotated_archive):
    archive, raw, affines = rotated_archive
    # the cubic spline, accurate on this smooth image, so that the bound tests the geometry
    got = aligned_cube(archive, chunk=64, dtype="float32", kernel="cubic").compute()[1, 0, 0]
    base = raw[1, 0, 0].astype(float) / 40000.0 * signal()[0, 0]
    # compare with the smooth image evaluated at the mapped positions, away from the edges
    r, c = np.mgrid[40:160, 40:130]
    x = affines[1][0, 0] * c + affines[1][0, 1] * r + affines[1][0, 2]
    y = affines[1][1, 0] * c + affines[1][1, 1] * r + affines[1][1, 2]
    expected = smooth_image((200, 170), 1, scale=20.0)
    from scipy.ndimage import map_coordinates
    truth = map_coordinates(expected, [y, x], order=5) * 8000 / 40000.0 * signal()[0, 0]
    ok = np.hypot(x - 60, y - 50) > 4  # away from the saturated pixel
    # uint16 rounding of the scan (0.5 DN in ~16000) dominates: 1e-4 relative
    assert np.max(np.abs(got[40:160, 40:130] - truth)[ok]) < 2e-4 * truth.mean()
    assert np.isfinite(base).all()


def test_saturation_is_carried_to_the_painting_frame(rotated_archive):
    archive, _, affines = rotated_archive
    sat = saturated_cube(archive, chunk=64).compute()
    assert not sat[0].any() and not sat[1, 1].any()
    y, x = np.nonzero(sat[1, 0])
    inverse = np.linalg.inv(np.vstack([affines[1], [0, 0, 1]]))
    c, r, _ = inverse @ [60, 50, 1]
    assert 1 <= len(y) <= 6
    assert np.all(np.hypot(x - c, y - r) < 1.5)


def test_unknown_kernel_refused(rotated_archive):
    archive, _, _ = rotated_archive
    with pytest.raises(ValueError, match="kernel 'nearest': choose one of 'linear', 'cubic', 'quintic'"):
        aligned_cube(archive, kernel="nearest")


def test_uncovered_block_is_all_nan():
    rho, sat = warp_block(None, None, signal(), placement_affine(0, (5000, 0), (0, 0)), slice(0, 10), slice(0, 10),
                          (100, 100))
    assert np.isnan(rho).all() and not sat.any()


def test_warp_stage_stores_the_lazy_cubes_bit_for_bit_from_one_resampling(rotated_archive, monkeypatch):
    from paintscan_dask.stages import warp as warp_stage

    archive, _, _ = rotated_archive
    calls = []
    real = warp_stage.warp_block

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(warp_stage, "warp_block", counting)
    warp_stage.run(None, archive, chunk=64)  # 200 x 170: 4 x 3 blocks, 2 directions
    assert len(calls) == 4 * 3 * 2  # each block resampled once, not once per variable
    monkeypatch.setattr(warp_stage, "warp_block", real)
    group = zarr.open_group(archive, mode="r")
    aligned, saturated = group["aligned"], group["saturated"]
    assert aligned.dtype == np.float16 and saturated.dtype == bool  # stages.warp.DEFAULT_DTYPE
    assert aligned.chunks == (2, 2, 3, 64, 64) and saturated.chunks == (2, 2, 64, 64)
    np.testing.assert_array_equal(aligned[...], aligned_cube(archive, chunk=64).compute())
    np.testing.assert_array_equal(saturated[...], saturated_cube(archive, chunk=64).compute())
    assert saturated[...].any()


@pytest.mark.parametrize("angle", [0.0, 12.0, 45.0, 91.0, 180.0])
def test_compiled_bilinear_reproduces_map_coordinates_bit_for_bit(angle):
    from paintscan_dask.kernels.resampling import resample, resample_ndimage

    rng = np.random.default_rng(int(angle))
    planes = rng.uniform(0, 30, (3, 37, 53)).astype(np.float32)
    planes[0, 3, 4], planes[1, 10, 11], planes[2, 20, 5] = np.nan, np.inf, -np.inf
    t = np.deg2rad(angle)
    # reaches past every edge of the input: the clamped ("nearest") positions are compared too
    matrix = np.array([[np.cos(t), -np.sin(t), rng.uniform(-20, 40)], [np.sin(t), np.cos(t), rng.uniform(-20, 40)]])
    for values in (planes, np.nan_to_num(planes[1:2], posinf=0, neginf=0)):
        got = resample(values, matrix, (41, 29))
        with np.errstate(over="ignore"):  # the reference casts the float64 maximum (nan_to_num of inf)
            expected = resample_ndimage(values, matrix, (41, 29))
        np.testing.assert_array_equal(got, expected)
        assert got.dtype == np.float32 and got.shape == values.shape[:-2] + (41, 29)


def test_compiled_white_normalise_is_the_numpy_arithmetic():
    from paintscan_dask.kernels.resampling import white_normalise_numpy

    rng = np.random.default_rng(3)
    raw = rng.integers(0, 65536, (2, 3, 17, 23)).astype(np.uint16)
    white = rng.integers(0, 65536, (2, 3, 17, 23)).astype(np.uint16)
    white[0, 1, :2] = 0
    got = white_normalise(raw, white, signal())
    np.testing.assert_array_equal(got, white_normalise_numpy(raw, white, signal()))
    assert np.isnan(got[0, 1, :2]).all() and np.isfinite(got[0, 1, 2:]).all()


def test_coverage_is_the_margin_test_on_mapped_pixel_centres():
    affine = placement_affine(30.0, (2.5, -3.0), (20.0, 15.0))
    rows, cols = slice(3, 40), slice(5, 36)
    r, c = np.mgrid[rows, cols]
    x = affine[0, 0] * c + affine[0, 1] * r + affine[0, 2]
    y = affine[1, 0] * c + affine[1, 1] * r + affine[1, 2]
    for margin in (0, 2):
        expected = (x >= margin) & (x <= 33 - 1 - margin) & (y >= margin) & (y <= 29 - 1 - margin)
        got = coverage(affine, rows, cols, (29, 33), margin)
        assert expected.any() and not expected.all()
        np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("angle", [0.0, 12.0, 45.0, 91.0, 180.0])
def test_one_pass_bilinear_warp_is_the_separate_steps_bit_for_bit(angle, monkeypatch):
    from paintscan_dask.kernels import resampling

    rng = np.random.default_rng(int(angle) + 7)
    rows, cols = 43, 57
    counts = rng.integers(0, 65536, (2, 3, rows, cols)).astype(np.uint16)
    counts[0, 1, 10:12, 20], counts[1, 2, 30, 5] = 65535, 65535
    white = rng.integers(1000, 65536, (2, 3, rows, cols)).astype(np.uint16)
    white[1, 0, 20:23, 30:34] = 0
    affine = placement_affine(angle, (4.3, -2.6), (cols / 2, rows / 2))
    block = slice(2, 41), slice(-3, 50)  # reaches past the scan: uncovered pixels and clamped positions
    r0, r1, c0, c1 = source_window(affine, *block, (rows, cols), 2)
    origin = (block[0].start, block[1].start, r0, c0)
    args = (counts[..., r0:r1, c0:c1], white[..., r0:r1, c0:c1], signal(), origin, affine, *block, (rows, cols))
    expected_rho, expected_saturated = resampling.warp_steps(*args, kernel="linear")
    for tile in (512, 16):  # one tile; ragged tiles (39 = 2 x 16 + 7 rows)
        monkeypatch.setattr(resampling, "WARP_TILE", tile)
        rho, saturated = resampling.bilinear_warp(*args)
        np.testing.assert_array_equal(rho, expected_rho)
        np.testing.assert_array_equal(saturated, expected_saturated)
    assert np.isnan(rho).any() and np.isfinite(rho).any() and saturated.any()


def test_warp_does_not_depend_on_the_chunking_with_1_px_last_chunks(tmp_path):
    rows, cols = 263, 300
    base = smooth_image((rows, cols), 5, scale=6.0)  # steep: 0.9 of its range per 6 px
    raw = np.stack([np.stack([np.stack([base * 9000 * (1 + 0.1 * ch + 0.05 * lamp) for ch in range(3)])
                              for lamp in range(2)])] * 3).astype(np.uint16)
    raw[1, 1, 2, 100, 120] = raw[2, 0, 0, 30, 250] = 65535
    white = np.full((2, 3, rows, cols), 41000, np.uint16)
    centre = ((cols - 1) / 2, (rows - 1) / 2)
    affines = np.stack([placement_affine(0.0, (0, 0), (0, 0)), placement_affine(45.0, (3.7, -5.2), centre),
                        placement_affine(-12.5, (-6.1, 2.3), centre)])
    archive = make_archive(tmp_path / "ragged.zarr", raw, white, affines)
    whole = aligned_cube(archive, chunk=512, dtype="float32").compute()
    whole_saturated = saturated_cube(archive, chunk=512).compute()
    for chunk in (131, 299):  # 263 = 2 x 131 + 1 rows; 300 = 299 + 1 columns
        cube = aligned_cube(archive, chunk=chunk, dtype="float32")
        assert 1 in cube.chunks[3] + cube.chunks[4]
        np.testing.assert_array_equal(cube.compute(), whole)
        np.testing.assert_array_equal(saturated_cube(archive, chunk=chunk).compute(), whole_saturated)
    assert whole_saturated[1].any() and whole_saturated[2].any() and np.isnan(whole[1]).any()


def test_a_pixel_has_one_source_position_whatever_block_and_window_hold_it():
    """The position of a painting pixel in the scan, float64, from two blocks and windows that hold it (the
    windows start before it): they differ by exactly the windows' integer offset, while a matrix shifted
    to each block's origin rounds differently."""
    from paintscan_dask.kernels.resampling import NO_ORIGIN, source_position

    rng = np.random.default_rng(11)
    affine = placement_affine(37.3, (2.17, -1.93), (4000.3, 3000.7))
    r, c = rng.integers(0, 8192, (2, 20000)).astype(float)
    y, x = source_position(affine, np.asarray(NO_ORIGIN, float), r, c)
    a, b = (np.array([*rng.integers(0, 4096, 2), *rng.integers(0, 2048, 2)], float) for _ in range(2))
    on = (y >= max(a[2], b[2])) & (x >= max(a[3], b[3]))
    r, c, y, x = r[on], c[on], y[on], x[on]
    assert on.sum() > 5000
    ya, xa = source_position(affine, a, r - a[0], c - a[1])
    yb, xb = source_position(affine, b, r - b[0], c - b[1])
    np.testing.assert_array_equal(ya + a[2], y)
    np.testing.assert_array_equal(yb + b[2], y)
    np.testing.assert_array_equal(xa + a[3], x)
    np.testing.assert_array_equal(xb + b[3], x)
    folded = np.array(affine, float)  # the block's and the window's origins folded into the matrix
    folded[:, 2] += folded[:, :2] @ a[[1, 0]] - a[[3, 2]]
    y_folded = folded[1, 0] * (c - a[1]) + folded[1, 1] * (r - a[0]) + folded[1, 2]
    assert np.any(y_folded != ya)  # which the test tells apart
