"""Combining a pixel's observations into its six band values: the shading fit, its residuals, the noise.

A Lambertian surface with unit normal n, seen by direction j under lamp k, reads
``o_jk = a_jk rho`` with ``a_jk = (n . l_jk) / cos(i_k)``; ``combine_observations`` solves this for
rho by least squares over the valid observations (docs/method.md, "reflectance"). The spread of
the observations around that fit gives sigma^2 of Eq. 6 (``noise_variance``), the weight d0 of
sigma^2 against a pixel's own spread (``prior_dof_of``) and each pixel's moderated count
(``moderated_count``). ``reflectance_kernel`` does all of it on one tile, then
``estimation.estimate_reflectance``.

References
----------
Tominaga, S. et al., "Estimation of surface properties for art paintings using a six-band
scanner", Eq. 2-6.
"""

from __future__ import annotations

import numba
import numpy as np

from paintscan_dask.errors import PaintscanError
from paintscan_dask.kernels.adaptation import posterior_sd
from paintscan_dask.kernels.estimation import DEFAULT_METHOD, check_method, estimate_reflectance, float_dtype
from paintscan_dask.model.conventions import CHANNELS, DEFAULT_INCIDENCE_DEG

REFLECTANCE_DTYPE = np.float32
"""Dtype of the archive's ``reflectance``: float32, no scale factor.

float32 rather than uint16 with ``scale_factor = 1/65535``: uncovered pixels are NaN, which a
uint16 code range of exactly [0, 1] leaves no ``_FillValue`` for; the unbounded estimators
(e.g. the paper's "wiener") give values below 0 and above 1 that are archived as estimated; and
outside readers get the numbers without CF decoding. The cost is twice the bytes before
compression, for a precision (1e-7) far below the noise (~1e-3).
"""

MIN_SHADING = 0.2
"""Observations with ``(n . l) / cos(i)`` below this are not used (near-grazing, noise x 5)."""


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
    return rho.reshape(-1, *rho.shape[2:]).astype(np.promote_types(float_dtype(aligned), np.float32))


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
            out[b] = np.median(v[keep] / (_per_value(chi2.median, d[keep]) / d[keep]))
    return out


def _per_value(function, values):
    """``function(values)`` evaluated once per distinct value: the degrees of freedom take a few integer
    values over 10^5 pixels, and scipy's chi^2 median and polygamma took 1.9 s on them at 2048 px."""
    distinct, index = np.unique(values, return_inverse=True)
    return function(distinct)[index.reshape(values.shape)]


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
        e = np.log(v[keep]) - _per_value(digamma, half) + np.log(half)  # log s^2 with its chi^2 bias taken out
        excess = e.var() - _per_value(lambda x: polygamma(1, x), half).mean()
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
                       metric_noise=None, shift=None):
    """Kernel: observation stack tile -> reflectance tile (61, y, x) float32.

    ``noise`` is sigma^2 per band; with ``noise_dof`` (d0 per band, ``prior_dof_of``) each pixel's
    noise is moderated by its own residuals (``moderated_count``), without it every pixel has
    sigma^2. ``metric_noise``: see ``estimation.estimate_reflectance``. ``shift`` (61,): added to
    every estimate (``adaptation.mean_shift``), then projected onto [0, 1] again for a bounded method.
    """
    rho, count = _combined_moderated(aligned, valid, normal, light, incidence_deg, noise=noise, noise_dof=noise_dof,
                                    min_shading=min_shading)
    return _estimate(rho, count, H, method=method, prior=prior, noise=noise, metric_noise=metric_noise, shift=shift)


def reflectance_sd_kernel(aligned, valid, normal, light, H, *, covariance, scale=1.0, wavelength_index=slice(None),
                          incidence_deg=DEFAULT_INCIDENCE_DEG, noise, noise_dof=None, min_shading=MIN_SHADING):
    """Kernel: observation stack tile -> the sd of its reflectance error (k, y, x) float32.

    ``scale`` times ``adaptation.posterior_sd`` with the prior ``covariance`` and each pixel's noise
    ``sigma^2 / count`` per band (``count`` as ``reflectance_kernel`` has it), at the wavelengths
    ``wavelength_index``; NaN where the pixel has no band value.
    """
    rho, count = _combined_moderated(aligned, valid, normal, light, incidence_deg, noise=noise, noise_dof=noise_dof,
                                    min_shading=min_shading)
    return _error_sd(rho, count, H, noise, covariance, scale, wavelength_index)


def reflectance_and_sd_kernel(aligned, valid, normal, light, H, *, covariance, scale=1.0,
                              wavelength_index=slice(None), incidence_deg=DEFAULT_INCIDENCE_DEG, method=DEFAULT_METHOD,
                              prior=None, noise, noise_dof=None, min_shading=MIN_SHADING, metric_noise=None,
                              shift=None):
    """``reflectance_kernel`` and ``reflectance_sd_kernel`` of one tile from one shading fit."""
    rho, count = _combined_moderated(aligned, valid, normal, light, incidence_deg, noise=noise, noise_dof=noise_dof,
                                    min_shading=min_shading)
    return (_estimate(rho, count, H, method=method, prior=prior, noise=noise, metric_noise=metric_noise, shift=shift),
            _error_sd(rho, count, H, noise, covariance, scale, wavelength_index))


