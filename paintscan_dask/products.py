"""Products derived from an archive, lazily: a region in mm, area-averaged reductions, colour and
normal maps. Exports, pyramids, the report and the xarray accessor are built on these.

Every function takes and returns xarray objects backed by dask (nothing is computed here), with the
archive's coordinates ``y`` and ``x`` in mm (``docs/conventions.md``: x right, y down).
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from paintscan_dask.errors import PaintscanError
from paintscan_dask.model import colour as cie
from paintscan_dask.parameters import check_choice

COLOUR_SPACES = ("sRGB", "linear-sRGB", "XYZ", "Lab")
"""``sRGB`` is gamma-encoded and clipped to [0, 1]; ``linear-sRGB`` and ``XYZ`` (Y = 1 for the perfect
diffuser) are not clipped; ``Lab`` is CIELAB with the perfect diffuser under the illuminant as white."""


def parse_region(text: str) -> tuple[float, float, float, float]:
    """``"X0,Y0,X1,Y1"`` (mm) -> a region tuple, for command lines."""
    try:
        values = tuple(float(part) for part in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 4:
        raise PaintscanError(f"region {text!r}: give X0,Y0,X1,Y1 in mm, e.g. 10,5,20,15")
    return values


def select_region(ds, region_mm=None):
    """The pixels of ``ds`` whose centres lie in ``region_mm = (x0, y0, x1, y1)`` (mm, either order).

    ``None`` is the whole grid. An empty region or one outside the painting frame is refused.
    """
    if region_mm is None:
        return ds
    x0, y0, x1, y1 = (float(v) for v in region_mm)
    part = ds.sel(x=slice(min(x0, x1), max(x0, x1)), y=slice(min(y0, y1), max(y0, y1)))
    if part.sizes["x"] == 0 or part.sizes["y"] == 0:
        raise PaintscanError(
            f"region {region_mm}: holds no pixel of the painting frame, which spans x "
            f"{float(ds.x[0]):.3f}..{float(ds.x[-1]):.3f} mm and y {float(ds.y[0]):.3f}..{float(ds.y[-1]):.3f} mm")
    return part


def area_mean(data, factor: int):
    """Means over ``factor`` x ``factor`` px blocks in y and x, NaN ignored (NaN only where a block has no
    value); a partial block at the far edges is the mean of the pixels it has. Coordinates become the
    blocks' mean positions, so a reduced grid stays in mm."""
    factor = int(factor)
    if factor < 1:
        raise PaintscanError(f"scale {factor}: give a whole number of pixels, 1 or more")
    if factor == 1:
        return data
    return data.coarsen(y=factor, x=factor, boundary="pad", coord_func="mean").mean()


def colour(ds, *, illuminant: str = cie.ILLUMINANT, space: str = "sRGB"):
    """The colour of ``reflectance`` under ``illuminant`` (a CIE illuminant name known to colour-science),
    as (y, x, colour_channel) float32; NaN where there is no reflectance."""
    check_choice("space", space, COLOUR_SPACES)
    reflectance = ds.reflectance
    channels = {"XYZ": ["X", "Y", "Z"], "Lab": ["L", "a", "b"]}.get(space, ["R", "G", "B"])

    weights = np.asarray(cie.xyz_weights(illuminant), dtype=np.float32)

    def kernel(block):
        # (61, y, x) contracted in place: 0.05 s a 512 px chunk, against 0.18 s with the wavelengths moved last
        values = np.moveaxis(np.tensordot(weights.T, block, axes=(1, 0)), 0, -1)
        if space == "Lab":
            values = cie.xyz_to_lab(values, illuminant=illuminant)
        elif space == "linear-sRGB":
            values = cie.xyz_to_linear_srgb(values)
        elif space == "sRGB":
            linear = cie.xyz_to_linear_srgb(values)
            values = np.where(np.isnan(linear), np.nan, cie.srgb_encode(linear))
        return values.astype(np.float32)

    data = reflectance.data.rechunk({0: -1}).map_blocks(
        kernel, dtype=np.float32, chunks=reflectance.data.chunks[1:] + ((3,),), drop_axis=0, new_axis=2)
    return xr.DataArray(data, dims=("y", "x", "colour_channel"),
                        coords={"y": ds.y, "x": ds.x, "colour_channel": channels},
                        attrs={"long_name": f"colour ({space}) under {illuminant}", "units": "1",
                               "illuminant": illuminant, "colour_space": space})


