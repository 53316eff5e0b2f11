"""The compiled (numba) passes of ``selection.lambertian_select``, one pixel at a time, with their references.

Arrays are lamp-major, (L, D, P) or (L, D, y, x), so that each lamp's (D, P) slice is contiguous.

- ``lamp_observations``: the channel sums, ``usable`` and the ``dark`` test in one pass; its reference
  is ``np.nansum``, ``selection.usable`` and ``selection.quantile_over_directions``
  (``observations_reference``).
- ``scatter_residuals``: per pixel, both lamps' ``lambertian_fit.trimmed_residuals_numba`` and
  ``selection.median_over_directions`` of the kept ones, plus the least-squares residuals over all
  usable observations (``lambertian_fit.consensus_fit_numba``'s first fit).
- ``grow_halo``: the highlight halo; ``halo_reference`` (3 x 3 dilations in NumPy) is its reference.
- ``backward_fit_numba``: ``lambertian_fit.backward_fit`` (``fit="backward"``, which
  ``selection.estimate_noise`` iterates), which is its reference.
"""

from __future__ import annotations

import functools

import numba
import numpy as np
from numba.core import types
from numba.extending import overload

from paintscan_dask.kernels.lambertian_fit import UNSURE, _near, _relative_residual_pixel, backward_fit
from paintscan_dask.kernels.resampling import finite_value

UPPER_QUARTILE = 0.75
"""The quantile over directions that the ``dark`` test scales (``lambertian_select``)."""


@functools.lru_cache
def half_table():
    """(65536,) float64: the value of every float16 bit pattern (exact)."""
    return np.arange(1 << 16, dtype=np.uint16).view(np.float16).astype(np.float64)


def lamp_observations(aligned, saturated=None, *, dark):
    """(L, D, P) float64 intensity (``np.nansum`` over the channels, same order) and (L, D, P) bool valid:
    usable (``selection.usable``) and not below ``dark`` times the pixel's nearest-rank upper quartile
    over the usable directions (``observations_reference``). float16 values are decoded by table."""
    d, n_lamp, n_channel = aligned.shape[:3]
    values = np.ascontiguousarray(aligned).reshape(d, n_lamp, n_channel, -1)
    table = half_table()
    if values.dtype == np.float16:
        values = values.view(np.uint16)
    elif values.dtype not in (np.float32, np.float64):
        values = values.astype(np.float64)
    clipped = (np.zeros((d, n_lamp, 1), bool) if saturated is None
               else np.ascontiguousarray(saturated, dtype=bool).reshape(d, n_lamp, -1))
    intensity = np.empty((n_lamp, d, values.shape[-1]))
    valid = np.empty(intensity.shape, bool)
    _lamp_observations(values, table, clipped, float(dark), UPPER_QUARTILE, intensity, valid)
    return intensity, valid


def observations_reference(aligned, saturated=None, *, dark):
    """``lamp_observations`` in NumPy."""
    from paintscan_dask.kernels.selection import quantile_over_directions, usable

    d, n_lamp = aligned.shape[:2]
    intensity = np.nansum(np.asarray(aligned, np.float64), axis=2).reshape(d, n_lamp, -1).transpose(1, 0, 2)
    valid = usable(aligned, saturated).reshape(d, n_lamp, -1).transpose(1, 0, 2).copy()
    for k in range(n_lamp):
        level = quantile_over_directions(intensity[k], valid[k], UPPER_QUARTILE)
        valid[k] &= ~(intensity[k] < dark * level)
    return np.ascontiguousarray(intensity), valid


def _as_double(value, table):
    """``value`` as float64: a float16 bit pattern (uint16) through ``table``, a float cast."""


@overload(_as_double)
def _as_double_overload(value, table):
    if isinstance(value, types.Integer):
        return lambda value, table: table[value]
    return lambda value, table: np.float64(value)


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _lamp_observations(values, table, clipped, dark, q, intensity, valid):
    d, n_lamp, n_channel, n_pixels = values.shape
    for j in range(d):
        for k in range(n_lamp):
            for p in range(n_pixels):
                total = 0.0
                ok = not clipped[j, k, min(p, clipped.shape[2] - 1)]
                for c in range(n_channel):
                    v = _as_double(values[j, k, c, p], table)
                    ok &= np.isfinite(v)
                    v = 0.0 if np.isnan(v) else v
                    total = v if c == 0 else total + v
                intensity[k, j, p] = total
                valid[k, j, p] = ok
    ordered = np.empty(d)
    for k in range(n_lamp):
        for p in range(n_pixels):
            count = _sorted_valid(intensity[k], valid[k], p, ordered)
            if count:
                level = dark * ordered[max(int(np.rint(q * (count - 1))), 0)]
                for j in range(d):
                    valid[k, j, p] &= not intensity[k, j, p] < level


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _sorted_valid(values, valid, p, out):
    """The valid ``values[:, p]`` into ``out`` in ascending order (insertion sort); returns their count."""
    count = 0
    for j in range(values.shape[0]):
        if valid[j, p]:
            count = _insert(out, count, values[j, p])
    return count


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _insert(out, count, v):
    """Insert ``v`` into the ascending ``out[:count]``; returns ``count + 1``."""
    i = count
    while i > 0 and out[i - 1] > v:
        out[i] = out[i - 1]
        i -= 1
    out[i] = v
    return count + 1


