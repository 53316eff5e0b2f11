"""Data selection: which observations (direction, lamp) of each pixel photometric stereo may use.

Every method drops uncovered (NaN) and saturated observations; then it drops shadows and highlights by
one of the tests of ``METHODS``:

``"ratio"``
    The paper's Eq. 4, ``|rgb_1| / |rgb_2| >= T``, between the two lamps of one direction. The ratio is
    divided by its per-pixel median over directions (the paint's own ratio of the two lamps), and the
    lamp that departs more from its own median over directions is the one dropped. It cannot see a
    shadow or highlight that both lamps share, so it finds nothing when both lamps light from the same
    side (``docs/method.md``, "select").
``"lambertian"``
    Per pixel and lamp, a robust Lambertian fit ``I_j = m . l_j`` over the directions (``I`` = sum of
    the lamp's three channels, ``l_j`` the registered light vectors): observations darker than ``dark``
    times the pixel's upper quartile are shadows; then the largest set of observations that one ``m``
    explains within ``threshold`` times the local scatter is kept (``fit="consensus"``, below); finally
    the neighbours of highlights that are brighter than the fit go too. Works for any lamp geometry.

    The consensus tries the ``m`` through every three observations of a pixel and lamp (56 for eight
    directions) and keeps the one most observations agree with, as RANSAC does with all its minimal
    samples. Dropping the worst residual of the full fit one at a time (``fit="backward"``) fails where
    two highlights pull the first fit: the clean observations then look worst and go, and the
    highlights stay (on a 2048 px painting, seed 8513, the consensus gives a mean normal error of 1.56
    degrees against 1.80; ``docs/method.md``). It runs only where the least-squares fit leaves an
    outlier, compiled (``lambertian_fit.consensus_fit_numba``).

    The scatter is local because the model error is: on smooth paint the residuals are the sensor noise
    (~0.7 %), but where the relief changes within a pixel each direction, rotated on the bed, resamples
    it differently and clean residuals reach 5 % and more. On simulated 1024 px paintings, at highlight
    and shadow recall >= 0.9, the local scatter drops 21-23 % of the clean observations, one global
    sigma 25-32 % (``docs/method.md``).

References
----------
Tominaga et al., "Estimation of surface properties for art paintings using a six-band scanner", Eq. 4
and Eq. 9.
"""

from __future__ import annotations

import functools
import inspect

import numba
import numpy as np

from paintscan_dask.errors import PaintscanError
from paintscan_dask.kernels._selection_compiled import (apply_network, backward_fit_numba, grow_halo,
                                                        lamp_observations, scatter_residuals, sorting_network)
from paintscan_dask.kernels.lambertian_fit import UNSURE, consensus_fit_numba, trimmed_residuals_numba
from paintscan_dask.parameters import check_choice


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