def normal_map(ds, *, y_up: bool = False):
    """Unit normals encoded as a normal map, ``(n + 1) / 2`` in [0, 1], as (y, x, component) float32.

    The components are those of ``docs/conventions.md`` (x right, y down the image, z toward the
    viewer); ``y_up=True`` negates y, the convention of RTI viewers (Relight) and of most 3-D software.
    NaN where there is no normal.
    """
    normal = ds.normal
    if y_up:
        normal = normal * xr.DataArray([1.0, -1.0, 1.0], dims="component", coords={"component": normal.component})
    encoded = ((normal + 1.0) / 2.0).astype(np.float32).transpose("y", "x", "component")
    encoded.attrs = {"long_name": "normal map (n + 1) / 2" + (", y up" if y_up else ", y down"), "units": "1",
                     "y_axis": "up" if y_up else "down"}
    return encoded


def covered_by_all(ds, step: int = 1) -> np.ndarray:
    """Boolean (y, x) mask, every ``step``-th pixel, of the painting-frame pixels that every direction's
    scan covers, from the registered ``affine`` and the scan size (no pixel data read)."""
    rows, cols = ds.sizes["row"], ds.sizes["col"]
    r, c = np.mgrid[0:ds.sizes["y"]:step, 0:ds.sizes["x"]:step].astype(np.float64)
    covered = np.ones(r.shape, bool)
    for affine in ds.affine.values:
        sc = affine[0, 0] * c + affine[0, 1] * r + affine[0, 2]
        sr = affine[1, 0] * c + affine[1, 1] * r + affine[1, 2]
        covered &= (sc >= 0) & (sc <= cols - 1) & (sr >= 0) & (sr <= rows - 1)
    return covered


def _largest_rectangle(mask: np.ndarray) -> tuple[int, int, int, int]:
    """(row0, col0, row1, col1), inclusive, of the largest all-True axis-aligned rectangle of ``mask``
    (the histogram method: for each row, the largest rectangle under the heights of True runs above it)."""
    best, best_area = (0, 0, -1, -1), 0
    heights = np.zeros(mask.shape[1] + 1, int)
    for row in range(mask.shape[0]):
        heights[:-1] = np.where(mask[row], heights[:-1] + 1, 0)
        stack = []
        for col, height in enumerate(heights):
            start = col
            while stack and stack[-1][1] >= height:
                start, top = stack.pop()
                if top * (col - start) > best_area:
                    best_area = top * (col - start)
                    best = (row - top + 1, start, row, col - 1)
            stack.append((start, height))
    return best


def painting_extent(ds) -> tuple[float, float, float, float]:
    """The region (x0, y0, x1, y1) in mm of the largest axis-aligned rectangle that every direction covers:
    the painting without the wedges that some rotations leave uncovered. Found on a grid of at most
    ~256 px a side, so its edges are within one step of that grid (kept on the inside)."""
    step = max(1, max(ds.sizes["y"], ds.sizes["x"]) // 256)
    r0, c0, r1, c1 = _largest_rectangle(covered_by_all(ds, step))
    if r1 < r0:
        raise PaintscanError("no pixel of the painting frame is covered by every direction: nothing to crop to")
    ys, xs = ds.y.values[::step], ds.x.values[::step]
    return float(xs[c0]), float(ys[r0]), float(xs[c1]), float(ys[r1])
