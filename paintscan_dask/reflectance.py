"""Spectral reflectance from the six bands: combining observations, noise, Wiener-type estimators.

Three layers, in this order in the file:

1. Pure NumPy kernels on one tile (no dask): ``combine_observations`` (shading-corrected mean of
   the valid observations of each band, REFERENCE section 2), ``noise_variance`` (sigma^2 of
   Eq. 6 from the spread of those observations), ``estimate_reflectance`` (the front door to the
   estimators of ``METHODS``).
2. The dask layer: ``reflectance`` and ``rgb_preview`` map the kernels over a cube chunked
   (direction, lamp, channel, ty, tx) with whole stacks per chunk.
3. Report helpers: ``spectro_point_errors`` samples an estimate at the spectro points and scores
   it (RMSE, CIE DE2000); ``plot_spectro_points`` draws the paper's Fig. 8.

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

import warnings
from dataclasses import dataclass

import numpy as np

from .conventions import CHANNELS, DEFAULT_INCIDENCE_DEG, WAVELENGTHS
from .errors import PaintscanError
from .priors import Prior, as_prior

REFLECTANCE_DTYPE = np.float32
"""Dtype of the archive's ``reflectance``: float32 (see ``reflectance_encoding``)."""

MIN_SHADING = 0.2
"""Observations with ``(n . l) / cos(i)`` below this are not used (near-grazing, noise x 5)."""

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


# ----------------------------------------------------------------------------- observations

def shading_factors(normal, light, incidence_deg=DEFAULT_INCIDENCE_DEG) -> np.ndarray:
    """Lambertian shading ``(n . l_jk) / cos(i_k)`` (D, L, y, x) relative to a flat surface.

    Parameters
    ----------
    normal : array_like (3, y, x) or None
        Unit normals (x, y, z) in the painting frame; None means flat, n = (0, 0, 1).
    light : array_like (D, L, 3)
        Unit light vectors of direction j, lamp k in the painting frame.
    incidence_deg : float or array_like (L,)
        Incidence angle i_k of each lamp on the flat painting (degrees).
    """
    light = np.asarray(light, dtype=np.float64)
    cos_i = np.cos(np.deg2rad(np.broadcast_to(np.asarray(incidence_deg, dtype=np.float64), light.shape[1:2])))
    if normal is None:
        n_dot_l = light[..., 2][..., None, None]
    else:
        n_dot_l = np.einsum("dlc,cyx->dlyx", light, np.asarray(normal, dtype=np.float64))
    return n_dot_l / cos_i[None, :, None, None]


def _check_stack(aligned, valid, normal, light):
    aligned = np.asarray(aligned)
    valid = np.asarray(valid, dtype=bool)
    if aligned.ndim != 5 or aligned.shape[2] != len(CHANNELS):
        raise PaintscanError(f"aligned must be (direction, lamp, 3, y, x), got {aligned.shape}")
    d, l, _, y, x = aligned.shape
    if valid.shape != (d, l, y, x):
        raise PaintscanError(f"valid must be {(d, l, y, x)} to match aligned, got {valid.shape}")
    if normal is not None and np.shape(normal) != (3, y, x):
        raise PaintscanError(f"normal must be {(3, y, x)}, got {np.shape(normal)}")
    if np.shape(light) != (d, l, 3):
        raise PaintscanError(f"light must be {(d, l, 3)} (direction, lamp, component), got {np.shape(light)}")
    return aligned, valid


def _shading_fit(aligned, valid, normal, light, incidence_deg, min_shading):
    """Least-squares fit ``o_j = a_j rho`` per pixel, lamp and channel over the usable observations."""
    aligned, valid = _check_stack(aligned, valid, normal, light)
    obs = aligned.astype(np.float64)
    a = np.broadcast_to(shading_factors(normal, light, incidence_deg), valid.shape)
    use = valid & (a >= min_shading) & np.all(np.isfinite(obs), axis=2)
    a = np.where(use, a, 0.0)
    obs = np.where(use[:, :, None], obs, 0.0)
    num = np.einsum("dlyx,dlcyx->lcyx", a, obs)
    den = np.einsum("dlyx,dlyx->lyx", a, a)
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = np.where(den[:, None] > 0, num / den[:, None], np.nan)
    return obs, a, use, rho, den


