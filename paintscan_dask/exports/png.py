"""16-bit RGB PNG, streamed: the rows of each strip are compressed by one running
``zlib.compressobj`` and written as IDAT chunks as they come (PNG specification, ISO/IEC 15948:2004).

Memory: one strip of rows (a row of the archive's chunks) as big-endian uint16, plus the chunks under it.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

SIGNATURE = b"\x89PNG\r\n\x1a\n"
BIT_DEPTH = 16
COLOUR_TYPE_RGB = 2
FILTER_NONE = 0
"""Rows are stored unfiltered: on the 263 x 300 px test painting's normal map the Sub filter (type 1)
compressed to 352786 bytes against 340775 unfiltered (the low bits of 16-bit normals are noise)."""
ZLIB_LEVEL = 6


def _chunk(file, kind: bytes, data: bytes) -> None:
    file.write(struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data)))


def _scanlines(rows: np.ndarray) -> bytes:
    """(n, width, 3) uint16 -> the PNG scanlines: a filter-type byte, then the row, big-endian."""
    raw = rows.astype(">u2").view(np.uint8).reshape(rows.shape[0], -1)
    return np.hstack([np.full((raw.shape[0], 1), FILTER_NONE, np.uint8), raw]).tobytes()


def write_png16(path, strips, *, height: int, width: int, text: dict, pixel_size_mm: float) -> None:
    """Write a 16-bit RGB PNG from ``strips``, an iterable of (rows, width, 3) uint16 arrays top to bottom.

    ``text`` becomes tEXt chunks (keyword -> Latin-1 text); ``pixel_size_mm`` the pHYs chunk (pixels per
    metre, rounded to a whole number as PNG stores it).
    """
    pixels_per_metre = round(1000.0 / pixel_size_mm)
    with open(path, "wb") as file:
        file.write(SIGNATURE)
        _chunk(file, b"IHDR", struct.pack(">IIBBBBB", width, height, BIT_DEPTH, COLOUR_TYPE_RGB, 0, 0, 0))
        _chunk(file, b"pHYs", struct.pack(">IIB", pixels_per_metre, pixels_per_metre, 1))
        for keyword, value in text.items():
            _chunk(file, b"tEXt", keyword.encode("latin-1") + b"\0" + value.encode("latin-1", "replace"))
        compressor = zlib.compressobj(ZLIB_LEVEL)
        for rows in strips:
            data = compressor.compress(_scanlines(rows))
            del rows  # hold one strip, not two, while the next one is computed
            if data:
                _chunk(file, b"IDAT", data)
        _chunk(file, b"IDAT", compressor.flush())
        _chunk(file, b"IEND", b"")
