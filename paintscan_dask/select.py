"""Data selection: which observations (direction, lamp) of each pixel photometric stereo may use.

Every method drops uncovered (NaN) and saturated observations; then it drops shadows and
highlights by one of the tests of ``METHODS``:

``"ratio"``
    The paper's Eq. 4, ``|rgb_1| / |rgb_2| >= T``, between the two lamps of one direction.
    The ratio is divided by its per-pixel median over directions (the paint's own ratio of
    the two lamps), and the lamp that departs more from its own median over directions is
    the one dropped. It cannot see a shadow or highlight that both lamps share, so it finds
    nothing when both lamps light from the same side (REFERENCE section 2).
``"lambertian"``
    Per pixel and lamp, a robust Lambertian fit ``I_j = m . l_j`` over the directions
    (``I`` = sum of the lamp's three channels, ``l_j`` the registered light vectors):
    observations darker than ``dark`` times the pixel's median are shadows; then, one at a
    time, the observation with the largest relative residual is dropped while it exceeds
    ``threshold`` noise sigmas and more than ``min_kept`` remain. Works for any lamp geometry.

References
----------
Tominaga, S. et al., "Estimation of surface properties for art paintings using a six-band
scanner" (the seed paper), Eq. 4 and Eq. 9.
"""

from __future__ import annotations

import inspect

import dask.array as da
import numpy as np
import xarray as xr
import zarr

from . import archive as archive_io
from .blockstore import store_blocks
from .observations import is_stored
from .errors import PaintscanError


# ---- kernels ---------------------------------------------------------------------------
def usable(aligned, saturated=None):
    """(D, L, ...) bool: covered (no NaN channel) and not saturated."""
    ok = np.all(np.isfinite(aligned), axis=2)
    return ok if saturated is None else ok & ~np.asarray(saturated, bool)


def quantile_over_directions(values, valid, q):
    """The ``q`` quantile (nearest rank) of ``values`` (D, ...) over axis 0 where ``valid``; NaN if none.

    Much faster than ``np.nanpercentile`` along a short axis.
    """
    ordered = np.sort(np.where(valid, values, np.inf), axis=0)
    count = valid.sum(axis=0)
    rank = np.clip(np.rint(q * (count - 1)).astype(int), 0, None)
    out = np.take_along_axis(ordered, rank[None], axis=0)[0]
    return np.where(count > 0, out, np.nan)


def ratio_select(aligned, light, saturated=None, *, threshold=1.3):
    """Eq. 4 between two lamps; see the module docstring.

    Parameters
    ----------
    aligned : (D, 2, 3, ...) float
        White-normalised values (``aligned``).
    light : (D, 2, 3)
        Unused (the test needs no geometry); kept for one signature.
    threshold : float
        T of Eq. 4 (> 1), on the ratio divided by its median over directions.

    Returns
    -------
    (D, 2, ...) bool
    """
    if aligned.shape[1] != 2:
        raise PaintscanError(f"method 'ratio' compares two lamps; the archive has {aligned.shape[1]}")
    if not threshold > 1:
        raise PaintscanError(f"threshold {threshold}: T of Eq. 4 must exceed 1")
    valid = usable(aligned, saturated)
    with np.errstate(divide="ignore", invalid="ignore"):
        norm = np.sqrt(np.sum(np.asarray(aligned, np.float64) ** 2, axis=2))  # (D, 2, ...)
        both = valid.all(axis=1)
        norm = np.where(both[:, None], norm, np.nan)
        log_norm = np.log(np.maximum(np.nan_to_num(norm), 1e-12))
        level = log_norm - quantile_over_directions(log_norm, both[:, None], 0.5)
        q = level[:, 0] - level[:, 1]  # log of the normalised ratio
        q = q - quantile_over_directions(q, both, 0.5)
    flagged = np.abs(q) >= np.log(threshold)
    # q > 0: lamp 1 too bright (highlight) or lamp 2 too dark (shadow); the larger departure loses
    drop_first = flagged & (np.abs(level[:, 0]) >= np.abs(level[:, 1]))
    valid[:, 0] &= ~drop_first
    valid[:, 1] &= ~(flagged & ~drop_first)
    return valid


