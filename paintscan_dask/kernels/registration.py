"""Registration kernels: features that lighting does not change, SIFT, Lucas-Kanade and affine fits.

Each direction lights the relief from another side, so luminance features move with
the shading. Registration therefore works on an image that lighting does not change:
the chromaticity of each lamp's RGB triple (``R/S, B/S`` with ``S = R + G + B``).
Shading multiplies the three channels of one lamp alike and cancels; shadows (too dark
to carry a colour) and saturated pixels are masked; highlights, which desaturate the
colour, are down-weighted as outliers.

1. Coarse: SIFT on a block-averaged chromaticity image, Lowe's ratio test and RANSAC
   (``cv2.estimateAffinePartial2D``): any rotation, any placement.
2. Fine: tiles spread over the painting, read at full resolution, each aligned by robust
   multi-channel Lucas-Kanade (a translation, Tukey weights), then one affine fitted to all
   tile centres by least squares with outlier rejection.

``paintscan_dask.stages.register`` reads the scans and runs these steps per direction.

References
----------
Lowe, D. G., "Distinctive image features from scale-invariant keypoints", IJCV 60 (2004),
doi:10.1023/B:VISI.0000029664.99615.94.
Baker, S. and Matthews, I., "Lucas-Kanade 20 years on", IJCV 56 (2004),
doi:10.1023/B:VISI.0000011205.11775.fd.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from paintscan_dask.errors import RegistrationError
from paintscan_dask.kernels._lucas_kanade_compiled import _lk_steps, _residual_and_gradients, _tukey_inv_scale
from paintscan_dask.kernels.resampling import coverage
from paintscan_dask.parameters import check_choice

MODELS = ("rigid", "similarity", "affine")
LK_LINEAR_STEPS = 10
"""Robust Lucas-Kanade steps per resampling of the scan window (``lk_translation``).