def combine_observations(aligned, valid, normal=None, light=None, incidence_deg=DEFAULT_INCIDENCE_DEG, *,
                         min_shading=MIN_SHADING):
    """Shading-corrected 6-band rho of each pixel from its valid observations (kernel).

    A Lambertian surface with unit normal n observed by direction j under lamp k reads
    ``o_jk = a_jk rho`` with ``a_jk = (n . l_jk) / cos(i_k)`` (1 on a flat surface; the white
    normalisation is to a flat white). rho is the least-squares solution over the valid
    observations, ``rho = sum_j a_j o_j / sum_j a_j^2``: for equal noise this is the
    maximum-likelihood estimate, and it equals the plain average of the divided observations
    ``o_j / a_j`` on a flat surface (the paper's direction average) without blowing up the
    noise of weakly lit ones. Observations with ``a < min_shading`` (near grazing, attached
    shadow) or non-finite values are not used.

    Parameters
    ----------
    aligned : array_like (D, L, 3, y, x)
        White-normalised observations in units of H s, NaN where uncovered.
    valid : array_like of bool (D, L, y, x)
        Observations kept by data selection.
    normal : array_like (3, y, x) or None
        Unit normals from photometric stereo; None for a flat surface.
    light : array_like (D, L, 3)
        Unit light vectors in the painting frame.
    incidence_deg : float or array_like (L,)
        Incidence angle of each lamp on the flat painting.
    min_shading : float
        Smallest usable shading factor.

    Returns
    -------
    rho : ndarray (L*3, y, x)
        Band values, lamp-major (white R, G, B, blue R, G, B), dtype of ``aligned`` (float64 for
        integer input); NaN for a lamp without a usable observation.
    count : ndarray (L, y, x) float32
        Effective number of observations ``sum_j a_j^2`` per lamp (the number of valid
        observations on a flat surface): the noise variance of rho is sigma^2 / count.

    Examples
    --------
    >>> light = np.array([[[0.0, -0.6, 0.8]], [[0.0, 0.6, 0.8]]])   # 2 directions, 1 lamp
    >>> aligned = np.full((2, 1, 3, 1, 1), 0.4)
    >>> rho, count = combine_observations(aligned, np.ones((2, 1, 1, 1), bool), None, light,
    ...                                   np.rad2deg(np.arccos(0.8)))
    >>> rho[:, 0, 0].round(6).tolist(), count[:, 0, 0].tolist()
    ([0.4, 0.4, 0.4], [2.0])
    """
    _, _, _, rho, den = _shading_fit(aligned, valid, normal, light, incidence_deg, min_shading)
    dtype = _float_dtype(aligned)
    return rho.reshape(-1, *rho.shape[2:]).astype(dtype), den.astype(np.float32)


def _float_dtype(array):
    dtype = np.asarray(array).dtype
    return dtype if np.issubdtype(dtype, np.floating) else np.dtype(np.float64)