def lambertian_residuals(intensity, light, valid):
    """Weighted least-squares ``m`` of ``I_j = m . l_j`` per pixel and the predictions.

    ``intensity``, ``valid`` (D, P); ``light`` (D, 3). Returns ``m`` (P, 3), ``pred`` (D, P).
    """
    w = valid.astype(np.float64)
    normal = np.einsum("dp,di,dj->pij", w, light, light) + 1e-9 * np.eye(3)
    rhs = np.einsum("dp,dp,di->pi", w, np.where(valid, intensity, 0.0), light)
    m = np.linalg.solve(normal, rhs[..., None])[..., 0]
    return m, light @ m.T


def lambertian_select(aligned, light, saturated=None, *, threshold=5.0, noise=0.05, dark=0.25, halo=1.0,
                      min_kept=4, max_drop=5):
    """Robust per-pixel Lambertian test; see the module docstring.

    Parameters
    ----------
    aligned : (D, L, 3, ...) float
    light : (D, L, 3)
        Unit light vectors in the painting frame (registered rotation).
    threshold : float
        Drop an observation whose relative residual ``(I - m.l) / max(m.l, 0.3 mean I)``
        exceeds ``threshold * noise`` (in units of the measured noise).
    noise : float
        Relative sigma of a clean observation about the Lambertian fit (``estimate_noise``).
    dark : float
        Observations below ``dark`` times the pixel's upper-quartile intensity (over
        directions) are shadows.
    halo : float
        Highlight halo, in units of ``noise``: an observation next to (3 x 3, same
        direction and lamp) a saturated or too-bright observation is dropped when its own
        residual exceeds ``halo * noise``. Needs 2-D blocks (..., y, x); ``None`` turns it off.
    min_kept : int
        Never keep fewer (3 unknowns of Eq. 9, plus one to check them).
    max_drop : int
        At most this many residual drops per pixel and lamp.

    Returns
    -------
    (D, L, ...) bool
    """
    aligned = np.asarray(aligned)
    valid = usable(aligned, saturated)
    d, n_lamp = valid.shape[:2]
    spatial = valid.shape[2:]
    intensity = np.nansum(np.asarray(aligned, np.float64), axis=2).reshape(d, n_lamp, -1)
    valid = valid.reshape(d, n_lamp, -1)
    bright = np.zeros(valid.shape, bool)
    rel = np.zeros(valid.shape)
    for k in range(n_lamp):
        i_k, v_k, l_k = intensity[:, k], valid[:, k], np.asarray(light, np.float64)[:, k]
        level = quantile_over_directions(i_k, v_k, 0.75)
        v_k &= ~(i_k < dark * level)
        for _ in range(max_drop + 1):
            rel[:, k] = _relative_residual(i_k, l_k, v_k)
            score = np.where(v_k, np.abs(rel[:, k]), -np.inf)
            worst = np.argmax(score, axis=0)
            columns = np.arange(score.shape[1])
            drop = (score[worst, columns] > threshold * noise) & (v_k.sum(axis=0) > min_kept)
            if not drop.any():
                break
            bright[worst[drop], k, columns[drop]] |= rel[worst[drop], k, columns[drop]] > 0
            v_k[worst[drop], np.nonzero(drop)[0]] = False
        valid[:, k] = v_k
    valid = valid.reshape(d, n_lamp, *spatial)
    if halo is not None and len(spatial) == 2:
        seeds = bright.reshape(valid.shape)
        if saturated is not None:
            seeds |= np.asarray(saturated, bool)
        near = _dilate(seeds)
        valid &= ~(near & (rel.reshape(valid.shape) > halo * noise))
    return valid