On 60 tiles of a simulated 2048 px scan set, tiles need 6.3 resamplings each instead of 12.1
(one step per resampling), and 60 instead of 58 converge.
"""


def chromaticity(bands, saturated=None, *, dark=0.02, erode_px=0):
    """Illumination-invariant features of a scan window and their weights.

    Parameters
    ----------
    bands : (L, 3, h, w) array_like
        Counts of each lamp's R, G, B divided by the white paper's typical counts
        (so about reflectance, 0..1).
    saturated : (h, w) bool array_like, optional
        Pixels where any band is at full scale.
    dark : float
        Mean reflectance below which a pixel carries no colour (shadow); 0..1.
    erode_px : int
        Also zero the weight this many pixels around an unusable pixel (gradients).

    Returns
    -------
    features : (2 L, h, w) float32
        ``R/S`` and ``B/S`` of each lamp, 0 where unusable.
    weight : (h, w) float32
        1 where every lamp gives a usable colour, else 0.
    """
    bands = np.asarray(bands, dtype=np.float32)
    total = bands.sum(axis=1)  # (L, h, w)
    ok = np.all(total > 3 * dark, axis=0)
    if saturated is not None:
        ok &= ~np.asarray(saturated, dtype=bool)
    with np.errstate(invalid="ignore", divide="ignore"):
        features = bands[:, (0, 2)] / total[:, None]
    features = np.where(ok, features.reshape(-1, *total.shape[1:]), 0.0).astype(np.float32)
    weight = ok.astype(np.uint8)
    if erode_px > 0:
        weight = cv2.erode(weight, np.ones((2 * erode_px + 1,) * 2, np.uint8))
    return features, weight.astype(np.float32)


def fill_masked(features, weight, *, sigma_px=2.0):
    """Features with unusable pixels filled by normalised Gaussian convolution; (C, h, w), new weight."""
    den = cv2.GaussianBlur(weight, (0, 0), sigma_px)
    num = np.stack([cv2.GaussianBlur(plane * weight, (0, 0), sigma_px) for plane in features])
    filled = np.where(weight > 0, features, num / np.maximum(den, 1e-6))
    return filled.astype(np.float32), (den > 1e-3).astype(np.float32)


def sift_image(features, weight, projection):
    """One 8-bit image for SIFT: the features projected on ``projection`` (C,), stretched.

    ``projection`` holds ``(vector (C,), low, high)``: the value range mapped to 0..255.
    """
    vector, low, high = projection
    value = np.tensordot(vector, features, 1)
    image = np.clip((value - low) / (high - low) * 255.0, 0, 255)
    return np.where(weight > 0, image, 127).astype(np.uint8)


def principal_projection(features, weight):
    """The first principal component of the features over weighted pixels, with its 1-99 % range."""
    samples = features[:, weight > 0].T.astype(np.float64)
    mean = samples.mean(axis=0)
    _, _, vt = np.linalg.svd(samples - mean, full_matrices=False)
    value = samples @ vt[0]
    low, high = np.percentile(value, [1, 99])
    return vt[0], low, high


def sift_features(image, mask=None):
    """SIFT keypoint positions (n, 2) float32 (x, y px) and descriptors (n, 128) of an 8-bit image
    (``cv2.SIFT``), where ``mask`` is non-zero; plain arrays, so that they pickle to other processes."""
    keypoints, descriptors = cv2.SIFT_create().detectAndCompute(image, mask)
    return np.float32([k.pt for k in keypoints]).reshape(-1, 2), descriptors


def sift_affine(ref_image, scan_image, ref_mask=None, scan_mask=None, *, ratio=0.75, ransac_px=2.0,
                ref_features=None):
    """Coarse affine ref -> scan of two 8-bit images by SIFT, Lowe's ratio test and RANSAC.

    ``ref_features``, the ``sift_features`` of the reference image, spares detecting them again
    when several scans are matched to one reference.

    Returns
    -------
    affine : (2, 3) float64
        Rotation, uniform scale and translation (``cv2.estimateAffinePartial2D``), px of the images.
    inliers : int
    """
    k1, d1 = sift_features(ref_image, ref_mask) if ref_features is None else ref_features
    k2, d2 = sift_features(scan_image, scan_mask)
    if d1 is None or d2 is None or len(k1) < 3 or len(k2) < 3:
        raise RegistrationError("too few SIFT features; is the painting in the scan?")
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d1, d2, k=2)
    good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < ratio * p[1].distance]
    if len(good) < 6:
        raise RegistrationError(f"only {len(good)} SIFT matches pass the ratio test {ratio}")
    src = k1[[m.queryIdx for m in good]]
    dst = k2[[m.trainIdx for m in good]]
    affine, inliers = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=ransac_px,
                                                  maxIters=10000, confidence=0.999, refineIters=20)
    if affine is None or inliers.sum() < 6:
        raise RegistrationError("RANSAC found no consistent affine among the SIFT matches")
    return affine.astype(np.float64), int(inliers.sum())


def warp_window(window, matrix, shape, *, flags=cv2.INTER_CUBIC):
    """Resample ``window`` (..., h, w) at ``matrix`` (2, 3: output pixel -> window pixel), shape (rows, cols)."""
    lead = window.shape[:-2]
    flat = np.asarray(window, dtype=np.float32).reshape(-1, *window.shape[-2:])
    out = warp_channels(np.moveaxis(flat, 0, -1), matrix, shape, flags=flags)
    return np.moveaxis(out.reshape(*shape, -1), -1, 0).reshape(*lead, *shape)


def warp_channels(window, matrix, shape, *, flags=cv2.INTER_CUBIC):
    """``warp_window`` of a channels-last window (h, w, C) float32: (rows, cols, C), edge values outside.

    cv2 resamples up to 4 channels in one call, sharing the source positions.
    """
    window = np.asarray(window, dtype=np.float32)
    out = np.empty((*shape, window.shape[-1]), np.float32)
    for k in range(0, window.shape[-1], 4):
        part = cv2.warpAffine(np.ascontiguousarray(window[..., k:k + 4]), matrix, (shape[1], shape[0]),
                              flags=flags | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
        out[..., k:k + 4] = part.reshape(*shape, -1)
    return out


def central_gradient(values):
    """``np.gradient(values, axis=(0, 1))`` of an (h, w, ...) array (h, w >= 2), the same values, in fewer passes.

    Central differences ``(f[i+1] - f[i-1]) / 2`` inside, one-sided differences at the edges.
    """
    gy, gx = np.empty_like(values), np.empty_like(values)
    np.subtract(values[2:], values[:-2], out=gy[1:-1])
    gy[1:-1] *= 0.5
    np.subtract(values[1], values[0], out=gy[0])
    np.subtract(values[-1], values[-2], out=gy[-1])
    np.subtract(values[:, 2:], values[:, :-2], out=gx[:, 1:-1])
    gx[:, 1:-1] *= 0.5
    np.subtract(values[:, 1], values[:, 0], out=gx[:, 0])
    np.subtract(values[:, -1], values[:, -2], out=gx[:, -1])
    return gy, gx


def structure_tensor(weight, gx, gy):
    """The 2 x 2 weighted sum of gradient products ``[[gx gx, gx gy], [gx gy, gy gy]]`` over all channels."""
    return np.array([[np.sum(weight * gx * gx), np.sum(weight * gx * gy)],
                     [np.sum(weight * gx * gy), np.sum(weight * gy * gy)]])


def texture_strength(features, weight):
    """The smaller eigenvalue of the ``structure_tensor`` of a tile's features (C, h, w): how well it aligns."""
    gy, gx = np.gradient(features, axis=(1, 2))
    return float(np.linalg.eigvalsh(structure_tensor(weight, gx, gy))[0])


