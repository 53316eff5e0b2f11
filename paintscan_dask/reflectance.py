"""Spectral reflectance from the six bands: combining observations, noise, the stage.

Two layers, in this order in the file:

1. Pure NumPy kernels on one tile (no dask): ``combine_observations`` (shading-corrected mean of
   the valid observations of each band, REFERENCE section 2), ``noise_variance`` (sigma^2 of
   Eq. 6 from the spread of those observations), ``prior_dof_of`` and ``moderated_count`` (each
   pixel's noise moderated by its own spread) and ``reflectance_kernel`` (all of it, then
   ``wiener.estimate_reflectance``, the front door to the estimators of ``wiener.METHODS``).
2. The dask layer: ``reflectance`` and ``rgb_preview`` map the kernels over a cube chunked
   (direction, lamp, channel, ty, tx) with whole stacks per chunk; ``reflectance_stage`` is the
   pipeline's stage ``reflectance``.

The estimators (``rho = H s + n``, Eq. 5, solved for s) are in ``wiener``; the comparison of an
estimate with the spectro-radiometer readings (RMSE, DE2000, the paper's Fig. 8) in ``spectro``.

References
----------
Tominaga, S. et al., "Estimation of surface properties for art paintings using a six-band
scanner" (the seed paper), Eq. 2-6.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from paintscan_dask.model.conventions import CHANNELS, DEFAULT_INCIDENCE_DEG, WAVELENGTHS
from paintscan_dask.errors import PaintscanError
from paintscan_dask.model.priors import Prior, as_prior
from paintscan_dask.wiener import (DEFAULT_METHOD, _float_dtype, check_method, check_noise, check_response_matrix,
                     estimate_reflectance)

REFLECTANCE_DTYPE = np.float32
"""Dtype of the archive's ``reflectance``: float32 (see ``reflectance_encoding``)."""

MIN_SHADING = 0.2
"""Observations with ``(n . l) / cos(i)`` below this are not used (near-grazing, noise x 5)."""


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
    """Least-squares fit ``o_j = a_j rho`` per pixel, lamp and channel over the usable observations.

    Returns the observations (float64, zero where not usable), the usable mask, rho (L, 3, y, x)
    and ``den = sum_j a_j^2`` (L, y, x).
    """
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
    return obs, use, rho, den


def _bands(rho, aligned):
    """rho (L, 3, y, x) as lamp-major bands (L*3, y, x) in aligned's float dtype, at least float32
    (a float16 cube gives float32 bands; integer input float64)."""
    return rho.reshape(-1, *rho.shape[2:]).astype(np.promote_types(_float_dtype(aligned), np.float32))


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
        Band values, lamp-major (white R, G, B, blue R, G, B), dtype of ``aligned`` but at least
        float32 (float64 for integer input); NaN for a lamp without a usable observation.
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
    _, _, rho, den = _shading_fit(aligned, valid, normal, light, incidence_deg, min_shading)
    return _bands(rho, aligned), den.astype(np.float32)


def _residual_sums(obs, use, rho, den):
    """Per pixel: sum of squared residuals of the shading fit (L, 3, y, x) and their degrees of freedom
    (L, y, x), the number of usable observations minus one (0 or less: no spread to measure).

    ``sum_j (o_j - a_j rho)^2 = sum_j o_j^2 - rho^2 sum_j a_j^2`` at the least-squares rho, so no
    residual cube is built (``obs`` is zero where not usable).
    """
    sumsq = np.einsum("dlcyx,dlcyx->lcyx", obs, obs)
    with np.errstate(invalid="ignore"):
        ss = np.where(den[:, None] > 0, np.maximum(sumsq - np.nan_to_num(rho) ** 2 * den[:, None], 0.0), 0.0)
    return ss, use.sum(axis=0) - 1