def _relative_residual(intensity, light, valid):
    _, pred = lambertian_residuals(intensity, light, valid)
    mean = np.sum(np.where(valid, intensity, 0), axis=0) / np.maximum(valid.sum(axis=0), 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.nan_to_num((intensity - pred) / np.maximum(pred, 0.3 * mean))


def _dilate(mask):
    """3 x 3 binary dilation over the last two axes."""
    padded = np.pad(mask, [(0, 0)] * (mask.ndim - 2) + [(1, 1), (1, 1)])
    out = np.zeros_like(mask)
    rows, cols = mask.shape[-2:]
    for dr in range(3):
        for dc in range(3):
            out |= padded[..., dr:dr + rows, dc:dc + cols]
    return out


def estimate_noise(aligned, light, saturated=None, *, dark=0.25, iterations=10):
    """Relative sigma of clean observations about the Lambertian fit, from a sample block.

    Shadows go by the ``dark`` test. A first fit always sets the worst observation of each
    pixel aside (a trimmed start, so that one highlight per pixel cannot inflate the scale);
    then a 3-sigma rejection is iterated to convergence. The sigma is the MAD of the kept
    relative residuals at pixels whose fit keeps at least 5 observations (over-determined by 2).
    """
    valid = lambertian_select(aligned, light, saturated, threshold=0.0, noise=1.0, dark=dark, halo=None,
                              max_drop=1)
    sigma = _residual_mad(aligned, light, valid)
    for _ in range(iterations):
        valid = lambertian_select(aligned, light, saturated, threshold=3.0, noise=sigma, dark=dark, halo=None)
        new = _residual_mad(aligned, light, valid)
        if abs(new - sigma) < 0.02 * sigma:
            return new
        sigma = new
    return sigma


def _residual_mad(aligned, light, valid):
    d, n_lamp = valid.shape[:2]
    intensity = np.nansum(np.asarray(aligned, np.float64), axis=2).reshape(d, n_lamp, -1)
    valid = valid.reshape(d, n_lamp, -1)
    rel = []
    for k in range(n_lamp):
        over = valid[:, k].sum(axis=0) >= 5
        r = _relative_residual(intensity[:, k], np.asarray(light, float)[:, k], valid[:, k])
        rel.append(r[:, over][valid[:, k][:, over]])
    rel = np.concatenate(rel)
    return float(1.4826 * np.median(np.abs(rel))) if rel.size else 0.05


METHODS = {"ratio": ratio_select, "lambertian": lambertian_select}
"""Selection methods by name."""
DEFAULT_METHOD = "lambertian"
HALO_PX = 1
"""Neighbours a chunk reads from each side (the 3 x 3 highlight halo)."""


def select_observations(aligned, light, saturated=None, *, method=DEFAULT_METHOD, **params):
    """Data selection on one block: ``valid`` (D, L, ...) bool.

    Parameters
    ----------
    aligned : (D, L, 3, ...) float
        White-normalised values in the painting frame, NaN where uncovered.
    light : (D, L, 3)
        Unit light vectors in the painting frame.
    saturated : (D, L, ...) bool, optional
    method : {"lambertian", "ratio"}
    **params
        Parameters of the method (``lambertian_select``, ``ratio_select``).

    Examples
    --------
    >>> import numpy as np
    >>> select_observations(np.ones((8, 2, 3, 1, 1)), np.zeros((8, 2, 3)), method="median")
    Traceback (most recent call last):
    ...
    paintscan_dask.errors.PaintscanError: unknown selection method 'median'; valid methods: ratio, lambertian
    """
    check_method(method, params)
    return METHODS[method](aligned, light, saturated, **params)


def check_method(method, params):
    """Refuse an unknown method or parameter, naming the valid ones."""
    if method not in METHODS:
        raise PaintscanError(f"unknown selection method {method!r}; valid methods: {', '.join(METHODS)}")
    accepted = [p.name for p in inspect.signature(METHODS[method]).parameters.values() if p.kind is p.KEYWORD_ONLY]
    unknown = sorted(set(params) - set(accepted))
    if unknown:
        raise PaintscanError(f"method {method!r} has no parameter(s) {', '.join(unknown)}; "
                             f"it takes: {', '.join(accepted)}")


# ---- the dask layer --------------------------------------------------------------------
def valid_cube(aligned, light, saturated=None, *, method=DEFAULT_METHOD, **params) -> da.Array:
    """Lazy ``valid`` (direction, lamp, y, x) from a dask ``aligned`` cube, chunk by chunk.

    Each chunk of ``aligned`` must hold whole direction/lamp/channel stacks. Chunks read a
    one-pixel halo of their neighbours (the highlight halo test), so the result does not
    depend on the chunking.
    """
    check_method(method, params)
    if aligned.numblocks[:3] != (1, 1, 1):
        raise ValueError("aligned must keep whole direction/lamp/channel stacks in one chunk")
    light = np.asarray(light, np.float64)
    if saturated is None:
        saturated = da.zeros(aligned.shape[:2] + aligned.shape[3:], dtype=bool,
                             chunks=aligned.chunks[:2] + aligned.chunks[3:])
    saturated = saturated.rechunk(aligned.chunks[:2] + aligned.chunks[3:])
    a = da.overlap.overlap(aligned, depth={3: HALO_PX, 4: HALO_PX}, boundary="none")
    s = da.overlap.overlap(saturated, depth={2: HALO_PX, 3: HALO_PX}, boundary="none")

    def block(a_block, s_block):
        return select_observations(a_block, light, s_block[:, :, 0], method=method, **params)

    out = da.map_blocks(block, a, s[:, :, None], drop_axis=2, dtype=bool,
                        meta=np.empty((0, 0, 0, 0), dtype=bool))
    return da.overlap.trim_internal(out, {2: HALO_PX, 3: HALO_PX}, boundary="none")


def _inputs(archive, kernel, chunk):
    from .warp import aligned_cube, saturated_cube

    group = zarr.open_group(str(archive), mode="r", use_consolidated=False)
    if is_stored(group, "aligned") and is_stored(group, "saturated"):
        aligned = da.from_zarr(group["aligned"])
        saturated = da.from_zarr(group["saturated"])
    else:
        aligned = aligned_cube(archive, kernel=kernel, chunk=chunk)
        saturated = saturated_cube(archive, kernel=kernel, chunk=chunk)
    return aligned, saturated, np.asarray(group["light"][...])


def central_block(cube, size):
    """The (..., size, size) window at the middle of a dask cube's last two axes (for sampling)."""
    rows, cols = cube.shape[-2:]
    r0, c0 = max((rows - size) // 2, 0), max((cols - size) // 2, 0)
    return cube[..., r0:r0 + size, c0:c0 + size]


def select(scanset, archive, *, progress=None, method: str = DEFAULT_METHOD, threshold: float | None = None,
           dark: float = 0.25, halo: float | None = 1.0, kernel: str = "cubic", chunk: int = 512,
           noise_sample_px: int = 256) -> None:
    """Stage ``select``: store ``valid`` (direction, lamp, y, x).

    Reads the stored ``aligned`` if the warp stage finished, else computes it lazily
    (``kernel``, ``chunk``). For ``"lambertian"`` the noise sigma is measured once on the
    central ``noise_sample_px`` square (so every chunk uses the same threshold).
    """
    aligned, saturated, light = _inputs(archive, kernel, chunk)
    if method == "lambertian":
        a, s = (np.asarray(x) for x in (central_block(aligned, noise_sample_px), central_block(saturated, noise_sample_px)))
        params = {"noise": estimate_noise(a, light, s, dark=dark), "dark": dark, "halo": halo,
                  **({} if threshold is None else {"threshold": threshold})}
    else:
        params = {} if threshold is None else {"threshold": threshold}
    valid = valid_cube(aligned, light, saturated, method=method, **params)
    attrs = {"units": "1", "long_name": "observation kept by data selection", "method": method,
             **{k: float(v) for k, v in params.items() if v is not None}}
    template = xr.Dataset({"valid": (("direction", "lamp", "y", "x"), valid, attrs)})
    archive_io.declare(archive, template, {"valid": valid.chunksize})
    store_blocks(valid, archive, "valid", progress=progress)
