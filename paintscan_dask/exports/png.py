"""16-bit (or 8-bit) RGB PNG, streamed: the rows of each strip are compressed by one running
``zlib.compressobj`` and written as IDAT chunks as they come (PNG specification, ISO/IEC 15948:2004).

Memory: one strip of rows (a row of the archive's chunks) as big-endian uint16, plus the chunks under it.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

SIGNATURE = b"\x89PNG\r\n\x1a\n"
BIT_DEPTHS = {np.dtype(np.uint8): 8, np.dtype(np.uint16): 16}
COLOUR_TYPE_RGB = 2
FILTER_NONE = 0
"""Rows are stored unfiltered by default: on the 263 x 300 px test painting's normal map the Sub filter (type 1)
compressed to 352786 bytes against 340775 unfiltered (the low bits of 16-bit normals are noise)."""
FILTER_SUB = 1
"""The Sub filter (each byte less the byte one pixel to its left, modulo 256), for 8-bit images: the default
render of the simulated 2048 px painting compresses to 4.80 MB with it against 5.41 MB unfiltered, that of
the 8192 px one to 61.9 MB against 73.1 MB (``paintscan render``)."""
ZLIB_LEVEL = 6


def _chunk(file, kind: bytes, data: bytes) -> None:
    file.write(struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data)))


def _scanlines(rows: np.ndarray, filter_type: int = FILTER_NONE) -> bytes:
    """(n, width, 3) uint16 or uint8 -> the PNG scanlines: a filter-type byte, then the row, big-endian,
    filtered by ``FILTER_NONE`` or ``FILTER_SUB``."""
    raw = rows.astype(rows.dtype.newbyteorder(">")).view(np.uint8).reshape(rows.shape[0], -1)
    if filter_type == FILTER_SUB:
        pixel = 3 * rows.dtype.itemsize
        filtered = raw.copy()
        filtered[:, pixel:] -= raw[:, :-pixel]  # uint8: modulo 256, as the filter is defined
        raw = filtered
    return np.hstack([np.full((raw.shape[0], 1), filter_type, np.uint8), raw]).tobytes()


def write_png(path, strips, *, height: int, width: int, text: dict, pixel_size_mm: float, dtype=np.uint16,
              filter_type: int = FILTER_NONE) -> None:
    """Write a 16-bit (``dtype`` uint16) or 8-bit (uint8) RGB PNG from ``strips``, an iterable of
    (rows, width, 3) arrays of that dtype, top to bottom, every row filtered by ``filter_type``.

    ``text`` becomes tEXt chunks (keyword -> Latin-1 text); ``pixel_size_mm`` the pHYs chunk (pixels per
    metre, rounded to a whole number as PNG stores it).
    """
    pixels_per_metre = round(1000.0 / pixel_size_mm)
    with open(path, "wb") as file:
        file.write(SIGNATURE)
        bit_depth = BIT_DEPTHS[np.dtype(dtype)]
        _chunk(file, b"IHDR", struct.pack(">IIBBBBB", width, height, bit_depth, COLOUR_TYPE_RGB, 0, 0, 0))
        _chunk(file, b"pHYs", struct.pack(">IIB", pixels_per_metre, pixels_per_metre, 1))
        for keyword, value in text.items():
            _chunk(file, b"tEXt", keyword.encode("latin-1") + b"\0" + value.encode("latin-1", "replace"))
        compressor = zlib.compressobj(ZLIB_LEVEL)
        for rows in strips:
            if rows.dtype != dtype:
                raise ValueError(f"a strip of {rows.dtype} in a PNG of {np.dtype(dtype)}")
            data = compressor.compress(_scanlines(rows, filter_type))
            del rows  # hold one strip, not two, while the next one is computed
            if data:
                _chunk(file, b"IDAT", data)
        _chunk(file, b"IDAT", compressor.flush())
        _chunk(file, b"IEND", b"")
