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
- ``"adaptive-wiener"``: per pixel, K = a local second moment, the prior samples near the first
  estimate weighted by a Gaussian in the metric of that estimate, blended with the global C;
- each of them with ``"-bounded"``: the estimate projected onto [0, 1] (reflectance factors of
  non-fluorescent paints lie there; the projection can only reduce the error to a truth in [0, 1]).

The default, ``"adaptive-wiener-bounded"``, and its constants (80 neighbours, blend 0.7, KM
mixtures at c = 0.5 in the default prior) were chosen on development splits of the default
prior's own sets only (CIE 2017 vs NIST CQS + CIE 1995); on the held-out ColorChecker paints of the
simulator it gives mean RMSE ~0.024 and mean DE2000 ~0.65 where the paper's ``"wiener"`` gives
~0.030 and ~0.85 (``benchmarks/reflectance_estimators.py``). It costs ~40 us per pixel against
~1.5 us for the linear estimators (a k-d tree query and a 6 x 6 solve per pixel).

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

_BLOCK = 4096  # pixels per batch in the per-pixel kernels (bounds temporary memory)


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


def _adaptive_index(prior: Prior, H, observed, noise_level):
    """Cached per (H, band pattern): metric of the first estimate and a KD tree of the prior in it."""
    from scipy.spatial import cKDTree

    # the metric depends only weakly on the noise: quantise it (factors of sqrt 2) so that tiles share it
    level = np.exp2(np.round(2 * np.log2(np.maximum(noise_level[observed], 1e-30))) / 2)
    key = ("adaptive", H.tobytes(), observed.tobytes(), level.tobytes())
    cache = prior._cache  # shared by the threads of a dask worker: a race only computes it twice
    entry = cache.get(key)
    if entry is None:
        Hb = H[observed]
        C = prior.correlation
        HC = Hb @ C
        G = np.linalg.solve(HC @ Hb.T + np.diag(level), HC).T  # (61, b): first estimate
        # distance between first estimates: ||G (rho - Hs)||, a Euclidean one after z = rho @ L
        L = np.linalg.cholesky(G.T @ G + 1e-12 * np.trace(G.T @ G) * np.eye(len(Hb)))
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
    finite = np.isfinite(rho)
    patterns, inverse = np.unique(finite, axis=0, return_inverse=True)
    inverse = inverse.ravel()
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
}
"""Estimators by name (``estimate_reflectance(method=...)``)."""

DEFAULT_METHOD = "adaptive-wiener-bounded"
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


def estimate_reflectance(rho, H, *, method=DEFAULT_METHOD, prior=None, noise, count=None):
    """Spectral reflectance (61, ...) from band values (B, ...) (kernel, front door).

    Parameters
    ----------
    rho : array_like (B, ...)
        Band values in the units of ``H s`` (rho of Eq. 5), band axis first, lamp-major.
        NaN bands are missing: a pixel with one lamp's bands NaN is estimated from the other
        lamp's bands alone (the sub-matrix of H); all NaN gives NaN.
    H : array_like (B, 61)
        Response matrix (Eq. 5, ``instrument.response_matrix``).
    method : {"adaptive-wiener-bounded", "wiener", "wiener-bounded", "centred-wiener",
              "centred-wiener-bounded", "adaptive-wiener"}
        Estimator (``METHODS``); "wiener" is the paper's Eq. 6.
    prior : Prior or array_like (n, 61) or None
        Prior reflectances (C = E[s s^T]); None: ``priors.default_prior()``.
    noise : float or array_like (B,)
        sigma^2 of Eq. 6 per band: the noise variance of one observation (``noise_variance``),
        or of rho itself when ``count`` is None.
    count : array_like (L, ...) or (B, ...) or None
        Effective number of observations averaged in rho per lamp (``combine_observations``);
        the noise covariance of a pixel is ``diag(sigma^2 / count)``.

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
    s = entry.kernel(flat, H, prior, noise_p)
    if entry.bounded:
        s = np.clip(s, 0.0, 1.0)
    out = np.moveaxis(s, -1, 0).reshape(H.shape[1], *spatial)
    return out.astype(_float_dtype(rho_arr))


def reflectance_kernel(aligned, valid, normal, light, H, *, incidence_deg=DEFAULT_INCIDENCE_DEG,
                       method=DEFAULT_METHOD, prior=None, noise, min_shading=MIN_SHADING):
    """Kernel: observation stack tile -> reflectance tile (61, y, x) float32."""
    rho, count = combine_observations(aligned, valid, normal, light, incidence_deg, min_shading=min_shading)
    s = estimate_reflectance(rho.astype(np.float64), H, method=method, prior=prior, noise=noise, count=count)
    return s.astype(REFLECTANCE_DTYPE)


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

    def kernel(a, v, n):
        return reflectance_kernel(a, v[:, :, 0], n[0, 0], light, H, incidence_deg=incidence_deg,
                                  method=method, prior=prior, noise=noise, min_shading=min_shading)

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
