"""``local-wiener``: the Wiener estimate with the prior samples in a ball around the first estimate (kernel).

The prior is split into cells (k-means of its H s in the metric of the first estimate,
``LOCAL_CELL_SAMPLES`` samples per cell); each cell keeps its ``LOCAL_CANDIDATES`` nearest prior
samples, the radius r of its ball of ``LOCAL_NEIGHBOURS`` samples and their median distance h.
A pixel with first estimate z takes the cell c whose centre is nearest and weights the cell's
candidates j by ``max(exp((r^2 + |z - c|^2 - |z - z_j|^2) / (2 h^2)) - 1, 0)``: a Gaussian
centred on the pixel, shifted to 0 on a ball of radius ``sqrt(r^2 + |z - c|^2)`` around it. Its
prior second moment is ``LOCAL_BLEND`` of that weighted moment plus the rest of the global C.
A compiled kernel (numba, ``_local_rows_compiled``) takes one pixel at a time: its cell by an
exact search from its neighbour's cell, its weights, moments (about the cell's centre, whitened
by the cell's spread, in float32) and estimate over the candidates inside its ball only, and its
b x b system by Cholesky in float64. ``_local_rows``, three float32 matrix products per cell in
NumPy, is its reference (the same estimates to float32 rounding).

The constants were chosen on development splits of the default prior's own sets (docs/method.md,
"reflectance"). A pixel far from every prior sample (the ColorChecker's white, 1.3 ball radii
from its cell) has few samples in its ball, so its errors are larger.

References
----------
Shen, H.-L., Xin, J. H. (2004), "Spectral characterization of a color scanner by adaptive
estimation", J. Opt. Soc. Am. A 21, 1125-1130 (adaptive, locally weighted training samples).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from paintscan_dask.kernels._local_wiener_compiled import _local_rows_kernel, _nearest_listed
from paintscan_dask.kernels.wiener import band_patterns, first_estimate_metric, quantised_level
from paintscan_dask.model.priors import Prior

LOCAL_NEIGHBOURS = 80
"""``local-wiener``: the ball of a cell holds this many prior samples around its centre."""
LOCAL_BLEND = 0.8
"""``local-wiener``: weight of the local second moment against the global C."""
LOCAL_CELL_SAMPLES = 8
"""``local-wiener``: prior samples per cell (k-means of the prior in the metric of the first estimate)."""
LOCAL_CANDIDATES = 240
"""``local-wiener``: prior samples (nearest a cell's centre) that the balls of its pixels draw from.

160 to 320 give RMSE within 0.00006 of 240 on the development splits."""
LOCAL_KMEANS_ITERATIONS = 20
"""``local-wiener``: Lloyd iterations of the k-means that places the cells."""

_CHUNK = 8192  # pixels per chunk of local-wiener (its temporaries: ~1.3 kB per pixel)
_MAX_LOG_WEIGHT = 60.0  # local-wiener: float32 weights stay below exp(60) ~ 1e26 (overflow at exp(88))
_LOCAL_CACHE_ENTRIES = 8  # local-wiener indexes kept per prior (~20 MB each for the default prior, by their sizes)
_NEIGHBOUR_CELLS = 256
"""Nearest other cells that each cell lists for the compiled search of a pixel's cell.

A pixel whose cell the list cannot prove (its search ball reaches past the last listed cell)
goes to the k-d tree: 5.1 % of the central 512 px block of the 2048 px simulated painting (seed 4242)."""
_DESCENT_CELLS = 16
"""The compiled cell search first moves to the nearest of its cell's first this many neighbours while closer.

On the same block 8, 16 and 32 leave 5.6 %, 5.1 % and 5.1 % of the pixels to the tree, in
0.094, 0.106 and 0.137 s of search; 16 costs the least with the tree's share."""


def _kmeans(points, n_centres, *, iterations=LOCAL_KMEANS_ITERATIONS, seed=0):
    """Deterministic k-means of (n, d) points: k-means++ seeding from a fixed seed, then Lloyd steps."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    n = len(points)
    centres = np.empty((n_centres, points.shape[1]))
    centres[0] = points[rng.integers(n)]
    d2 = ((points - centres[0]) ** 2).sum(axis=1)
    for j in range(1, n_centres):
        total = d2.sum()
        if total <= 0:  # fewer distinct points than centres
            centres = centres[:j]
            break
        centres[j] = points[rng.choice(n, p=d2 / total)]
        np.minimum(d2, ((points - centres[j]) ** 2).sum(axis=1), out=d2)
    for _ in range(iterations):
        _, label = cKDTree(centres).query(points)
        count = np.bincount(label, minlength=len(centres))
        sums = np.zeros_like(centres)
        np.add.at(sums, label, points)
        used = count > 0
        centres[used] = sums[used] / count[used, None]
    return centres


@dataclass(frozen=True, eq=False)
class _LocalIndex:
    """What ``local_wiener`` precomputes per (prior, H, band pattern, noise level); b bands, K cells,
    m candidates per cell, n prior samples."""

    L: np.ndarray  # (b, b): z = rho_b @ L, Euclidean distance in z = distance between first estimates
    centres: np.ndarray  # (K, b): cell centres in z
    tree: object  # cKDTree of the centres
    neighbours: np.ndarray  # (K, k) int32: each cell and its nearest other cells, nearest first
    neighbour_dist: np.ndarray  # (K, k): their distances from the cell's centre
    candidates: np.ndarray  # (K, m): indices of the prior samples nearest each centre, nearest first
    radius2: np.ndarray  # (K,): r^2, the squared distance of the LOCAL_NEIGHBOURS-th candidate
    width2: np.ndarray  # (K,): h^2, the squared median distance of the first LOCAL_NEIGHBOURS
    U: np.ndarray  # (K, b + 1, m) float32: log(1 + weight) of the candidates = [z, 1] @ U[c]
    bias: np.ndarray  # (K, m) float32: log(1 + weight) = (z - centre) @ U[c, :b] + bias[c]
    fallback: np.ndarray  # (K, m) float32: the weights at the centre itself (never all 0)
    log_weight_bound: np.ndarray  # (K, 2): log(1 + weight) <= [0] + [1] * |z - centre|
    hs_centres: np.ndarray  # (K, b): the centres in rho (H s) units
    whiten: np.ndarray  # (K, b, b): T with T^T V T = I, V the spread of a cell's candidates about its centre
    mu_whitened: np.ndarray  # (K, b): hs_centres @ T
    A_whitened: np.ndarray  # (K, b, b): T^T A_global T + blend mu^T mu
    noise_whiten: np.ndarray  # (K, b, b * b): noise @ noise_whiten[c] = T^T diag(noise) T
    cross: np.ndarray  # (K, b, b * b): d @ cross[c] = d^T mu + mu^T d
    HC_whitened: np.ndarray  # (K, b, 61) float32: T^T HC_global, y @ HC_whitened = x @ HC_global for x = T y
    hs: np.ndarray  # (n, b): H s_i of the prior samples
    samples: np.ndarray  # (n, 61) float32
    A_global: np.ndarray  # (b, b): (1 - blend) H C H^T
    HC_global: np.ndarray  # (b, 61): (1 - blend) H C
    blend: float


def _local_index(prior: Prior, H, observed, noise_level) -> _LocalIndex:
    """The cells of ``local_wiener`` for one band pattern, cached on the prior (~1 s to build).

    The prior's H s in the metric of the first estimate (z) is split into cells by k-means
    (``LOCAL_CELL_SAMPLES`` samples per cell). Each cell keeps its ``LOCAL_CANDIDATES`` nearest
    prior samples, the radius r of the ball that holds ``LOCAL_NEIGHBOURS`` of them around its
    centre and the median distance h of those (the kernel width).
    """
    from scipy.spatial import cKDTree

    neighbours, blend = LOCAL_NEIGHBOURS, LOCAL_BLEND
    level = quantised_level(noise_level[observed])
    key = ("local", H.tobytes(), observed.tobytes(), level.tobytes(), neighbours, blend, LOCAL_CELL_SAMPLES,
           LOCAL_CANDIDATES)
    cache = prior._cache  # shared by the threads of a dask worker: a race only computes it twice
    entry = cache.get(key)
    if entry is not None:
        return entry
    Hb = H[observed]
    b = len(Hb)
    L = first_estimate_metric(prior, Hb, level)
    hs = prior.samples @ Hb.T  # (n, b)
    Z = hs @ L
    n = len(Z)
    k = min(neighbours, n)
    m = min(max(LOCAL_CANDIDATES, k), n)
    centres = _kmeans(Z, max(1, -(-n // LOCAL_CELL_SAMPLES)))
    dist, cand = cKDTree(Z).query(centres, k=m)
    dist, cand = dist.reshape(len(centres), m), cand.reshape(len(centres), m)
    h2 = np.maximum(np.median(dist[:, :k], axis=1), 1e-12 * (1 + dist[:, -1])) ** 2  # squared kernel width
    r2 = dist[:, k - 1] ** 2  # squared radius of the ball of k samples around the centre
    Y = Z[cand] - centres[:, None, :]  # (K, m, b): candidates relative to their centre
    # weight + 1 = exp((r^2 + |z - centre|^2 - |z - Z_j|^2) / (2 h^2)) = exp((r^2 + 2 z'.Y_j - |Y_j|^2) / (2 h^2))
    bias = (r2[:, None] - (Y ** 2).sum(axis=2)) / (2 * h2[:, None])
    U = np.concatenate([(Y / h2[:, None, None]).transpose(0, 2, 1), bias[:, None, :]], axis=1)
    fallback = np.maximum(np.expm1(bias), 0)
    none = fallback.sum(axis=1) <= 0  # all k samples on the ball's surface: equal weights
    fallback[none, :k] = 1.0
    # whitening of each cell: float32 moments of D @ T are of order 1 in every direction
    hs_centres = np.linalg.solve(L.T, centres.T).T  # z = hs @ L
    D = hs[cand] - hs_centres[:, None, :]
    w0 = fallback / fallback.sum(axis=1, keepdims=True)
    V = np.einsum("km,kmb,kmc->kbc", w0, D, D)
    V += ((1e-9 * (np.trace(V, axis1=1, axis2=2) + (hs_centres ** 2).sum(axis=1)) + np.finfo(float).tiny)
          [:, None, None] * np.eye(b))
    whiten = np.linalg.inv(np.linalg.cholesky(V)).transpose(0, 2, 1)  # V = R R^T -> T = R^-T
    HC = Hb @ prior.correlation
    A_global = (1 - blend) * (HC @ Hb.T)
    mu = np.einsum("kb,kbc->kc", hs_centres, whiten)
    tree = cKDTree(centres)
    near_dist, near = tree.query(centres, k=min(len(centres), _NEIGHBOUR_CELLS + 1))
    entry = _LocalIndex(
        L=L, centres=centres, tree=tree, neighbours=near.reshape(len(centres), -1).astype(np.int32),
        neighbour_dist=near_dist.reshape(len(centres), -1), candidates=cand.astype(np.int32), radius2=r2, width2=h2,
        U=(U - np.concatenate([np.zeros((len(U), b, m)), np.einsum("kb,kbm->km", centres, U[:, :b])[:, None]],
                              axis=1)).astype(np.float32),  # for [z, 1] rather than [z - centre, 1]
        bias=bias.astype(np.float32), fallback=fallback.astype(np.float32),
        log_weight_bound=np.stack([bias.max(axis=1), np.sqrt((Y ** 2).sum(axis=2)).max(axis=1) / h2], axis=1),
        hs_centres=hs_centres, whiten=whiten, mu_whitened=mu,
        A_whitened=whiten.transpose(0, 2, 1) @ A_global @ whiten + blend * mu[:, :, None] * mu[:, None, :],
        noise_whiten=(whiten[:, :, :, None] * whiten[:, :, None, :]).reshape(len(U), b, b * b),
        cross=(np.eye(b)[None, :, :, None] * mu[:, None, None, :]
               + mu[:, None, :, None] * np.eye(b)[None, :, None, :]).reshape(len(U), b, b * b),
        HC_whitened=(whiten.transpose(0, 2, 1) @ ((1 - blend) * HC)).astype(np.float32),
        hs=hs, samples=_samples32(prior), A_global=A_global, HC_global=(1 - blend) * HC,
        blend=float(blend))
    local = [kk for kk in list(cache) if kk[0] == "local"]
    for kk in local[:max(0, len(local) - _LOCAL_CACHE_ENTRIES + 1)]:
        cache.pop(kk, None)
    cache[key] = entry
    return entry


def _samples32(prior: Prior) -> np.ndarray:
    """The prior's samples in float32, one copy per prior (shared by its local-wiener indexes)."""
    samples = prior._cache.get("samples32")
    if samples is None:
        samples = prior._cache["samples32"] = prior.samples.astype(np.float32)
    return samples


def local_wiener(rho, H, prior: Prior, noise, *, level=None):
    """Wiener estimate with the prior samples in a ball around the first estimate (kernel on (P, B) rows).

    Per pixel, with z its plain Wiener estimate (in the metric ``first_estimate_metric``) and c the
    nearest cell centre (``_local_index``), prior sample j gets the weight
    ``max(exp((r_c^2 + |z - c|^2 - |z - z_j|^2) / (2 h_c^2)) - 1, 0)``: a Gaussian of width h_c
    centred on the pixel, shifted to reach 0 on the surface of a ball of radius
    ``sqrt(r_c^2 + |z - c|^2)`` around it (about ``LOCAL_NEIGHBOURS`` samples where the prior is as
    dense around the pixel as around the centre; fewer for a pixel far from every sample). The
    pixel's prior second moment is ``blend * sum_j w_j s_j s_j^T / sum_j w_j + (1 - blend) * C``
    (blend = ``LOCAL_BLEND``), and its estimate the Wiener one with that moment and the pixel's own
    noise.
    Bands missing in a pixel drop out (the sub-matrix of H, with its own cells). ``level`` (B,):
    the noise variance that the metric and the cells are built for (default: the median of the
    rows' noise; see ``estimate_reflectance(metric_noise=...)``).
    """
    patterns, inverse = band_patterns(np.isfinite(rho))
    if len(patterns) == 1 and patterns[0].all():  # the common case: every band of every pixel
        return _local_rows_compiled(rho, noise, _local_index(prior, H, patterns[0],
                                                             np.median(noise, axis=0) if level is None else level))
    out = np.full((len(rho), H.shape[1]), np.nan, np.float32)
    for p, observed in enumerate(patterns):
        if not observed.any():
            continue
        rows = np.flatnonzero(inverse == p)
        index = _local_index(prior, H, observed, np.median(noise[rows], axis=0) if level is None else level)
        out[rows] = _local_rows_compiled(rho[np.ix_(rows, observed)], noise[np.ix_(rows, observed)], index)
    return out


def _local_rows(r, noise, ix: _LocalIndex):
    """local_wiener estimates (P, 61) float32 of the rows r (P, b) of one band pattern; noise (P, b).

    Pixels are sorted by cell and taken in chunks. Within a cell, every pixel's weights over the
    cell's candidates come from one float32 matrix product and its moments from a second one
    (about the cell's centre, whitened by the cell's spread: of order 1, so that float32 rounding
    stays far below the noise); the b x b systems of a chunk are then solved at once, in each
    cell's whitened frame, and a third product per cell gives the estimates. BLAS rounds a row's
    product by its place in the block (OpenBLAS 0.3.31 sgemm), so that another chunking of the same
    pixels changes an estimate by float32 rounding only: at most 5e-6 in reflectance, measured by
    ``tests/test_reflectance.py``.
    """
    P, b = r.shape
    n_out = ix.samples.shape[1]
    z = r @ ix.L
    cell = np.empty(P, dtype=np.intp)
    delta = np.empty(P)
    for start in range(0, P, _CHUNK):
        delta[start:start + _CHUNK], cell[start:start + _CHUNK] = ix.tree.query(z[start:start + _CHUNK])
    order = np.argsort(cell.astype(np.int16 if len(ix.centres) < 2 ** 15 else np.int32), kind="stable")
    iu, ju = np.triu_indices(b)
    n_tri = len(iu)
    upper, lower, off = iu * b + ju, ju * b + iu, iu != ju
    m = ix.candidates.shape[1]
    ones = np.ones((m, 1))
    ones_rows = np.ones((min(P, _CHUNK), 1))
    out = np.empty((P, n_out), np.float32)  # float32: the archive's dtype, rounding far below the noise
    for c0 in range(0, P, _CHUNK):
        rows = order[c0:c0 + _CHUNK]
        cells = cell[rows]
        n = len(rows)
        starts = np.flatnonzero(np.r_[True, cells[1:] != cells[:-1]])
        ends = np.r_[starts[1:], n]
        A = np.empty((n, b * b))
        rhs = np.empty((n, b))
        scale = np.empty(n)
        groups = []
        for s, e in zip(starts, ends):  # pass 1: weights, moments and the b x b systems
            c = cells[s]
            g = rows[s:e]
            T = ix.whiten[c]
            D = (ix.hs[ix.candidates[c]] - ix.hs_centres[c]) @ T  # (m, b) whitened, about the centre
            Q = np.hstack([D[:, iu] * D[:, ju], D, ones[:m]]).astype(np.float32)
            # the weights of the m candidates, then b columns of 1 (they carry y through pass 2)
            wb = np.empty((len(g), m + b), np.float32)
            w = wb[:, :m]
            np.matmul(np.hstack([z[g], ones_rows[:len(g)]]).astype(np.float32), ix.U[c], out=w)  # log(1 + weight)
            far = ix.log_weight_bound[c, 0] + ix.log_weight_bound[c, 1] * delta[g] > _MAX_LOG_WEIGHT
            if far.any():  # would overflow float32: scale those pixels' weights (exp(l) - 1 ~ exp(l) there)
                w[far] -= np.maximum(w[far].max(axis=1, keepdims=True) - _MAX_LOG_WEIGHT, 0)
            np.expm1(w, out=w)
            np.maximum(w, 0, out=w)  # 0 on and outside the ball
            wb[:, m:] = 1
            mom = (w @ Q).astype(np.float64)  # sum_j w_j [D_j D_j^T (upper), D_j, 1]
            empty = mom[:, -1] <= 0  # no candidate in the ball (far from every sample): the centre's weights
            if empty.any():
                w[empty] = ix.fallback[c]
                mom[empty] = ix.fallback[c] @ Q
            sc = ix.blend / mom[:, -1]
            mom[:, :-1] *= sc[:, None]
            # blend E_w[(mu + D)^T (mu + D)] + T^T (A_global + diag(noise)) T, in the whitened frame
            Ag = np.empty((len(g), b * b))
            Ag[:, upper] = mom[:, :n_tri]
            Ag[:, lower[off]] = mom[:, :n_tri][:, off]
            Ag += mom[:, n_tri:n_tri + b] @ ix.cross[c]  # blend (E_w[D]^T mu + mu^T E_w[D])
            Ag += noise[g] @ ix.noise_whiten[c]
            Ag += ix.A_whitened[c].ravel()
            A[s:e], scale[s:e] = Ag, sc
            rhs[s:e] = r[g] @ T
            groups.append((s, e, c, wb, D))
        # the systems of the chunk at once: (T^T A T) y = T^T rho, x = T y
        y = _cholesky_solve(A.reshape(n, b, b), rhs)
        ys = y * scale[:, None]
        # [blend (H s_j . x) / sum w for each candidate j, y] from [ys, ys . mu, y]
        ya = np.hstack([ys, (ys * ix.mu_whitened[cells]).sum(axis=1, keepdims=True), y]).astype(np.float32)
        proj = np.zeros((2 * b + 1, m + b), np.float32)
        proj[b, :m] = 1
        proj[b + 1:, m:] = np.eye(b)
        for s, e, c, wb, D in groups:  # pass 2: the estimates
            g = np.arange(s, e)
            proj[:b, :m] = D.T
            a = ya[g] @ proj
            a *= wb
            # sum_j a_j s_j + (1 - blend) x H C; the latter from y, in the whitened frame where y is of order 1
            est = a @ np.vstack([ix.samples[ix.candidates[c]], ix.HC_whitened[c]])
            out[rows[s:e]] = est
    return out


def _cholesky_solve(A, r):
    """x (P, b) with ``A x = r`` per row, A (P, b, b) symmetric positive definite, vectorised over rows.

    Rows whose A is not numerically positive definite (a rank-deficient prior at sigma^2 = 0) are
    solved with the pseudo-inverse.
    """
    P, b = r.shape
    At = np.ascontiguousarray(A.transpose(1, 2, 0))  # (b, b, P)
    L = np.zeros((b, b, P))
    y = np.empty((b, P))
    with np.errstate(invalid="ignore", divide="ignore"):
        for j in range(b):
            L[j, j] = np.sqrt(At[j, j] - np.einsum("kp,kp->p", L[j, :j], L[j, :j]))
            if j + 1 < b:
                L[j + 1:, j] = (At[j + 1:, j] - np.einsum("ikp,kp->ip", L[j + 1:, :j], L[j, :j])) / L[j, j]
            y[j] = (r[:, j] - np.einsum("kp,kp->p", L[j, :j], y[:j])) / L[j, j]
        x = np.empty((b, P))
        for j in range(b - 1, -1, -1):
            x[j] = (y[j] - np.einsum("kp,kp->p", L[j + 1:, j], x[j + 1:])) / L[j, j]
    x = x.T
    bad = ~np.isfinite(x).all(axis=1)
    if bad.any():
        x[bad] = (np.linalg.pinv(A[bad], hermitian=True) @ r[bad][..., None])[..., 0]
    return x


# ----------------------------------------------------------------------------- compiled kernel

def _local_rows_compiled(r, noise, ix: _LocalIndex):
    """``_local_rows`` compiled (numba), one pixel at a time: the same estimates to float32 rounding.

    Per pixel only the candidates inside its ball (about half of them) enter the moments and the
    estimate, and the b x b system is solved in float64 right away; the cell's whitened candidates
    are set up once per run of pixels of one cell (pixels are taken in cell order). The nearest
    cell comes from ``_nearest_cells``. Rows whose system is not numerically positive definite
    go to ``_local_rows`` (its pseudo-inverse).
    """
    # one memory layout, so that numba compiles the kernel once (a Fortran-ordered copy cost a second 5 s compile)
    r, noise = np.ascontiguousarray(r, np.float64), np.ascontiguousarray(noise, np.float64)
    P, b = r.shape
    z = r @ ix.L
    cell, delta = _nearest_cells(z, ix)
    order = np.argsort(cell.astype(np.int16 if len(ix.centres) < 2 ** 15 else np.int32), kind="stable")
    out = np.empty((P, ix.samples.shape[1]), np.float32)
    bad = _local_rows_kernel(r, noise, z, cell, delta, order, ix.centres, ix.U, ix.bias, ix.log_weight_bound,
                             ix.fallback, ix.hs, ix.hs_centres, ix.whiten, ix.mu_whitened, ix.A_whitened,
                             ix.noise_whiten, ix.HC_whitened, ix.candidates, ix.samples, ix.blend, _MAX_LOG_WEIGHT, out)
    if bad.any():
        out[bad] = _local_rows(r[bad], noise[bad], ix)
    return out


def _nearest_cells(z, ix: _LocalIndex):
    """The cell (nearest centre) of each row of z (P, b) and the distance to its centre, as ``ix.tree.query``.

    Rows are taken in order, each starting from the previous row's cell (neighbouring pixels share
    cells); ``_nearest_listed`` proves the nearest from the cell's list of neighbours, the k-d tree
    answers the rows it cannot.
    """
    cell = np.empty(len(z), np.intp)
    delta = np.empty(len(z))
    unresolved = _nearest_listed(z, ix.centres, ix.neighbours, ix.neighbour_dist, min(_DESCENT_CELLS,
                                 ix.neighbours.shape[1]), cell, delta)
    if unresolved.any():
        delta[unresolved], cell[unresolved] = ix.tree.query(z[unresolved])
    return cell, delta
