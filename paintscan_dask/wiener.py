"""Wiener-type estimators of spectral reflectance from band values (pure NumPy kernels).

``estimate_reflectance`` is the front door to the estimators of ``METHODS``; the stage
``reflectance`` (module ``reflectance``) feeds it the shading-corrected band values of each tile.

The estimators solve ``rho = H s + n`` (Eq. 5) for s (61 samples, 400..700 nm) from a 6-band rho
(or 3 bands where one lamp has no valid observation). All are linear minimum-mean-square-error
(Wiener) estimates ``s = m + K H^T (H K H^T + N)^-1 (rho - H m)`` for some prior moments (m, K)
and a per-pixel diagonal noise covariance N:

- ``"wiener"``: the paper's Eq. 6: m = 0, K = C = E[s s^T] over the prior (non-centred);
- ``"centred-wiener"``: m = E[s], K = Cov[s];
- ``"adaptive-wiener"``: per pixel, K = a local second moment, the 80 prior samples nearest the
  first (plain Wiener) estimate weighted by a Gaussian in the metric of that estimate, blended
  with the global C (a k-d tree query per pixel: ~20-40 us per pixel);
- ``"local-wiener"``: the same idea, organised so that pixels share the work. The prior is split
  into cells (k-means of its H s in the metric of the first estimate, ``LOCAL_CELL_SAMPLES`` = 8
  samples per cell); each cell keeps its ``LOCAL_CANDIDATES`` = 240 nearest prior samples, the
  radius r of its ball of ``LOCAL_NEIGHBOURS`` = 80 samples and their median distance h. A pixel
  with first estimate z takes the cell c whose centre is nearest and weights the cell's
  candidates j by ``max(exp((r^2 + |z - c|^2 - |z - z_j|^2) / (2 h^2)) - 1, 0)``: a Gaussian
  centred on the pixel, shifted to 0 on a ball of radius ``sqrt(r^2 + |z - c|^2)`` around it;
  its prior second moment is ``LOCAL_BLEND`` = 0.8 of that weighted moment plus 0.2 of C. The
  weights, moments and estimates of a cell's pixels are three matrix products (float32, made
  safe by whitening each cell's moments), the 6 x 6 systems are solved in batches;
- each of them with ``"-bounded"``: the estimate projected onto [0, 1] (reflectance factors of
  non-fluorescent paints lie there; the projection can only reduce the error to a truth in [0, 1]).

The default, ``"local-wiener-bounded"``, replaced ``"adaptive-wiener-bounded"`` (still selectable,
as are all the others) for speed: ~3.3 us per pixel on one core against ~21 us, measured side by
side on a shared machine (docs/performance.md). Its constants were chosen on the development splits of the default
prior's own sets only (prior from CIE 2017, test on NIST CQS + CIE 1995, and the reverse, each
with KM mixtures; 6 noise draws): a kernel centred on the pixel (one local moment per cell,
used as it is for the cell's pixels, lost 0.0002-0.0008 RMSE against adaptive-wiener), shifted
to 0 on the ball's surface (a plain truncated Gaussian did worse), the ball radius
``sqrt(r^2 + |z - c|^2)`` (a fixed r did worse), k = 80 as before, blend 0.8 (0.6-0.9 tried; 0.7, the adaptive
method's, was chosen for that method), 8 samples per cell (4 and 16 did worse) and 240 candidates
(160, 200 and 320 give RMSE within 0.00006 of it). On those splits it beats adaptive-wiener in
mean RMSE by ~0.0003 and in mean DE2000 by ~0.02. On the held-out ColorChecker paints of the
simulator (never used for a choice; 10 noise draws each) it gives mean RMSE / DE2000 0.0233 /
0.59 (ColorChecker), 0.0177 / 0.58 (KM mixtures of it) and 0.0238 / 0.60 (Ohta's ColorChecker)
where adaptive-wiener gives 0.0232 / 0.61, 0.0178 / 0.59 and 0.0236 / 0.62, and the paper's
``"wiener"`` 0.0302 / 0.85, 0.0208 / 0.71 and 0.0329 / 0.91 (``benchmarks/reflectance_estimators.py
--noise-seeds 10``). Its largest errors are larger: a pixel far from every prior sample (the
ColorChecker's white, 1.3 ball radii from its cell) has few samples in its ball.

References
----------
Tominaga, S. et al., "Estimation of surface properties for art paintings using a six-band
scanner" (the seed paper), Eq. 2-6.
Shen, H.-L., Xin, J. H. (2004), "Spectral characterization of a color scanner by adaptive
estimation", J. Opt. Soc. Am. A 21, 1125-1130 (adaptive, locally weighted training samples).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from paintscan_dask.model.conventions import WAVELENGTHS
from paintscan_dask.errors import PaintscanError
from paintscan_dask.model.priors import Prior, as_prior

ADAPTIVE_NEIGHBOURS = 80
"""Prior samples in each pixel's local prior (``adaptive-wiener``)."""
ADAPTIVE_BLEND = 0.7
"""Weight of the local second moment against the global C (``adaptive-wiener``)."""