def median_over_directions(values, valid):
    """The median of ``values`` (D, ...) over axis 0 where ``valid`` (the mean of the middle two for an
    even count, as ``np.nanmedian``); NaN if none. A sort along the short axis: 5x faster than
    ``np.nanmedian``, which masks."""
    ordered = np.sort(np.where(valid, values, np.inf), axis=0)
    count = valid.sum(axis=0)
    low = np.take_along_axis(ordered, np.maximum((count - 1) // 2, 0)[None], axis=0)[0]
    high = np.take_along_axis(ordered, (count // 2)[None], axis=0)[0]
    with np.errstate(invalid="ignore"):
        return np.where(count > 0, (low + high) / 2, np.nan)


def median_filter_numba(image, size):
    """``ndimage.median_filter(image, size=size, mode="nearest")`` of a finite (y, x) float64 image, compiled:
    the same values (the rank ``size**2 // 2`` element of each window, with ``ndimage``'s origin).

    Each row of windows runs through one sorting network (``median_network``), a comparator at a time
    over the whole row, branch-free: 17-33 ms against ``ndimage``'s 130 ms on a 520 px square, size 5.
    """
    out = np.empty(np.shape(image))
    pairs, width = median_network(int(size))
    _median_filter(np.ascontiguousarray(image, np.float64), int(size), pairs, width, out)
    return out


@functools.lru_cache
def median_network(size):
    """Comparators (K, 2) of ``sorting_network(size**2)`` (Batcher's odd-even merge sort of ``width``, the
    power of two >= size**2, values), keeping only those the rank ``size**2 // 2`` output depends on
    (153 of 191 for size 5), and ``width``. The inputs past size**2 are +inf.
    """
    pairs, width = sorting_network(size * size)
    needed, kept = {size * size // 2}, []
    for a, b in reversed(pairs.tolist()):
        if a in needed or b in needed:
            kept.append((a, b))
            needed |= {a, b}
    return np.array(kept[::-1], np.int64).reshape(-1, 2), width


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _median_filter(image, size, pairs, width, out):
    rows, cols = image.shape
    half = size // 2
    window = np.empty((width, cols))
    for r in range(rows):
        n = 0
        for a in range(size):
            source = image[min(max(r - half + a, 0), rows - 1)]
            for b in range(size):
                for c in range(cols):
                    window[n, c] = source[min(max(c - half + b, 0), cols - 1)]
                n += 1
        window[n:] = np.inf
        apply_network(window, pairs, cols)
        out[r] = window[size * size // 2]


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


def lambertian_select(aligned, light, saturated=None, *, threshold=8.0, noise=0.05, dark=0.25, halo=1.0,
                      halo_px=2, min_kept=4, max_drop=5, scatter_px=5, fit="consensus"):
    """Robust per-pixel Lambertian test; see the module docstring.

    Parameters
    ----------
    aligned : (D, L, 3, ...) float
    light : (D, L, 3)
        Unit light vectors in the painting frame (registered rotation).
    threshold : float
        Drop an observation whose relative residual ``(I - m.l) / max(m.l, 0.3 mean I)`` exceeds
        ``threshold`` times the local scatter (below). A strict test: the weaker rims of highlights
        go by the ``halo`` growth from their cores.
    noise : float
        Relative sigma of a clean observation about the Lambertian fit on smooth paint
        (``estimate_noise``): the floor of the local scatter.
    dark : float
        Observations below ``dark`` times the pixel's upper-quartile intensity (over directions)
        are shadows.
    halo : float
        Highlight halo, in units of the local scatter: an observation next to (3 x 3, same direction
        and lamp) a saturated, too-bright or halo observation is dropped when its own residual
        exceeds ``halo`` scatters. Needs 2-D blocks (..., y, x); ``None`` turns it off.
    halo_px : int
        Rounds of that growth: how far (px) the halo reaches from a highlight's core. The default
        covers the reach of the warp kernels (1 px linear, 2 px cubic), over which they spread a
        highlight.
    min_kept : int
        Never keep fewer (3 unknowns of Eq. 9, plus one to check them).
    max_drop : int
        At most this many residual drops per pixel and lamp (``fit="backward"``).
    scatter_px : int or None
        Window of the local scatter (module docstring): the median, over the window and over all
        directions and lamps, of 1.4826 |residual| after setting each pixel's two worst
        observations aside (``SCATTER_TRIM``), never below ``noise``. Needs 2-D blocks; ``None``
        uses ``noise`` everywhere.
    fit : {"consensus", "backward"}
        How the outliers are found (module docstring). ``estimate_noise`` uses ``"backward"``: it
        sets exactly one observation aside, then iterates a 3-sigma test.

    Returns
    -------
    (D, L, ...) bool
    """
    aligned = np.asarray(aligned)
    d, n_lamp = aligned.shape[:2]
    spatial = aligned.shape[3:]
    intensity, valid = lamp_observations(aligned, saturated, dark=dark)  # (L, D, P)
    light = np.asarray(light, np.float64)
    scale, residual = np.full(valid.shape[-1], float(noise)), None
    if scatter_px is not None and len(spatial) == 2:
        scale, residual = local_scatter(intensity, light, valid, spatial, floor=noise, size=scatter_px)
    bright = np.zeros(valid.shape, bool)
    rel = np.zeros(valid.shape)
    check_choice("fit", fit, FITS)
    limit = threshold * scale
    for k in range(n_lamp):
        if fit == "consensus":
            rel[k], bright[k] = consensus_fit_numba(intensity[k], light[:, k], valid[k], limit, min_kept=min_kept,
                                                    residual=None if residual is None else residual[k])
        else:
            rel[k], bright[k] = backward_fit_numba(intensity[k], light[:, k], valid[k], limit, min_kept=min_kept,
                                                   max_drop=max_drop)
    if halo is not None and len(spatial) == 2:
        image = (n_lamp, d, *spatial)
        grow_halo(valid.reshape(image), bright.reshape(image), saturated, rel.reshape(image),
                  (halo * scale).reshape(spatial), halo_px)
    return valid.reshape(n_lamp, d, *spatial).swapaxes(0, 1).copy()


FITS = ("consensus", "backward")
"""How ``lambertian_select`` finds the outliers (``kernels.lambertian_fit``)."""

SCATTER_TRIM = 2
"""Observations per pixel and lamp set aside before the local scatter is measured: a cast shadow
the ``dark`` test missed and a highlight can spoil the same pixel."""


def local_scatter(intensity, light, valid, spatial, *, floor, size):
    """(P,) robust local scatter of the relative residuals (``lambertian_select``'s ``scatter_px``) of the
    (L, D, P) observations, and their least-squares relative residuals (L, D, P) over ``valid``."""
    per_pixel, residual, unsure = scatter_residuals(intensity, light, valid, trim=SCATTER_TRIM, tol=UNSURE)
    redo = np.nonzero(unsure)[0]
    if redo.size:  # the pixels trimmed_residuals_numba redoes in NumPy
        trimmed = [trimmed_residuals_numba(intensity[k][:, redo], light[:, k], valid[k][:, redo], trim=SCATTER_TRIM)
                   for k in range(len(intensity))]
        per_pixel[redo] = 1.4826 * median_over_directions(*map(np.concatenate, zip(*trimmed)))
    per_pixel = np.where(np.isfinite(per_pixel), per_pixel, floor).reshape(spatial)  # nothing usable: the floor
    return np.maximum(median_filter_numba(per_pixel, size), floor).reshape(-1), residual


def estimate_noise(aligned, light, saturated=None, *, dark=0.25, iterations=10):
    """Relative sigma of clean observations about the Lambertian fit, from a sample block.

    Shadows go by the ``dark`` test. A first fit always sets the worst observation of each
    pixel aside (a trimmed start, so that one highlight per pixel cannot inflate the scale);
    then a 3-sigma rejection is iterated to convergence. The sigma is the MAD of the kept
    relative residuals at pixels whose fit keeps at least 5 observations (over-determined by 2).
    Each round is ``lambertian_select(..., fit="backward", scatter_px=None, halo=None)`` with
    ``threshold * noise`` = 0 (one drop), then 3 sigma (``max_drop`` drops), on observations
    summed and dark-tested once.
    """
    intensity, usable = lamp_observations(aligned, saturated, dark=dark)  # (L, D, P)
    light = np.asarray(light, np.float64)
    defaults = inspect.signature(lambertian_select).parameters
    min_kept, max_drop = defaults["min_kept"].default, defaults["max_drop"].default

    def mad_after_fit(limit, drops):
        valid, rel = usable.copy(), np.empty(usable.shape)
        for k in range(len(valid)):
            rel[k], _ = backward_fit_numba(intensity[k], light[:, k], valid[k], np.full(valid.shape[-1], limit),
                                           min_kept=min_kept, max_drop=drops)
        return _residual_mad(rel, valid)

    sigma = mad_after_fit(0.0, 1)
    for _ in range(iterations):
        new = mad_after_fit(3.0 * sigma, max_drop)
        if abs(new - sigma) < 0.02 * sigma:
            return new
        sigma = new
    return sigma


def _residual_mad(rel, valid):
    """1.4826 median |rel| of the kept observations at pixels keeping >= 5 (0.05 if none); (L, D, P) arrays."""
    kept = valid & (valid.sum(axis=1, keepdims=True) >= 5)
    values = np.abs(rel[kept])
    return float(1.4826 * np.median(values)) if values.size else 0.05


METHODS = {"ratio": ratio_select, "lambertian": lambertian_select}
"""Selection methods by name."""
DEFAULT_METHOD = "lambertian"


def halo_px(method, params) -> int:
    """Neighbours a chunk must read from each side: the highlight halo's reach plus half the scatter window.

    The halo grows from cores found with their own scatter window, so this is a safe bound.
    """
    if method != "lambertian":
        return 0
    defaults = inspect.signature(lambertian_select).parameters
    value = {name: params.get(name, defaults[name].default) for name in ("scatter_px", "halo", "halo_px")}
    halo = 0 if value["halo"] is None else int(value["halo_px"])
    return halo + (0 if value["scatter_px"] is None else int(value["scatter_px"]) // 2)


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
    paintscan_dask.errors.ChoiceError: selection method 'median': choose one of 'ratio', 'lambertian'
    """
    check_method(method, params)
    return METHODS[method](aligned, light, saturated, **params)


def check_method(method, params):
    """Refuse an unknown method or parameter, naming the valid ones."""
    check_choice("selection method", method, tuple(METHODS))
    accepted = [p.name for p in inspect.signature(METHODS[method]).parameters.values() if p.kind is p.KEYWORD_ONLY]
    unknown = sorted(set(params) - set(accepted))
    if unknown:
        raise PaintscanError(f"method {method!r} has no parameter(s) {', '.join(unknown)}; "
                             f"it takes: {', '.join(accepted)}")
