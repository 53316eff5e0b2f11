"""Warp kernels: white normalisation in the scanner frame and resampling into the painting frame.

White normalisation happens in the scanner frame (``docs/conventions.md``, instrument model), where
the white paper lies: ``rho = raw / white * (H s_white)`` per band. A painting-frame block maps its
corners through the direction's affine (reference pixel -> scan pixel) and reads only that window of
the scan (a rotated footprint for a 45-degree scan, never whole rows), which it resamples.

A block's output holds NaN where the direction does not cover a pixel, and flags as saturated the
pixels whose bilinear footprint touches a scan pixel with a channel at full scale.
"""

from __future__ import annotations

import cv2
import numba
import numpy as np
from scipy import ndimage

from paintscan_dask.model.conventions import FULL_SCALE

KERNELS = {"linear": 1, "cubic": 3, "quintic": 5}
"""Interpolation kernels by name: the order of the ``scipy.ndimage.map_coordinates`` spline.

Not ``cv2.warpAffine``: it rounds source positions to 1/32 px in fixed point, so its result
depends on where a chunk starts (chunked != unchunked) and adds up to 1/64 px of position error.
Nor ``cv2.remap``: OpenCV 5.1 does not round float32 maps to 1/32 px, but the maps hold float32
positions relative to the window a chunk reads, so the same pixel from two windows differs by up
to 2.2e-5 on values in [0, 1] (2.9e-5 from ``map_coordinates``), for 15 % less time than the
compiled ``bilinear_planes`` (4.9 against 5.7 ns per sample, one thread; ``benchmarks/remap_check.py``).
``"linear"`` runs the compiled ``bilinear_planes`` / ``bilinear_warp``, the same arithmetic as
``map_coordinates(order=1)``; every block takes a pixel's position from the direction's affine
(``source_position``), so the values do not depend on the chunking, bit for bit."""
SUPPORT_PX = {"linear": 1, "cubic": 12, "quintic": 16}
"""Margin (px) read around a window: the kernel's reach, or for the splines the decay of
their prefilter (pole 0.27 for cubic: 0.27^12 < 1e-6), so that chunks agree to float32."""
DEFAULT_KERNEL = "linear"
"""The default: photometric stereo needs each resampled observation to be a convex mixture of the
scan pixels around it. The cubic spline is the more accurate interpolator of smooth images, but its
negative lobes ring at stroke walls, where the shading changes within a pixel, into mixtures no
normal explains: on the 2048 px development paintings (seeds 8513, 8601) the mean normal error is
1.26 / 1.52 degrees with linear against 1.57 / 2.22 with the cubic spline, and the mean height error
9.2 / 12.1 against 11.6 / 18.3 um (``docs/method.md``)."""
SATURATED_WEIGHT = 1e-3
"""An output pixel is saturated when saturated scan pixels carry more than this share of its bilinear weight
(that is: any; a clipped neighbour biases the interpolated value)."""


def white_normalise(raw, white, signal):
    """White normalisation: ``rho = raw / white * (H s_white)``, float32 (``docs/conventions.md``).

    Parameters
    ----------
    raw, white : (L, 3, h, w) array_like
        Scanner counts of the painting and of the white paper (same scanner-frame pixels).
    signal : (L, 3) array_like
        ``H s_white`` per band (``instrument.white_signal``), in the units of ``H s``.

    Returns
    -------
    (L, 3, h, w) float32, NaN where ``white <= 0``; the float32 arithmetic of
    ``white_normalise_numpy`` in one compiled pass (27.5 -> 5.9 ms on a 2 x 3 x 729 x 729 window).
    """
    raw, white = np.asarray(raw), np.asarray(white)
    out = np.empty(np.broadcast_shapes(raw.shape, white.shape), np.float32)
    _white_normalise(np.broadcast_to(raw, out.shape), np.broadcast_to(white, out.shape),
                     np.broadcast_to(np.asarray(signal, np.float32), out.shape[:2]), out)
    return out


