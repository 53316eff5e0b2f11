"""The Wiener estimate of Eq. 6 and the linear algebra that the other estimators share (kernels on (P, B) rows).

A linear minimum-mean-square-error estimate of s from ``rho = H s + n`` (Eq. 5) with prior
moments (m, K) and a per-pixel diagonal noise covariance N is
``s = m + K H^T (H K H^T + N)^-1 (rho - H m)``; ``wiener`` is the paper's Eq. 6 (m = 0,
K = C = E[s s^T] over the prior), ``centred_wiener`` takes the prior's mean and covariance.
Bands that are NaN in a pixel drop out of its estimate exactly (the sub-matrix of H).

References
----------
Tominaga, S. et al., "Estimation of surface properties for art paintings using a six-band
scanner", Eq. 5-6.
"""

from __future__ import annotations

import numpy as np

from paintscan_dask.model.priors import Prior


def _solve_and_apply(rho, HK, A, noise, mean_h, mean):
    """``s = mean + x @ HK`` with ``(A + diag(noise)) x = rho - mean_h``, per pixel; NaN bands dropped.

    rho (P, B); HK (B, 61) or (P, B, 61); A (B, B) or (P, B, B); noise (P, B); mean_h (B,) or
    (P, B); mean (61,) or (P, 61).
    """
    x = solve_with_noise(rho - mean_h, A, noise)
    if HK.ndim == 2:
        s = x @ HK
    else:
        s = np.einsum("pb,pbl->pl", x, HK)
    s = s + mean
    s[np.all(~np.isfinite(rho), axis=1)] = np.nan
    return s


def solve_with_noise(r, A, noise):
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


def band_patterns(finite):
    """Distinct rows of the bool array ``finite`` (P, B) and the pattern index of each row."""
    codes = finite.astype(np.int64) @ (np.int64(1) << np.arange(finite.shape[1], dtype=np.int64))
    _, first, inverse = np.unique(codes, return_index=True, return_inverse=True)
    return finite[first], inverse.ravel()


def quantised_level(noise_level):
    """The noise level of the metric, rounded to factors of sqrt 2 (the metric depends on it weakly),
    so that the tiles of a painting share their cached indexes."""
    return np.exp2(np.round(2 * np.log2(np.maximum(noise_level, 1e-30))) / 2)


def first_estimate_metric(prior: Prior, Hb, level):
    """L (b, b) with ``||(rho - rho') @ L|| = ||G (rho - rho')||``, G the plain Wiener estimator at ``level``."""
    HC = Hb @ prior.correlation
    G = np.linalg.solve(HC @ Hb.T + np.diag(level), HC).T  # (61, b): first estimate
    return np.linalg.cholesky(G.T @ G + 1e-12 * np.trace(G.T @ G) * np.eye(len(Hb)))
