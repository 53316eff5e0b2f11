"""Stage ``register``: the affine map reference pixel (c, r, 1) -> scan pixel (c, r) of every direction.

``ScanSource`` reads windows and block means of the archive's ``raw``; ``register_archive`` runs the
kernels of ``paintscan_dask.kernels.registration`` on them, one dask task per direction (a
full-resolution scan is never loaded whole); ``run`` stores the result.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import dask
import dask.array as da
import numpy as np
import xarray as xr
import zarr

from paintscan_dask.errors import RegistrationError
from paintscan_dask.io import archive as archive_io
from paintscan_dask.kernels.registration import (MODELS, chromaticity, downsampled_to_full, fill_masked, fit_affine,
                                                 lk_translation, prepare_features, principal_projection,
                                                 sift_affine, sift_features, sift_image, texture_strength, tile_grid)
from paintscan_dask.kernels.resampling import affine_footprint
from paintscan_dask.model.conventions import FULL_SCALE, affine_rotation_deg, compose_affines
from paintscan_dask.model.instrument import light_vectors
from paintscan_dask.parameters import Choice, Integer, Number, check_choice

MIN_TILE_PX = 128
SMALL_SCAN_TILES = 4
"""On a scan smaller than ``SMALL_SCAN_TILES * MIN_TILE_PX``, tiles shrink to a quarter of its side."""
SMALLEST_TILE_PX = 32

PARAMETERS = {
    "sift_size": Integer(minimum=64), "tile_px": Integer(minimum=SMALLEST_TILE_PX, optional=True),
    "max_tiles_per_side": Integer(minimum=2), "model": Choice(*MODELS), "ratio": Number(above=0, below=1),
    "dark": Number(minimum=0, below=1), "passes": Integer(minimum=1, maximum=10),
}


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
        return (*self._bands(direction, np.asarray(self.raw[direction, :, :, r0:r1, c0:c1])), (r0, c0))

    def windows(self, direction, boxes):
        """``window`` of each box (r0, r1, c0, c1), yielded as (index, bands, saturated, origin) in row order.

        Each chunk of ``raw`` is decoded at most once and dropped once the boxes left (sorted by r0)
        start below it: a box reads only the chunks it overlaps, and no chunk is read twice.
        """
        ch, cw = self.raw.chunks[-2:]
        clipped = [(max(r0, 0), min(r1, self.rows), max(c0, 0), min(c1, self.cols)) for r0, r1, c0, c1 in boxes]
        chunks = {}
        for index in sorted(range(len(boxes)), key=lambda i: clipped[i][0]):
            r0, r1, c0, c1 = clipped[index]
            for key in [k for k in chunks if k[0] < r0 // ch]:
                del chunks[key]
            counts = np.empty((self.n_lamp, 3, r1 - r0, c1 - c0), self.raw.dtype)
            for kr in range(r0 // ch, (r1 - 1) // ch + 1):
                for kc in range(c0 // cw, (c1 - 1) // cw + 1):
                    if (kr, kc) not in chunks:
                        chunks[kr, kc] = np.asarray(self.raw[direction, :, :, kr * ch:(kr + 1) * ch,
                                                             kc * cw:(kc + 1) * cw])
                    rs, cs = slice(max(r0, kr * ch), min(r1, (kr + 1) * ch)), slice(max(c0, kc * cw),
                                                                                 min(c1, (kc + 1) * cw))
                    counts[..., rs.start - r0:rs.stop - r0, cs.start - c0:cs.stop - c0] = \
                        chunks[kr, kc][..., rs.start - kr * ch:rs.stop - kr * ch, cs.start - kc * cw:cs.stop - kc * cw]
            yield (index, *self._bands(direction, counts), (r0, c0))

    def _bands(self, direction, counts):
        saturated = np.any(counts >= FULL_SCALE, axis=(0, 1))
        bands = counts.astype(np.float32) / self.white_gain[direction][:, :, None, None].astype(np.float32)
        return bands, saturated

    def downsampled(self, direction, factor):
        """(L, 3, rows // f, cols // f) block means (gain-normalised) and their saturation.

        Read in blocks of whole chunks (sides a multiple of ``factor`` too), each chunk decoded once.
        """
        rows, cols = (self.rows // factor) * factor, (self.cols // factor) * factor
        step_r, step_c = (int(np.lcm(n, factor)) for n in self.raw.chunks[-2:])
        means = np.empty((self.n_lamp, 3, rows // factor, cols // factor), np.float32)
        sat = np.empty((rows // factor, cols // factor), bool)
        for r0 in range(0, rows, step_r):
            r1 = min(r0 + step_r, rows)
            for c0 in range(0, cols, step_c):
                c1 = min(c0 + step_c, cols)
                counts = np.asarray(self.raw[direction, :, :, r0:r1, c0:c1])
                peak = counts.max(axis=(0, 1))
                out = (slice(r0 // factor, r1 // factor), slice(c0 // factor, c1 // factor))
                total = np.zeros(means[(..., *out)].shape, np.float32)  # integer sums: exact below 2**24
                block_peak = np.zeros(total.shape[-2:], peak.dtype)
                for dr in range(factor):
                    for dc in range(factor):
                        total += counts[..., dr::factor, dc::factor]
                        np.maximum(block_peak, peak[dr::factor, dc::factor], out=block_peak)
                means[(..., *out)] = total / (factor * factor)
                sat[out] = block_peak >= FULL_SCALE
        return means / self.white_gain[direction][:, :, None, None].astype(np.float32), sat


def default_tile_px(rows: int, cols: int, max_tiles_per_side: int) -> int:
    """Side of the fine-alignment tiles: the tiles of one side span half of it, and are at least 128 px;
    but at most a quarter of the shorter side (at least 32 px), so that a small scan still holds a few.

    Measured at 8192 px: 256 px tiles leave the worst direction 0.11 px off (mean), 128 px tiles 0.43 px.
    On simulated 256 and 384 px scan sets (a quicklook's binned scans), a quarter of the side registers
    to 0.19 px mean, 0.39 px max (worst direction).
    """
    tile = max(MIN_TILE_PX, max(rows, cols) // (2 * max_tiles_per_side))
    return max(SMALLEST_TILE_PX, min(tile, min(rows, cols) // SMALL_SCAN_TILES))


def register_archive(archive, *, reference_index=0, sift_size=1024, tile_px=None, max_tiles_per_side=16,
                     model="affine", ratio=0.75, dark=0.02, passes=2, min_coverage=0.3, progress=None):
    """Register every direction of an archive's ``raw`` to the reference direction.

    Coarse: ``sift_affine`` on block-averaged chromaticity images. Fine: ``lk_translation`` of
    the reference's textured tiles in windows of the scan, then ``fit_affine`` to the tile centres;
    ``passes`` times, each pass starting from the previous affine.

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
    min_coverage : float
        Share of usable pixels a reference tile needs.
    progress : callable, optional
        A context manager factory wrapped around the computation of the directions (a progress bar).

    Returns
    -------
    dict
        ``affine`` (D, 2, 3), ``rotation_deg`` (D,), ``residual_px`` (D,), ``tiles`` (D,) inlier counts,
        ``coarse`` (D, 2, 3).
    """
    check_choice("model", model, MODELS)
    src = ScanSource(archive)
    tile_px = tile_px or default_tile_px(src.rows, src.cols, max_tiles_per_side)
    factor = 1
    while max(src.rows, src.cols) / (factor * 2) >= sift_size:
        factor *= 2
    to_full = downsampled_to_full(factor)
    to_down = np.linalg.inv(np.vstack([to_full, [0, 0, 1]]))[:2]

    ref_down, ref_sat = src.downsampled(reference_index, factor)
    ref_feat, ref_w = fill_masked(*chromaticity(ref_down, ref_sat, dark=dark, erode_px=0))
    projection = principal_projection(ref_feat, ref_w)
    ref_img = sift_image(ref_feat, ref_w, projection)
    ref_mask = (ref_w > 0).astype(np.uint8)
    ref_sift = sift_features(ref_img, ref_mask)

    # reference tiles with enough structure
    tiles = []
    grid = tile_grid(src.rows, src.cols, tile_px, max_tiles_per_side)
    boxes = [(r - 4, r + tile_px + 4, c - 4, c + tile_px + 4) for r, c in grid]
    for index, bands, sat, _ in src.windows(reference_index, boxes):
        r, c = grid[index]
        feat, w = prepare_features(bands, sat, dark=dark)
        feat, w = feat[:, 4:-4, 4:-4], w[4:-4, 4:-4]
        if w.mean() < min_coverage:
            continue
        tiles.append((r, c, feat, w, texture_strength(feat, w)))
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
            coarse_down, _ = sift_affine(ref_img, sift_image(feat, w, projection), ref_mask,
                                         (w > 0).astype(np.uint8), ratio=ratio, ransac_px=2.0, ref_features=ref_sift)
        except RegistrationError as exc:
            raise RegistrationError(f"the scans of direction {src.directions[j]:g} do not match the reference "
                                    f"scan's ({exc}): check that they show the same painting, or loosen the "
                                    f"ratio test (--set register.ratio=0.8)") from None
        coarse = compose_affines(to_full, compose_affines(coarse_down, to_down))
        margin = int(np.ceil(6 + 2 * factor))
        affine = coarse
        for _ in range(passes):
            on_scan, boxes = [], []
            for i, (r, c, *_) in enumerate(tiles):
                lo, hi = affine_footprint(affine, c, r, c + tile_px, r + tile_px, margin)
                if np.any(lo < 0) or hi[0] > src.cols or hi[1] > src.rows:
                    continue  # the tile does not lie wholly on this scan
                on_scan.append(i)
                boxes.append((lo[1], hi[1], lo[0], hi[0]))
            centres = np.array([[c + (tile_px - 1) / 2, r + (tile_px - 1) / 2] for r, c, *_ in
                                (tiles[i] for i in on_scan)], float).reshape(-1, 2)
            found = np.full(centres.shape, np.nan)
            # each window is aligned as it is read and then dropped: the memory of one chunk row, not of every tile
            for k, bands, wsat, (wr, wc) in src.windows(j, boxes):
                r, c, feat_t, w_t, _ = tiles[on_scan[k]]
                scan_f, scan_w = prepare_features(bands, wsat, dark=dark)
                local = compose_affines(affine, np.array([[1.0, 0, c], [0, 1.0, r]]))
                local[:, 2] -= (wc, wr)
                v, q = lk_translation(feat_t, w_t, scan_f, scan_w, local)
                if q["converged"]:
                    found[k] = affine[:, :2] @ (centres[k] + v) + affine[:, 2]
            if np.isfinite(found).all(axis=1).sum() < 6:
                raise RegistrationError(f"direction {src.directions[j]:g}: fewer than 6 of {len(tiles)} tiles "
                                        f"aligned; try smaller tiles (--set register.tile_px=64)")
            affine, inliers, resid = fit_affine(centres, found, model=model)
        rms = float(np.sqrt(np.mean(resid[inliers] ** 2)))
        return affine, coarse, rms, int(inliers.sum())

    with progress() if progress else contextlib.nullcontext():
        results = dask.compute(*[dask.delayed(one)(j) for j in range(src.n_dir)])
    affine = np.stack([r[0] for r in results])
    return {"affine": affine, "coarse": np.stack([r[1] for r in results]),
            "rotation_deg": np.array([affine_rotation_deg(a) for a in affine]),
            "residual_px": np.array([r[2] for r in results]), "tiles": np.array([r[3] for r in results])}


def run(scanset, archive, *, progress=None, sift_size: int = 1024, tile_px: int | None = None,
        max_tiles_per_side: int = 16, model: str = "affine", ratio: float = 0.75, dark: float = 0.02,
        passes: int = 2) -> None:
    """Stage ``register``: write ``affine``, ``rotation_deg``, ``light`` and ``registration_residual_px``.

    Parameters are those of ``register_archive``. The light vectors use the registered rotation.
    """
    reference_index = list(scanset.directions_deg).index(scanset.reference_direction)
    result = register_archive(archive, reference_index=reference_index, sift_size=sift_size, tile_px=tile_px,
                              max_tiles_per_side=max_tiles_per_side, model=model, ratio=ratio, dark=dark,
                              passes=passes, progress=progress)
    light = light_vectors(scanset.lamps, result["rotation_deg"])
    ds = xr.Dataset(
        {
            "affine": (("direction", "affine_row", "affine_col"), result["affine"],
                       {"units": "px", "long_name": "registered map reference pixel (c, r, 1) -> scan pixel (c, r)"}),
            "rotation_deg": (("direction",), result["rotation_deg"],
                             {"units": "degree", "long_name": "registered rotation of the painting in each scan"}),
            "light": (("direction", "lamp", "component"), light,
                      {"units": "1", "long_name": "unit light vector in the painting frame (registered rotation)"}),
            "registration_residual_px": (("direction",), result["residual_px"],
                                         {"units": "px", "long_name": "RMS residual of tile alignments about the affine"}),
            "registration_tiles": (("direction",), result["tiles"],
                                   {"units": "1", "long_name": "tiles kept in the affine fit"}),
        },
    )
    archive_io.write_variables(archive, ds)
