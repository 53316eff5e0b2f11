"""Reading RGB scans from TIFF files a few rows at a time.

Scanners and other tools write TIFFs in many layouts: tiled or in strips,
uncompressed or compressed (deflate, LZW, ...), classic or BigTIFF, samples
interleaved or in planes. ``inspect_scan`` checks a file against the scan-set
contract without reading its pixels; ``read_rows`` returns a band of rows and
never decodes more of the file than the strips or tiles that band touches.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tifffile

from .errors import ScanSetError


@dataclass(frozen=True)
class ScanInfo:
    """What ``inspect_scan`` learns of one RGB scan from its header."""

    path: Path
    rows: int
    cols: int
    planar: bool  # samples stored as three planes (S, Y, X) rather than (Y, X, S)
    contiguous_offset: int | None  # where uncompressed, contiguous pixel data starts
    byteorder: str
    dpi: float | None

    @property
    def shape(self) -> tuple[int, int]:
        return self.rows, self.cols


def inspect_scan(path) -> ScanInfo:
    """Check that ``path`` is a readable, complete 16-bit RGB TIFF and describe it.

    Raises
    ------
    ScanSetError
        Naming the file: missing, not a TIFF, truncated, not 16-bit integer,
        not three channels, or more than one image.
    """
    path = Path(path)
    if not path.is_file():
        raise ScanSetError(path, "no such file")
    try:
        with tifffile.TiffFile(path) as tif:
            return _describe(path, tif)
    except ScanSetError:
        raise
    except Exception as exc:  # tifffile raises many kinds on a damaged file
        raise ScanSetError(path, f"not a readable TIFF ({exc})") from None


def _describe(path: Path, tif: tifffile.TiffFile) -> ScanInfo:
    if len(tif.series) != 1 or len(tif.series[0].pages) != 1:
        raise ScanSetError(path, "holds more than one image; need one RGB image per file")
    page = tif.pages[0]
    dtype = np.dtype(page.dtype) if page.dtype is not None else None
    if dtype is None or dtype.kind not in "ui" or dtype.itemsize != 2:
        depth = f"{page.bitspersample}-bit {'float' if page.sampleformat == 3 else 'integer'}"
        raise ScanSetError(path, f"{depth} samples; need 16-bit unsigned integer RGB")
    if dtype.kind != "u":
        raise ScanSetError(path, "signed 16-bit samples; need 16-bit unsigned integer RGB")
    if page.samplesperpixel != 3:
        raise ScanSetError(path, f"{page.samplesperpixel} channel(s); need exactly 3 (RGB)")
    planar = page.planarconfig == 2
    size = os.path.getsize(path)
    ends = [o + n for o, n in zip(page.dataoffsets, page.databytecounts)]
    if not ends or max(ends) > size or min(page.databytecounts) == 0:
        raise ScanSetError(path, f"truncated: pixel data ends at byte {max(ends, default=0)}, file has {size}")
    contiguous = page.compression == 1 and bool(page.is_contiguous)
    return ScanInfo(
        path=path,
        rows=int(page.imagelength),
        cols=int(page.imagewidth),
        planar=planar,
        contiguous_offset=int(page.dataoffsets[0]) if contiguous else None,
        byteorder=tif.byteorder,
        dpi=_dpi(page),
    )


def _dpi(page) -> float | None:
    tag = page.tags.get("XResolution")
    unit = page.tags.get("ResolutionUnit")
    if tag is None or unit is None or unit.value not in (2, 3):
        return None
    num, den = tag.value
    if not den or not num:
        return None
    per_unit = num / den
    return per_unit if unit.value == 2 else per_unit * 2.54


def read_rows(info: ScanInfo, start: int, stop: int) -> np.ndarray:
    """Rows ``start:stop`` of a scan as ``(3, stop - start, cols)`` uint16."""
    if info.contiguous_offset is not None:
        return _read_contiguous(info, start, stop)
    store = tifffile.imread(info.path, aszarr=True)
    try:
        import zarr

        band = zarr.open_array(store, mode="r")[(slice(None),) * info.planar + (slice(start, stop),)]
    finally:
        store.close()
    band = np.asarray(band, dtype=np.uint16)
    return band if info.planar else np.moveaxis(band, -1, 0)


def _read_contiguous(info: ScanInfo, start: int, stop: int) -> np.ndarray:
    dtype = np.dtype(info.byteorder + "u2")
    n = stop - start
    with open(info.path, "rb") as f:
        if info.planar:
            plane = info.rows * info.cols * 2
            out = np.empty((3, n, info.cols), dtype=np.uint16)
            for s in range(3):
                f.seek(info.contiguous_offset + s * plane + start * info.cols * 2)
                out[s] = np.fromfile(f, dtype=dtype, count=n * info.cols).reshape(n, info.cols)
            return out
        f.seek(info.contiguous_offset + start * info.cols * 6)
        band = np.fromfile(f, dtype=dtype, count=n * info.cols * 3).reshape(n, info.cols, 3)
    return np.ascontiguousarray(np.moveaxis(band, -1, 0), dtype=np.uint16)