LOCAL_NEIGHBOURS = 80
"""``local-wiener``: the ball of a cell holds this many prior samples around its centre."""
LOCAL_BLEND = 0.8
"""``local-wiener``: weight of the local second moment against the global C."""
LOCAL_CELL_SAMPLES = 8
"""``local-wiener``: prior samples per cell (k-means of the prior in the metric of the first estimate)."""
LOCAL_CANDIDATES = 240
"""``local-wiener``: prior samples (nearest a cell's centre) that the balls of its pixels draw from."""
LOCAL_KMEANS_ITERATIONS = 20
"""``local-wiener``: Lloyd iterations of the k-means that places the cells."""

_BLOCK = 4096  # pixels per batch in the per-pixel kernels (bounds temporary memory)
_CHUNK = 8192  # pixels per chunk of local-wiener (its temporaries: ~1.3 kB per pixel)
_MAX_LOG_WEIGHT = 60.0  # local-wiener: float32 weights stay below exp(60) ~ 1e26 (overflow at exp(88))
_LOCAL_CACHE_ENTRIES = 8  # local-wiener indexes kept per prior (~16 MB each for the default prior)


# ----------------------------------------------------------------------------- estimators

def _float_dtype(array):
    dtype = np.asarray(array).dtype
    return dtype if np.issubdtype(dtype, np.floating) else np.dtype(np.float64)


def _solve_and_apply(rho, HK, A, noise, mean_h, mean):
    """``s = mean + x @ HK`` with ``(A + diag(noise)) x = rho - mean_h``, per pixel; NaN bands dropped.

    rho (P, B); HK (B, 61) or (P, B, 61); A (B, B) or (P, B, B); noise (P, B); mean_h (B,) or
    (P, B); mean (61,) or (P, 61).
    """
    x = _solve(rho - mean_h, A, noise)
    if HK.ndim == 2:
        s = x @ HK
    else:
        s = np.einsum("pb,pbl->pl", x, HK)
    s = s + mean
    s[np.all(~np.isfinite(rho), axis=1)] = np.nan
    return s


def _solve(r, A, noise):
    """x (P, B) with ``(A + diag(noise)) x = r`` per pixel; NaN entries of r drop out exactly."""
    miss = ~np.isfinite(r)
    r = np.where(miss, 0.0, r)
    A = np.array(np.broadcast_to(A, (len(r),) + A.shape[-2:]))
    idx = np.arange(r.shape[1])
    A[:, idx, idx] += np.where(miss, 0.0, noise)
    # a missing band: its row and column become those of the identity and its residual 0,
    # so it drops out of the solution exactly (the sub-matrix estimator of the other bands)
    A = np.where(miss[:, :, None] | miss[:, None, :], 0.0, A)
    A[:, idx, idx] = np.where(miss, 1.0, A[:, idx, idx])
    try:
        return np.linalg.solve(A, r[..., None])[..., 0]
    except np.linalg.LinAlgError:  # a rank-deficient prior (fewer samples than bands) at sigma^2 = 0
        return (np.linalg.pinv(A, hermitian=True) @ r[..., None])[..., 0]


def _linear(rho, H, noise, mean, cov):
    HK = H @ cov
    return _solve_and_apply(rho, HK, HK @ H.T, noise, H @ mean, mean)


