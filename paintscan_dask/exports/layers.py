"""The arrays that the exports write, lazily (dask), on the grid of a region and a scale: normal and
colour codes, height, reflectance and their description.

A region (mm) keeps the pixels whose centres lie in it (``products.select_region``); a scale N averages
N x N px blocks (``products.area_mean``), NaN ignored, so an exported pixel is the mean of the archive
pixels it covers and its position the mean of theirs.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from paintscan_dask import __version__, products
from paintscan_dask.errors import PaintscanError
from paintscan_dask.model import colour as cie

CODE_MAX = 65535
NO_NORMAL_CODE = 0
"""The code of all three components of a pixel without a normal: (0, 0, 0) decodes to (-1, -1, -1), which
no unit normal is, so a reader can tell a missing normal from a real one (a flat (0, 0, 1) would not)."""


def grid(ds, names, region_mm=None, scale: int = 1) -> xr.Dataset:
    """The variables ``names`` of ``ds`` on the export grid: the pixels in ``region_mm``, averaged over
    ``scale`` x ``scale`` px blocks. An archive without them (an ``ingest`` workflow's) is refused."""
    missing = [name for name in names if name not in ds]
    if missing:
        raise PaintscanError(f"the archive has no {', '.join(missing)}: run the workflow that makes it "
                             "(docs/workflows.md) before exporting it")
    return products.area_mean(products.select_region(ds[list(names)], region_mm), scale)


def _codes(values, top: int, missing: int = 0):
    """Values in [0, 1] -> rounded integer codes 0..``top`` (uint16 or uint8 by ``top``), ``missing``
    where NaN."""
    dtype = np.uint8 if top <= 255 else np.uint16
    codes = (values.astype(np.float64).clip(0.0, 1.0) * top).round()  # methods: np.clip would compute it
    return xr.where(np.isnan(values), missing, codes).astype(dtype)


def normal_codes(ds, *, region_mm=None, scale: int = 1, y_up: bool = False) -> xr.DataArray:
    """16-bit normal map (y, x, component) uint16: ``round((n + 1) / 2 * 65535)``, with n the unit normal
    (after a scale, the block mean made unit again, as a mip-map of a normal map is), y down or up;
    ``NO_NORMAL_CODE`` where there is no normal."""
    normal = grid(ds, ["normal"], region_mm, scale).normal
    if scale > 1:
        normal = (normal / np.sqrt((normal ** 2).sum("component", skipna=False))).astype(np.float32)
    encoded = products.normal_map(xr.Dataset({"normal": normal}), y_up=y_up)
    return _codes(encoded, CODE_MAX, NO_NORMAL_CODE)


def colour_codes(ds, *, region_mm=None, scale: int = 1, illuminant: str = cie.ILLUMINANT,
                 top: int = CODE_MAX) -> xr.DataArray:
    """sRGB (y, x, colour_channel) of the (block-mean) reflectance under ``illuminant`` as codes
    ``round(c * top)``: 16-bit by default, 8-bit with ``top=255``; 0 where there is no reflectance."""
    cie.xyz_weights(illuminant)  # an unknown illuminant is refused now, not halfway through the export
    srgb = products.colour(grid(ds, ["reflectance"], region_mm, scale), illuminant=illuminant, space="sRGB")
    return _codes(srgb, top)


def height_um(ds, *, region_mm=None, scale: int = 1) -> xr.DataArray:
    """Height (y, x) float32 in um, NaN where unknown."""
    return grid(ds, ["height"], region_mm, scale).height.astype(np.float32)


def reflectance(ds, *, region_mm=None, scale: int = 1) -> xr.DataArray:
    """Reflectance factor (y, x, wavelength) float32, all wavelengths in one chunk, NaN where unknown.
    Exact at scale 1: a stored code is ``code * 2^-15 - 0.5`` (``docs/archive.md``), 17 significant bits."""
    cube = grid(ds, ["reflectance"], region_mm, scale).reflectance.astype(np.float32)
    return cube.transpose("y", "x", "wavelength").chunk({"wavelength": -1})


def pixel_size_mm(ds, scale: int = 1) -> float:
    """The side of an exported pixel, mm: the archive's ``pixel_pitch_mm`` times the scale."""
    return float(ds.attrs["pixel_pitch_mm"]) * scale


def description(ds, data: xr.DataArray, *, what: str, scale: int, **more) -> dict:
    """What an exported file records about itself: the painting, the software, the grid (first pixel
    centre and pixel size, mm, painting frame of ``docs/conventions.md``), and ``more``."""
    return {"paintscan_export": what, "painting": ds.attrs.get("painting", ""),
            "software": f"paintscan {__version__}",
            "frame": "x right (columns), y down (rows), painting frame, mm",
            "x0_mm": round(float(data.x[0]), 6), "y0_mm": round(float(data.y[0]), 6),
            "pixel_size_mm": pixel_size_mm(ds, scale), "scale": scale, **more}
