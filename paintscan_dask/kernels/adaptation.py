"""The painting's own spectra in the estimate, and its uncertainty (kernels).

A prior of measured library spectra decides what six bands cannot see (the ends of the
spectrum, 400-450 and 650-700 nm) from the spectra it holds, and a painting whose paints it does
not hold gets the same error at every point there. The spectro points of the scan set are
measured spectra of this painting: ``mean_shift`` moves the prior's mean by their median residual
``b = median_j (m_j - s_j)`` (measured minus estimated, per wavelength). A Wiener estimate
``s = mu + K (rho - H mu)`` whose prior mean moves by ``b`` moves by ``(I - K H) b``, the part of
``b`` the bands do not determine (``null_space_projector``); an empirical-Bayes update of the prior
mean (Morris 1983). ``leave_one_out_shifts`` gives each point the shift of the other points, so a
point is scored by an estimate that did not use it.

``posterior_sd`` is the standard deviation per wavelength of the error of a Wiener estimate with
the prior's covariance and a pixel's own noise: the diagonal of ``S - S H^T (H S H^T + N)^-1 H S``
(Eq. 6's error covariance). ``coverage_scale`` calibrates it on the points' leave-one-out errors:
the factor that puts 68.3 % of them (the share a normal distribution has within +-1 sd) within
+-1 sd, whatever their distribution (a split-conformal quantile; Vovk et al. 2005).

References
----------
Morris, C. N. (1983), "Parametric empirical Bayes inference: theory and applications",
J. Am. Stat. Assoc. 78, 47-55.
Vovk, V., Gammerman, A., Shafer, G. (2005), "Algorithmic learning in a random world", Springer.
"""

from __future__ import annotations

import numba
import numpy as np

from paintscan_dask.errors import PaintscanError

MIN_ADAPT_POINTS = 3
"""Points needed to shift the prior: each point's leave-one-out shift is the median of at least two others."""
ONE_SD_SHARE = 0.6826894921370859
"""Share of a normal distribution within +-1 sd: the coverage ``coverage_scale`` calibrates to."""
_MISSING_BAND_VARIANCE = 1e12  # a band a pixel did not observe: its noise variance, so that it carries no weight
_SD_BLOCK = 16384  # pixels per batch of _posterior_sd_numpy (its temporaries: ~1 kB per pixel)


def null_space_projector(H, covariance, noise) -> np.ndarray:
    """``I - K H`` (61, 61) with the Wiener gain ``K = S H^T (H S H^T + diag(noise))^-1``.

    Applied to a change of the prior's mean it gives the change of the estimate: the part that the
    bands (B, 61) do not determine. ``noise`` (B,): the variance of a pixel's band values.
    """
    H = np.asarray(H, dtype=np.float64)
    S = np.asarray(covariance, dtype=np.float64)
    HS = H @ S
    gain = np.linalg.solve(HS @ H.T + np.diag(np.asarray(noise, dtype=np.float64)), HS).T
    return np.eye(S.shape[0]) - gain @ H


def mean_shift(residuals, projector) -> np.ndarray:
    """The estimate's shift (61,): ``projector @ b`` with b the median residual per wavelength.

    ``residuals`` (n, 61): measured minus estimated at n points; rows with NaN are left out. The
    median rather than the mean: a point on a paint's edge, or misplaced, does not move it.

    >>> r = np.vstack([np.full(61, 0.02), np.full(61, 0.03), np.full(61, 0.5)])
    >>> float(mean_shift(r, np.eye(61))[0])
    0.03
    """
    residuals = np.asarray(residuals, dtype=np.float64)
    good = residuals[np.isfinite(residuals).all(axis=1)]
    if len(good) < MIN_ADAPT_POINTS - 1:
        raise PaintscanError(f"the prior's shift needs at least {MIN_ADAPT_POINTS - 1} points with an estimate, "
                             f"got {len(good)}")
    return projector @ np.median(good, axis=0)


def leave_one_out_shifts(residuals, projector) -> np.ndarray:
    """Per point (n, 61): ``mean_shift`` of the other points' residuals (NaN rows: never used)."""
    residuals = np.asarray(residuals, dtype=np.float64)
    return np.array([mean_shift(np.delete(residuals, i, axis=0), projector) for i in range(len(residuals))])