def wiener(rho, H, prior: Prior, noise):
    """Eq. 6: ``s = C H^T (H C H^T + N)^-1 rho`` with C = E[s s^T] (kernel on (P, B) rows)."""
    return _linear(rho, H, noise, np.zeros(H.shape[1]), prior.correlation)


def centred_wiener(rho, H, prior: Prior, noise):
    """``s = m + K H^T (H K H^T + N)^-1 (rho - H m)`` with the prior's mean m and covariance K."""
    return _linear(rho, H, noise, prior.mean, prior.covariance)


def _band_patterns(finite):
    """Distinct rows of the bool array ``finite`` (P, B) and the pattern index of each row."""
    codes = finite.astype(np.int64) @ (np.int64(1) << np.arange(finite.shape[1], dtype=np.int64))
    _, first, inverse = np.unique(codes, return_index=True, return_inverse=True)
    return finite[first], inverse.ravel()


def _quantised_level(noise_level):
    """The noise level of the metric, rounded to factors of sqrt 2 (the metric depends on it weakly),
    so that the tiles of a painting share their cached indexes."""
    return np.exp2(np.round(2 * np.log2(np.maximum(noise_level, 1e-30))) / 2)


def _first_estimate_metric(prior: Prior, Hb, level):
    """L (b, b) with ``||(rho - rho') @ L|| = ||G (rho - rho')||``, G the plain Wiener estimator at ``level``."""
    HC = Hb @ prior.correlation
    G = np.linalg.solve(HC @ Hb.T + np.diag(level), HC).T  # (61, b): first estimate
    return np.linalg.cholesky(G.T @ G + 1e-12 * np.trace(G.T @ G) * np.eye(len(Hb)))


def _adaptive_index(prior: Prior, H, observed, noise_level):
    """Cached per (H, band pattern): metric of the first estimate and a KD tree of the prior in it."""
    from scipy.spatial import cKDTree

    level = _quantised_level(noise_level[observed])
    key = ("adaptive", H.tobytes(), observed.tobytes(), level.tobytes())
    cache = prior._cache  # shared by the threads of a dask worker: a race only computes it twice
    entry = cache.get(key)
    if entry is None:
        # distance between first estimates: ||G (rho - Hs)||, a Euclidean one after z = rho @ L
        L = _first_estimate_metric(prior, H[observed], level)
        hs = prior.samples @ H.T  # (n, B), all bands
        tree = cKDTree(hs[:, observed] @ L)
        if len(cache) > 32:
            cache.clear()
        entry = cache[key] = (L, tree, hs)
    return entry


def adaptive_wiener(rho, H, prior: Prior, noise, *, neighbours=ADAPTIVE_NEIGHBOURS, blend=ADAPTIVE_BLEND,
                    level=None):
    """Wiener estimate with a per-pixel local prior (kernel on (P, B) rows).

    The first estimate is the plain Wiener one; the ``neighbours`` prior samples nearest to it
    (distance between the Wiener estimates of rho and of each sample's H s) get Gaussian weights
    of width their median distance, and the pixel's prior second moment is
    ``blend * sum_i w_i s_i s_i^T + (1 - blend) * C``. Bands missing in a pixel drop out of both
    the distance and the estimate. ``level`` (B,): the noise the metric is built for (as in
    ``local_wiener``); None: the median over the rows of each band pattern.
    """
    n_out = H.shape[1]
    out = np.full((len(rho), n_out), np.nan)
    patterns, inverse = _band_patterns(np.isfinite(rho))
    C = prior.correlation
    HC_global = H @ C
    A_global = HC_global @ H.T
    k = min(neighbours, len(prior))
    for p, observed in enumerate(patterns):
        if not observed.any():
            continue
        rows = np.flatnonzero(inverse == p)
        L, tree, hs = _adaptive_index(prior, H, observed, np.median(noise[rows], axis=0) if level is None else level)
        for start in range(0, len(rows), _BLOCK):
            sel = rows[start:start + _BLOCK]
            out[sel] = _adaptive_block(rho[sel], noise[sel], observed, L, tree, hs, prior.samples,
                                       HC_global, A_global, k, blend)
    return out


