"""The compiled (numba) loops of ``registration._warp_steps_compiled``: one warp's Lucas-Kanade steps.

``_residual_and_gradients`` fills the residual, the gradients and the weights of a warp, ``_tukey_inv_scale``
the robust scale (a median by ``_select_key``'s radix selection), ``_lk_steps`` the steps (``_weigh``,
BLAS dot products); ``registration._warp_steps_numpy`` (NumPy) is their reference.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _residual_and_gradients(ref, gx_ref, gy_ref, features, weight, work):
    """Fill ``work`` (6, h, w, C) with ``ref - features``, the mean gradients x and y, the features'
    gradients x and y (``central_gradient``, h, w >= 2) and the weight (h, w) per channel; return the
    count of pixels of positive weight."""
    h, w, nc = features.shape
    row, size = w * nc, h * w * nc
    values = features.ravel()
    error, gx, gy, gx_scan, gy_scan, weights = (work[0].ravel(), work[1].ravel(), work[2].ravel(),
                                                work[3].ravel(), work[4].ravel(), work[5].ravel())
    _halved_difference(values, gy_scan, row)
    for k in range(row):
        gy_scan[k] = values[row + k] - values[k]
        gy_scan[size - row + k] = values[size - row + k] - values[size - 2 * row + k]
    _halved_difference(values, gx_scan, nc)  # across the rows' ends too, where it is replaced
    for i in range(h):
        for c in range(nc):
            first, last = i * row + c, (i + 1) * row - nc + c
            gx_scan[first] = values[first + nc] - values[first]
            gx_scan[last] = values[last] - values[last - nc]
    _difference(ref.ravel(), values, error)
    _mean(gx_scan, gx_ref.ravel(), gx)
    _mean(gy_scan, gy_ref.ravel(), gy)
    pixel_weights = weight.ravel()
    used = 0
    for p in range(pixel_weights.size):
        used += pixel_weights[p] > 0
    for p in range(pixel_weights.size):
        for c in range(nc):
            weights[p * nc + c] = pixel_weights[p]
    return used


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _halved_difference(values, out, step):
    """``out[k] = (values[k + step] - values[k - step]) * 0.5`` for ``step <= k < size - step`` (1-d float32)."""
    m = values.size - 2 * step
    ahead, behind, inner = values[2 * step:], values[:m], out[step:step + m]
    half = np.float32(0.5)
    for k in range(m):
        inner[k] = (ahead[k] - behind[k]) * half


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _difference(a, b, out):
    """``out = a - b`` (1-d)."""
    for k in range(a.size):
        out[k] = a[k] - b[k]


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _mean(a, b, out):
    """``out = 0.5 * (a + b)`` (1-d float32)."""
    half = np.float32(0.5)
    for k in range(a.size):
        out[k] = half * (a[k] + b[k])


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _tukey_inv_scale(error, weight):
    """``1 / (4.685 sigma)`` (h, w, C) float32 of a residual ``error`` (h, w, C), ``sigma`` 1.4826 times the
    median ``|error|`` of each channel over the pixels of positive ``weight`` (h, w), plus 1e-6."""
    h, w, nc = error.shape
    values = np.empty(h * w, np.float32)
    out = np.empty_like(error)
    for c in range(nc):
        n = 0
        for i in range(h):
            for j in range(w):
                if weight[i, j] > 0:
                    values[n] = abs(error[i, j, c])
                    n += 1
        sigma = np.float32(1.4826) * _median_of_nonnegative(values[:n]) + np.float32(1e-6)
        out[:, :, c] = np.float32(1) / (np.float32(4.685) * sigma)
    return out


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _median_of_nonnegative(values):
    """``np.median`` (float32) of a non-empty 1-d float32 array of non-negative numbers, whose bits,
    read as unsigned integers, order them as their values do; by radix selection."""
    keys = values.view(np.uint32)
    n = keys.size
    middle = np.empty(2, np.uint32)
    middle[0] = _select_key(keys.copy(), (n - 1) // 2)
    middle[1] = middle[0] if n % 2 else _select_key(keys.copy(), n // 2)
    low, high = middle.view(np.float32)
    return (low + high) / np.float32(2)


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _select_key(keys, rank):
    """The ``rank``-th smallest (from 0) of 1-d uint32 ``keys``, by 11, 11 and 10 bit digits; reorders ``keys``."""
    n = keys.size
    counts = np.empty(2048, np.int64)
    key = 0
    for shift in (21, 10, 0):
        mask = 2047 if shift else 1023
        counts[:] = 0
        for i in range(n):
            counts[(np.int64(keys[i]) >> shift) & mask] += 1
        digit = 0
        while rank >= counts[digit]:
            rank -= counts[digit]
            digit += 1
        kept = 0
        for i in range(n):  # keep the keys of that digit, which share the digits found before
            if (np.int64(keys[i]) >> shift) & mask == digit:
                keys[kept] = keys[i]
                kept += 1
        n = kept
        key |= digit << shift
    return key


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _lk_steps(work, inv_scale, steps, tol_px, scratch):
    """The step loop of ``_warp_steps_numpy`` on ``_residual_and_gradients``' ``work``: robust with
    ``inv_scale`` (h, w, C), least squares if it is empty; ``scratch`` (5, h, w, C) float32. Returns whether
    ``H`` stayed positive definite, ``dv`` (2,), ``H``'s (xx, xy, yy) of the last step and the RMS residual
    of the first."""
    error, gx, gy, gx_scan, gy_scan, weight = (work[0].ravel(), work[1].ravel(), work[2].ravel(),
                                               work[3].ravel(), work[4].ravel(), work[5].ravel())
    predicted, tukey, wgx, wgy, we = (scratch[0].ravel(), scratch[1].ravel(), scratch[2].ravel(),
                                      scratch[3].ravel(), scratch[4].ravel())
    scale = inv_scale.ravel()
    n = error.size
    dv = np.zeros(2)
    h_sums = np.zeros(3)
    rms = np.nan
    for inner in range(steps):
        e = error
        if dv[0] != 0 or dv[1] != 0:  # the error predicted after the shift dv
            shift_x, shift_y = np.float32(-dv[0]), np.float32(dv[1])
            for k in range(n):
                predicted[k] = (gx_scan[k] * shift_x - gy_scan[k] * shift_y) + error[k]
            e = predicted
        w = _weigh(e, gx, gy, weight, scale, tukey, wgx, wgy, we)
        s0, s1, s2 = np.float64(np.dot(wgx, gx)), np.float64(np.dot(wgx, gy)), np.float64(np.dot(wgy, gy))
        s3, s4 = np.float64(np.dot(we, gx)), np.float64(np.dot(we, gy))
        h_sums[0], h_sums[1], h_sums[2] = s0, s1, s2
        det = s0 * s2 - s1 * s1
        if not det > 0:
            return False, dv, h_sums, rms
        step_x, step_y = (s2 * s3 - s1 * s4) / det, (s0 * s4 - s1 * s3) / det
        if inner == 0:
            rms = np.sqrt(np.float64(np.dot(we, e)) / max(_sum64(w), 1e-9))
        dv[0] += min(max(step_x, -1.0), 1.0)
        dv[1] += min(max(step_y, -1.0), 1.0)
        if max(abs(step_x), abs(step_y)) < tol_px:
            break
    return True, dv, h_sums, rms


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _weigh(e, gx, gy, weight, scale, tukey, wgx, wgy, we):
    """``wgx, wgy, we = w gx, w gy, w e`` (1-d float32), ``w`` the ``weight`` times Tukey's ``(1 - u^2)^2``
    (0 for ``|u| >= 1``, ``u = e scale``), stored in ``tukey``, or the ``weight`` if ``scale`` is empty;
    returns ``w``."""
    one, zero = np.float32(1), np.float32(0)
    if scale.size == 0:
        for k in range(e.size):
            wgx[k] = weight[k] * gx[k]
            wgy[k] = weight[k] * gy[k]
            we[k] = weight[k] * e[k]
        return weight
    for k in range(e.size):
        u = e[k] * scale[k]
        t = max(one - u * u, zero)
        w = t * t * weight[k]
        tukey[k] = w
        wgx[k] = w * gx[k]
        wgy[k] = w * gy[k]
        we[k] = w * e[k]
    return tukey


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _sum64(values):
    """The float64 sum of a 1-d array, in eight interleaved partial sums."""
    partial = np.zeros(8)
    n = values.size - values.size % 8
    for k in range(0, n, 8):
        for lane in range(8):
            partial[lane] += values[k + lane]
    for k in range(n, values.size):
        partial[0] += values[k]
    return partial.sum()
