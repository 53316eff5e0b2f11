"""An ENVI image: a plain-text header (``.hdr``) beside the raw band-sequential (BSQ) float32 data
(``.img``), little endian, written block by block at each block's place in the file (``os.pwrite``), in
whatever order the blocks come. ENVI, GDAL / QGIS, Spectral Python and MATLAB's ``hypercube`` read it.

Memory: one dask block of the cube (one chunk of the archive's reflectance, all wavelengths).
"""

from __future__ import annotations

import os

import numpy as np

from paintscan_dask.exports.blocks import blocks

ENVI_FLOAT32 = 4
"""ENVI ``data type`` code of 32-bit IEEE floats."""
LITTLE_ENDIAN = 0


def _value(value) -> str:
    if isinstance(value, (list, tuple, np.ndarray)):
        return "{" + ", ".join(f"{v:.10g}" if isinstance(v, (float, np.floating)) else str(v) for v in value) + "}"
    return str(value)


def write_header(path, *, lines: int, samples: int, bands: int, fields: dict) -> None:
    """The ``.hdr`` of a BSQ float32 little-endian image, then ``fields`` (name -> value; a list is
    written in braces, ``description`` too)."""
    header = {"description": "{" + fields.pop("description", "") + "}", "samples": samples, "lines": lines,
              "bands": bands, "header offset": 0, "file type": "ENVI Standard", "data type": ENVI_FLOAT32,
              "interleave": "bsq", "byte order": LITTLE_ENDIAN, **fields}
    with open(path, "w", encoding="ascii") as file:
        file.write("ENVI\n" + "".join(f"{name} = {_value(value)}\n" for name, value in header.items()))


def write_bsq(path, cube) -> None:
    """Write ``cube`` (y, x, band) float32 (dask, every band in one chunk) as BSQ: band b, row r, column
    c at byte ``4 * ((b * rows + r) * cols + c)``."""
    cube = getattr(cube, "data", cube)
    rows, cols, bands = cube.shape
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        os.ftruncate(fd, rows * cols * bands * 4)
        for (r0, c0), block in blocks(cube):
            planes = np.ascontiguousarray(np.moveaxis(block, -1, 0), dtype="<f4")
            del block  # hold one block, not two, while the next one is computed
            for band, plane in enumerate(planes):
                offset = 4 * ((band * rows + r0) * cols + c0)
                if plane.shape[1] == cols:  # whole rows: one contiguous run
                    os.pwrite(fd, plane.tobytes(), offset)
                    continue
                for i, row in enumerate(plane):
                    os.pwrite(fd, row.tobytes(), offset + 4 * i * cols)
            del planes, plane
    finally:
        os.close(fd)
