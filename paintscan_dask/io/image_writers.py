"""Streamed image writers: an RGB image arriving as horizontal strips, written without ever holding it whole.

Both take the image's shape and an iterator of strips (rows, width, 3) of gamma-encoded values in
[0, 1] (NaN: no data, written black), top to bottom, and hold at most one row of TIFF tiles (or one
strip) in memory.

- ``write_tiff16``: a tiled 16-bit RGB TIFF (tifffile, deflate with the horizontal predictor), BigTIFF
  when the uncompressed image passes 2 GiB.
- ``write_png8``: an 8-bit RGB PNG, its rows filtered (Sub) and deflated (zlib) strip by strip into IDAT
  chunks as they come (the PNG format allows any number of IDAT chunks of one zlib stream).

References
----------
PNG (Portable Network Graphics) Specification, Third Edition, W3C (2025), sections 5, 7.3, 9, 11.2.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

TIFF_TILE = 256
"""Side of a TIFF tile (px; TIFF wants a multiple of 16)."""
PNG_LEVEL = 6
"""zlib level of the PNG stream (the zlib default)."""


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


def _tiff_tiles(shape, strips, tile):
    """Tiles (tile, tile, 3) uint16 in row-major order from strips of any height."""
    rows, cols = shape
    band = np.zeros((tile, cols, 3), np.uint16)
    filled = 0
    done = 0
    for strip in strips:
        strip = to_codes(strip, np.uint16)
        start = 0
        while start < strip.shape[0]:
            take = min(tile - filled, strip.shape[0] - start)
            band[filled:filled + take] = strip[start:start + take]
            filled, start = filled + take, start + take
            if filled == tile or done + filled == rows:
                for c0 in range(0, cols, tile):
                    out = np.zeros((tile, tile, 3), np.uint16)
                    out[:filled, :min(tile, cols - c0)] = band[:filled, c0:c0 + tile]
                    yield out
                done, filled = done + filled, 0
        del strip  # before the next strip is computed
    if done != rows:
        raise ValueError(f"strips held {done + filled} rows, the image {rows}")


def write_tiff16(path, shape, strips, *, dpi: float | None = None, tile: int = TIFF_TILE) -> None:
    """Write strips of an RGB image (``shape`` = rows, cols) as a tiled 16-bit TIFF."""
    import tifffile

    rows, cols = shape
    resolution = {"resolution": (dpi, dpi), "resolutionunit": "INCH"} if dpi else {}
    with tifffile.TiffWriter(path, bigtiff=rows * cols * 6 > 2**31) as tif:
        tif.write(_tiff_tiles(shape, strips, tile), shape=(rows, cols, 3), dtype=np.uint16, tile=(tile, tile),
                  photometric="rgb", planarconfig="contig", compression="zlib", predictor=True, metadata=None,
                  **resolution)


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def _sub_filtered(rows) -> bytes:
    """Rows (n, width, 3) uint8, each led by filter type 1 (Sub: the difference to the pixel on its left)."""
    filtered = rows.copy()
    filtered[:, 1:] -= rows[:, :-1]  # uint8: modulo 256, as the filter is defined
    lead = np.ones((rows.shape[0], 1), np.uint8)
    return np.hstack([lead, filtered.reshape(rows.shape[0], -1)]).tobytes()


def write_png8(path, shape, strips, *, dpi: float | None = None) -> None:
    """Write strips of an RGB image (``shape`` = rows, cols) as an 8-bit PNG, deflated as they come."""
    rows, cols = shape
    compressor = zlib.compressobj(PNG_LEVEL)
    written = 0
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n")
        f.write(_png_chunk(b"IHDR", struct.pack(">IIBBBBB", cols, rows, 8, 2, 0, 0, 0)))
        if dpi:
            per_metre = int(round(dpi / 0.0254))
            f.write(_png_chunk(b"pHYs", struct.pack(">IIB", per_metre, per_metre, 1)))
        for strip in strips:
            codes = to_codes(strip, np.uint8)
            written += codes.shape[0]
            data = compressor.compress(_sub_filtered(codes))
            if data:
                f.write(_png_chunk(b"IDAT", data))
            del strip, codes  # before the next strip is computed
        if written != rows:
            raise ValueError(f"strips held {written} rows, the image {rows}")
        f.write(_png_chunk(b"IDAT", compressor.flush()))
        f.write(_png_chunk(b"IEND", b""))