def lk_translation(ref, ref_weight, scan, scan_weight, matrix, *, iterations=30, tol_px=5e-3, robust_after=3,
                   linear_steps=LK_LINEAR_STEPS, compiled=True):
    """Robust multi-channel Lucas-Kanade: the shift ``v`` (px, reference frame) of one tile.

    The tile's reference pixel p is found in the scan window at ``matrix @ (p + v, 1)``.
    Each step solves ``H dv = b`` with ``H = sum w g g^T``, ``b = sum w g e`` over pixels and
    channels, ``e`` the reference less the warped scan and ``g`` the mean of both gradients
    (efficient second-order minimisation). After ``robust_after`` least-squares steps, Tukey
    weights ``w = (1 - (e / 4.685 sigma)^2)^2`` (zero beyond) drop outliers such as highlights;
    ``sigma`` is 1.4826 times the median ``|e|`` per channel, taken once after those steps.

    Parameters
    ----------
    ref, ref_weight : (C, h, w), (h, w) float32
        ``prepare_features`` of the reference tile.
    scan, scan_weight : (C, H, W), (H, W) float32
        ``prepare_features`` of the scan window.
    matrix : (2, 3)
        Current map tile pixel (x, y) -> window pixel.
    linear_steps : int
        Robust steps per warp: after the first, the error is predicted as ``e - J dv`` (``J`` the
        warped scan's gradient) and reweighted, without resampling; a warp whose steps move the
        tile less than ``tol_px`` ends the iterations. 1: one step per warp.
    compiled : bool
        The steps of each warp (residual, gradients, weights and normal equations) in fused numba
        loops that release the GIL (``_warp_steps_compiled``), with the float32 arithmetic of the
        NumPy reference ``_warp_steps_numpy`` (``normal_equations``), which False runs.

    Returns
    -------
    shift : (2,) float64, px (x, y); NaN if the tile could not be aligned
    quality : dict
        ``min_eig`` (structure of the tile), ``rms`` (robust residual), ``converged``.
    """
    failed = np.full(2, np.nan), {"min_eig": 0.0, "rms": np.nan, "converged": False}
    shape = ref.shape[1:]
    lin = matrix[:, :2]
    v = np.zeros(2)
    ref = np.ascontiguousarray(np.moveaxis(np.asarray(ref, np.float32), 0, -1))
    scan = np.ascontiguousarray(np.moveaxis(np.asarray(scan, np.float32), 0, -1))
    scan_weight = np.asarray(scan_weight, np.float32)
    whole = bool(np.all(scan_weight == 1))  # the warped weight is then 1 everywhere (edges replicated)
    gy_ref, gx_ref = central_gradient(ref)
    converged, h_mat, rms, inv_scale = False, np.zeros((2, 2)), np.nan, None
    ref_weight = ref_weight * coverage(matrix, slice(0, shape[0]), slice(0, shape[1]), scan.shape[:2], margin=3.0)
    warp_steps = (functools.partial(_warp_steps_compiled, work=np.empty((11, *ref.shape), np.float32)) if compiled
                  else _warp_steps_numpy)
    for it in range(iterations):
        m = matrix.copy()
        m[:, 2] += lin @ v
        features = warp_channels(scan, m, shape)
        weight = ref_weight if whole else ref_weight * (cv2.warpAffine(
            scan_weight, m, (shape[1], shape[0]), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REPLICATE) > 0.999)
        robust = it >= robust_after
        outcome = warp_steps(ref, gx_ref, gy_ref, features, weight, robust, inv_scale,
                             linear_steps if robust else 1, tol_px)
        if outcome is None:
            return failed
        dv, h_mat, rms, inv_scale = outcome
        v += dv
        if robust and np.max(np.abs(dv)) < tol_px:
            converged = True
            break
    return v, {"min_eig": float(np.linalg.eigvalsh(h_mat)[0]), "rms": rms, "converged": converged}