def white_normalise_numpy(raw, white, signal):
    """``white_normalise`` in NumPy: the reference of the compiled pass."""
    white = np.asarray(white, dtype=np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = np.asarray(raw, dtype=np.float32) / white * np.asarray(signal, np.float32)[..., None, None]
    return np.where(white > 0, rho, np.nan).astype(np.float32)


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _white_normalise(raw, white, signal, out):
    n_lamp, n_channel, h, w = out.shape
    for k in range(n_lamp):
        for ch in range(n_channel):
            s = np.float32(signal[k, ch])
            for i in range(h):
                for j in range(w):
                    wh = np.float32(white[k, ch, i, j])
                    out[k, ch, i, j] = np.float32(raw[k, ch, i, j]) / wh * s if wh > 0 else np.nan


def affine_footprint(affine, x0, y0, x1, y1, margin):
    """Integer box around the rectangle with corners (x0, y0) and (x1, y1) mapped by ``affine`` (2, 3).

    Returns ``(low, high)``: (2,) int, (x, y), the floor of the mapped corners' minimum less ``margin``
    and the ceiling of their maximum plus ``margin``; not clipped.
    """
    corners = np.array([[x0, y0], [x1, y0], [x0, y1], [x1, y1]], float)
    mapped = corners @ np.asarray(affine)[:, :2].T + np.asarray(affine)[:, 2]
    return np.floor(mapped.min(axis=0)).astype(int) - margin, np.ceil(mapped.max(axis=0)).astype(int) + margin


def source_window(affine, rows, cols, scan_shape, margin):
    """Scan rows/cols ``(r0, r1, c0, c1)`` that output rows ``rows`` and cols ``cols`` (slices) map into.

    The ``affine_footprint`` of the output block's corner pixels, grown by ``margin`` px and clipped
    to the scan. ``None`` when empty.
    """
    (c0, r0), high = affine_footprint(affine, cols.start, rows.start, cols.stop - 1, rows.stop - 1, margin)
    c1, r1 = high + 1
    r0, c0 = max(r0, 0), max(c0, 0)
    r1, c1 = min(r1, scan_shape[0]), min(c1, scan_shape[1])
    return None if r0 >= r1 or c0 >= c1 else (r0, r1, c0, c1)


def coverage(affine, rows, cols, scan_shape, margin=0):
    """(h, w) bool: output pixels whose scan position lies on the scan, ``margin`` px or more inside
    its outer pixel centres."""
    out = np.empty((rows.stop - rows.start, cols.stop - cols.start), bool)
    _coverage(np.asarray(affine, np.float64), rows.start, cols.start, float(scan_shape[0] - 1 - margin),
              float(scan_shape[1] - 1 - margin), float(margin), out)
    return out


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _coverage(affine, r0, c0, y_max, x_max, low, out):
    for i in range(out.shape[0]):
        for j in range(out.shape[1]):
            r, c = r0 + i, c0 + j
            x = affine[0, 0] * c + affine[0, 1] * r + affine[0, 2]
            y = affine[1, 0] * c + affine[1, 1] * r + affine[1, 2]
            out[i, j] = (x >= low) & (x <= x_max) & (y >= low) & (y <= y_max)


NO_ORIGIN = (0, 0, 0, 0)
"""``origin`` of a ``matrix`` that maps the output's own pixels to the input's (``source_position``)."""


def source_position(matrix, origin, r, c):
    """Input position (y, x) of output pixel (r, c): ``matrix @ (c + oc, r + or, 1) - (wc, wr)``.

    ``origin`` = (or, oc, wr, wc): where the output block starts in the frame ``matrix`` maps from, and
    the input window in the frame it maps to (integers). With ``matrix`` a direction's affine, a
    painting pixel gets the same float64 position from every block and window that hold it (the
    subtraction of an integer window origin is exact), so the warp does not depend on the chunking.
    """
    y = matrix[1, 0] * (c + origin[1]) + matrix[1, 1] * (r + origin[0]) + matrix[1, 2] - origin[2]
    x = matrix[0, 0] * (c + origin[1]) + matrix[0, 1] * (r + origin[0]) + matrix[0, 2] - origin[3]
    return y, x


_source_position = numba.njit(nogil=True, cache=True, error_model="numpy")(source_position)


def resample(values, matrix, shape, *, kernel=DEFAULT_KERNEL, origin=NO_ORIGIN):
    """Resample planes ``values`` (..., h, w) at ``matrix`` (output pixel (x, y) -> input pixel), float32.

    Source positions (``source_position`` with ``origin``) are computed in float64; outside the input,
    the nearest edge value; NaN reads 0 (``np.nan_to_num``). ``"linear"`` runs ``bilinear_planes``, the
    splines ``scipy.ndimage.map_coordinates`` (``resample_ndimage``).
    """
    if kernel != "linear":
        return resample_ndimage(values, matrix, shape, kernel=kernel, origin=origin)
    lead = values.shape[:-2]
    flat = np.ascontiguousarray(values, dtype=np.float32).reshape(-1, *values.shape[-2:])
    out = np.empty((flat.shape[0],) + tuple(shape), np.float32)
    bilinear_planes(flat, np.asarray(matrix, dtype=np.float64), np.asarray(origin, np.float64), out,
                    finite=bool(np.isfinite(flat).all()))
    return out.reshape(*lead, *shape)


def resample_ndimage(values, matrix, shape, *, kernel=DEFAULT_KERNEL, origin=NO_ORIGIN):
    """``resample`` by ``scipy.ndimage.map_coordinates`` (spline order ``KERNELS[kernel]``, mode "nearest"):
    the reference of ``bilinear_planes`` and the path of the spline kernels."""
    lead = values.shape[:-2]
    flat = np.asarray(values, dtype=np.float64).reshape(-1, *values.shape[-2:])
    r, c = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float64)
    coords = np.stack(source_position(np.asarray(matrix, np.float64), np.asarray(origin, np.float64), r, c))
    out = [ndimage.map_coordinates(np.nan_to_num(plane), coords, order=KERNELS[kernel], mode="nearest")
           for plane in flat]
    return np.stack(out).astype(np.float32).reshape(*lead, *shape)


