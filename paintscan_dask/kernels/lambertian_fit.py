"""Per-pixel fits of the Lambertian model ``I_j = m . l_j`` over one lamp's directions (data selection).

``lambertian_residuals`` is the weighted least-squares fit; ``consensus_fit`` and ``backward_fit`` find
the observations it must leave out (``kernels.selection``, ``fit="consensus"`` and ``fit="backward"``).
Arrays are (D, P): directions by pixels; ``light`` (D, 3) holds one lamp's unit light vectors.

References
----------
Tominaga et al., "Estimation of surface properties for art paintings using a six-band scanner", Eq. 9.
"""

from __future__ import annotations

import itertools

import numba
import numpy as np
from llvmlite import ir
from numba.core import cgutils, types
from numba.extending import intrinsic

from paintscan_dask.kernels.resampling import finite_value


def lambertian_residuals(intensity, light, valid):
    """Weighted least-squares ``m`` of ``I_j = m . l_j`` per pixel and the predictions.

    ``intensity``, ``valid`` (D, P); ``light`` (D, 3). Returns ``m`` (P, 3), ``pred`` (D, P).
    The symmetric 3 x 3 normal equations are solved by Cramer's rule on (P,) rows: about 6x
    faster on a 512 x 512 px block than a batched ``linalg.solve`` of (P, 3, 3) arrays.
    """
    w = valid.astype(np.float64)
    pairs = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
    a00, a01, a02, a11, a12, a22 = np.stack([light[:, i] * light[:, j] for i, j in pairs]) @ w
    a00, a11, a22 = a00 + 1e-9, a11 + 1e-9, a22 + 1e-9
    b = light.T @ (w * np.where(valid, intensity, 0.0))
    c00, c01, c02 = a11 * a22 - a12 * a12, a02 * a12 - a01 * a22, a01 * a12 - a02 * a11
    c11, c12, c22 = a00 * a22 - a02 * a02, a01 * a02 - a00 * a12, a00 * a11 - a01 * a01
    with np.errstate(invalid="ignore", divide="ignore"):
        inverse_det = 1.0 / (a00 * c00 + a01 * c01 + a02 * c02)
    m = np.stack([c00 * b[0] + c01 * b[1] + c02 * b[2],
                  c01 * b[0] + c11 * b[1] + c12 * b[2],
                  c02 * b[0] + c12 * b[1] + c22 * b[2]]) * inverse_det
    return m.T, light @ m


def consensus_fit(intensity, light, valid, limit, *, min_kept):
    """Keep the largest set of observations one Lambertian ``m`` explains within ``limit``.

    ``intensity``, ``valid`` (D, P), ``light`` (D, 3), ``limit`` (P,). Pixels whose least-squares
    fit explains every usable observation keep them all. Elsewhere each ``m`` through three
    usable observations (facing the sensor: ``m_z > 0``) is scored by the number of usable
    observations within ``limit`` (relative residual), ties by their sum of squares; the best
    set is refitted and topped up to ``min_kept`` with the closest of the rest (pixels with no
    such ``m`` keep everything usable). Updates ``valid`` in place; returns the relative
    residuals of the final fit and the mask of the dropped observations brighter than it.
    """
    usable = valid.copy()
    rel = relative_residual(intensity, light, usable)
    doubt = np.nonzero(np.any(usable & (np.abs(rel) > limit), axis=0))[0]
    if doubt.size:
        keep = _best_consensus(intensity[:, doubt], light, usable[:, doubt], limit[doubt])
        rel[:, doubt] = relative_residual(intensity[:, doubt], light, keep)
        target = np.minimum(min_kept, usable[:, doubt].sum(axis=0))
        short = np.nonzero(keep.sum(axis=0) < target)[0]
        while short.size:
            columns = doubt[short]
            closest = np.argmin(np.where(usable[:, columns] & ~keep[:, short], np.abs(rel[:, columns]), np.inf), axis=0)
            keep[closest, short] = True
            rel[:, columns] = relative_residual(intensity[:, columns], light, keep[:, short])
            short = short[keep[:, short].sum(axis=0) < target[short]]
        valid[:, doubt] = keep
    return rel, usable & ~valid & (rel > 0)