def noise_variance_parts(aligned, valid, normal=None, light=None, incidence_deg=DEFAULT_INCIDENCE_DEG, *,
                         min_shading=MIN_SHADING):
    """Per-pixel residual variances of the shading fit, the sums ``noise_variance`` reduces.

    Returns
    -------
    s2 : ndarray (L*3, n)
        Unbiased residual variance ``sum_j (o_j - a_j rho)^2 / (k - 1)`` of each pixel with
        k >= 2 usable observations, divided by the median of chi^2_{k-1} / (k - 1), so that the
        median over pixels estimates sigma^2 whatever mix of k the tile has; NaN-padded where
        the lamps have different numbers of such pixels (reduce with ``np.nanmedian``).
    """
    from scipy.stats import chi2

    obs, a, use, rho, _ = _shading_fit(aligned, valid, normal, light, incidence_deg, min_shading)
    resid = np.where(use[:, :, None], obs - a[:, :, None] * np.nan_to_num(rho)[None], 0.0)
    k = use.sum(axis=0)  # (L, y, x)
    ss = np.einsum("dlcyx,dlcyx->lcyx", resid, resid)
    out = []
    for lamp in range(k.shape[0]):
        kk = k[lamp].ravel()
        keep = kk >= 2
        dof = kk[keep] - 1
        scale = chi2.median(dof) / dof  # median of chi^2_dof / dof
        for c in range(ss.shape[1]):
            out.append(ss[lamp, c].ravel()[keep] / dof / scale)
    n = max(len(o) for o in out)
    return np.stack([np.pad(o, (0, n - len(o)), constant_values=np.nan) for o in out])