def _adaptive_block(r, noise, observed, L, tree, hs, samples, HC_global, A_global, k, blend):
    """Local-prior Wiener estimates of the rows ``r`` (P, B) sharing one band pattern."""
    from scipy.sparse import csr_matrix

    n_pix = len(r)
    d, idx = tree.query(np.where(observed, r, 0.0)[:, observed] @ L, k=k)
    d, idx = d.reshape(n_pix, k), idx.reshape(n_pix, k)
    width = np.maximum(np.median(d, axis=1, keepdims=True), 1e-12)
    w = np.exp(-0.5 * (d / width) ** 2)
    w *= blend / w.sum(axis=1, keepdims=True)
    hs_k = hs[idx]  # (P, k, B)
    # local second moment M = sum_k w_k s_k s_k^T + (1 - blend) C: A = H M H^T, s = M H^T x
    A = np.matmul((hs_k * w[:, :, None]).transpose(0, 2, 1), hs_k) + (1 - blend) * A_global
    miss = ~observed[None, :].repeat(n_pix, axis=0)
    rr = np.where(miss, np.nan, r)
    x = _solve(rr, A, noise)
    a = w * np.matmul(hs_k, x[:, :, None])[:, :, 0]
    weights = csr_matrix((a.ravel(), idx.ravel(), np.arange(0, n_pix * k + 1, k)), shape=(n_pix, len(samples)))
    return weights @ samples + (1 - blend) * (x @ HC_global)


# ----- local-wiener: a ball of the prior around the first estimate, from precomputed cells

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
    candidates: np.ndarray  # (K, m): indices of the prior samples nearest each centre, nearest first
    radius2: np.ndarray  # (K,): r^2, the squared distance of the LOCAL_NEIGHBOURS-th candidate
    width2: np.ndarray  # (K,): h^2, the squared median distance of the first LOCAL_NEIGHBOURS
    U: np.ndarray  # (K, b + 1, m) float32: log(1 + weight) of the candidates = [z, 1] @ U[c]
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

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.centres, self.candidates, self.U, self.fallback, self.hs_centres,
                                      self.whiten, self.mu_whitened, self.A_whitened, self.noise_whiten,
                                      self.cross, self.HC_whitened, self.hs, self.samples))