@numba.njit(nogil=True, cache=True, error_model="numpy")
def finite_value(v):
    """``np.nan_to_num`` of one float64 (compiled, for the per-pixel loops)."""
    if v != v:
        return 0.0
    if v == np.inf:
        return 1.7976931348623157e308
    if v == -np.inf:
        return -1.7976931348623157e308
    return v


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _bilinear_footprint(matrix, origin, r, c, h, w):
    """Neighbours (i0, j0, i1, j1) and weights (wy0, wx0, wy1, wx1) of output pixel (c, r) in an (h, w) input:
    ``map_coordinates(order=1, mode="nearest")``'s arithmetic (``bilinear_planes``)."""
    y, x = _source_position(matrix, origin, float(r), float(c))
    y = min(max(y, 0.0), h - 1.0)
    x = min(max(x, 0.0), w - 1.0)
    y0, x0 = np.floor(y), np.floor(x)
    wy0 = 1.0 - (y - y0)
    wx0 = 1.0 - (x - x0)
    i0, j0 = int(y0), int(x0)
    return i0, j0, min(i0 + 1, h - 1), min(j0 + 1, w - 1), wy0, wx0, 1.0 - wy0, 1.0 - wx0


@numba.njit(nogil=True, cache=True, error_model="numpy")
def bilinear_planes(planes, matrix, origin, out, finite=False):
    """Bilinear resampling of ``planes`` (n, h, w) float32 into ``out`` (n, rows, cols) float32.

    Output pixel (c, r) reads input position ``source_position(matrix, origin, r, c)`` (float64),
    clamped to the outer pixel centres; the value is ``sum w_y w_x v`` over the four
    neighbours (indices clamped to the input), in float64, with ``v`` the ``np.nan_to_num`` of the
    input (``finite=True`` promises that there is nothing to replace). The same arithmetic, in the same
    order, as ``ndimage.map_coordinates(order=1, mode="nearest")``, whose result it reproduces bit for
    bit (``tests/test_warp.py``): 131 -> 29 ms for six 512 px planes of a 45-degree direction, as
    positions, weights and neighbours are computed once for all planes.
    """
    n, h, w = planes.shape
    rows, cols = out.shape[1], out.shape[2]
    for r in range(rows):
        for c in range(cols):
            i0, j0, i1, j1, wy0, wx0, wy1, wx1 = _bilinear_footprint(matrix, origin, r, c, h, w)
            for p in range(n):
                v00, v01, v10, v11 = planes[p, i0, j0], planes[p, i0, j1], planes[p, i1, j0], planes[p, i1, j1]
                if not finite:
                    v00, v01, v10, v11 = finite_value(v00), finite_value(v01), finite_value(v10), finite_value(v11)
                t = 0.0
                t += v00 * wy0 * wx0
                t += v01 * wy0 * wx1
                t += v10 * wy1 * wx0
                t += v11 * wy1 * wx1
                out[p, r, c] = t


