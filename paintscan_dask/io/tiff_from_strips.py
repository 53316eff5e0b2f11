"""A tiled 16-bit RGB TIFF written from an image arriving as horizontal strips, without ever holding it whole.

``write_tiff16`` takes the image's shape and an iterator of strips (rows, width, 3) of gamma-encoded
values in [0, 1] (NaN: no data, written black), top to bottom, of any height, and holds one row of TIFF
tiles: tifffile writes them from an iterator (deflate with the horizontal predictor; BigTIFF when the
uncompressed image passes 2 GiB). ``to_codes`` and ``code_strips`` turn such values into 8- or 16-bit
code values (the 8-bit PNG of a render goes through ``exports.png.write_png``).
"""

from __future__ import annotations

import numpy as np

TIFF_TILE = 256
"""Side of a TIFF tile (px; TIFF wants a multiple of 16)."""
CODE_BLOCK_ROWS = 64
"""Rows of a strip turned into code values at a time: the float64 temporaries stay 12 MiB at 8192 px wide."""


def to_codes(encoded, dtype) -> np.ndarray:
    """Integer code values of gamma-encoded values in [0, 1]: ``rint(v * max)``, NaN -> 0, ``CODE_BLOCK_ROWS``
    rows at a time."""
    top = np.iinfo(dtype).max
    encoded = np.asarray(encoded)
    out = np.empty(encoded.shape, dtype)
    for r0 in range(0, encoded.shape[0], CODE_BLOCK_ROWS):
        v = np.array(encoded[r0:r0 + CODE_BLOCK_ROWS], dtype=np.float64)
        np.nan_to_num(v, copy=False, nan=0.0)
        np.clip(v, 0.0, 1.0, out=v)
        v *= top
        out[r0:r0 + CODE_BLOCK_ROWS] = np.rint(v, out=v)
    return out


def code_strips(strips, dtype):
    """``to_codes`` of each strip, holding neither the strip nor its codes while the next strip is made."""
    for strip in strips:
        codes = to_codes(strip, dtype)
        del strip
        yield codes
        del codes


def _tiff_tiles(shape, strips, tile):
    """Tiles (tile, tile, 3) uint16 in row-major order from strips of any height."""
    rows, cols = shape
    band = np.zeros((tile, cols, 3), np.uint16)
    filled = 0
    done = 0
    for codes in code_strips(strips, np.uint16):
        start = 0
        while start < codes.shape[0]:
            take = min(tile - filled, codes.shape[0] - start)
            band[filled:filled + take] = codes[start:start + take]
            filled, start = filled + take, start + take
            if filled == tile or done + filled == rows:
                for c0 in range(0, cols, tile):
                    out = np.zeros((tile, tile, 3), np.uint16)
                    out[:filled, :min(tile, cols - c0)] = band[:filled, c0:c0 + tile]
                    yield out
                done, filled = done + filled, 0
        del codes  # before the next strip is computed
    if done != rows:
        raise ValueError(f"strips held {done + filled} rows, the image {rows}")


def write_tiff16(path, shape, strips, *, pixel_size_mm: float, description: str, tile: int = TIFF_TILE) -> None:
    """Write strips of an RGB image (``shape`` = rows, cols) as a tiled 16-bit TIFF, with the pixel size in
    its resolution tags and ``description`` as its ImageDescription."""
    import tifffile

    rows, cols = shape
    pixels_per_cm = 10.0 / pixel_size_mm
    with tifffile.TiffWriter(path, bigtiff=rows * cols * 6 > 2**31) as tif:
        tif.write(_tiff_tiles(shape, strips, tile), shape=(rows, cols, 3), dtype=np.uint16, tile=(tile, tile),
                  photometric="rgb", planarconfig="contig", compression="zlib", predictor=True, metadata=None,
                  description=description, resolution=(pixels_per_cm, pixels_per_cm), resolutionunit="CENTIMETER")