def _estimate(rho, count, H, *, method, prior, noise, metric_noise, shift):
    # rho keeps its dtype (float32 from a float32 cube): the estimators compute in float64 (local-wiener
    # partly in float32) either way, and a float32 rho gets its float32 result without a float64 copy
    s = estimate_reflectance(rho, H, method=method, prior=prior, noise=noise, count=count, metric_noise=metric_noise)
    if shift is not None:
        s = s + np.asarray(shift, dtype=s.dtype).reshape((-1,) + (1,) * (s.ndim - 1))
        if check_method(method).bounded:
            np.clip(s, 0.0, 1.0, out=s)
    return s.astype(REFLECTANCE_DTYPE, copy=False)


def _error_sd(rho, count, H, noise, covariance, scale, wavelength_index):
    bands, y, x = rho.shape
    per_band = np.repeat(count.reshape(count.shape[0], -1), bands // count.shape[0], axis=0)
    with np.errstate(divide="ignore"):
        variance = np.where(per_band > 0, np.asarray(noise, dtype=np.float64).reshape(-1, 1) / per_band, np.inf)
    variance = np.where(np.isfinite(rho.reshape(bands, -1)), variance, np.inf).T
    sd = scale * posterior_sd(H, covariance, variance, wavelength_index)
    sd[~np.isfinite(variance).any(axis=1)] = np.nan
    return sd.T.reshape(-1, y, x).astype(np.float32)


def _combined_moderated(aligned, valid, normal, light, incidence_deg=DEFAULT_INCIDENCE_DEG, *, noise, noise_dof=None,
                       min_shading=MIN_SHADING):
    """The band values and counts that ``reflectance_kernel`` estimates from, in one compiled pass (kernel).

    ``combine_observations``'s rho (L*3, y, x) and, with ``noise_dof``, ``moderated_count`` of its
    count from the residuals of the same fit (float64, (L, y, x)); without it the count itself.
    Equal to the NumPy functions up to the rounding of their sums (the fit's sums run in another
    order), measured by ``tests/test_reflectance.py``.
    """
    aligned, valid = _check_stack(aligned, valid, normal, light)
    out_dtype = np.promote_types(float_dtype(aligned), np.float32)
    cube = aligned.astype(np.promote_types(aligned.dtype, np.float32) if aligned.dtype.kind == "f" else np.float64,
                          copy=False)
    d, lamps, _, y, x = cube.shape
    light = np.ascontiguousarray(light, dtype=np.float64)
    cos_i = np.cos(np.deg2rad(np.broadcast_to(np.asarray(incidence_deg, dtype=np.float64), (lamps,))))
    if normal is None:
        normal = np.zeros((3, y, x))
        normal[2] = 1.0
    sigma2 = np.broadcast_to(np.asarray(noise, dtype=np.float64), (lamps * 3,)).reshape(lamps, 3)
    moderate = noise_dof is not None
    d0 = (np.broadcast_to(np.asarray(noise_dof, dtype=np.float64), (lamps * 3,)).reshape(lamps, 3) if moderate
          else np.full((lamps, 3), np.inf))
    rho = np.empty((lamps * 3, y, x), out_dtype)
    count = np.empty((lamps, y, x))
    _combine_kernel(np.ascontiguousarray(cube), np.ascontiguousarray(valid), np.asarray(normal, dtype=np.float64),
                    light, cos_i, float(min_shading), np.ascontiguousarray(sigma2), np.ascontiguousarray(d0),
                    moderate, rho, count)
    return rho, count


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _combine_kernel(cube, valid, normal, light, cos_i, min_shading, sigma2, d0, moderate, rho, count):
    """``_shading_fit``, ``_residual_sums`` and ``moderated_count`` per image row (compiled), into rho and count."""
    n_dir, lamps, _, rows, cols = cube.shape
    num = np.empty((3, cols))
    sumsq = np.empty((3, cols))
    den = np.empty(cols)
    used = np.empty(cols)
    for yy in range(rows):
        for lamp in range(lamps):
            num[:] = 0.0
            sumsq[:] = 0.0
            den[:] = 0.0
            used[:] = 0.0
            for j in range(n_dir):
                l0, l1, l2 = light[j, lamp, 0], light[j, lamp, 1], light[j, lamp, 2]
                for xx in range(cols):
                    a = (l0 * normal[0, yy, xx] + l1 * normal[1, yy, xx] + l2 * normal[2, yy, xx]) / cos_i[lamp]
                    o0 = np.float64(cube[j, lamp, 0, yy, xx])
                    o1 = np.float64(cube[j, lamp, 1, yy, xx])
                    o2 = np.float64(cube[j, lamp, 2, yy, xx])
                    if (valid[j, lamp, yy, xx] and a >= min_shading and np.isfinite(o0) and np.isfinite(o1)
                            and np.isfinite(o2)):
                        num[0, xx] += a * o0
                        num[1, xx] += a * o1
                        num[2, xx] += a * o2
                        sumsq[0, xx] += o0 * o0
                        sumsq[1, xx] += o1 * o1
                        sumsq[2, xx] += o2 * o2
                        den[xx] += a * a
                        used[xx] += 1.0
            for xx in range(cols):
                dd = den[xx]
                dof = max(used[xx] - 1.0, 0.0)
                ratio = 0.0
                for ch in range(3):
                    if dd > 0:
                        value = num[ch, xx] / dd
                        ss = max(sumsq[ch, xx] - value * value * dd, 0.0)
                    else:
                        value = np.nan
                        ss = 0.0
                    rho[lamp * 3 + ch, yy, xx] = value
                    s2, prior_dof = sigma2[lamp, ch], d0[lamp, ch]
                    if np.isinf(prior_dof) or dof == 0:
                        variance = s2
                    else:
                        variance = (prior_dof * s2 + ss) / (prior_dof + dof)
                    ratio += s2 / variance if variance > 0 else 1.0
                count[lamp, yy, xx] = dd * ratio / 3.0 if moderate else dd
