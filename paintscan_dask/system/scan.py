"""One channel of a test-chart scan (a 16-bit RGB TIFF, the scan-set format), and its pixel pitch.

The chart is checked like a scan (``io.tiff.inspect_scan``: a readable, complete 16-bit RGB TIFF,
any layout) and read ``BAND_ROWS`` rows at a time, keeping only the wanted channel as float32: the
memory is 4 bytes per pixel of the window read, plus one band of rows.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from paintscan_dask.errors import ChartError, ChoiceError
from paintscan_dask.io.tiff import ScanInfo, inspect_scan, read_window
from paintscan_dask.model.conventions import CHANNELS

MM_PER_INCH = 25.4
BAND_ROWS = 512


def read_channel(path, *, channel: str = "G", window=None) -> tuple[np.ndarray, ScanInfo]:
    """The linear values of one channel of a chart scan, as float32 (rows, cols), and the scan's header.

    Parameters
    ----------
    path : path
        A 16-bit RGB TIFF.
    channel : {"R", "G", "B"}
        The channel to measure; G by default (the one nearest the luminance).
    window : (row0, row1, col0, col1), optional
        Only these rows and columns (Python slices' ends); the whole scan by default.
    """
    if channel not in CHANNELS:
        raise ChoiceError(f"unknown channel {channel!r}; choose one of: {', '.join(CHANNELS)}")
    info = inspect_scan(path)
    r0, r1, c0, c1 = (0, info.rows, 0, info.cols) if window is None else (int(v) for v in window)
    if not (0 <= r0 < r1 <= info.rows and 0 <= c0 < c1 <= info.cols):
        raise ChartError(f"{info.path}: window rows {r0}:{r1}, columns {c0}:{c1} is not inside its "
                         f"{info.rows} x {info.cols} px")
    values = np.empty((r1 - r0, c1 - c0), dtype=np.float32)
    band = CHANNELS.index(channel)
    for start in range(r0, r1, BAND_ROWS):
        stop = min(start + BAND_ROWS, r1)
        values[start - r0:stop - r0] = read_window(info, (start, stop), (c0, c1))[band]
    return values, info


def pixel_pitch(info: ScanInfo, *, pixel_pitch_mm: float | None = None, dpi: float | None = None) -> float:
    """The pixel pitch in mm: the one given, else from ``dpi``, else from the TIFF's resolution tag."""
    if pixel_pitch_mm is not None and dpi is not None:
        raise ChartError("give the pixel pitch or the dpi, not both")
    if pixel_pitch_mm is None:
        dpi = dpi if dpi is not None else info.dpi
        if dpi is None:
            raise ChartError(f"{Path(info.path)}: has no resolution tag; give the dpi or the pixel pitch")
        pixel_pitch_mm = MM_PER_INCH / dpi if dpi > 0 else 0.0
    if not np.isfinite(pixel_pitch_mm) or not pixel_pitch_mm > 0:
        raise ChartError(f"the pixel pitch must be a positive number of mm, got {pixel_pitch_mm:g}")
    return float(pixel_pitch_mm)
