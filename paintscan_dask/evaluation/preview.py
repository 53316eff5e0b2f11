"""Previews of an archive's maps for figures: the painting's extent, area-averaged to at most ~1024 px a side.

Every preview is read lazily and reduced chunk by chunk with dask (``block_means``): a task holds one
stored chunk (512 x 512 px by default) and the sums of the blocks it touches, never the whole painting, so
the memory a report needs is bounded by a row of chunks' partial sums plus a few copies of the preview
(1024 x 1024 x 3 float64, 25 MB), whatever the size of the painting.

Measured with benchmarks/preview_memory.py (tracemalloc peak of an area mean to 820 x 600 px of a
(y, x, 3) float32 dask array in 512 px chunks of 4100 x 3000, 8200 x 6000 and 16400 x 12000 px): 54, 42
and 44 MB; ``products.area_mean`` (xarray's ``coarsen``, whose rechunk to whole blocks holds rows of
chunks) gave the same means at a peak of 121, 221 and 467 MB, growing with the painting.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import numpy as np
import xarray as xr

from paintscan_dask import products

PREVIEW_PX = 1024
"""The longest side of a preview (px); a report's maps are drawn at about 6-10 inches wide, 864-1440 px at
the report's 144 dpi, so a finer preview would only be resampled away."""