def noise_variance(aligned, valid, normal=None, light=None, incidence_deg=DEFAULT_INCIDENCE_DEG, *,
                   min_shading=MIN_SHADING) -> np.ndarray:
    """sigma^2 of Eq. 6 per band, measured from the scans (kernel).

    The noise of one white-normalised observation (shot and read noise of the scan and of the
    white paper, registration and model error), estimated from the spread of each pixel's
    shading-corrected observations across directions: per pixel the residual variance of the
    fit ``o_j = a_j rho`` (``k - 1`` degrees of freedom), then the median over pixels
    (robust against the few pixels that data selection left with a highlight or a
    misregistered edge), made unbiased for Gaussian noise by the median of chi^2.

    Parameters
    ----------
    aligned, valid, normal, light, incidence_deg, min_shading
        As in ``combine_observations``.

    Returns
    -------
    ndarray (L*3,) float64
        Variance of one observation, in the units of H s squared; NaN for a band with no pixel
        of two or more usable observations. The noise of the combined rho is this / count.
    """
    s2 = noise_variance_parts(aligned, valid, normal, light, incidence_deg, min_shading=min_shading)
    if s2.shape[1] == 0:
        return np.full(s2.shape[0], np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a lamp without repeats: NaN, as documented
        return np.nanmedian(s2, axis=1)


# ----------------------------------------------------------------------------- estimators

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


def adaptive_wiener(rho, H, prior: Prior, noise, *, neighbours=ADAPTIVE_NEIGHBOURS, blend=ADAPTIVE_BLEND):
    """Wiener estimate with a per-pixel local prior (kernel on (P, B) rows).

    The first estimate is the plain Wiener one; the ``neighbours`` prior samples nearest to it
    (distance between the Wiener estimates of rho and of each sample's H s) get Gaussian weights
    of width their median distance, and the pixel's prior second moment is
    ``blend * sum_i w_i s_i s_i^T + (1 - blend) * C``. Bands missing in a pixel drop out of both
    the distance and the estimate.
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
        L, tree, hs = _adaptive_index(prior, H, observed, np.median(noise[rows], axis=0))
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
    cell's whitened frame, and a third product per cell gives the estimates. Every product that
    involves pixels has at least 2 rows and a fixed inner size, so that BLAS gives each pixel the
    same arithmetic whatever else is in the tile (the result does not depend on the chunking).
    """
    P, b = r.shape
    n_out = ix.samples.shape[1]
    z = (_rows_at_least_2(r) @ ix.L)[:P]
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
    ones_rows = np.ones((max(min(P, _CHUNK), 2), 1))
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
            g = _rows_at_least_2(rows[s:e])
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
            k = e - s
            A[s:e], scale[s:e] = Ag[:k], sc[:k]
            rhs[s:e] = (r[g] @ T)[:k]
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
            g = _rows_at_least_2(np.arange(s, e))
            proj[:b, :m] = D.T
            a = ya[g] @ proj
            a *= wb
            # sum_j a_j s_j + (1 - blend) x H C; the latter from y, in the whitened frame where y is of order 1
            est = a @ np.vstack([ix.samples[ix.candidates[c]], ix.HC_whitened[c]])
            out[rows[s:e]] = est[:e - s]
    return out


def _rows_at_least_2(a):
    """a, or its single row twice (BLAS takes another path for one row, with other rounding)."""
    return np.repeat(a, 2, axis=0) if len(a) == 1 else a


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
        sigma^2 of Eq. 6 per band: the noise variance of one observation (``noise_variance``),
        or of rho itself when ``count`` is None.
    count : array_like (L, ...) or (B, ...) or None
        Effective number of observations averaged in rho per lamp (``combine_observations``);
        the noise covariance of a pixel is ``diag(sigma^2 / count)``.
    metric_noise : float or array_like (B,) or None
        ``local-wiener`` only: the noise variance of rho that its metric of first estimates (and
        so its cached cells) is built for. None: the median over the pixels of this call, so
        that tiles with other counts may get other cells; the dask layer passes one value for a
        whole painting (sigma^2 over the number of directions), so that every tile shares them.

    Returns
    -------
    ndarray (61, ...)
        Reflectance factor at ``conventions.WAVELENGTHS``; float32 for float32 rho, else float64.

    Examples
    --------
    >>> from paintscan_dask.priors import Prior
    >>> H = np.eye(6, 61) * 5.0
    >>> s = estimate_reflectance(np.full(6, 2.5), H, method="wiener",
    ...                          prior=Prior(np.full((2, 61), 0.5)), noise=0.0)
    >>> s.shape, float(s[0].round(6))
    ((61,), 0.5)
    """
    entry = check_method(method)
    rho_arr = np.asarray(rho)
    if rho_arr.ndim < 1:
        raise PaintscanError(f"rho must be (bands, ...), got a scalar")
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
    if metric_noise is not None and entry.kernel is local_wiener:
        s = local_wiener(flat, H, prior, noise_p, level=check_noise(metric_noise, bands))
    else:
        s = entry.kernel(flat, H, prior, noise_p)
    if entry.bounded:
        s = np.clip(s, 0.0, 1.0, out=s)
    out = np.moveaxis(s, -1, 0).reshape(H.shape[1], *spatial)
    return out.astype(_float_dtype(rho_arr), copy=False)


def reflectance_kernel(aligned, valid, normal, light, H, *, incidence_deg=DEFAULT_INCIDENCE_DEG,
                       method=DEFAULT_METHOD, prior=None, noise, min_shading=MIN_SHADING, metric_noise=None):
    """Kernel: observation stack tile -> reflectance tile (61, y, x) float32 (``metric_noise``: see
    ``estimate_reflectance``)."""
    rho, count = combine_observations(aligned, valid, normal, light, incidence_deg, min_shading=min_shading)
    # rho keeps its dtype (float32 from a float32 cube): the estimators compute in float64 (local-wiener
    # partly in float32) either way, and a float32 rho gets its float32 result without a float64 copy
    s = estimate_reflectance(rho, H, method=method, prior=prior, noise=noise, count=count, metric_noise=metric_noise)
    return s.astype(REFLECTANCE_DTYPE, copy=False)


# ----------------------------------------------------------------------------- dask layer

def reflectance_attrs(method: str, prior: Prior, noise) -> dict:
    """``units``, ``long_name`` and provenance attrs of the archive's ``reflectance`` variable."""
    return {
        "units": "1",
        "long_name": "spectral reflectance factor",
        "estimator": method,
        "prior": prior.name,
        "prior_samples": int(len(prior)),
        "noise_variance": [float(v) for v in np.atleast_1d(noise)],
    }


def reflectance_encoding() -> dict:
    """Zarr encoding of ``reflectance``: float32, no scale factor (the dtype decision, in one place).

    float32 rather than uint16 with ``scale_factor = 1/65535``: uncovered pixels are NaN, which a
    uint16 code range of exactly [0, 1] leaves no ``_FillValue`` for; the unbounded estimators
    (e.g. the paper's "wiener") give values below 0 and above 1 that should be archived as
    estimated; and outside readers get the numbers without CF decoding. The cost is twice the
    bytes before compression, for a precision (1e-7) far below the noise (~1e-3).
    """
    return {"dtype": "float32"}


def _dask():
    import dask.array as da

    return da


def _spatial_chunks(aligned):
    da = _dask()
    aligned = da.asarray(aligned)
    if aligned.ndim != 5:
        raise PaintscanError(f"aligned must be (direction, lamp, channel, y, x), got {aligned.shape}")
    whole = [len(c) == 1 for c in aligned.chunks[:3]]
    if not all(whole):
        raise PaintscanError("aligned: direction, lamp and channel must each be one chunk "
                             f"(whole stacks per chunk), got chunks {aligned.chunks[:3]}")
    return aligned, aligned.chunks[3:]


def _stack_inputs(aligned, valid, normal):
    """aligned, valid[:, :, None] and normal[None, None] as 5-D dask arrays on aligned's spatial chunks."""
    da = _dask()
    aligned, (ych, xch) = _spatial_chunks(aligned)
    d, l, c, y, x = aligned.shape
    valid = da.asarray(valid)
    if valid.shape != (d, l, y, x):
        raise PaintscanError(f"valid must be {(d, l, y, x)} to match aligned, got {valid.shape}")
    valid = valid.rechunk((d, l, ych, xch))[:, :, None]
    if normal is None:
        normal = da.broadcast_to(da.from_array(np.array([0.0, 0.0, 1.0]))[:, None, None], (3, y, x))
    normal = da.asarray(normal)
    if normal.shape != (3, y, x):
        raise PaintscanError(f"normal must be {(3, y, x)}, got {normal.shape}")
    normal = normal.rechunk((3, ych, xch))[None, None]
    return aligned, valid, normal, ych, xch


def noise_variance_dask(aligned, valid, normal=None, light=None, incidence_deg=DEFAULT_INCIDENCE_DEG, *,
                        min_shading=MIN_SHADING, max_blocks=16) -> np.ndarray:
    """``noise_variance`` of a dask cube from up to ``max_blocks`` evenly spread spatial chunks (computes).

    The median over all pixels of the chosen chunks; a painting's noise statistics do not need
    every pixel, and this keeps the pass to a few chunks.
    """
    import dask

    aligned, valid, normal, ych, xch = _stack_inputs(aligned, valid, normal)
    light = np.asarray(light, dtype=np.float64)
    blocks = [(i, j) for i in range(len(ych)) for j in range(len(xch))]
    pick = np.unique(np.linspace(0, len(blocks) - 1, min(max_blocks, len(blocks))).round().astype(int))

    def part(a, v, n):
        return noise_variance_parts(a, v[:, :, 0], n[0, 0], light, incidence_deg, min_shading=min_shading)

    tasks = []
    for b in pick:
        i, j = blocks[b]
        tasks.append(dask.delayed(part)(aligned.blocks[:, :, :, i, j], valid.blocks[:, :, :, i, j],
                                        normal.blocks[:, :, :, i, j]))
    parts = dask.compute(*tasks)
    s2 = np.concatenate(parts, axis=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        var = np.nanmedian(s2, axis=1) if s2.shape[1] else np.full(s2.shape[0], np.nan)
    if not np.all(np.isfinite(var)):
        raise PaintscanError("noise: some band has no pixel with two usable observations in the sampled "
                             "chunks; pass noise= (sigma^2 per band) explicitly")
    return var


def reflectance(aligned, valid, normal, light, H, *, incidence_deg=DEFAULT_INCIDENCE_DEG,
                method=DEFAULT_METHOD, prior=None, noise=None, min_shading=MIN_SHADING):
    """Spectral reflectance (wavelength, y, x) float32 as a lazy dask array (the archive product).

    Parameters
    ----------
    aligned : dask or numpy array (D, L, 3, y, x)
        White-normalised observations, chunked (D, L, 3, ty, tx) (whole stacks per chunk).
    valid : array (D, L, y, x) bool
        Data selection; rechunked to aligned's spatial chunks.
    normal : array (3, y, x) or None
        Unit normals (photometric stereo); None for a flat painting.
    light : array_like (D, L, 3)
        Light vectors in the painting frame.
    H : array_like (L*3, 61)
        Response matrix (Eq. 5).
    incidence_deg : float or array_like (L,)
        Lamp incidence angles.
    method : str
        See ``estimate_reflectance``.
    prior : Prior or array or None
        Prior reflectances; None: ``priors.default_prior()``.
    noise : float or array_like (L*3,) or None
        sigma^2 per band of one observation; None: measured now with ``noise_variance_dask``
        (this computes a few chunks while the graph is built).

    Returns
    -------
    dask.array.Array (61, y, x) float32, chunks ((61,), ty, tx)
    """
    check_method(method)
    aligned, valid, normal, ych, xch = _stack_inputs(aligned, valid, normal)
    d, l, c = aligned.shape[:3]
    light = np.asarray(light, dtype=np.float64)
    if light.shape != (d, l, 3):
        raise PaintscanError(f"light must be {(d, l, 3)}, got {light.shape}")
    H = check_response_matrix(H, l * c)
    if noise is None:
        noise = noise_variance_dask(aligned[:, :, :], valid[:, :, 0], normal[0, 0], light, incidence_deg,
                                    min_shading=min_shading)
    noise = check_noise(noise, l * c)
    prior = as_prior(prior)

    metric_noise = noise / d  # a pixel seen in every direction: one set of local-wiener cells for all tiles

    def kernel(a, v, n):
        return reflectance_kernel(a, v[:, :, 0], n[0, 0], light, H, incidence_deg=incidence_deg,
                                  method=method, prior=prior, noise=noise, min_shading=min_shading,
                                  metric_noise=metric_noise)

    da = _dask()
    from dask.base import tokenize

    name = "reflectance-" + tokenize(aligned, valid, normal, light, H, incidence_deg, method,
                                     prior.samples, noise, min_shading)
    return da.map_blocks(kernel, aligned, valid, normal, drop_axis=[0, 1], chunks=((WAVELENGTHS.size,), ych, xch),
                         dtype=REFLECTANCE_DTYPE, name=name, meta=np.empty((0, 0, 0), REFLECTANCE_DTYPE))


def rgb_preview(reflectance_array):
    """8-bit sRGB preview (y, x, 3) uint8 under D65, CIE 1931 2 degree, of a (61, y, x) array (lazy).

    uint8 because it is a preview for viewers (and NGFF/PNG export), not data: the spectra are in
    ``reflectance``. Uncovered (NaN) pixels are black; colours outside sRGB are clipped.
    """
    from .colour_preview import RGB_DTYPE, srgb_preview_kernel

    da = _dask()
    refl = da.asarray(reflectance_array)
    if refl.ndim != 3 or refl.shape[0] != WAVELENGTHS.size:
        raise PaintscanError(f"reflectance must be ({WAVELENGTHS.size}, y, x), got {refl.shape}")
    if len(refl.chunks[0]) != 1:
        refl = refl.rechunk({0: -1})
    return da.map_blocks(srgb_preview_kernel, refl, drop_axis=0, new_axis=2,
                         chunks=(refl.chunks[1], refl.chunks[2], (3,)), dtype=RGB_DTYPE,
                         meta=np.empty((0, 0, 0), RGB_DTYPE))


# ----------------------------------------------------------------------------- report helpers

@dataclass(frozen=True)
class SpectroComparison:
    """An estimate sampled at the spectro points and its errors (``spectro_point_errors``)."""

    xy_mm: np.ndarray  # (n, 2)
    estimate: np.ndarray  # (n, 61), NaN where the disc has no estimate
    measured: np.ndarray  # (n, 61)
    rmse: np.ndarray  # (n,)
    de2000: np.ndarray  # (n,)

    @property
    def mean_rmse(self) -> float:
        return float(np.nanmean(self.rmse))

    @property
    def mean_de2000(self) -> float:
        return float(np.nanmean(self.de2000))


def sample_discs(reflectance_array, xy_mm, *, pitch_mm, radius_mm=0.5) -> np.ndarray:
    """Mean spectrum (n, 61) of the pixels within ``radius_mm`` of each point (x_mm, y_mm).

    Pixel (r, c) is at ``x = c * pitch``, ``y = r * pitch`` (painting frame). Works on numpy,
    dask or xarray (wavelength, y, x) arrays; only each disc's window is read. NaN pixels are
    left out; a disc with none gives NaN (also for points off the painting).
    """
    data = reflectance_array.data if hasattr(reflectance_array, "dims") else reflectance_array  # xarray
    _, rows, cols = data.shape
    out = np.full((len(xy_mm), data.shape[0]), np.nan)
    rad_px = radius_mm / pitch_mm
    for i, (x, y) in enumerate(np.asarray(xy_mm, dtype=np.float64)):
        c, r = x / pitch_mm, y / pitch_mm
        r0, r1 = max(int(np.floor(r - rad_px)), 0), min(int(np.ceil(r + rad_px)) + 1, rows)
        c0, c1 = max(int(np.floor(c - rad_px)), 0), min(int(np.ceil(c + rad_px)) + 1, cols)
        if r0 >= r1 or c0 >= c1:
            continue
        rr, cc = np.mgrid[r0:r1, c0:c1]
        disc = (rr - r) ** 2 + (cc - c) ** 2 <= max(rad_px, 0.5) ** 2
        if not disc.any():
            continue
        window = np.asarray(data[:, r0:r1, c0:c1], dtype=np.float64)[:, disc]
        good = np.all(np.isfinite(window), axis=0)
        if good.any():
            out[i] = window[:, good].mean(axis=1)
    return out


def spectro_point_errors(reflectance_array, xy_mm, measured, *, pitch_mm, radius_mm=0.5) -> SpectroComparison:
    """Score an estimate at the spectro points: per-point RMSE and CIE DE2000 (D65, 2 degree).

    Parameters
    ----------
    reflectance_array : array (61, y, x)
        The archive's reflectance (numpy, dask or xarray).
    xy_mm : array_like (n, 2)
        Point positions (x_mm, y_mm) in the painting frame (scan set ``spectro_points``).
    measured : array_like (n, 61)
        Measured reflectances on ``conventions.WAVELENGTHS``.
    pitch_mm : float
        Pixel pitch.
    radius_mm : float
        Radius of the averaging disc: the spectro-radiometer's spot, no larger than the uniform
        paint area around the points (the simulator picks points whose disc of
        ``min(0.6, side / 60)`` mm holds one paint: ~0.17 mm on a 384 px test painting).
    """
    from .colour_preview import delta_e2000, rmse

    xy = np.asarray(xy_mm, dtype=np.float64).reshape(-1, 2)
    measured = np.asarray(measured, dtype=np.float64)
    if measured.shape != (len(xy), WAVELENGTHS.size):
        raise PaintscanError(f"measured must be ({len(xy)}, {WAVELENGTHS.size}), got {measured.shape}")
    est = sample_discs(reflectance_array, xy, pitch_mm=pitch_mm, radius_mm=radius_mm)
    return SpectroComparison(xy, est, measured, rmse(est, measured), delta_e2000(est, measured))


def plot_spectro_points(comparison: SpectroComparison, *, columns=5, title=None):
    """A grid of small panels, estimate (red) vs measurement (black) per point, like the paper's Fig. 8.

    Returns a ``matplotlib.figure.Figure`` (not shown; save it with ``fig.savefig``).
    """
    from matplotlib.figure import Figure

    n = len(comparison.xy_mm)
    columns = max(1, min(columns, n))
    rows = max(1, -(-n // columns))
    fig = Figure(figsize=(2.2 * columns, 1.8 * rows + 0.6), layout="constrained")
    axes = fig.subplots(rows, columns, sharex=True, sharey=True, squeeze=False)
    for i, ax in enumerate(axes.ravel()):
        if i >= n:
            ax.set_axis_off()
            continue
        ax.plot(WAVELENGTHS, comparison.measured[i], color="black", lw=1.2, label="measured")
        ax.plot(WAVELENGTHS, comparison.estimate[i], color="red", lw=1.2, label="estimated")
        ax.set_title(f"{i + 1}: RMSE {comparison.rmse[i]:.4f}, "
                     f"$\\Delta E_{{00}}$ {comparison.de2000[i]:.2f}", fontsize=7)
        ax.set_ylim(0, 1)
        ax.tick_params(labelsize=6)
    axes[0, 0].legend(fontsize=6, loc="upper left")
    fig.supxlabel("wavelength (nm)", fontsize=8)
    fig.supylabel("reflectance factor", fontsize=8)
    fig.suptitle(title or f"{n} spectro points: mean RMSE {comparison.mean_rmse:.4f}, "
                          f"mean $\\Delta E_{{00}}$ {comparison.mean_de2000:.2f}", fontsize=9)
    return fig


def reflectance_stage(scanset, archive, *, progress=None, method: str = DEFAULT_METHOD, noise=None,
                      min_shading: float = MIN_SHADING) -> None:
    """Stage ``reflectance``: ``reflectance`` (wavelength, y, x) and its sRGB preview ``rgb`` (y, x, rgb).

    The prior is the scan set's ``reflectance_prior`` when it has one, else ``priors.default_prior()``.
    """
    import xarray as xr
    import zarr

    from . import archive as archive_io
    from .blockstore import store_blocks
    from .observations import observations, stored
    from .priors import Prior

    check_method(method)
    obs = observations(archive)
    group = zarr.open_group(str(archive), mode="r", use_consolidated=False)
    normal = stored(group, "normal").rechunk({1: obs.aligned.chunks[3], 2: obs.aligned.chunks[4]})
    prior = (Prior(np.asarray(group["prior_reflectance"][...]), name="scan set reflectance_prior")
             if "prior_reflectance" in group else None)
    prior = as_prior(prior)
    if noise is None:
        noise = noise_variance_dask(obs.aligned, obs.valid, normal, obs.light, obs.incidence_deg,
                                    min_shading=min_shading)
    estimate = reflectance(obs.aligned, obs.valid, normal, obs.light, obs.H, incidence_deg=obs.incidence_deg,
                           method=method, prior=prior, noise=noise, min_shading=min_shading)
    template = xr.Dataset({"reflectance": (("wavelength", "y", "x"), estimate,
                                           reflectance_attrs(method, prior, noise))})
    archive_io.declare(archive, template, {"reflectance": estimate.chunksize})
    store_blocks(estimate, archive, "reflectance", progress=progress)

    preview = rgb_preview(stored(zarr.open_group(str(archive), mode="r", use_consolidated=False), "reflectance"))
    template = xr.Dataset(
        {"rgb": (("y", "x", "rgb_channel"), preview,
                 {"units": "1", "long_name": "sRGB preview under D65 (CIE 1931 2 degree), 8-bit"})},
        coords={"rgb_channel": ("rgb_channel", np.array(CHANNELS, dtype=object), {"long_name": "sRGB channel"})},
    )
    archive_io.declare(archive, template, {"rgb": preview.chunksize})
    store_blocks(preview, archive, "rgb", progress=progress)