def warp_block(raw, white, signal, affine, rows, cols, scan_shape, *, kernel=DEFAULT_KERNEL):
    """White-normalised values and saturation of one direction on one painting-frame block.

    Parameters
    ----------
    raw, white : callables ``(r0, r1, c0, c1) -> (L, 3, h, w)`` counts of the scan / white paper
    signal : (L, 3)
        ``H s_white``.
    affine : (2, 3)
        Reference pixel (c, r, 1) -> scan pixel (c, r) of this direction.
    rows, cols : slice
        The block in the painting frame (reference pixels).
    kernel : {"linear", "cubic", "quintic"}
        ``"linear"`` runs the one compiled pass ``bilinear_warp``; the splines the separate steps of
        ``warp_steps`` (its reference).

    Returns
    -------
    rho : (L, 3, h, w) float32, NaN where uncovered
    saturated : (L, h, w) bool
    """
    shape = (rows.stop - rows.start, cols.stop - cols.start)
    n_lamp = len(signal)
    window = source_window(affine, rows, cols, scan_shape, SUPPORT_PX[kernel] + 1)
    if window is None:
        return np.full((n_lamp, 3) + shape, np.nan, np.float32), np.zeros((n_lamp,) + shape, bool)
    r0, r1, c0, c1 = window
    counts, white_counts = raw(r0, r1, c0, c1), white(r0, r1, c0, c1)
    origin = (rows.start, cols.start, r0, c0)
    if kernel != "linear":
        return warp_steps(counts, white_counts, signal, origin, affine, rows, cols, scan_shape, kernel=kernel)
    return bilinear_warp(counts, white_counts, signal, origin, affine, rows, cols, scan_shape)


def warp_steps(counts, white, signal, origin, affine, rows, cols, scan_shape, *, kernel=DEFAULT_KERNEL):
    """``warp_block`` on its scan window in separate steps: ``white_normalise``, ``resample`` of the values
    and of the full-scale mask, ``coverage``. The path of the splines and the reference of ``bilinear_warp``.

    ``counts``, ``white`` (L, 3, h, w): the window of the scan and of the white paper; ``origin``:
    (block row, block col, window row, window col) of ``source_position`` with the ``affine``; the other
    parameters are ``warp_block``'s.
    """
    shape = (rows.stop - rows.start, cols.stop - cols.start)
    values = resample(white_normalise(counts, white, signal), affine, shape, kernel=kernel, origin=origin)
    full = (np.asarray(counts) >= FULL_SCALE).any(axis=1).astype(np.float32)
    touched = resample(full, affine, shape, kernel="linear", origin=origin) > SATURATED_WEIGHT
    inside = coverage(affine, rows, cols, scan_shape)
    return np.where(inside, values, np.float32(np.nan)), touched & inside