@dataclass(frozen=True)
class PreviewGrid:
    """The grid of a preview: archive pixels ``y0:y1, x0:x1`` in blocks of ``factor`` x ``factor``.

    The crop is trimmed to whole blocks (at most ``factor - 1`` px off its far edges), so every preview
    pixel is the mean of exactly ``factor**2`` archive pixels and ``extent_mm`` is exact.
    """

    y0: int
    y1: int
    x0: int
    x1: int
    factor: int
    pitch_mm: float  # archive pixel pitch

    @classmethod
    def of(cls, ds: xr.Dataset, *, max_px: int = PREVIEW_PX) -> "PreviewGrid":
        """The grid of ``ds`` cropped to ``products.painting_extent`` (the whole frame if unregistered)."""
        pitch = float(ds.attrs["pixel_pitch_mm"])
        if "affine" in ds:
            x_lo, y_lo, x_hi, y_hi = products.painting_extent(ds)
            y0, y1 = np.searchsorted(ds.y.values, [y_lo, y_hi], side="left")
            x0, x1 = np.searchsorted(ds.x.values, [x_lo, x_hi], side="left")
            y1, x1 = y1 + 1, x1 + 1  # painting_extent's edges are pixel centres, inclusive
        else:
            y0, y1, x0, x1 = 0, ds.sizes["y"], 0, ds.sizes["x"]
        factor = max(1, -(-max(y1 - y0, x1 - x0) // max_px))
        y1 = y0 + max(1, (y1 - y0) // factor) * factor
        x1 = x0 + max(1, (x1 - x0) // factor) * factor
        return cls(int(y0), int(y1), int(x0), int(x1), int(factor), pitch)

    @property
    def preview_pitch_mm(self) -> float:
        return self.pitch_mm * self.factor

    @property
    def extent_mm(self) -> tuple[float, float, float, float]:
        """(left, right, bottom, top) in mm of the preview's outer pixel edges, for ``imshow(extent=)``
        with y down (pixel (r, c) is centred on ``(c * pitch, r * pitch)``)."""
        half = self.pitch_mm / 2
        return (self.x0 * self.pitch_mm - half, self.x1 * self.pitch_mm - half,
                self.y1 * self.pitch_mm - half, self.y0 * self.pitch_mm - half)

    def crop(self, data):
        """The grid's pixels of a (y, x, ...) DataArray or Dataset, by position (lazy)."""
        return data.isel(y=slice(self.y0, self.y1), x=slice(self.x0, self.x1))

    def mean(self, array: xr.DataArray) -> np.ndarray:
        """The area means of ``array`` (dims y, x, then any others) on the grid, computed block by block."""
        cropped = self.crop(array).transpose("y", "x", ...)
        return block_means(cropped.data, self.factor)


def block_means(data, factor: int) -> np.ndarray:
    """Means (NaN ignored; NaN where a block has none) over ``factor`` x ``factor`` px blocks of a dask
    array (y, x, ...), blocks counted from its first pixel; a partial block at the far edges is the mean of
    the pixels it has (the means of ``products.area_mean``).

    Each stored chunk gives the sums and counts of the blocks it touches (one task, no rechunk); they are
    computed a row of chunks at a time and added up, so the blocks that straddle two chunks get both
    parts. Memory: a row of chunks' partial sums, the sums and counts of the preview and the result.
    """
    import dask.array as da

    data = da.asarray(data)
    if factor == 1:
        return data.astype(np.float64).compute()
    firsts, counts = [], []
    for chunks in data.chunks[:2]:
        starts = np.cumsum((0,) + chunks[:-1])
        first, last = starts // factor, (starts + np.asarray(chunks) - 1) // factor
        firsts.append(first)
        counts.append(tuple(int(n) for n in last - first + 1))

    def partial(block, block_info=None):
        (r0, r1), (c0, c1) = block_info[0]["array-location"][:2]
        top, left = r0 % factor, c0 % factor
        rows, cols = -(-(top + r1 - r0) // factor), -(-(left + c1 - c0) // factor)
        values = np.full((rows * factor, cols * factor) + block.shape[2:], np.nan)  # whole blocks
        values[top:top + r1 - r0, left:left + c1 - c0] = block
        finite = np.isfinite(values)
        values[~finite] = 0.0
        shape = (rows, factor, cols, factor) + block.shape[2:]
        return np.stack([values.reshape(shape).sum(axis=(1, 3)), finite.reshape(shape).sum(axis=(1, 3))], axis=-1)

    parts = data.map_blocks(partial, dtype=np.float64, new_axis=data.ndim,
                            chunks=tuple(counts) + data.chunks[2:] + ((2,),))
    cols = np.concatenate([np.arange(f, f + n) for f, n in zip(firsts[1], counts[1])])
    total = np.zeros((firsts[0][-1] + counts[0][-1], cols[-1] + 1) + parts.shape[2:])
    for band, (first, count) in enumerate(zip(firsts[0], counts[0])):  # a row of chunks at a time
        np.add.at(total, (np.arange(first, first + count)[:, None], cols[None, :]), parts.blocks[band].compute())
    with np.errstate(invalid="ignore", divide="ignore"):
        return total[..., 0] / total[..., 1]


def colour_preview(grid: PreviewGrid, rgb: xr.DataArray) -> np.ndarray:
    """(y, x, 3) sRGB in [0, 1] of the archive's 8-bit ``rgb``, averaged in linear light (IEC 61966-2-1
    decoded through a 256-entry table, then encoded again), so a mean of black and white is mid-grey in
    luminance, not the darker mean of the code values."""
    import colour

    table = colour.cctf_decoding(np.arange(256) / 255.0, function="sRGB")
    linear = rgb.copy(data=rgb.data.map_blocks(partial(np.take, table), dtype=np.float64))
    return np.clip(colour.cctf_encoding(grid.mean(linear), function="sRGB"), 0, 1)


def normal_preview(grid: PreviewGrid, normal: xr.DataArray) -> np.ndarray:
    """(3, y, x) unit normals: the area mean of the archive's normals, renormalised (the normal of the
    mean surface orientation over each block; NaN where a block has no normal)."""
    mean = np.moveaxis(grid.mean(normal), -1, 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return mean / np.linalg.norm(mean, axis=0)


def robust_limits(values, percentile: float) -> tuple[float, float]:
    """The ``100 - percentile`` and ``percentile`` percentiles of the finite ``values``."""
    finite = np.asarray(values)[np.isfinite(values)]
    if not finite.size:
        return 0.0, 1.0
    low, high = np.percentile(finite, [100 - percentile, percentile])
    return float(low), float(high) if high > low else float(low) + 1.0


def values_at(array: xr.DataArray, xy_mm, *, pitch_mm: float) -> np.ndarray:
    """Values of a (y, x) map at the pixels nearest to points ``xy_mm`` (n, 2: x, y in mm), NaN off the
    frame; vectorised indexing reads only the chunks that hold the points."""
    xy = np.asarray(xy_mm, dtype=np.float64).reshape(-1, 2)
    cols, rows = np.rint(xy[:, 0] / pitch_mm).astype(int), np.rint(xy[:, 1] / pitch_mm).astype(int)
    inside = (rows >= 0) & (rows < array.sizes["y"]) & (cols >= 0) & (cols < array.sizes["x"])
    out = np.full(len(xy), np.nan)
    if inside.any():
        out[inside] = array.isel(y=xr.DataArray(rows[inside], dims="point"),
                                 x=xr.DataArray(cols[inside], dims="point")).values
    return out