def scatter_residuals(intensity, light, valid, *, trim, tol):
    """Per pixel, 1.4826 times the median of every lamp's kept trimmed residuals (NaN if none), and the
    least-squares relative residuals (L, D, P) over ``valid``.

    The trimmed residuals are ``trimmed_residuals_numba``'s compiled ones; pixels flagged True in the
    third output (a near tie of ``tol``) are those it redoes in NumPy, left to the caller. The median
    sorts each pixel's values through a sorting network (``sorting_network``), a row of pixels at a time.
    """
    n_lamp, d, n_pixels = intensity.shape
    residual = np.empty(intensity.shape)
    trimmed = np.empty(intensity.shape)
    unsure = np.zeros(n_pixels, bool)
    for k in range(n_lamp):
        _trimmed_lamp(intensity[k], np.ascontiguousarray(light[:, k], np.float64), valid[k], int(trim), tol,
                      residual[k], trimmed[k], unsure)
    per_pixel = np.empty(n_pixels)
    pairs, width = sorting_network(n_lamp * d)
    _median_of_rows(trimmed.reshape(n_lamp * d, n_pixels), pairs, width, per_pixel)
    return per_pixel, residual, unsure


@functools.lru_cache
def sorting_network(n):
    """Comparators (K, 2) of Batcher's odd-even merge sort of ``width`` (the power of two >= n) values,
    and ``width``: after them, each row holds the rank-th smallest value.

    References
    ----------
    Batcher, "Sorting networks and their applications", AFIPS 1968, doi:10.1145/1468075.1468121.
    """
    width = 1
    while width < n:
        width *= 2
    pairs, p = [], 1
    while p < width:
        k = p
        while k >= 1:
            for j in range(k % p, width - k, 2 * k):
                for i in range(min(k, width - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p):
                        pairs.append((i + j, i + j + k))
            k //= 2
        p *= 2
    return np.array(pairs, np.int64).reshape(-1, 2), width


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _trimmed_lamp(intensity, light, valid, trim, tol, residual, trimmed, unsure):
    """One lamp (D, P), ``CHUNK`` pixels at a time: ``residual``, the fit over ``valid``; ``trimmed``,
    the |residual| after ``trim`` rounds of dropping each pixel's worst while it keeps more than 4
    (``trimmed_residuals``), +inf where dropped or unusable; ``unsure``, a near tie for the worst."""
    d, n_pixels = intensity.shape
    mask = np.empty((d, CHUNK), np.bool_)
    scratch = np.empty((15, CHUNK))
    r = np.empty((d, CHUNK))
    for start in range(0, n_pixels, CHUNK):
        n = min(CHUNK, n_pixels - start)
        for j in range(d):
            for t in range(n):
                mask[j, t] = valid[j, start + t]
        _fit_chunk(intensity[:, start:start + n], light, mask, scratch, r)
        residual[:, start:start + n] = r[:, :n]
        for _ in range(trim):
            _drop_worst(r, mask, n, tol, unsure[start:start + n])
            _fit_chunk(intensity[:, start:start + n], light, mask, scratch, r)
        for j in range(d):
            for t in range(n):
                trimmed[j, start + t] = abs(r[j, t]) if mask[j, t] else np.inf


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _drop_worst(r, mask, n, tol, unsure):
    """Drop, from ``mask`` (D, n), each pixel's largest |``r``| while it keeps more than 4 (the first of
    equals); ``unsure`` where another is within ``tol`` of it."""
    d = r.shape[0]
    worst = np.zeros(n, np.int64)
    largest = np.full(n, -np.inf)
    count = np.zeros(n, np.int64)
    for j in range(d):
        for t in range(n):
            e = abs(r[j, t])
            better = mask[j, t] and e > largest[t]
            worst[t] = j if better else worst[t]
            largest[t] = e if better else largest[t]
            count[t] += mask[j, t]
    for j in range(d):
        for t in range(n):
            drop = count[t] > 4
            unsure[t] |= drop & mask[j, t] & (j != worst[t]) & _near(abs(r[j, t]), largest[t], tol)
            mask[j, t] &= not (drop and j == worst[t])


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _fit_chunk(intensity, light, mask, scratch, r):
    """``_relative_residual_pixel`` of the (D, n) pixels of ``intensity`` over ``mask`` into ``r``, the
    same operations in the same order, a row of pixels at a time (an unused observation adds 0)."""
    d, n = intensity.shape
    scratch[:11, :n] = 0.0
    a00, a01, a02, a11, a12, a22 = scratch[0], scratch[1], scratch[2], scratch[3], scratch[4], scratch[5]
    b0, b1, b2, total, count = scratch[6], scratch[7], scratch[8], scratch[9], scratch[10]
    for j in range(d):
        lx, ly, lz = light[j, 0], light[j, 1], light[j, 2]
        xx, xy, xz, yy, yz, zz = lx * lx, lx * ly, lx * lz, ly * ly, ly * lz, lz * lz
        for t in range(n):
            ok, v = mask[j, t], intensity[j, t]
            a00[t] += xx if ok else 0.0
            a01[t] += xy if ok else 0.0
            a02[t] += xz if ok else 0.0
            a11[t] += yy if ok else 0.0
            a12[t] += yz if ok else 0.0
            a22[t] += zz if ok else 0.0
            b0[t] += lx * v if ok else 0.0
            b1[t] += ly * v if ok else 0.0
            b2[t] += lz * v if ok else 0.0
            total[t] += v if ok else 0.0
            count[t] += 1.0 if ok else 0.0
    m0, m1, m2, floor = scratch[11], scratch[12], scratch[13], scratch[14]
    for t in range(n):
        x00, x11, x22, x01, x02, x12 = a00[t] + 1e-9, a11[t] + 1e-9, a22[t] + 1e-9, a01[t], a02[t], a12[t]
        c00, c01, c02 = x11 * x22 - x12 * x12, x02 * x12 - x01 * x22, x01 * x12 - x02 * x11
        c11, c12, c22 = x00 * x22 - x02 * x02, x01 * x02 - x00 * x12, x00 * x11 - x01 * x01
        inverse_det = 1.0 / (x00 * c00 + x01 * c01 + x02 * c02)
        m0[t] = (c00 * b0[t] + c01 * b1[t] + c02 * b2[t]) * inverse_det
        m1[t] = (c01 * b0[t] + c11 * b1[t] + c12 * b2[t]) * inverse_det
        m2[t] = (c02 * b0[t] + c12 * b1[t] + c22 * b2[t]) * inverse_det
        floor[t] = 0.3 * (total[t] / max(count[t], 1.0))
    for j in range(d):
        lx, ly, lz = light[j, 0], light[j, 1], light[j, 2]
        for t in range(n):
            pred = lx * m0[t] + ly * m1[t] + lz * m2[t]
            r[j, t] = finite_value((intensity[j, t] - pred) / np.maximum(pred, floor[t]))


@numba.njit(nogil=True, cache=True, error_model="numpy")
def apply_network(window, pairs, cols):
    """Sort each of the first ``cols`` columns of ``window`` (rows: the values) by the comparators ``pairs``
    (``sorting_network``), one comparator at a time over the columns, branch-free."""
    for q in range(pairs.shape[0]):
        low, high = window[pairs[q, 0]], window[pairs[q, 1]]
        for c in range(cols):
            x, y = low[c], high[c]
            low[c] = min(x, y)
            high[c] = max(x, y)


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _median_of_rows(values, pairs, width, out):
    """``out[p]`` = 1.4826 times the median of the finite ``values[:, p]`` (the mean of the middle two
    for an even count; NaN if none), the +inf ones left out: sorted ``CHUNK`` pixels at a time."""
    n, n_pixels = values.shape
    window = np.empty((width, CHUNK))
    for start in range(0, n_pixels, CHUNK):
        cols = min(CHUNK, n_pixels - start)
        for i in range(width):
            for c in range(cols):
                window[i, c] = values[i, start + c] if i < n else np.inf
        apply_network(window, pairs, cols)
        for c in range(cols):
            count = 0
            for i in range(n):
                count += window[i, c] < np.inf
            middle = (window[(count - 1) // 2, c] + window[count // 2, c]) / 2
            out[start + c] = 1.4826 * middle if count else np.nan


CHUNK = 256
"""Pixels sorted together by ``_median_of_rows``."""


def grow_halo(valid, bright, saturated, rel, limit, rounds):
    """The highlight halo of ``lambertian_select``, in place on ``valid`` (L, D, y, x): ``rounds`` times,
    drop the observations with ``rel > limit`` (y, x) next to (3 x 3, same image) a seed; dropped ones
    become seeds. The first seeds are ``bright`` (L, D, y, x) and ``saturated`` (D, L, y, x) or None."""
    if saturated is None:
        saturated = np.zeros((1, 1, 1, 1), bool)
    _grow_halo(valid, bright, np.ascontiguousarray(saturated, dtype=bool), rel, limit, int(rounds))


def halo_reference(valid, bright, saturated, rel, limit, rounds):
    """``grow_halo`` in NumPy."""
    seeds = bright | (False if saturated is None else np.asarray(saturated, bool).transpose(1, 0, 2, 3))
    excess = rel > limit
    for _ in range(rounds):
        grown = dilate(seeds) & excess & valid
        valid &= ~grown
        seeds = seeds | grown


def dilate(mask):
    """3 x 3 binary dilation over the last two axes."""
    padded = np.pad(mask, [(0, 0)] * (mask.ndim - 2) + [(1, 1), (1, 1)])
    out = np.zeros_like(mask)
    rows, cols = mask.shape[-2:]
    for dr in range(3):
        for dc in range(3):
            out |= padded[..., dr:dr + rows, dc:dc + cols]
    return out


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _grow_halo(valid, bright, saturated, rel, limit, rounds):
    n_lamp, d, rows, cols = valid.shape
    seeds = np.zeros((rows + 2, cols + 2), np.bool_)  # a border of False: the dilation's padding
    grown = np.empty((rows, cols), np.bool_)
    for k in range(n_lamp):
        for j in range(d):
            sat = saturated[min(j, saturated.shape[0] - 1), min(k, saturated.shape[1] - 1)]
            for y in range(rows):
                for x in range(cols):
                    seeds[y + 1, x + 1] = bright[k, j, y, x] | sat[min(y, sat.shape[0] - 1), min(x, sat.shape[1] - 1)]
            for _ in range(rounds):
                if not _grow_round(seeds, valid[k, j], rel[k, j], limit, grown):
                    break


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _grow_round(seeds, valid, rel, limit, grown):
    """One round of ``grow_halo`` on one image; returns whether any observation was dropped."""
    rows, cols = valid.shape
    for y in range(rows):
        above, here, below = seeds[y], seeds[y + 1], seeds[y + 2]
        for x in range(cols):
            near = (above[x] | above[x + 1] | above[x + 2] | here[x] | here[x + 1] | here[x + 2]
                    | below[x] | below[x + 1] | below[x + 2])
            grown[y, x] = near & valid[y, x] & (rel[y, x] > limit[y, x])
    any_grown = False
    for y in range(rows):
        for x in range(cols):
            if grown[y, x]:
                valid[y, x] = False
                seeds[y + 1, x + 1] = True
                any_grown = True
    return any_grown


def backward_fit_numba(intensity, light, valid, limit, *, min_kept, max_drop):
    """``lambertian_fit.backward_fit`` compiled, pixel by pixel: same arguments, same ``valid``.

    The least-squares fits sum in another order than NumPy's, so their residuals differ by float64
    rounding; a pixel where a decision could turn on that (its worst residual within ``UNSURE`` of
    ``limit`` or of the runner-up) is redone by ``backward_fit`` itself. The residuals returned
    agree with ``backward_fit``'s to float64 rounding where a pixel keeps more than three observations
    (with three or fewer the fit is exact and its residuals are rounding).
    """
    intensity = np.ascontiguousarray(intensity, np.float64)
    light = np.ascontiguousarray(light, np.float64)
    limit = np.ascontiguousarray(limit, np.float64)
    before = valid.copy()
    rel = np.empty(intensity.shape)
    bright = np.zeros(intensity.shape, bool)
    unsure = np.zeros(intensity.shape[1], bool)
    _backward_fit(intensity, light, valid, limit, int(min_kept), int(max_drop), UNSURE, rel, bright, unsure)
    redo = np.nonzero(unsure)[0]
    if redo.size:
        again = before[:, redo]
        rel[:, redo], bright[:, redo] = backward_fit(intensity[:, redo], light, again, limit[redo],
                                                     min_kept=min_kept, max_drop=max_drop)
        valid[:, redo] = again
    return rel, bright


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _backward_fit(intensity, light, valid, limit, min_kept, max_drop, tol, rel, bright, unsure):
    d, n_pixels = intensity.shape
    r = np.empty(d)
    for p in range(n_pixels):
        _relative_residual_pixel(intensity, light, valid, p, r)
        for _ in range(max_drop):
            worst, score, runner_up, count = 0, -np.inf, -np.inf, 0
            for j in range(d):
                if valid[j, p]:
                    count += 1
                    value = abs(r[j])
                    if value > score:
                        worst, score, runner_up = j, value, score
                    elif value > runner_up:
                        runner_up = value
            if count == 0:
                break
            if _near(score, limit[p], tol) or (count > 1 and _near(score, runner_up, tol)):
                unsure[p] = True
            if not (score > limit[p] and count > min_kept):
                break
            bright[worst, p] = r[worst] > 0
            valid[worst, p] = False
            _relative_residual_pixel(intensity, light, valid, p, r)
        for j in range(d):
            rel[j, p] = r[j]