def _best_consensus(intensity, light, usable, limit):
    """(D, P) the inliers of the best three-observation fit of each pixel (``consensus_fit``)."""
    floor = 0.3 * np.sum(np.where(usable, intensity, 0), axis=0) / np.maximum(usable.sum(axis=0), 1)
    best_count = np.full(intensity.shape[1], -1)
    best_cost = np.full(intensity.shape[1], np.inf)
    best = np.zeros(usable.shape, bool)
    for trio in map(list, itertools.combinations(range(len(light)), 3)):
        if abs(np.linalg.det(light[trio])) < 1e-6:
            continue
        m = np.linalg.inv(light[trio]) @ np.where(usable[trio], intensity[trio], 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            rel = (intensity - light @ m) / np.maximum(light @ m, floor)
        inliers = usable & (np.abs(rel) <= limit)
        count = inliers.sum(axis=0)
        cost = np.sum(np.where(inliers, rel * rel, 0.0), axis=0)
        better = usable[trio].all(axis=0) & (m[2] > 0) & ((count > best_count) | ((count == best_count) & (cost < best_cost)))
        best_count[better], best_cost[better] = count[better], cost[better]
        best[:, better] = inliers[:, better]
    return np.where(best_count >= 3, best, usable)


def backward_fit(intensity, light, valid, limit, *, min_kept, max_drop):
    """Drop, one per round, each pixel's worst observation while its |residual| > ``limit``.

    Updates ``valid`` (D, P) in place; returns the final relative residuals and the mask of
    observations dropped for being too bright. Only pixels that dropped one are refitted.
    """
    rel = relative_residual(intensity, light, valid)
    bright = np.zeros(valid.shape, bool)
    active = np.arange(valid.shape[1])
    for _ in range(max_drop):
        sub_valid, sub_rel = valid[:, active], rel[:, active]
        score = np.where(sub_valid, np.abs(sub_rel), -np.inf)
        worst = np.argmax(score, axis=0)
        columns = np.arange(active.size)
        drop = (score[worst, columns] > limit[active]) & (sub_valid.sum(axis=0) > min_kept)
        if not drop.any():
            break
        active, worst = active[drop], worst[drop]
        bright[worst, active] = rel[worst, active] > 0
        valid[worst, active] = False
        rel[:, active] = relative_residual(intensity[:, active], light, valid[:, active])
    return rel, bright


def relative_residual(intensity, light, valid):
    """(D, P) ``(I - m.l) / max(m.l, 0.3 mean I)`` of the least-squares fit over ``valid``; 0 where undefined."""
    _, pred = lambertian_residuals(intensity, light, valid)
    mean = np.sum(np.where(valid, intensity, 0), axis=0) / np.maximum(valid.sum(axis=0), 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.nan_to_num((intensity - pred) / np.maximum(pred, 0.3 * mean))


def consensus_fit_numba(intensity, light, valid, limit, *, min_kept, residual=None):
    """``consensus_fit`` compiled, pixel by pixel: same arguments, same results.

    The three-observation fits reproduce the NumPy version's arithmetic bit for bit, the BLAS
    products included (``_dot3``): their costs decide between exact fits, which tie but for
    rounding. The least-squares fits sum in another order, so their residuals differ by float64
    rounding; where a decision could turn on that (a residual within ``UNSURE`` of ``limit``, a
    near tie in the top-up), the pixel is redone by ``consensus_fit`` itself. ``residual`` (D, P),
    if given, holds the compiled least-squares residuals over ``valid`` (``least_squares_numba``) and
    is overwritten with the final ones.
    """
    trios = np.array(list(itertools.combinations(range(len(light)), 3)), dtype=np.int64)
    solvable = np.array([abs(np.linalg.det(light[t])) >= 1e-6 for t in trios], dtype=bool)
    trios = trios[solvable]
    inverses = np.array([np.linalg.inv(light[t]) for t in trios]).reshape(-1, 3, 3)
    intensity = np.ascontiguousarray(intensity, np.float64)
    light = np.ascontiguousarray(light, np.float64)
    limit = np.ascontiguousarray(limit, np.float64)
    rel = least_squares_numba(intensity, light, valid) if residual is None else residual
    bright = np.zeros(intensity.shape, bool)
    unsure = np.zeros(intensity.shape[1], bool)
    doubt = np.nonzero(_doubt_pixels(rel, valid, limit, UNSURE, unsure))[0]
    if doubt.size:
        sub = np.ascontiguousarray(intensity[:, doubt])
        usable = np.ascontiguousarray(valid[:, doubt])
        keep = np.empty(usable.shape, bool)
        sub_unsure = np.zeros(doubt.size, bool)
        _trio_consensus(sub, usable, limit[doubt], light, trios, inverses, UNSURE, keep, sub_unsure)
        sub_rel = np.empty(sub.shape)
        sub_bright = np.zeros(sub.shape, bool)
        _top_up(sub, light, usable, keep, int(min_kept), UNSURE, sub_rel, sub_bright, sub_unsure)
        unsure[doubt] |= sub_unsure
    redo = np.nonzero(unsure)[0]
    again = valid[:, redo]
    if doubt.size:
        rel[:, doubt], bright[:, doubt], valid[:, doubt] = sub_rel, sub_bright, keep
    if redo.size:
        rel[:, redo], bright[:, redo] = consensus_fit(intensity[:, redo], light, again, limit[redo], min_kept=min_kept)
        valid[:, redo] = again
    return rel, bright


def least_squares_numba(intensity, light, valid):
    """``relative_residual`` compiled: (D, P) float64, equal to float64 rounding."""
    rel = np.empty(np.shape(intensity))
    _least_squares(np.ascontiguousarray(intensity, np.float64), np.ascontiguousarray(light, np.float64),
                   np.ascontiguousarray(valid, dtype=bool), rel)
    return rel


UNSURE = 1e-9
"""Relative margin within which the compiled fits leave a decision to the NumPy version: float64
rounding of the residuals is ~1e-15."""


@intrinsic
def _fma(typingctx, a, b, c):
    """``a * b + c`` rounded once (``llvm.fma``)."""
    def codegen(context, builder, signature, args):
        double = ir.DoubleType()
        fma = cgutils.get_or_insert_function(builder.module, ir.FunctionType(double, [double] * 3), "llvm.fma.f64")
        return builder.call(fma, args)
    return types.float64(types.float64, types.float64, types.float64), codegen


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _dot3(a0, a1, a2, b0, b1, b2):
    """``a . b`` as OpenBLAS's dgemm computes a product over three terms: ``fma(a2, b2, fma(a1, b1,
    a0 b0))`` (0 mismatches in 10,100 products of (8, 3) and (3, 3) by (3, P) matrices, AMD EPYC;
    the plain sum mismatches 30 %)."""
    return _fma(a2, b2, _fma(a1, b1, a0 * b0))


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _relative_residual_pixel(intensity, light, valid, p, out):
    """``relative_residual`` of pixel ``p`` (column of ``intensity`` and ``valid``) into ``out`` (D,)."""
    d = light.shape[0]
    a00 = a01 = a02 = a11 = a12 = a22 = 0.0
    b0 = b1 = b2 = 0.0
    total = 0.0
    count = 0
    for j in range(d):
        if valid[j, p]:
            lx, ly, lz = light[j, 0], light[j, 1], light[j, 2]
            a00 += lx * lx
            a01 += lx * ly
            a02 += lx * lz
            a11 += ly * ly
            a12 += ly * lz
            a22 += lz * lz
            v = intensity[j, p]
            b0 += lx * v
            b1 += ly * v
            b2 += lz * v
            total += v
            count += 1
    a00, a11, a22 = a00 + 1e-9, a11 + 1e-9, a22 + 1e-9
    c00, c01, c02 = a11 * a22 - a12 * a12, a02 * a12 - a01 * a22, a01 * a12 - a02 * a11
    c11, c12, c22 = a00 * a22 - a02 * a02, a01 * a02 - a00 * a12, a00 * a11 - a01 * a01
    inverse_det = 1.0 / (a00 * c00 + a01 * c01 + a02 * c02)
    m0 = (c00 * b0 + c01 * b1 + c02 * b2) * inverse_det
    m1 = (c01 * b0 + c11 * b1 + c12 * b2) * inverse_det
    m2 = (c02 * b0 + c12 * b1 + c22 * b2) * inverse_det
    floor = 0.3 * (total / max(count, 1))
    for j in range(d):
        pred = light[j, 0] * m0 + light[j, 1] * m1 + light[j, 2] * m2
        out[j] = finite_value((intensity[j, p] - pred) / np.maximum(pred, floor))


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _near(a, b, tol):
    return abs(a - b) <= tol * max(abs(a), abs(b))


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _trio_consensus(intensity, usable, limit, light, trios, inverses, tol, keep, unsure):
    """``_best_consensus`` on the (D, P) columns into ``keep`` (D, P); flags in ``unsure`` the pixels
    with a residual within ``tol`` of ``limit``.

    Each pixel's residuals of every trio's fit are computed at once (``_trio_residuals``), then the
    trios are scanned in order (``_scan_trios``) as if each fit's residuals were tested one by one and
    its test stopped once its count cannot reach the best: fits through unusable or back-facing trios
    cannot win and are skipped, and the near-``limit`` flags come from the residuals tested only.
    Sets of observations are bit masks.
    """
    d, n_pixels = intensity.shape
    n_trios = trios.shape[0]
    trio_bits = np.empty(n_trios, np.int64)
    for t in range(n_trios):
        trio_bits[t] = (1 << trios[t, 0]) | (1 << trios[t, 1]) | (1 << trios[t, 2])
    index = np.empty(d, np.int64)
    values = np.empty(d)
    rows = np.empty((d, 3))
    m = np.empty((3, n_trios))
    inlier_bits = np.empty(n_trios, np.int64)
    near_bits = np.empty(n_trios, np.int64)
    cost = np.empty(n_trios)
    for p in range(n_pixels):
        total, used, usable_bits = 0.0, 0, 0
        for j in range(d):
            total += intensity[j, p] if usable[j, p] else 0.0
            if usable[j, p]:
                index[used], values[used] = j, intensity[j, p]
                rows[used, 0], rows[used, 1], rows[used, 2] = light[j, 0], light[j, 1], light[j, 2]
                usable_bits |= 1 << j
                used += 1
        for t in range(n_trios):
            v0, v1, v2 = intensity[trios[t, 0], p], intensity[trios[t, 1], p], intensity[trios[t, 2], p]
            for i in range(3):
                m[i, t] = _dot3(inverses[t, i, 0], inverses[t, i, 1], inverses[t, i, 2], v0, v1, v2)
        _trio_residuals(values, rows, used, m, limit[p], 0.3 * total / max(used, 1), tol, inlier_bits, near_bits,
                        cost)
        best, near = _scan_trios(usable_bits, trio_bits, m[2], used, inlier_bits, near_bits, cost)
        unsure[p] |= near
        for j in range(d):
            keep[j, p] = False
        for q in range(used):
            keep[index[q], p] = best == 0 or (best >> q) & 1 != 0


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _trio_residuals(values, rows, used, m, lim, floor, tol, inlier_bits, near_bits, cost):
    """For every fit ``m`` (3, T): bit q of ``inlier_bits`` set where the relative residual of usable
    observation q is within ``lim``, of ``near_bits`` where it is within ``tol`` of ``lim``; ``cost``,
    the inliers' sum of squares in q order."""
    n_trios = m.shape[1]
    m0, m1, m2 = m[0], m[1], m[2]
    inlier_bits[:] = 0
    near_bits[:] = 0
    cost[:] = 0.0
    for q in range(used):
        lx, ly, lz, v = rows[q, 0], rows[q, 1], rows[q, 2], values[q]
        for t in range(n_trios):
            pred = _dot3(lx, ly, lz, m0[t], m1[t], m2[t])
            e = abs((v - pred) / np.maximum(pred, floor))
            inlier = e <= lim
            inlier_bits[t] |= np.int64(inlier) << q
            near_bits[t] |= np.int64(_near(e, lim, tol)) << q
            cost[t] += e * e if inlier else 0.0


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _scan_trios(usable_bits, trio_bits, m2, used, inlier_bits, near_bits, cost):
    """The inlier bits (over the usable observations) of the best trio, 0 if it has fewer than 3, and
    whether a tested residual was near the limit. A fit's residuals are tested in q order until its
    misses exceed ``used - best count`` (it cannot reach the best count): up to that miss."""
    best_count, best_cost, best_bits = -1, np.inf, 0
    near = False
    everything = (1 << used) - 1
    for t in range(trio_bits.size):
        if usable_bits & trio_bits[t] != trio_bits[t] or m2[t] <= 0:
            continue
        misses = everything & ~inlier_bits[t]
        for _ in range(used - best_count):
            misses &= misses - 1
        if misses:  # stopped at the lowest remaining miss
            near |= near_bits[t] & ((misses & -misses) * 2 - 1) != 0
            continue
        near |= near_bits[t] != 0
        count = _popcount(inlier_bits[t])
        if count > best_count or (count == best_count and cost[t] < best_cost):
            best_count, best_cost, best_bits = count, cost[t], inlier_bits[t]
    return (best_bits if best_count >= 3 else 0), near


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _popcount(bits):
    count = 0
    while bits:
        bits &= bits - 1
        count += 1
    return count


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _least_squares(intensity, light, valid, rel):
    d, n_pixels = intensity.shape
    r = np.empty(d)
    for p in range(n_pixels):
        _relative_residual_pixel(intensity, light, valid, p, r)
        for j in range(d):
            rel[j, p] = r[j]


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _doubt_pixels(rel, valid, limit, tol, unsure):
    """True where a ``valid`` residual ``rel`` (D, P) exceeds ``limit``; flags in ``unsure`` those within ``tol``."""
    d, n_pixels = rel.shape
    doubt = np.zeros(n_pixels, np.bool_)
    for p in range(n_pixels):
        for j in range(d):
            if valid[j, p]:
                doubt[p] |= abs(rel[j, p]) > limit[p]
                unsure[p] |= _near(abs(rel[j, p]), limit[p], tol)
    return doubt


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _top_up(intensity, light, usable, keep, min_kept, tol, rel, bright, unsure):
    """``consensus_fit``'s refit and top-up of the columns ``keep`` (D, P); fills ``rel`` and ``bright``."""
    d, n_pixels = intensity.shape
    r = np.empty(d)
    for p in range(n_pixels):
        _relative_residual_pixel(intensity, light, keep, p, r)
        kept, n_usable = 0, 0
        for j in range(d):
            kept += keep[j, p]
            n_usable += usable[j, p]
        while kept < min(min_kept, n_usable):
            closest, smallest = 0, np.inf
            for j in range(d):
                if usable[j, p] and not keep[j, p] and abs(r[j]) < smallest:
                    closest, smallest = j, abs(r[j])
            for j in range(d):
                if usable[j, p] and not keep[j, p] and j != closest:
                    unsure[p] |= _near(abs(r[j]), smallest, tol)
            keep[closest, p] = True
            kept += 1
            _relative_residual_pixel(intensity, light, keep, p, r)
        for j in range(d):
            rel[j, p] = r[j]
            bright[j, p] = usable[j, p] and not keep[j, p] and r[j] > 0
            unsure[p] |= usable[j, p] and not keep[j, p] and abs(r[j]) <= tol


def trimmed_residuals(intensity, light, valid, *, trim):
    """|relative residual| (D, P) of the least-squares fit after setting aside, ``trim`` times, each
    pixel's worst observation (while it keeps more than 4), and the mask (D, P) of those kept."""
    kept = valid.copy()
    columns = np.arange(valid.shape[-1])
    for _ in range(trim):
        rel = relative_residual(intensity, light, kept)
        worst = np.argmax(np.where(kept, np.abs(rel), -np.inf), axis=0)
        kept[worst, columns] &= kept.sum(axis=0) <= 4
    return np.abs(relative_residual(intensity, light, kept)), kept


def trimmed_residuals_numba(intensity, light, valid, *, trim):
    """``trimmed_residuals`` compiled; a pixel whose worst observation is a near tie (``UNSURE``) is
    redone by ``trimmed_residuals``, so the kept observations are the NumPy version's and the
    residuals agree to float64 rounding."""
    intensity = np.ascontiguousarray(intensity, np.float64)
    light = np.ascontiguousarray(light, np.float64)
    kept = np.array(valid, dtype=bool, order="C")
    residual = np.empty(intensity.shape)
    unsure = np.zeros(intensity.shape[1], bool)
    _trimmed_residuals(intensity, light, kept, int(trim), UNSURE, residual, unsure)
    redo = np.nonzero(unsure)[0]
    if redo.size:
        residual[:, redo], kept[:, redo] = trimmed_residuals(intensity[:, redo], light, valid[:, redo], trim=trim)
    return residual, kept


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _trimmed_residuals(intensity, light, kept, trim, tol, residual, unsure):
    d, n_pixels = intensity.shape
    r = np.empty(d)
    for p in range(n_pixels):
        for _ in range(trim):
            _relative_residual_pixel(intensity, light, kept, p, r)
            worst, largest, count = 0, -np.inf, 0
            for j in range(d):
                if kept[j, p]:
                    count += 1
                    if abs(r[j]) > largest:
                        worst, largest = j, abs(r[j])
            if count > 4:
                for j in range(d):
                    if kept[j, p] and j != worst:
                        unsure[p] |= _near(abs(r[j]), largest, tol)
                kept[worst, p] = False
        _relative_residual_pixel(intensity, light, kept, p, r)
        for j in range(d):
            residual[j, p] = abs(r[j])