def _local_index(prior: Prior, H, observed, noise_level) -> _LocalIndex:
    """The cells of ``local_wiener`` for one band pattern, cached on the prior (~1 s to build).

    The prior's H s in the metric of the first estimate (z) is split into cells by k-means
    (``LOCAL_CELL_SAMPLES`` samples per cell). Each cell keeps its ``LOCAL_CANDIDATES`` nearest
    prior samples, the radius r of the ball that holds ``LOCAL_NEIGHBOURS`` of them around its
    centre and the median distance h of those (the kernel width).
    """
    from scipy.spatial import cKDTree

    neighbours, blend = LOCAL_NEIGHBOURS, LOCAL_BLEND
    level = _quantised_level(noise_level[observed])
    key = ("local", H.tobytes(), observed.tobytes(), level.tobytes(), neighbours, blend, LOCAL_CELL_SAMPLES,
           LOCAL_CANDIDATES)
    cache = prior._cache  # shared by the threads of a dask worker: a race only computes it twice
    entry = cache.get(key)
    if entry is not None:
        return entry
    Hb = H[observed]
    b = len(Hb)
    L = _first_estimate_metric(prior, Hb, level)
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
    entry = _LocalIndex(
        L=L, centres=centres, tree=cKDTree(centres), candidates=cand.astype(np.int32), radius2=r2, width2=h2,
        U=(U - np.concatenate([np.zeros((len(U), b, m)), np.einsum("kb,kbm->km", centres, U[:, :b])[:, None]],
                              axis=1)).astype(np.float32),  # for [z, 1] rather than [z - centre, 1]
        fallback=fallback.astype(np.float32),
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

    Per pixel, with z its plain Wiener estimate (in the metric ``_first_estimate_metric``) and c the
    nearest cell centre (``_local_index``), prior sample j gets the weight
    ``max(exp((r_c^2 + |z - c|^2 - |z - z_j|^2) / (2 h_c^2)) - 1, 0)``: a Gaussian of width h_c
    centred on the pixel, shifted to reach 0 on the surface of a ball of radius
    ``sqrt(r_c^2 + |z - c|^2)`` around it (about ``LOCAL_NEIGHBOURS`` samples where the prior is as
    dense around the pixel as around the centre; fewer for a pixel far from every sample). The pixel's prior second moment is ``blend * sum_j w_j s_j s_j^T / sum_j w_j +
    (1 - blend) * C``, and its estimate the Wiener one with that moment and the pixel's own noise.
    Bands missing in a pixel drop out (the sub-matrix of H, with its own cells). ``level`` (B,):
    the noise variance that the metric and the cells are built for (default: the median of the
    rows' noise; see ``estimate_reflectance(metric_noise=...)``).
    """
    patterns, inverse = _band_patterns(np.isfinite(rho))
    if len(patterns) == 1 and patterns[0].all():  # the common case: every band of every pixel
        return _local_rows(rho, noise, _local_index(prior, H, patterns[0],
                                                    np.median(noise, axis=0) if level is None else level))
    out = np.full((len(rho), H.shape[1]), np.nan)
    for p, observed in enumerate(patterns):
        if not observed.any():
            continue
        rows = np.flatnonzero(inverse == p)
        index = _local_index(prior, H, observed, np.median(noise[rows], axis=0) if level is None else level)
        out[rows] = _local_rows(rho[np.ix_(rows, observed)], noise[np.ix_(rows, observed)], index)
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


@dataclass(frozen=True)
class Method:
    kernel: object
    bounded: bool
    description: str


METHODS = {
    "wiener": Method(wiener, False, "the paper's Eq. 6, non-centred C = E[s s^T]"),
    "wiener-bounded": Method(wiener, True, "Eq. 6, projected onto [0, 1]"),
    "centred-wiener": Method(centred_wiener, False, "prior mean and covariance"),
    "centred-wiener-bounded": Method(centred_wiener, True, "centred, projected onto [0, 1]"),
    "adaptive-wiener": Method(adaptive_wiener, False, "local prior around the first estimate"),
    "adaptive-wiener-bounded": Method(adaptive_wiener, True, "local prior, projected onto [0, 1]"),
    "local-wiener": Method(local_wiener, False, "prior samples in a ball around the first estimate, via cells"),
    "local-wiener-bounded": Method(local_wiener, True, "local-wiener, projected onto [0, 1]"),
}
"""Estimators by name (``estimate_reflectance(method=...)``)."""

DEFAULT_METHOD = "local-wiener-bounded"
"""Chosen on development splits of the prior's own sets (benchmarks/reflectance_estimators.py)."""


def check_method(method: str) -> Method:
    """The registry entry of ``method``, or a PaintscanError listing the valid names."""
    if method not in METHODS:
        raise PaintscanError(f"unknown reflectance method {method!r}; choose one of: {', '.join(METHODS)}")
    return METHODS[method]


def check_noise(noise, bands: int) -> np.ndarray:
    """sigma^2 per band (bands,) from a scalar or a (bands,) array; refuses negative or NaN."""
    if noise is None:
        raise PaintscanError("noise: pass sigma^2 of Eq. 6 per band (e.g. reflectance.noise_variance(...)) "
                             "or a number")
    if np.shape(noise) not in ((), (bands,)):
        raise PaintscanError(f"noise must be a number or ({bands},) per-band variances, got shape {np.shape(noise)}")
    var = np.broadcast_to(np.asarray(noise, dtype=np.float64), (bands,))
    if not np.all(np.isfinite(var)) or np.any(var < 0):
        raise PaintscanError(f"noise variances must be finite and >= 0, got {var.tolist()}")
    return np.array(var)


def check_response_matrix(H, bands: int | None = None) -> np.ndarray:
    H = np.asarray(H, dtype=np.float64)
    if H.ndim != 2 or H.shape[1] != WAVELENGTHS.size or (bands is not None and H.shape[0] != bands):
        want = f"({bands if bands is not None else 'bands'}, {WAVELENGTHS.size})"
        raise PaintscanError(f"H must be {want} (Eq. 5), got {H.shape}")
    return H


def estimate_reflectance(rho, H, *, method=DEFAULT_METHOD, prior=None, noise, count=None, metric_noise=None):
    """Spectral reflectance (61, ...) from band values (B, ...) (kernel, front door).

    Parameters
    ----------
    rho : array_like (B, ...)
        Band values in the units of ``H s`` (rho of Eq. 5), band axis first, lamp-major.
        NaN bands are missing: a pixel with one lamp's bands NaN is estimated from the other
        lamp's bands alone (the sub-matrix of H); all NaN gives NaN.
    H : array_like (B, 61)
        Response matrix (Eq. 5, ``instrument.response_matrix``).
    method : {"local-wiener-bounded", "local-wiener", "wiener", "wiener-bounded", "centred-wiener",
              "centred-wiener-bounded", "adaptive-wiener", "adaptive-wiener-bounded"}
        Estimator (``METHODS``); "wiener" is the paper's Eq. 6, "local-wiener-bounded" the default.
    prior : Prior or array_like (n, 61) or None
        Prior reflectances (C = E[s s^T]); None: ``priors.default_prior()``.
    noise : float or array_like (B,)
        sigma^2 of Eq. 6 per band: the noise variance of one observation (``reflectance.noise_variance``),
        or of rho itself when ``count`` is None.
    count : array_like (L, ...) or (B, ...) or None
        Effective number of observations averaged in rho per lamp (``reflectance.combine_observations``);
        the noise covariance of a pixel is ``diag(sigma^2 / count)``.
    metric_noise : float or array_like (B,) or None
        ``local-wiener`` and ``adaptive-wiener`` only: the noise variance of rho that its metric of first estimates (and
        so its cached cells) is built for. None: the median over the pixels of this call, so
        that tiles with other counts may get other cells; the dask layer passes one value for a
        whole painting (sigma^2 over the number of directions), so that every tile shares them.

    Returns
    -------
    ndarray (61, ...)
        Reflectance factor at ``conventions.WAVELENGTHS``; float32 for float32 rho, else float64.

    Examples
    --------
    >>> from paintscan_dask.model.priors import Prior
    >>> H = np.eye(6, 61) * 5.0
    >>> s = estimate_reflectance(np.full(6, 2.5), H, method="wiener",
    ...                          prior=Prior(np.full((2, 61), 0.5)), noise=0.0)
    >>> s.shape, float(s[0].round(6))
    ((61,), 0.5)
    """
    entry = check_method(method)
    rho_arr = np.asarray(rho)
    if rho_arr.ndim < 1:
        raise PaintscanError("rho must be (bands, ...), got a scalar")
    bands = rho_arr.shape[0]
    H = check_response_matrix(H, bands)
    var = check_noise(noise, bands)
    prior = as_prior(prior)
    spatial = rho_arr.shape[1:]
    flat = np.moveaxis(rho_arr.reshape(bands, -1).astype(np.float64), 0, -1)  # (P, B)
    if count is None:
        noise_p = np.broadcast_to(var, flat.shape)
    else:
        count = np.asarray(count, dtype=np.float64)
        if count.shape[1:] != spatial or bands % count.shape[0]:
            raise PaintscanError(f"count must be (lamps, {', '.join(map(str, spatial))}) to match rho "
                                 f"{rho_arr.shape}, got {count.shape}")
        per_band = np.repeat(count.reshape(count.shape[0], -1), bands // count.shape[0], axis=0).T
        with np.errstate(divide="ignore"):
            noise_p = np.where(per_band > 0, var / per_band, np.inf)
        flat = np.where(per_band > 0, flat, np.nan)
    if metric_noise is not None and entry.kernel in (local_wiener, adaptive_wiener):
        s = entry.kernel(flat, H, prior, noise_p, level=check_noise(metric_noise, bands))
    else:
        s = entry.kernel(flat, H, prior, noise_p)
    if entry.bounded:
        s = np.clip(s, 0.0, 1.0, out=s)
    out = np.moveaxis(s, -1, 0).reshape(H.shape[1], *spatial)
    return out.astype(_float_dtype(rho_arr), copy=False)