def residual_variances(aligned, valid, normal=None, light=None, incidence_deg=DEFAULT_INCIDENCE_DEG, *,
                       min_shading=MIN_SHADING):
    """Per-pixel residual variances of the shading fit and their degrees of freedom (kernel).

    Returns
    -------
    s2 : ndarray (L*3, n)
        Unbiased residual variance ``sum_j (o_j - a_j rho)^2 / (k - 1)`` of each pixel with k >= 2
        usable observations; NaN-padded where the lamps have different numbers of such pixels.
    dof : ndarray (L*3, n)
        ``k - 1`` of each entry (NaN in the padding).
    """
    obs, use, rho, den = _shading_fit(aligned, valid, normal, light, incidence_deg, min_shading)
    ss, dof = _residual_sums(obs, use, rho, den)
    s2, dofs = [], []
    for lamp in range(dof.shape[0]):
        d = dof[lamp].ravel()
        keep = d >= 1
        for c in range(ss.shape[1]):
            s2.append(ss[lamp, c].ravel()[keep] / d[keep])
            dofs.append(d[keep].astype(np.float64))
    n = max(len(v) for v in s2)
    return tuple(np.stack([np.pad(v, (0, n - len(v)), constant_values=np.nan) for v in values])
                 for values in (s2, dofs))


def noise_variance_of(s2, dof) -> np.ndarray:
    """sigma^2 per band from ``residual_variances``: the median over pixels of each s^2 divided by
    the median of chi^2_dof / dof (so that the median estimates sigma^2 whatever mix of k the
    pixels have), robust against the few pixels with a highlight or a misregistered edge left."""
    from scipy.stats import chi2

    out = np.full(len(s2), np.nan)
    for b, (v, d) in enumerate(zip(s2, dof)):
        keep = np.isfinite(v) & np.isfinite(d)
        if keep.any():
            out[b] = np.median(v[keep] / (chi2.median(d[keep]) / d[keep]))
    return out


def prior_dof_of(s2, dof) -> np.ndarray:
    """d0 per band: how many observations' worth the painting's sigma^2 counts against a pixel's own spread.

    The per-pixel variances of a painting spread more than noise alone would make them: where
    the Lambertian model fails (a relief that changes within a pixel, a soft shadow edge) the
    observations disagree. Model each pixel's variance as drawn from a scaled inverse
    chi^2 with d0 degrees of freedom and fit d0 by moments on ``log s^2`` (Smyth 2004, section 6.2):
    with ``e = log s^2 - digamma(dof / 2) + log(dof / 2)``,
    ``var(e) - mean(trigamma(dof / 2)) = trigamma(d0 / 2)``. Large d0: the pixels are
    alike and sigma^2 fits all of them; small d0: they differ and each pixel's own spread
    should count (``moderated_count``). ``inf`` where the spread is no more than noise's.

    References
    ----------
    Smyth, G. K. (2004), "Linear models and empirical Bayes methods for assessing differential
    expression in microarray experiments", Stat. Appl. Genet. Mol. Biol. 3(1), doi:10.2202/1544-6115.1027.
    """
    from scipy.optimize import brentq
    from scipy.special import digamma, polygamma

    out = np.full(len(s2), np.nan)
    for b, (v, d) in enumerate(zip(s2, dof)):
        keep = np.isfinite(v) & np.isfinite(d) & (v > 0)
        if keep.sum() < 2:
            continue
        half = d[keep] / 2.0
        e = np.log(v[keep]) - digamma(half) + np.log(half)  # log s^2 with its chi^2 bias taken out
        excess = e.var() - polygamma(1, half).mean()
        out[b] = np.inf if excess <= 0 else brentq(lambda x: polygamma(1, x / 2) - excess, 1e-6, 1e8)
    return out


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
    return noise_variance_of(*residual_variances(aligned, valid, normal, light, incidence_deg,
                                                 min_shading=min_shading))


