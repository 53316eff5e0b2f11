"""Reading RGB scans from TIFF files a few rows at a time.

Scanners and other tools write TIFFs in many layouts: tiled or in strips,
uncompressed or compressed (deflate, LZW, ...), classic or BigTIFF, samples
interleaved or in planes. ``inspect_scan`` checks a file against the scan-set
contract without reading its pixels; ``read_window`` returns a window of pixels
and never decodes more of the file than the strips or tiles it touches.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tifffile

from paintscan_dask.errors import ScanSetError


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
        raise ScanSetError(path, f"not a readable TIFF ({_short(exc)})") from None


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
    if page.imagelength < 1 or page.imagewidth < 1:
        raise ScanSetError(path, f"{page.imagelength} x {page.imagewidth} px: an empty image")
    if page.planarconfig not in (1, 2):
        raise ScanSetError(path, f"invalid PlanarConfiguration tag {int(page.planarconfig)}; need 1 or 2")
    axes = tif.series[0].axes
    if axes not in ("YXS", "SYX"):
        raise ScanSetError(path, f"pixels laid out as {axes!r}; need rows, columns and 3 samples (YXS or SYX)")
    planar = axes == "SYX"  # what tifffile reads, whatever value the PlanarConfiguration tag holds
    size = os.path.getsize(path)
    ends = [o + n for o, n in zip(page.dataoffsets, page.databytecounts)]
    if not ends or max(ends) > size or min(page.databytecounts) == 0:
        raise ScanSetError(path, f"truncated: pixel data ends at byte {max(ends, default=0)}, file has {size}")
    # raw 16-bit samples in file order can be read by seeking; anything else goes through tifffile
    contiguous = (page.compression == 1 and page.predictor == 1 and page.fillorder == 1
                  and page.planarconfig in (1, 2) and bool(page.is_contiguous))
    return ScanInfo(
        path=path,
        rows=int(page.imagelength),
        cols=int(page.imagewidth),
        planar=planar,
        contiguous_offset=int(page.dataoffsets[0]) if contiguous else None,
        byteorder=tif.byteorder,
        dpi=_dpi(page),
    )


def _short(exc: BaseException) -> str:
    """An exception in one short line."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 100 else text[:97] + "..."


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


def read_window(info: ScanInfo, rows: tuple[int, int], cols: tuple[int, int]) -> np.ndarray:
    """Pixels ``rows[0]:rows[1]``, ``cols[0]:cols[1]`` of a scan as ``(3, h, w)`` uint16.

    Only the strips or tiles that the window touches are decoded, and only the
    window is kept, so memory follows the window, not the scan.
    """
    (r0, r1), (c0, c1) = rows, cols
    if info.contiguous_offset is not None:
        return _read_contiguous(info, r0, r1, c0, c1)
    try:
        store = tifffile.imread(info.path, aszarr=True)
    except Exception as exc:  # the header was checked: the file changed since
        raise ScanSetError(info.path, f"not a readable TIFF any more ({_short(exc)})") from None
    try:
        import zarr

        window = zarr.open_array(store, mode="r")[(slice(None),) * info.planar + (slice(r0, r1), slice(c0, c1))]
    except MemoryError:
        raise
    except Exception as exc:  # tifffile and the codecs raise many kinds on damaged strips or tiles
        raise ScanSetError(info.path, f"damaged pixel data in rows {r0}-{r1 - 1}, columns {c0}-{c1 - 1} "
                                      f"({_short(exc)})") from None
    finally:
        store.close()
    window = np.asarray(window, dtype=np.uint16)
    return window if info.planar else np.ascontiguousarray(np.moveaxis(window, -1, 0))


def _read_contiguous(info: ScanInfo, r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
    shape = (3, info.rows, info.cols) if info.planar else (info.rows, info.cols, 3)
    pixels = np.memmap(info.path, dtype=np.dtype(info.byteorder + "u2"), mode="r",
                       offset=info.contiguous_offset, shape=shape)
    try:
        window = pixels[:, r0:r1, c0:c1] if info.planar else np.moveaxis(pixels[r0:r1, c0:c1], -1, 0)
        return np.array(window, dtype=np.uint16)  # a copy: the mapping is released below
    finally:
        del pixels