def bilinear_warp(counts, white, signal, origin, affine, rows, cols, scan_shape):
    """``warp_steps`` with the linear kernel in one compiled pass, bit for bit (``tests/test_warp.py``).

    The block is done in tiles of ``WARP_TILE`` px. For each, the window pixels its bilinear
    footprint touches are white-normalised into one pixel-interleaved float32 buffer (the 3 L values,
    NaN read as 0 as ``resample`` reads them, and L full-scale flags); each output pixel then
    interpolates all 4 L planes with one position and one set of weights, from two runs of
    contiguous memory, with ``bilinear_planes``'s arithmetic and ``coverage``'s test. No
    intermediate array of the block's size is made (``warp_steps`` makes six).

    Parameters are ``warp_steps``'s; ``counts`` and ``white`` are integer counts (uint16).
    Memory: the outputs and one buffer of at most (1.42 ``WARP_TILE`` + 6)^2 x 4 L float32.
    """
    n_lamp = len(signal)
    shape = (rows.stop - rows.start, cols.stop - cols.start)
    rho = np.empty((n_lamp, 3) + shape, np.float32)
    saturated = np.empty((n_lamp,) + shape, bool)
    counts = np.asarray(counts)
    white = np.broadcast_to(white, counts.shape)  # as ``white_normalise`` broadcasts
    _warp_tiles(counts, white, np.asarray(signal, np.float32), np.asarray(origin, np.float64),
                np.asarray(affine, np.float64), rows.start, cols.start, float(scan_shape[0] - 1),
                float(scan_shape[1] - 1), FULL_SCALE, SATURATED_WEIGHT, WARP_TILE, rho, saturated)
    return rho, saturated


WARP_TILE = 512
"""Side (px) of ``bilinear_warp``'s output tiles, which bounds its buffer (17 MB for a 45-degree tile of 2
lamps). Measured side by side on the windows of the central 512 px block of a 1024 px archive
(8 directions, reads excluded), CPU seconds, min / median of 12: tiles of 64 px 0.215 / 0.302, 128 px
0.132 / 0.330, the whole block 0.114 / 0.264, ``warp_steps`` 0.200 / 0.418."""


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _warp_tiles(counts, white, signal, origin, affine, r0, c0, y_last, x_last, full_scale, saturated_weight, tile,
                rho, saturated):
    n_lamp, n_channel, h, w = counts.shape
    rows, cols = rho.shape[2], rho.shape[3]
    box_rows = int((abs(affine[1, 0]) + abs(affine[1, 1])) * tile) + 6
    box_cols = int((abs(affine[0, 0]) + abs(affine[0, 1])) * tile) + 6
    buffer = np.empty((min(box_rows, h), min(box_cols, w), n_lamp * (n_channel + 1)), np.float32)
    for tr in range(0, rows, tile):
        for tc in range(0, cols, tile):
            tr1, tc1 = min(tr + tile, rows), min(tc + tile, cols)
            y_low, y_high, x_low, x_high = np.inf, -np.inf, np.inf, -np.inf
            for r in (tr, tr1 - 1):
                for c in (tc, tc1 - 1):
                    y, x = _source_position(affine, origin, float(r), float(c))
                    y_low, y_high = min(y_low, y), max(y_high, y)
                    x_low, x_high = min(x_low, x), max(x_high, x)
            i0 = min(max(int(np.floor(y_low)) - 1, 0), h - 1)
            j0 = min(max(int(np.floor(x_low)) - 1, 0), w - 1)
            i1 = min(max(int(np.ceil(y_high)) + 2, i0 + 1), h)
            j1 = min(max(int(np.ceil(x_high)) + 2, j0 + 1), w)
            _interleave(counts, white, signal, full_scale, i0, i1, j0, j1, buffer)
            _bilinear_interleaved(buffer, i0, j0, h, w, origin, affine, r0, c0, tr, tr1, tc, tc1, y_last, x_last,
                                  saturated_weight, rho, saturated)