def moderated_count(count, ss, dof, noise, noise_dof) -> np.ndarray:
    """Effective count (L, ...) per lamp that gives each pixel the noise of its own observations.

    A pixel's variance in band c is moderated between the painting's sigma_c^2 and its own
    residuals, ``v_c = (d0 sigma_c^2 + ss_c) / (d0 + dof)``: the posterior mean of Smyth (2004),
    with ``d0`` from ``prior_dof_of``. The shading factor that a wrong normal or a soft shadow
    gets wrong multiplies all three bands of a lamp alike, so the lamp's count is scaled by one
    factor, the mean of ``sigma_c^2 / v_c`` over its bands. Pixels whose observations
    disagree then lean on the prior rather than pass their error on to the spectrum's ends,
    where six bands see little; pixels with one observation keep their count.

    Parameters
    ----------
    count : (L, ...) ``sum_j a_j^2`` per lamp (``combine_observations``).
    ss : (L, 3, ...) squared residuals of the shading fit; dof : (L, ...) their degrees of freedom.
    noise : (L*3,) sigma^2; noise_dof : (L*3,) d0 (``inf``: the count unchanged).
    """
    lamps = count.shape[0]
    sigma2 = np.asarray(noise, dtype=np.float64).reshape(lamps, 3, *([1] * (count.ndim - 1)))
    d0 = np.asarray(noise_dof, dtype=np.float64).reshape(sigma2.shape)
    dof = np.maximum(dof, 0)[:, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        variance = np.where(np.isinf(d0) | (dof == 0), sigma2, (d0 * sigma2 + ss) / (d0 + dof))
        ratio = np.where(variance > 0, sigma2 / variance, 1.0)
    return count * ratio.mean(axis=1)


# ----------------------------------------------------------------------------- tile kernel

def reflectance_kernel(aligned, valid, normal, light, H, *, incidence_deg=DEFAULT_INCIDENCE_DEG,
                       method=DEFAULT_METHOD, prior=None, noise, noise_dof=None, min_shading=MIN_SHADING,
                       metric_noise=None):
    """Kernel: observation stack tile -> reflectance tile (61, y, x) float32.

    ``noise`` is sigma^2 per band; with ``noise_dof`` (d0 per band, ``prior_dof_of``) each pixel's
    noise is moderated by its own residuals (``moderated_count``), without it every pixel has
    sigma^2. ``metric_noise``: see ``wiener.estimate_reflectance``.
    """
    obs, use, rho, count = _shading_fit(aligned, valid, normal, light, incidence_deg, min_shading)
    if noise_dof is not None:
        count = moderated_count(count, *_residual_sums(obs, use, rho, count), noise, noise_dof)
    rho = _bands(rho, aligned)
    # rho keeps its dtype (float32 from a float32 cube): the estimators compute in float64 (local-wiener
    # partly in float32) either way, and a float32 rho gets its float32 result without a float64 copy
    s = estimate_reflectance(rho, H, method=method, prior=prior, noise=noise, count=count, metric_noise=metric_noise)
    return s.astype(REFLECTANCE_DTYPE, copy=False)


# ----------------------------------------------------------------------------- dask layer

def reflectance_attrs(method: str, prior: Prior, noise, noise_dof) -> dict:
    """``units``, ``long_name`` and provenance attrs of the archive's ``reflectance`` variable."""
    return {
        "units": "1",
        "long_name": "spectral reflectance factor",
        "estimator": method,
        "prior": prior.name,
        "prior_samples": int(len(prior)),
        "noise_variance": [float(v) for v in np.atleast_1d(noise)],
        # d0 = inf (no moderation) as a string: JSON has no infinity
        "noise_dof": [float(v) if np.isfinite(v) else "inf"
                      for v in np.broadcast_to(np.asarray(noise_dof, dtype=np.float64), np.shape(np.atleast_1d(noise)))],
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


class NoiseModel(NamedTuple):
    """The noise of one observation, measured on a painting (``noise_model_dask``)."""

    variance: np.ndarray
    """sigma^2 per band (``noise_variance_of``)."""
    dof: np.ndarray
    """d0 per band (``prior_dof_of``): the weight of sigma^2 against a pixel's own spread."""


def noise_model_dask(aligned, valid, normal=None, light=None, incidence_deg=DEFAULT_INCIDENCE_DEG, *,
                     min_shading=MIN_SHADING, max_blocks=16) -> NoiseModel:
    """sigma^2 and d0 of a dask cube from up to ``max_blocks`` evenly spread spatial chunks (computes).

    Both from the residual variances of all pixels of the chosen chunks; a painting's noise
    statistics do not need every pixel, and this keeps the pass to a few chunks.
    """
    import dask

    aligned, valid, normal, ych, xch = _stack_inputs(aligned, valid, normal)
    light = np.asarray(light, dtype=np.float64)
    blocks = [(i, j) for i in range(len(ych)) for j in range(len(xch))]
    pick = np.unique(np.linspace(0, len(blocks) - 1, min(max_blocks, len(blocks))).round().astype(int))

    def part(a, v, n):
        return residual_variances(a, v[:, :, 0], n[0, 0], light, incidence_deg, min_shading=min_shading)

    tasks = []
    for b in pick:
        i, j = blocks[b]
        tasks.append(dask.delayed(part)(aligned.blocks[:, :, :, i, j], valid.blocks[:, :, :, i, j],
                                        normal.blocks[:, :, :, i, j]))
    parts = dask.compute(*tasks)
    s2, dof = (np.concatenate([p[k] for p in parts], axis=1) for k in range(2))
    model = NoiseModel(noise_variance_of(s2, dof), prior_dof_of(s2, dof))
    if not np.all(np.isfinite(model.variance)):
        raise PaintscanError("noise: some band has no pixel with two usable observations in the sampled "
                             "chunks; pass noise= (sigma^2 per band) explicitly")
    return model


def noise_or_measured(noise, noise_dof, aligned, valid, normal, light, incidence_deg, *, min_shading=MIN_SHADING):
    """``noise`` and ``noise_dof`` as given, those that are None measured (``noise_model_dask``)."""
    if noise is None or noise_dof is None:
        measured = noise_model_dask(aligned, valid, normal, light, incidence_deg, min_shading=min_shading)
        noise = measured.variance if noise is None else noise
        noise_dof = measured.dof if noise_dof is None else noise_dof
    return noise, noise_dof


def reflectance(aligned, valid, normal, light, H, *, incidence_deg=DEFAULT_INCIDENCE_DEG,
                method=DEFAULT_METHOD, prior=None, noise=None, noise_dof=None, min_shading=MIN_SHADING):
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
        See ``wiener.estimate_reflectance``.
    prior : Prior or array or None
        Prior reflectances; None: ``priors.default_prior()``.
    noise : float or array_like (L*3,) or None
        sigma^2 per band of one observation; None: measured now with ``noise_model_dask``
        (this computes a few chunks while the graph is built).
    noise_dof : float or array_like (L*3,) or None
        d0 of ``moderated_count`` (each pixel's noise moderated by its own residuals); None:
        measured with ``noise_model_dask``; ``inf``: every pixel gets sigma^2.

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
    noise, noise_dof = noise_or_measured(noise, noise_dof, aligned, valid[:, :, 0], normal[0, 0], light,
                                         incidence_deg, min_shading=min_shading)
    noise = check_noise(noise, l * c)
    try:
        noise_dof = np.broadcast_to(np.asarray(noise_dof, dtype=np.float64), (l * c,))
    except ValueError:
        raise PaintscanError(f"noise_dof must be a number or {l * c} numbers (inf: no moderation), "
                             f"got {noise_dof!r}") from None
    if np.any(np.isnan(noise_dof) | (noise_dof <= 0)):
        raise PaintscanError(f"noise_dof must be > 0 (inf: no moderation), got {noise_dof.tolist()}")
    prior = as_prior(prior)

    metric_noise = noise / d  # a pixel seen in every direction: one set of local-wiener cells for all tiles

    def kernel(a, v, n):
        return reflectance_kernel(a, v[:, :, 0], n[0, 0], light, H, incidence_deg=incidence_deg,
                                  method=method, prior=prior, noise=noise, noise_dof=noise_dof,
                                  min_shading=min_shading, metric_noise=metric_noise)

    da = _dask()
    from dask.base import tokenize

    name = "reflectance-" + tokenize(aligned, valid, normal, light, H, incidence_deg, method,
                                     prior.samples, noise, noise_dof, min_shading)
    return da.map_blocks(kernel, aligned, valid, normal, drop_axis=[0, 1], chunks=((WAVELENGTHS.size,), ych, xch),
                         dtype=REFLECTANCE_DTYPE, name=name, meta=np.empty((0, 0, 0), REFLECTANCE_DTYPE))


def rgb_preview(reflectance_array):
    """8-bit sRGB preview (y, x, 3) uint8 under D65, CIE 1931 2 degree, of a (61, y, x) array (lazy).

    uint8 because it is a preview for viewers (and NGFF/PNG export), not data: the spectra are in
    ``reflectance``. Uncovered (NaN) pixels are black; colours outside sRGB are clipped.
    """
    from paintscan_dask.model.colour import RGB_DTYPE, srgb_preview_kernel

    da = _dask()
    refl = da.asarray(reflectance_array)
    if refl.ndim != 3 or refl.shape[0] != WAVELENGTHS.size:
        raise PaintscanError(f"reflectance must be ({WAVELENGTHS.size}, y, x), got {refl.shape}")
    if len(refl.chunks[0]) != 1:
        refl = refl.rechunk({0: -1})
    return da.map_blocks(srgb_preview_kernel, refl, drop_axis=0, new_axis=2,
                         chunks=(refl.chunks[1], refl.chunks[2], (3,)), dtype=RGB_DTYPE,
                         meta=np.empty((0, 0, 0), RGB_DTYPE))
