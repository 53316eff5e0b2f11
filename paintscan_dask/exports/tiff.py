"""Tiled TIFF, written tile by tile (tifffile), deflate-compressed with a predictor, with the pixel size
in the resolution tags and a JSON description (ImageDescription) that tifffile and any JSON reader parse.

Memory: one tile of the image (``blocks.tile_side``, at most 512 x 512 px) and the chunks of the archive
under it; tifffile is given one encoding thread, so it pulls one tile at a time from the iterator.
"""

from __future__ import annotations

import numpy as np
import tifffile

from paintscan_dask.exports.blocks import tile_side, tiles

GDAL_METADATA_TAG = 42112
GDAL_NODATA_TAG = 42113
BIGTIFF_BYTES = 2 ** 32 - 2 ** 26
"""Above this many bytes of pixels (before compression) the file is a BigTIFF, whose offsets are 64-bit;
classic TIFF offsets are 32-bit (4 GiB), less a margin for the tags."""


def write_tiff(path, data, *, metadata: dict, pixel_size_mm: float, photometric: str = "minisblack",
               iccprofile: bytes | None = None, extratags=()) -> None:
    """Write ``data`` (y, x) or (y, x, samples), a dask-backed array, as a tiled TIFF.

    Parameters
    ----------
    data : xarray.DataArray or dask array
        Samples per pixel last, contiguous (``planarconfig`` contig); float data gets the floating-point
        predictor (3), integers the horizontal one (2).
    metadata : dict
        Written as JSON in ImageDescription (tifffile's "shaped" description, with ``shape`` added).
    pixel_size_mm : float
        XResolution = YResolution = 10 / pixel_size_mm pixels per cm, ResolutionUnit centimeter.
    photometric : {"minisblack", "rgb"}
    iccprofile : bytes, optional
        An ICC profile, embedded as tag 34675 (InterColorProfile).
    extratags : sequence
        tifffile ``extratags`` tuples (code, dtype, count, value, writeonce).
    """
    array = getattr(data, "data", data)
    side = tile_side(array)
    pixels_per_cm = 10.0 / pixel_size_mm
    tifffile.imwrite(
        path, tiles(array, side), shape=array.shape, dtype=array.dtype, tile=(side, side),
        photometric=photometric, planarconfig="contig" if array.ndim == 3 else None,
        compression="zlib", predictor=3 if np.dtype(array.dtype).kind == "f" else 2,
        resolution=(pixels_per_cm, pixels_per_cm), resolutionunit="CENTIMETER", metadata=metadata,
        iccprofile=iccprofile, extratags=list(extratags), maxworkers=1,
        bigtiff=array.nbytes > BIGTIFF_BYTES)


def gdal_nodata_nan():
    """The GDAL_NODATA tag saying NaN is no data (GDAL, QGIS and rasterio read it)."""
    return (GDAL_NODATA_TAG, "s", 0, "nan", True)


def gdal_band_metadata(wavelengths_nm) -> tuple:
    """The GDAL_METADATA tag naming each band by its wavelength: a description ``"400 nm"`` and GDAL's
    ``CENTRAL_WAVELENGTH_UM`` in the IMAGERY domain, which GDAL (3.10 and later) reads as the band's
    wavelength."""
    items = []
    for band, nm in enumerate(wavelengths_nm):
        items.append(f'<Item name="DESCRIPTION" sample="{band}" role="description">{nm:g} nm</Item>')
        items.append(f'<Item name="CENTRAL_WAVELENGTH_UM" sample="{band}" domain="IMAGERY">{nm / 1000:g}</Item>')
    xml = "<GDALMetadata>\n" + "\n".join(items) + "\n</GDALMetadata>"
    return (GDAL_METADATA_TAG, "s", 0, xml, True)


def srgb_icc_profile() -> bytes:
    """An sRGB ICC profile (Little CMS's built-in sRGB, through Pillow's ImageCms), to embed."""
    from PIL import ImageCms

    return ImageCms.ImageCmsProfile(ImageCms.createProfile("sRGB")).tobytes()
