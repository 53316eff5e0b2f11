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

import numpy as np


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