def _warp_steps_numpy(ref, gx_ref, gy_ref, features, weight, robust, inv_scale, steps, tol_px):
    """The Lucas-Kanade steps of one warp of ``lk_translation``, in NumPy: the reference of ``_warp_steps_compiled``.

    Parameters
    ----------
    ref, gx_ref, gy_ref, features : (h, w, C) float32
        The reference tile, its gradients (x, y) and the warped scan.
    weight : (h, w) float32
        The pixels' weights before the Tukey weights.
    robust : bool
        Tukey weights (else least squares).
    inv_scale : (h, w, C) float32 or None
        ``1 / (4.685 sigma)`` per channel; None: taken from this warp's residual if ``robust``.
    steps : int
        At most this many steps; fewer once one moves less than ``tol_px``.

    Returns
    -------
    None if under 10 % of the pixels have weight or ``H`` is singular; else ``dv`` (2,) float64, the
    steps' sum; ``H`` (2, 2) of the last step; the weighted RMS residual of the first step; ``inv_scale``.
    """
    error = ref - features
    gy_scan, gx_scan = central_gradient(features)
    gx, gy = 0.5 * (gx_scan + gx_ref), 0.5 * (gy_scan + gy_ref)
    used = weight > 0
    if used.mean() < 0.1:
        return None
    if robust and inv_scale is None:  # the scale is fixed once, after the least-squares steps
        sigma = (1.4826 * np.median(np.abs(error[used]), axis=0) + 1e-6).astype(np.float32)
        inv_scale = np.broadcast_to(1 / (4.685 * sigma), error.shape).copy()
    weight = np.repeat(weight[..., None], error.shape[-1], axis=-1)
    dv, rms = np.zeros(2), np.nan
    for inner in range(steps):
        sums = normal_equations(error, gx, gy, weight, inv_scale if robust else None, gx_scan=gx_scan,
                                gy_scan=gy_scan, dv=dv)
        det = sums[0] * sums[2] - sums[1] * sums[1]
        if not det > 0:  # H is positive semi-definite: singular, or NaN
            return None
        step = np.array([sums[2] * sums[3] - sums[1] * sums[4], sums[0] * sums[4] - sums[1] * sums[3]]) / det
        if inner == 0:
            rms = float(np.sqrt(sums[5] / max(sums[6], 1e-9)))
        dv += np.clip(step, -1.0, 1.0)
        if np.max(np.abs(step)) < tol_px:
            break
    return dv, np.array([[sums[0], sums[1]], [sums[1], sums[2]]]), rms, inv_scale


