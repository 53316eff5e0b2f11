"""The compiled (numba) loops of ``local_wiener._local_rows_compiled``: one pixel at a time.

``_nearest_listed`` finds each pixel's cell, ``_local_rows_kernel`` its estimate, with
``_expm1_positive`` for its weights; ``local_wiener._local_rows`` (NumPy) is their reference.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _weighted_rows(out, index, weights, n, table, width):
    """``out[:width] = sum_q weights[q] table[index[q], :width]`` over q < n, four rows at a time (the
    caller pads index and weights, with weight 0, to whole groups of 4)."""
    out[:] = 0.0
    for q in range(0, n, 4):
        j0, j1, j2, j3 = index[q], index[q + 1], index[q + 2], index[q + 3]
        w0, w1, w2, w3 = weights[q], weights[q + 1], weights[q + 2], weights[q + 3]
        for t in range(width):
            out[t] += w0 * table[j0, t] + w1 * table[j1, t] + w2 * table[j2, t] + w3 * table[j3, t]


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _nearest_listed(z, centres, neighbours, neighbour_dist, descent, cell, delta):
    """Nearest centre of each row of z, proved from the neighbour lists (compiled); True where unproved.

    From a guess g at distance d from z, any centre nearer to z than d lies within 2 d of g
    (triangle inequality), so scanning g's neighbours (sorted by distance) up to 2 d finds the
    nearest. The guess is the previous row's cell, moved to the nearest of its first ``descent``
    neighbours while that is nearer to z (fewer centres within 2 d).
    """
    P, b = z.shape
    listed = neighbours.shape[1]
    everything = listed == centres.shape[0]
    unresolved = np.zeros(P, np.bool_)
    g = 0
    for p in range(P):
        d2g = 0.0
        for k in range(b):
            d2g += (z[p, k] - centres[g, k]) ** 2
        moved = True
        while moved:
            moved = False
            best, best_d2 = g, d2g
            for i in range(descent):
                c = neighbours[g, i]
                d2 = 0.0
                for k in range(b):
                    d2 += (z[p, k] - centres[c, k]) ** 2
                if d2 < best_d2:
                    best, best_d2 = c, d2
            if best != g:
                g, d2g, moved = best, best_d2, True
        reach = 2.0 * math.sqrt(d2g) * (1 + 1e-9)
        best, best_d2 = g, d2g
        i = 0
        while i < listed and neighbour_dist[g, i] <= reach:
            c = neighbours[g, i]
            d2 = 0.0
            for k in range(b):
                d2 += (z[p, k] - centres[c, k]) ** 2
            if d2 < best_d2:
                best, best_d2 = c, d2
            i += 1
        if i == listed and not everything:
            unresolved[p] = True
        cell[p] = best
        delta[p] = math.sqrt(best_d2)
        g = best
    return unresolved


@numba.njit(nogil=True, cache=True, error_model="numpy", fastmath={"contract"})
def _expm1_positive(x, n, bits, out):
    """out[:n] = exp(x[:n]) - 1 in float32 for 0 < x <= 88, in loops that vectorise (compiled).

    Below 0.35 the degree-8 Taylor series of exp(x) - 1 (truncation 2e-10 relative); above,
    exp(x) = 2^k p(x - k ln 2) with p the degree-7 Taylor polynomial of exp (5e-9 on
    |x - k ln 2| <= ln 2 / 2), so that the result is within a few float32 roundings of expm1.
    """
    for q in range(n):
        x_q = x[q]
        k = np.floor(x_q * np.float32(1.442695) + np.float32(0.5))
        bits[q] = (np.int32(k) + 127) << 23
        t = (x_q - k * np.float32(0.693359375)) + k * np.float32(2.12194440e-4)
        out[q] = np.float32(1) + t * (np.float32(1) + t * (np.float32(1 / 2) + t * (np.float32(1 / 6) + t * (
            np.float32(1 / 24) + t * (np.float32(1 / 120) + t * (np.float32(1 / 720) + t * np.float32(1 / 5040)))))))
    scale = bits[:n].view(np.float32)
    for q in range(n):
        x_q = x[q]
        small = x_q * (np.float32(1) + x_q * (np.float32(1 / 2) + x_q * (np.float32(1 / 6) + x_q * (
            np.float32(1 / 24) + x_q * (np.float32(1 / 120) + x_q * (np.float32(1 / 720) + x_q * (
                np.float32(1 / 5040) + x_q * np.float32(1 / 40320))))))))
        out[q] = small if x_q < np.float32(0.35) else out[q] * scale[q] - np.float32(1)


@numba.njit(nogil=True, cache=True, error_model="numpy", fastmath={"contract"})
def _local_rows_kernel(r, noise, z, cell, delta, order, centres, U, bias, bound, fallback, hs, hs_centres, whiten, mu, A_whitened,
                       noise_whiten, HC_whitened, candidates, samples, blend, max_log, out):
    """The estimates of ``_local_rows`` for the rows ``order`` (sorted by cell) into out (compiled).

    Per cell run: D_j = (H s_j - centre) T (float64), the products [D_j D_j^T (upper), D_j, 1]
    and the candidates' samples (float32, as the BLAS products of ``_local_rows``). Per pixel:
    log(1 + w_j) = (z - centre) U_c + bias_c (float32, about the centre), w_j = exp - 1 for the candidates inside the ball, the
    moments sum_j w_j [...] (float32), the whitened system solved by Cholesky (float64), and
    ``sum_j w_j (alpha + D_j . ys) s_j + y HC_whitened`` (float32). Returns the rows left unsolved.
    """
    P, b = r.shape
    m = candidates.shape[1]
    n_out = samples.shape[1]
    n_tri = b * (b + 1) // 2
    n_mom = n_tri + b + 1
    width_mom = -(-n_mom // 8) * 8  # padded to whole float32 vectors
    width_out = -(-n_out // 8) * 8
    D = np.empty((m, b))
    Q = np.zeros((m, width_mom), np.float32)
    S = np.zeros((m + b, width_out), np.float32)  # the candidates' samples, then the rows of HC_whitened
    log_w = np.empty(m, np.float32)
    inside = np.empty(m, np.float32)
    w = np.empty(m + 3, np.float32)
    bits = np.empty(m, np.int32)
    index = np.empty(m + 3, np.int64)
    coef = np.empty(m + 3, np.float32)
    mom = np.empty(width_mom, np.float32)
    est = np.empty(width_out, np.float32)
    A = np.empty((b, b))
    A_noise = np.empty(b * b)
    y = np.empty(b)
    bad = np.zeros(P, np.bool_)
    current = -1
    for i in range(P):
        p = order[i]
        c = cell[p]
        if c != current:
            current = c
            for j in range(m):
                s = candidates[c, j]
                for a in range(b):
                    t = 0.0
                    for k in range(b):
                        t += (hs[s, k] - hs_centres[c, k]) * whiten[c, k, a]
                    D[j, a] = t
                q = 0
                for a in range(b):
                    for e in range(a, b):
                        Q[j, q] = D[j, a] * D[j, e]
                        q += 1
                for a in range(b):
                    Q[j, n_tri + a] = D[j, a]
                Q[j, n_tri + b] = 1.0
                for t in range(n_out):
                    S[j, t] = samples[s, t]
            for a in range(b):
                for t in range(n_out):
                    S[m + a, t] = HC_whitened[c, a, t]
        for j in range(m):
            log_w[j] = bias[c, j]
        for k in range(b):
            z_k = np.float32(z[p, k] - centres[c, k])
            for j in range(m):
                log_w[j] += z_k * U[c, k, j]
        if bound[c, 0] + bound[c, 1] * delta[p] > max_log:  # as in _local_rows: no float32 overflow
            shift = max(log_w.max() - np.float32(max_log), np.float32(0.0))
            for j in range(m):
                log_w[j] -= shift
        n = 0
        for j in range(m):  # the candidates inside the ball, without a branch
            index[n] = j
            inside[n] = log_w[j]
            n += log_w[j] > 0
        _expm1_positive(inside, n, bits, w)
        if n == 0:  # no candidate in the ball: the centre's weights
            for j in range(m):
                if fallback[c, j] > 0:
                    index[n] = j
                    w[n] = fallback[c, j]
                    n += 1
        for q in range(n, -(-n // 4) * 4):  # whole groups of 4 candidates (the padding weighs 0)
            index[q] = index[0]
            w[q] = 0.0
        _weighted_rows(mom, index, w, n, Q, width_mom)
        sc = blend / np.float64(mom[n_tri + b])
        # blend E_w[(mu + D)^T (mu + D)] + T^T (A_global + diag(noise)) T, in the whitened frame
        for e in range(b * b):
            A_noise[e] = 0.0
        for k in range(b):
            noise_k = noise[p, k]
            for e in range(b * b):
                A_noise[e] += noise_k * noise_whiten[c, k, e]
        q = 0
        for a in range(b):
            for e in range(a, b):
                A[a, e] = (sc * (np.float64(mom[q]) + np.float64(mom[n_tri + a]) * mu[c, e]
                                 + mu[c, a] * np.float64(mom[n_tri + e])) + A_whitened[c, a, e] + A_noise[a * b + e])
                A[e, a] = A[a, e]
                q += 1
        for a in range(b):
            t = 0.0
            for k in range(b):
                t += r[p, k] * whiten[c, k, a]
            y[a] = t
        positive = True
        for j in range(b):  # Cholesky A = L L^T in the lower triangle, then the two triangular solves
            t = A[j, j]
            for k in range(j):
                t -= A[j, k] * A[j, k]
            if not t > 0:
                positive = False
                break
            t = math.sqrt(t)
            A[j, j] = t
            for e in range(j + 1, b):
                u = A[e, j]
                for k in range(j):
                    u -= A[e, k] * A[j, k]
                A[e, j] = u / t
        if not positive:
            bad[p] = True
            continue
        for j in range(b):
            t = y[j]
            for k in range(j):
                t -= A[j, k] * y[k]
            y[j] = t / A[j, j]
        for j in range(b - 1, -1, -1):
            t = y[j]
            for k in range(j + 1, b):
                t -= A[k, j] * y[k]
            y[j] = t / A[j, j]
        alpha = 0.0
        for a in range(b):
            alpha += y[a] * mu[c, a]
        for q in range(n):
            j = index[q]
            t = alpha
            for a in range(b):
                t += y[a] * D[j, a]
            coef[q] = sc * t * w[q]
        for q in range(n, -(-n // 4) * 4):
            coef[q] = 0.0
        _weighted_rows(est, index, coef, n, S, width_out)
        for a in range(b):
            y_a = np.float32(y[a])
            for t in range(width_out):
                est[t] += y_a * S[m + a, t]
        for t in range(n_out):
            out[p, t] = est[t]
    return bad
