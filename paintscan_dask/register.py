"""Registration: the affine map reference pixel (c, r, 1) -> scan pixel (c, r) of every direction.

Each direction lights the relief from another side, so luminance features move with
the shading. Registration therefore works on an image that lighting does not change:
the chromaticity of each lamp's RGB triple (``R/S, B/S`` with ``S = R + G + B``).
Shading multiplies the three channels of one lamp alike and cancels; shadows (too dark
to carry a colour) and saturated pixels are masked; highlights, which desaturate the
colour, are down-weighted as outliers.

1. Coarse: SIFT on a block-averaged chromaticity image, Lowe's ratio test and RANSAC
   (``cv2.estimateAffinePartial2D``): any rotation, any placement.
2. Fine: tiles spread over the painting, read at full resolution as windows of
   ``raw``, each aligned by robust multi-channel Lucas-Kanade (a translation, Tukey
   weights), then one affine fitted to all tile centres by least squares with outlier
   rejection; twice, the second pass starting from the first pass's affine.

Pure numpy/OpenCV kernels come first; ``register_archive`` and the stage ``register``
read the archive. A full-resolution scan is never loaded whole.

References
----------
Lowe, D. G., "Distinctive image features from scale-invariant keypoints", IJCV 60 (2004),
doi:10.1023/B:VISI.0000029664.99615.94.
Baker, S. and Matthews, I., "Lucas-Kanade 20 years on", IJCV 56 (2004),
doi:10.1023/B:VISI.0000011205.11775.fd.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import dask
import dask.array as da
import numpy as np
import zarr

from paintscan_dask.model.conventions import FULL_SCALE, affine_rotation_deg, compose_affines
from paintscan_dask.errors import RegistrationError

MODELS = ("rigid", "similarity", "affine")


# ---- kernels ---------------------------------------------------------------------------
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


def sift_affine(ref_image, scan_image, ref_mask=None, scan_mask=None, *, ratio=0.75, ransac_px=2.0):
    """Coarse affine ref -> scan of two 8-bit images by SIFT, Lowe's ratio test and RANSAC.

    Returns
    -------
    affine : (2, 3) float64
        Rotation, uniform scale and translation (``cv2.estimateAffinePartial2D``), px of the images.
    inliers : int
    """
    sift = cv2.SIFT_create()
    k1, d1 = sift.detectAndCompute(ref_image, ref_mask)
    k2, d2 = sift.detectAndCompute(scan_image, scan_mask)
    if d1 is None or d2 is None or len(k1) < 3 or len(k2) < 3:
        raise RegistrationError("too few SIFT features; is the painting in the scan?")
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d1, d2, k=2)
    good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < ratio * p[1].distance]
    if len(good) < 6:
        raise RegistrationError(f"only {len(good)} SIFT matches pass the ratio test {ratio}")
    src = np.float32([k1[m.queryIdx].pt for m in good])
    dst = np.float32([k2[m.trainIdx].pt for m in good])
    affine, inliers = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=ransac_px,
                                                  maxIters=10000, confidence=0.999, refineIters=20)
    if affine is None or inliers.sum() < 6:
        raise RegistrationError("RANSAC found no consistent affine among the SIFT matches")
    return affine.astype(np.float64), int(inliers.sum())


def warp_window(window, matrix, shape, *, flags=cv2.INTER_CUBIC):
    """Resample ``window`` (..., h, w) at ``matrix`` (2, 3: output pixel -> window pixel), shape (rows, cols)."""
    lead = window.shape[:-2]
    flat = np.asarray(window, dtype=np.float32).reshape(-1, *window.shape[-2:])
    out = [cv2.warpAffine(plane, matrix, (shape[1], shape[0]), flags=flags | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE) for plane in flat]
    return np.stack(out).reshape(*lead, *shape)


def _inside(matrix, shape, window_shape, margin=2.0):
    """Output pixels whose source lies inside the window by ``margin`` px."""
    rows, cols = np.mgrid[0:shape[0], 0:shape[1]]
    x = matrix[0, 0] * cols + matrix[0, 1] * rows + matrix[0, 2]
    y = matrix[1, 0] * cols + matrix[1, 1] * rows + matrix[1, 2]
    return ((x >= margin) & (x <= window_shape[1] - 1 - margin)
            & (y >= margin) & (y <= window_shape[0] - 1 - margin))


def lk_translation(ref, ref_weight, scan, scan_weight, matrix, *, iterations=30, tol_px=5e-3, robust_after=3):
    """Robust multi-channel Lucas-Kanade: the shift ``v`` (px, reference frame) of one tile.

    The tile's reference pixel p is found in the scan window at ``matrix @ (p + v, 1)``.
    After ``robust_after`` least-squares steps, Tukey weights (4.685 robust sigmas per
    channel) drop outliers such as highlights.

    Parameters
    ----------
    ref, ref_weight : (C, h, w), (h, w) float32
        ``prepare_features`` of the reference tile.
    scan, scan_weight : (C, H, W), (H, W) float32
        ``prepare_features`` of the scan window.
    matrix : (2, 3)
        Current map tile pixel (x, y) -> window pixel.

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
    gy_ref, gx_ref = np.gradient(ref, axis=(1, 2))
    converged, h_mat, rms, sigma = False, np.zeros((2, 2)), np.nan, None
    ref_weight = ref_weight * _inside(matrix, shape, scan.shape[-2:], margin=3.0)
    for it in range(iterations):
        m = matrix.copy()
        m[:, 2] += lin @ v
        features = warp_window(scan, m, shape)
        weight = ref_weight * (warp_window(scan_weight, m, shape, flags=cv2.INTER_LINEAR) > 0.999)
        error = ref - features
        gy, gx = np.gradient(features, axis=(1, 2))
        gx, gy = 0.5 * (gx + gx_ref), 0.5 * (gy + gy_ref)
        used = weight > 0
        if used.mean() < 0.1:
            return failed
        w = np.broadcast_to(weight, error.shape)
        if it >= robust_after:
            if sigma is None:  # the scale is fixed once, after the least-squares steps
                sigma = 1.4826 * np.median(np.abs(error[:, used]), axis=1) + 1e-6
            u = error / (4.685 * sigma[:, None, None])
            w = weight * np.where(np.abs(u) < 1, (1 - u**2) ** 2, 0.0)
        h_mat = np.array([[np.sum(w * gx * gx), np.sum(w * gx * gy)], [np.sum(w * gx * gy), np.sum(w * gy * gy)]])
        b = np.array([np.sum(w * gx * error), np.sum(w * gy * error)])
        try:
            step = np.linalg.solve(h_mat, b)
        except np.linalg.LinAlgError:
            return failed
        v += np.clip(step, -1.0, 1.0)
        rms = float(np.sqrt(np.sum(w * error**2) / max(np.sum(w), 1e-9)))
        if it >= robust_after and np.max(np.abs(step)) < tol_px:
            converged = True
            break
    return v, {"min_eig": float(np.linalg.eigvalsh(h_mat)[0]), "rms": rms, "converged": converged}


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
    if model not in MODELS:
        raise ValueError(f"model {model!r}: choose one of {', '.join(MODELS)}")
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


