"""``adaptive-wiener``: the Wiener estimate with a per-pixel local prior around the first estimate (kernel).

Per pixel, the ``ADAPTIVE_NEIGHBOURS`` prior samples nearest its plain Wiener estimate (found
by a k-d tree query, ~20-40 us per pixel) get Gaussian weights, and the pixel's prior second
moment is ``ADAPTIVE_BLEND`` of their weighted moment plus the rest of the global C.

References
----------
Shen, H.-L., Xin, J. H. (2004), "Spectral characterization of a color scanner by adaptive
estimation", J. Opt. Soc. Am. A 21, 1125-1130 (adaptive, locally weighted training samples).
"""

from __future__ import annotations

import numpy as np

from paintscan_dask.kernels.wiener import band_patterns, first_estimate_metric, quantised_level, solve_with_noise
from paintscan_dask.model.priors import Prior

ADAPTIVE_NEIGHBOURS = 80
"""Prior samples in each pixel's local prior (``adaptive-wiener``)."""
ADAPTIVE_BLEND = 0.7
"""Weight of the local second moment against the global C (``adaptive-wiener``)."""

_BLOCK = 4096  # pixels per batch in the per-pixel kernels (bounds temporary memory)


def _adaptive_index(prior: Prior, H, observed, noise_level):
    """Cached per (H, band pattern): metric of the first estimate and a KD tree of the prior in it."""
    from scipy.spatial import cKDTree

    level = quantised_level(noise_level[observed])
    key = ("adaptive", H.tobytes(), observed.tobytes(), level.tobytes())
    cache = prior._cache  # shared by the threads of a dask worker: a race only computes it twice
    entry = cache.get(key)
    if entry is None:
        # distance between first estimates: ||G (rho - Hs)||, a Euclidean one after z = rho @ L
        L = first_estimate_metric(prior, H[observed], level)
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
    patterns, inverse = band_patterns(np.isfinite(rho))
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
    x = solve_with_noise(rr, A, noise)
    a = w * np.matmul(hs_k, x[:, :, None])[:, :, 0]
    weights = csr_matrix((a.ravel(), idx.ravel(), np.arange(0, n_pix * k + 1, k)), shape=(n_pix, len(samples)))
    return weights @ samples + (1 - blend) * (x @ HC_global)