@numba.njit(nogil=True, cache=True, error_model="numpy")  # x / 0 is inf, not an exception
def _interleave(counts, white, signal, full_scale, i0, i1, j0, j1, planes):
    """planes[i - i0, j - j0] = (rho of lamp 0 channels 0-2, lamp 1, ..., full-scale flag of lamp 0, lamp 1, ...)
    for window rows i0:i1, cols j0:j1 (each row normalised in a contiguous run, which vectorises, then spread)."""
    n_lamp, n_channel = counts.shape[:2]
    n = j1 - j0
    run = np.empty(n, np.float32)
    full = np.empty(n, np.float32)
    for i in range(i0, i1):
        out = planes[i - i0]
        for k in range(n_lamp):
            full[:] = 0.0
            for ch in range(n_channel):
                s = signal[k, ch]
                raw, wh = counts[k, ch, i, j0:j1], white[k, ch, i, j0:j1]
                for j in range(n):
                    v = np.float32(raw[j]) / np.float32(wh[j]) * s
                    run[j] = v if wh[j] > 0 else np.float32(0.0)
                    full[j] = np.float32(1.0) if raw[j] >= full_scale else full[j]
                p = k * n_channel + ch
                for j in range(n):
                    out[j, p] = run[j]
            p = n_lamp * n_channel + k
            for j in range(n):
                out[j, p] = full[j]


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _bilinear_interleaved(planes, i_origin, j_origin, h, w, origin, affine, r0, c0, tr, tr1, tc, tc1, y_last, x_last,
                          saturated_weight, rho, saturated):
    """``bilinear_planes``'s arithmetic for the block's output rows tr:tr1, cols tc:tc1 from the pixel-interleaved
    ``planes`` of window rows/cols from (i_origin, j_origin) of an (h, w) window; ``coverage``'s test."""
    n = planes.shape[2]
    n_lamp, n_channel = rho.shape[:2]
    row = np.empty((tc1 - tc, n))
    inside = np.empty(tc1 - tc, np.bool_)
    for r in range(tr, tr1):
        for c in range(tc, tc1):
            ya = affine[1, 0] * (c0 + c) + affine[1, 1] * (r0 + r) + affine[1, 2]
            xa = affine[0, 0] * (c0 + c) + affine[0, 1] * (r0 + r) + affine[0, 2]
            inside[c - tc] = (xa >= 0.0) & (xa <= x_last) & (ya >= 0.0) & (ya <= y_last)
            i0, j0, i1, j1, wy0, wx0, wy1, wx1 = _bilinear_footprint(affine, origin, r, c, h, w)
            i0, j0, i1, j1 = i0 - i_origin, j0 - j_origin, i1 - i_origin, j1 - j_origin
            v00, v01, v10, v11, t = planes[i0, j0], planes[i0, j1], planes[i1, j0], planes[i1, j1], row[c - tc]
            for p in range(n):
                s = 0.0
                s += v00[p] * wy0 * wx0
                s += v01[p] * wy0 * wx1
                s += v10[p] * wy1 * wx0
                s += v11[p] * wy1 * wx1
                t[p] = s
        for k in range(n_lamp):
            for ch in range(n_channel):
                p = k * n_channel + ch
                out = rho[k, ch, r]
                for c in range(tc, tc1):
                    out[c] = row[c - tc, p] if inside[c - tc] else np.nan
            p = n_lamp * n_channel + k
            flags = saturated[k, r]
            for c in range(tc, tc1):
                flags[c] = inside[c - tc] and row[c - tc, p] > saturated_weight


def to_painting_frame(mask, affine, shape):
    """Nearest-neighbour warp of a scanner-frame image (rows, cols) into the painting frame ``shape``.

    For truth masks and other labels; pixels that map off the scan read 0.
    """
    matrix = np.asarray(affine, dtype=np.float64)
    return cv2.warpAffine(np.asarray(mask).astype(np.uint8), matrix, (shape[1], shape[0]),
                          flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=0) > 0