# ---- reading the archive ---------------------------------------------------------------
class ScanSource:
    """Windows of ``raw`` and the white gains of an archive, read with zarr slicing."""

    def __init__(self, archive):
        self.archive = str(Path(archive))
        self.raw = zarr.open_array(self.archive, path="raw", mode="r")
        white = zarr.open_array(self.archive, path="white_raw", mode="r")
        self.n_dir, self.n_lamp, _, self.rows, self.cols = self.raw.shape
        group = zarr.open_group(self.archive, mode="r", use_consolidated=False)
        self.directions = (np.asarray(group["direction"][...], dtype=float) if "direction" in group
                           else np.arange(self.n_dir, dtype=float))  # nominal angles, for messages
        wd = da.from_zarr(white)
        # typical white counts per (direction,) lamp, channel: the median of a coarse grid
        step = max(1, min(self.rows, self.cols) // 64)
        sample = np.asarray(wd[..., ::step, ::step], dtype=np.float64)
        gains = np.median(sample, axis=(-2, -1))
        self.white_gain = gains if gains.ndim == 3 else np.broadcast_to(gains, (self.n_dir,) + gains.shape)

    def window(self, direction, r0, r1, c0, c1):
        """(L, 3, h, w) gain-normalised counts and (h, w) saturation of scan rows r0:r1, cols c0:c1."""
        r0, c0 = max(r0, 0), max(c0, 0)
        r1, c1 = min(r1, self.rows), min(c1, self.cols)
        counts = np.asarray(self.raw[direction, :, :, r0:r1, c0:c1])
        saturated = np.any(counts >= FULL_SCALE, axis=(0, 1))
        bands = counts.astype(np.float32) / self.white_gain[direction][:, :, None, None].astype(np.float32)
        return bands, saturated, (r0, c0)

    def downsampled(self, direction, factor):
        """(L, 3, rows // f, cols // f) block means (gain-normalised) and their saturation, chunk by chunk."""
        cube = da.from_zarr(self.raw)[direction]
        rows, cols = (self.rows // factor) * factor, (self.cols // factor) * factor
        cube = cube[..., :rows, :cols]
        if factor > 1:
            means = da.coarsen(np.mean, cube.astype(np.float32), {2: factor, 3: factor})
            sat = da.coarsen(np.max, (cube >= FULL_SCALE).any(axis=(0, 1)), {0: factor, 1: factor})
        else:
            means, sat = cube.astype(np.float32), (cube >= FULL_SCALE).any(axis=(0, 1))
        means, sat = dask.compute(means, sat)
        return means / self.white_gain[direction][:, :, None, None].astype(np.float32), sat


def _down_to_full(factor):
    """Affine: downsampled pixel -> full-resolution pixel (block centres)."""
    off = (factor - 1) / 2.0
    return np.array([[factor, 0, off], [0, factor, off]], dtype=np.float64)


def _tile_grid(rows, cols, tile_px, max_per_side, border=4):
    step = max(3 * tile_px // 4, int(np.ceil((min(rows, cols) - tile_px - 2 * border) / max_per_side)))
    return [(r, c) for r in range(border, rows - tile_px - border + 1, step)
            for c in range(border, cols - tile_px - border + 1, step)]


# ---- registering an archive ------------------------------------------------------------
MIN_TILE_PX = 128
SMALL_SCAN_TILES = 4
"""On a scan smaller than ``SMALL_SCAN_TILES * MIN_TILE_PX``, tiles shrink to a quarter of its side."""
SMALLEST_TILE_PX = 32


def default_tile_px(rows: int, cols: int, max_tiles_per_side: int) -> int:
    """Side of the fine-alignment tiles: the tiles of one side span half of it, and are at least 128 px;
    but at most a quarter of the shorter side (at least 32 px), so that a small scan still holds a few.

    Measured at 8192 px: 128 px tiles left the worst direction 0.43 px off (mean), 256 px tiles 0.11 px;
    at 1024-2048 px 128 px tiles are within 0.14 px. Below 512 px (a quicklook's binned scans), 128 px
    tiles left too few on the painting ("too few tiles aligned" at 256 and 384 px); a quarter of the side
    registered simulated 256 and 384 px scan sets to 0.19 px mean, 0.39 px max (worst direction).
    """
    tile = max(MIN_TILE_PX, max(rows, cols) // (2 * max_tiles_per_side))
    return max(SMALLEST_TILE_PX, min(tile, min(rows, cols) // SMALL_SCAN_TILES))


def register_archive(archive, *, reference_index=0, sift_size=1024, tile_px=None, max_tiles_per_side=16,
                     model="affine", ratio=0.75, dark=0.02, passes=2, min_coverage=0.3):
    """Register every direction of an archive's ``raw`` to the reference direction.

    Parameters
    ----------
    archive : path
        An archive holding ``raw`` and ``white_raw``.
    reference_index : int
        Index of the reference direction (the painting frame).
    sift_size : int
        Side (px) of the block-averaged image for SIFT; the factor is a power of two.
    tile_px : int, optional
        Side of the full-resolution tiles of the fine alignment; default ``default_tile_px``.
    max_tiles_per_side : int
        At most this many candidate tiles along each side of the scan.
    model : {"rigid", "similarity", "affine"}
        Degrees of freedom of the fitted map.
    ratio : float
        Lowe's ratio test.
    dark : float
        Mean reflectance below which a pixel counts as shadow for the features.
    passes : int
        Fine-alignment passes.

    Returns
    -------
    dict
        ``affine`` (D, 2, 3), ``rotation_deg`` (D,), ``residual_px`` (D,), ``tiles`` (D,) inlier counts,
        ``coarse`` (D, 2, 3).
    """
    if model not in MODELS:
        raise ValueError(f"model {model!r}: choose one of {', '.join(MODELS)}")
    src = ScanSource(archive)
    tile_px = tile_px or default_tile_px(src.rows, src.cols, max_tiles_per_side)
    factor = 1
    while max(src.rows, src.cols) / (factor * 2) >= sift_size:
        factor *= 2
    to_full = _down_to_full(factor)
    to_down = np.linalg.inv(np.vstack([to_full, [0, 0, 1]]))[:2]

    ref_down, ref_sat = src.downsampled(reference_index, factor)
    ref_feat, ref_w = fill_masked(*chromaticity(ref_down, ref_sat, dark=dark, erode_px=0))
    projection = principal_projection(ref_feat, ref_w)
    ref_img = sift_image(ref_feat, ref_w, projection)

    # reference tiles with enough structure
    tiles = []
    for r, c in _tile_grid(src.rows, src.cols, tile_px, max_tiles_per_side):
        bands, sat, _ = src.window(reference_index, r - 4, r + tile_px + 4, c - 4, c + tile_px + 4)
        feat, w = prepare_features(bands, sat, dark=dark)
        feat, w = feat[:, 4:-4, 4:-4], w[4:-4, 4:-4]
        if w.mean() < min_coverage:
            continue
        gy, gx = np.gradient(feat, axis=(1, 2))
        h = np.array([[np.sum(w * gx * gx), np.sum(w * gx * gy)], [np.sum(w * gx * gy), np.sum(w * gy * gy)]])
        tiles.append((r, c, feat, w, float(np.linalg.eigvalsh(h)[0])))
    if not tiles:
        raise RegistrationError(f"no textured tile of {tile_px} px in the reference scan ({src.rows} x {src.cols} px); "
                                "try smaller tiles (--set register.tile_px=64)")
    strength = np.array([t[-1] for t in tiles])
    tiles = [t for t, s in zip(tiles, strength) if s >= 0.05 * np.percentile(strength, 90)]

    def one(j):
        if j == reference_index:
            return np.hstack([np.eye(2), np.zeros((2, 1))]), np.eye(2, 3), 0.0, len(tiles)
        down, sat = src.downsampled(j, factor)
        feat, w = fill_masked(*chromaticity(down, sat, dark=dark, erode_px=0))
        try:
            coarse_down, _ = sift_affine(ref_img, sift_image(feat, w, projection), (ref_w > 0).astype(np.uint8),
                                         (w > 0).astype(np.uint8), ratio=ratio, ransac_px=2.0)
        except RegistrationError as exc:
            raise RegistrationError(f"the scans of direction {src.directions[j]:g} do not match the reference "
                                    f"scan's ({exc}): check that they show the same painting, or loosen the "
                                    f"ratio test (--set register.ratio=0.8)") from None
        coarse = compose_affines(to_full, compose_affines(coarse_down, to_down))
        margin = int(np.ceil(6 + 2 * factor))
        windows = {}
        affine = coarse
        for _ in range(passes):
            centres, found = [], []
            for r, c, feat_t, w_t, _ in tiles:
                corners = np.array([[c, r], [c + tile_px, r], [c, r + tile_px], [c + tile_px, r + tile_px]], float)
                scan = corners @ affine[:, :2].T + affine[:, 2]
                lo = np.floor(scan.min(axis=0)).astype(int) - margin
                hi = np.ceil(scan.max(axis=0)).astype(int) + margin
                key = (r, c)
                if np.any(lo < 0) or hi[0] > src.cols or hi[1] > src.rows:
                    continue  # the tile does not lie wholly on this scan
                if key not in windows:
                    bands, wsat, origin = src.window(j, lo[1], hi[1], lo[0], hi[0])
                    windows[key] = (*prepare_features(bands, wsat, dark=dark), origin)
                scan_f, scan_w, (wr, wc) = windows[key]
                local = compose_affines(affine, np.array([[1.0, 0, c], [0, 1.0, r]]))
                local[:, 2] -= (wc, wr)
                v, q = lk_translation(feat_t, w_t, scan_f, scan_w, local)
                centre = np.array([c + (tile_px - 1) / 2, r + (tile_px - 1) / 2])
                centres.append(centre)
                found.append(affine[:, :2] @ (centre + v) + affine[:, 2] if q["converged"] else [np.nan] * 2)
            centres, found = np.array(centres, float).reshape(-1, 2), np.array(found, float).reshape(-1, 2)
            if np.isfinite(found).all(axis=1).sum() < 6:
                raise RegistrationError(f"direction {src.directions[j]:g}: fewer than 6 of {len(tiles)} tiles "
                                        f"aligned; try smaller tiles (--set register.tile_px=64)")
            affine, inliers, resid = fit_affine(centres, found, model=model)
        rms = float(np.sqrt(np.mean(resid[inliers] ** 2)))
        return affine, coarse, rms, int(inliers.sum())

    results = dask.compute(*[dask.delayed(one)(j) for j in range(src.n_dir)])
    affine = np.stack([r[0] for r in results])
    return {"affine": affine, "coarse": np.stack([r[1] for r in results]),
            "rotation_deg": np.array([affine_rotation_deg(a) for a in affine]),
            "residual_px": np.array([r[2] for r in results]), "tiles": np.array([r[3] for r in results])}




def reprojection_error(estimated, true, points):
    """Distances (px) between ``points`` (n, 2: reference (c, r)) mapped by two 2 x 3 affines."""
    points = np.asarray(points, dtype=np.float64)
    diff = points @ (np.asarray(estimated)[:, :2] - np.asarray(true)[:, :2]).T + (estimated[:, 2] - true[:, 2])
    return np.linalg.norm(diff, axis=1)