def _warp_steps_compiled(ref, gx_ref, gy_ref, features, weight, robust, inv_scale, steps, tol_px, *, work):
    """``_warp_steps_numpy`` in compiled loops, in ``work`` (11, h, w, C) float32, which one tile's warps reuse.

    The same float32 arithmetic per element and float32 BLAS dot products (``sdot``, as NumPy's ``@``)
    for the sums, but the sum of the weights (the RMS residual's denominator), which is float64 in
    another order.
    """
    if _residual_and_gradients(ref, gx_ref, gy_ref, features, weight, work[:6]) / weight.size < 0.1:
        return None
    if robust and inv_scale is None:
        inv_scale = _tukey_inv_scale(work[0], weight)
    ok, dv, h_sums, rms = _lk_steps(work[:6], inv_scale if robust else np.empty((0, 0, 0), np.float32), steps,
                                    tol_px, work[6:])
    if not ok:
        return None
    return dv, np.array([[h_sums[0], h_sums[1]], [h_sums[1], h_sums[2]]]), rms, inv_scale


def normal_equations(error, gx, gy, weight, inv_scale=None, *, gx_scan=None, gy_scan=None, dv=(0.0, 0.0)):
    """Weighted Lucas-Kanade normal equations of one step, summed over pixels and channels.

    The error after a further shift ``dv`` is predicted linearly, ``e = error - (gx_scan dv_x + gy_scan dv_y)``;
    the weights are ``weight`` times, if ``inv_scale`` is given, Tukey's ``(1 - u^2)^2`` with
    ``u = e inv_scale`` (zero for ``|u| >= 1``).

    Parameters
    ----------
    error, gx, gy : (h, w, C) float32
        Reference less warped scan, and the gradients (x, y) used in the step.
    weight : (h, w, C) float32
    inv_scale : (C,) or (h, w, C) float32, optional
        ``1 / (4.685 sigma)`` per channel; None: least squares. Arrays of the full shape are the
        fastest (NumPy loops slowly over a short last axis).
    gx_scan, gy_scan : (h, w, C) float32
        Gradients of the warped scan (for ``dv`` other than 0).
    dv : (2,)
        Shift (px, x y) since the warp.

    Returns
    -------
    (7,) float64
        ``sum w gx gx, sum w gx gy, sum w gy gy, sum w gx e, sum w gy e, sum w e^2, sum w``.
    """
    e = error
    if dv[0] != 0 or dv[1] != 0:
        e = gx_scan * np.float32(-dv[0])
        e -= gy_scan * np.float32(dv[1])
        e += error
    if inv_scale is None:
        w = weight
    else:
        w = e * inv_scale
        w *= w
        np.subtract(1, w, out=w)
        np.maximum(w, 0, out=w)
        w *= w
        w *= weight
    gxr, gyr = gx.ravel(), gy.ravel()
    wgx, wgy, we = (w * gx).ravel(), (w * gy).ravel(), (w * e).ravel()
    return np.array([wgx @ gxr, wgx @ gyr, wgy @ gyr, we @ gxr, we @ gyr, we @ e.ravel(),
                     np.sum(w, dtype=np.float64)], np.float64)