def posterior_sd(H, covariance, noise_rows, wavelength_index=slice(None)) -> np.ndarray:
    """The error's standard deviation (P, k) of a Wiener estimate at the k wavelengths ``wavelength_index``.

    ``sqrt(diag(S - S H^T (H S H^T + N_p)^-1 H S))`` with S the prior's covariance (61, 61) and
    ``N_p = diag(noise_rows[p])`` (P, B) the variance of pixel p's band values; an infinite or NaN
    variance is a band the pixel did not observe. Rows with no observed band give the prior's sd.
    Compiled (numba, one Cholesky factorisation per pixel); ``_posterior_sd_numpy`` is its reference.
    """
    G, HSH, prior_var, noise_rows = _sd_inputs(H, covariance, noise_rows, wavelength_index)
    out = np.empty((len(noise_rows), len(prior_var)))
    _posterior_sd_rows(np.ascontiguousarray(G), HSH, prior_var, np.ascontiguousarray(noise_rows), out)
    return out


def _sd_inputs(H, covariance, noise_rows, wavelength_index):
    H = np.asarray(H, dtype=np.float64)
    S = np.asarray(covariance, dtype=np.float64)
    noise_rows = np.asarray(noise_rows, dtype=np.float64)
    noise_rows = np.where(np.isfinite(noise_rows), noise_rows, _MISSING_BAND_VARIANCE)
    return H @ S[:, wavelength_index], H @ S @ H.T, np.diag(S)[wavelength_index].copy(), noise_rows


def _posterior_sd_numpy(H, covariance, noise_rows, wavelength_index=slice(None)) -> np.ndarray:
    """``posterior_sd`` with NumPy's batched solve, in blocks of ``_SD_BLOCK`` pixels (the reference)."""
    G, HSH, prior_var, noise_rows = _sd_inputs(H, covariance, noise_rows, wavelength_index)
    out = np.empty((len(noise_rows), len(prior_var)))
    eye = np.eye(len(HSH))
    for start in range(0, len(noise_rows), _SD_BLOCK):
        n = noise_rows[start:start + _SD_BLOCK]
        X = np.linalg.solve(HSH[None] + n[:, :, None] * eye[None], np.broadcast_to(G, (len(n),) + G.shape))
        out[start:start + _SD_BLOCK] = prior_var - np.einsum("bk,pbk->pk", G, X)
    return np.sqrt(np.maximum(out, 0.0))


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _posterior_sd_rows(G, HSH, prior_var, noise_rows, out):
    """Per pixel: Cholesky ``L L^T = HSH + diag(noise)``, then ``Y = L^-1 G`` by forward substitution,
    all k columns at once (a loop that vectorises, with the reciprocals of L's diagonal), and
    ``out = sqrt(prior_var - sum_i Y_i^2)``."""
    b, k = G.shape
    L = np.empty((b, b))
    inverse = np.empty(b)
    Y = np.empty((b, k))
    reduction = np.empty(k)
    for p in range(noise_rows.shape[0]):
        for i in range(b):
            for j in range(i + 1):
                acc = HSH[i, j] + (noise_rows[p, i] if i == j else 0.0)
                for m in range(j):
                    acc -= L[i, m] * L[j, m]
                if i == j:
                    L[i, i] = np.sqrt(max(acc, 1e-300))
                    inverse[i] = 1.0 / L[i, i]
                else:
                    L[i, j] = acc * inverse[j]
        for c in range(k):
            reduction[c] = 0.0
        for i in range(b):
            for c in range(k):
                Y[i, c] = G[i, c]
            for m in range(i):
                l_im = L[i, m]
                for c in range(k):
                    Y[i, c] -= l_im * Y[m, c]
            for c in range(k):
                Y[i, c] *= inverse[i]
                reduction[c] += Y[i, c] * Y[i, c]
        for c in range(k):
            out[p, c] = np.sqrt(max(prior_var[c] - reduction[c], 0.0))


def coverage_scale(errors, sd) -> float:
    """The factor on ``sd`` that puts ``ONE_SD_SHARE`` of the held-out ``errors`` within +-1 sd.

    ``errors`` and ``sd`` (n, k): held-out errors and their predicted sd; NaN entries are left out.
    The ``ONE_SD_SHARE`` quantile of ``|errors| / sd``.

    >>> rng = np.random.default_rng(0)
    >>> round(coverage_scale(rng.normal(0, 2.0, (4000, 1)), np.ones((4000, 1))), 1)
    2.0
    """
    z = np.abs(np.asarray(errors, dtype=np.float64)) / np.asarray(sd, dtype=np.float64)
    z = z[np.isfinite(z)]
    if not len(z):
        raise PaintscanError("coverage_scale: no finite error with a positive sd")
    return float(np.quantile(z, ONE_SD_SHARE))
