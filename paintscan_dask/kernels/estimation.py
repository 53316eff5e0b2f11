"""Spectral reflectance from band values: the estimators by name (``METHODS``) and their front door.

``estimate_reflectance`` solves ``rho = H s + n`` (Eq. 5) for s (61 samples, 400..700 nm) from a
6-band rho (or 3 bands where one lamp has no valid observation). Every estimator is a linear
minimum-mean-square-error (Wiener) estimate ``s = m + K H^T (H K H^T + N)^-1 (rho - H m)`` for
some prior moments (m, K) and a per-pixel diagonal noise covariance N:

- ``"wiener"``: the paper's Eq. 6, m = 0, K = C = E[s s^T] over the prior (``kernels.wiener``);
- ``"centred-wiener"``: m = E[s], K = Cov[s] (``kernels.wiener``);
- ``"adaptive-wiener"``: per pixel, K = a local second moment of the prior samples nearest the
  first (plain Wiener) estimate, blended with C (``kernels.adaptive_wiener``);
- ``"local-wiener"``: the same idea with precomputed cells of the prior, so that pixels share the
  work (``kernels.local_wiener``);
- each of them with ``"-bounded"``: the estimate projected onto [0, 1] (reflectance factors of
  non-fluorescent paints lie there; the projection can only reduce the error to a truth in [0, 1]).

The default, ``"local-wiener-bounded"``, is compiled (numba): with it ``shading.reflectance_kernel``
takes 5.2 CPU-us per pixel where its NumPy path (``local_wiener._local_rows``) took 13.0, measured
side by side on a loaded shared machine (``benchmarks/kernel_costs.py --clock cpu``). On the
held-out ColorChecker paints of the simulator (10 noise draws each) it gives mean RMSE / DE2000
0.0233 / 0.59 (ColorChecker), 0.0177 / 0.58 (KM mixtures of it) and 0.0238 / 0.60 (Ohta's
ColorChecker), where
adaptive-wiener gives 0.0232 / 0.61, 0.0178 / 0.59 and 0.0236 / 0.62, and the paper's
``"wiener"`` 0.0302 / 0.85, 0.0208 / 0.71 and 0.0329 / 0.91 (``benchmarks/reflectance_estimators.py
--noise-seeds 10``).

References
----------
Tominaga, S. et al., "Estimation of surface properties for art paintings using a six-band
scanner", Eq. 5-6.
Shen, H.-L., Xin, J. H. (2004), "Spectral characterization of a color scanner by adaptive
estimation", J. Opt. Soc. Am. A 21, 1125-1130 (adaptive, locally weighted training samples).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from paintscan_dask.errors import PaintscanError
from paintscan_dask.kernels.adaptive_wiener import adaptive_wiener
from paintscan_dask.kernels.local_wiener import local_wiener
from paintscan_dask.kernels.wiener import centred_wiener, wiener
from paintscan_dask.model.conventions import WAVELENGTHS
from paintscan_dask.model.priors import as_prior
from paintscan_dask.parameters import check_choice


def float_dtype(array):
    """The dtype of ``array`` if it is a floating one, else float64."""
    dtype = np.asarray(array).dtype
    return dtype if np.issubdtype(dtype, np.floating) else np.dtype(np.float64)


@dataclass(frozen=True)
class Method:
    """An estimator of ``METHODS``: its kernel on (P, B) rows and whether its estimate is projected onto [0, 1]."""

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
    """The registry entry of ``method``, or a ``ChoiceError`` (a PaintscanError) listing the valid names."""
    return METHODS[check_choice("reflectance method", method, METHODS)]


def check_noise(noise, bands: int) -> np.ndarray:
    """sigma^2 per band (bands,) from a scalar or a (bands,) array; refuses negative or NaN."""
    if noise is None:
        raise PaintscanError("noise: pass sigma^2 of Eq. 6 per band (e.g. shading.noise_variance(...)) "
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
        sigma^2 of Eq. 6 per band: the noise variance of one observation (``shading.noise_variance``),
        or of rho itself when ``count`` is None.
    count : array_like (L, ...) or (B, ...) or None
        Effective number of observations averaged in rho per lamp (``shading.combine_observations``);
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
    return out.astype(float_dtype(rho_arr), copy=False)