def prepare_features(bands, saturated, *, dark=0.02, smooth_px=1.0):
    """``chromaticity`` with unusable pixels filled, smoothed by a Gaussian of ``smooth_px``; and its weight."""
    features, weight = chromaticity(bands, saturated, dark=dark)
    return _smooth(fill_masked(features, weight)[0], smooth_px), weight


def _smooth(features, sigma_px):
    if sigma_px <= 0:
        return features
    return np.stack([cv2.GaussianBlur(p, (0, 0), sigma_px) for p in features])


def fit_affine(src, dst, *, model="affine", reject_sigma=3.0, floor_px=0.05, weights=None):
    """Least-squares 2 x 3 affine ``dst ~ A (src, 1)`` with iterative outlier rejection.

    Parameters
    ----------
    src, dst : (n, 2) array_like, px (c, r)
    model : {"rigid", "similarity", "affine"}
    reject_sigma : float
        Drop points whose residual exceeds this many robust sigmas (MAD), at least ``floor_px``.

    Returns
    -------
    affine : (2, 3) float64
    inliers : (n,) bool
    residual_px : (n,) float64
    """
    check_choice("model", model, MODELS)
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    weights = np.ones(len(src)) if weights is None else np.asarray(weights, float)
    inliers = np.isfinite(dst).all(axis=1) & np.isfinite(src).all(axis=1)
    for _ in range(20):
        affine = _solve_affine(src[inliers], dst[inliers], weights[inliers], model)
        pred = src @ affine[:, :2].T + affine[:, 2]
        resid = np.linalg.norm(np.where(np.isfinite(dst), dst, 1e9) - pred, axis=1)
        sigma = 1.4826 * np.median(resid[inliers])
        keep = np.isfinite(dst).all(axis=1) & (resid <= max(reject_sigma * sigma, floor_px))
        if np.array_equal(keep, inliers) or keep.sum() < 4:
            break
        inliers = keep
    return affine, inliers, resid


def _solve_affine(src, dst, w, model):
    sw = np.sqrt(w)[:, None]
    if model == "affine":
        design = np.column_stack([src, np.ones(len(src))])
        coef, *_ = np.linalg.lstsq(design * sw, dst * sw, rcond=None)
        return coef.T
    # similarity: x' = a x - b y + tx, y' = b x + a y + ty
    n = len(src)
    design = np.zeros((2 * n, 4))
    design[0::2] = np.column_stack([src[:, 0], -src[:, 1], np.ones(n), np.zeros(n)])
    design[1::2] = np.column_stack([src[:, 1], src[:, 0], np.zeros(n), np.ones(n)])
    w2 = np.repeat(sw[:, 0], 2)[:, None]
    (a, b, tx, ty), *_ = np.linalg.lstsq(design * w2, dst.reshape(-1, 1)[:, 0] * w2[:, 0], rcond=None)
    if model == "rigid":
        scale = np.hypot(a, b)
        a, b = a / scale, b / scale
        centre_s, centre_d = np.average(src, axis=0, weights=w), np.average(dst, axis=0, weights=w)
        tx, ty = centre_d - np.array([[a, -b], [b, a]]) @ centre_s
    return np.array([[a, -b, tx], [b, a, ty]])


def downsampled_to_full(factor):
    """Affine: pixel of a ``factor``-times block-averaged image -> full-resolution pixel (block centres)."""
    off = (factor - 1) / 2.0
    return np.array([[factor, 0, off], [0, factor, off]], dtype=np.float64)


def tile_grid(rows, cols, tile_px, max_per_side, border=4):
    """Top-left corners (r, c) of square tiles of ``tile_px`` on a scan, ``border`` px from its edges,
    at most about ``max_per_side`` along the shorter side, overlapping by at most a quarter."""
    step = max(3 * tile_px // 4, int(np.ceil((min(rows, cols) - tile_px - 2 * border) / max_per_side)))
    return [(r, c) for r in range(border, rows - tile_px - border + 1, step)
            for c in range(border, cols - tile_px - border + 1, step)]
