"""Resolution from a slanted edge: the e-SFR of ISO 12233:2017 (Annex D), as Burns' sfrmat3 computes it.

``edge_sfr`` is the kernel, on one 2-D array holding one straight edge a few degrees off the columns
or rows:

1. the edge's location in each row is the centroid of the row's derivative, weighted by a Hamming
   window (first centred on the array, then on the first line fit), and a line is fitted to them;
2. the rows are cut to a whole number of phase cycles (the edge moves a whole number of pixels);
3. every pixel's distance to the line, along its normal, is binned in bins of 1/4 px: the
   4x oversampled edge spread function (ESF);
4. its central difference, under a Hamming window centred on it, is the line spread function (LSF);
5. ``|FFT(LSF)|``, normalised at frequency 0, is the MTF, divided by the transfer functions of the
   central difference and of the 1/4 px bins (both known, and not the system's), and frequencies
   are in cycles per pixel along the edge normal.

MTF50 and MTF10 are where the MTF first falls to 0.5 and 0.1 (linear interpolation between the
zero-padded FFT's samples, 1/2048 cycles/px apart). ``measure_resolution`` is the driver: it reads a
window of one channel of a chart scan and turns MTF10 into the limiting resolution
``LW/PH = 2 * f10 * PH / pitch`` (line widths per picture height; a cycle is two line widths),
capped at Nyquist. Memory: the window, as float32, and its ESF.

References
----------
ISO 12233:2017, Photography - Electronic still picture imaging - Resolution and spatial frequency
responses, Annex D (e-SFR).
P. D. Burns, "Slanted-edge MTF for digital camera and scanner analysis", Proc. IS&T PICS 2000,
pp. 135-138; sfrmat3 (2015).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from paintscan_dask.errors import ChartError
from paintscan_dask.system.scan import pixel_pitch, read_channel

OVERSAMPLING = 4
"""ESF bins per pixel (ISO 12233's 4x)."""
FFT_LENGTH = 8192
"""The LSF is zero-padded to this many bins (of 1/4 px): MTF samples 1/2048 cycles/px apart."""
MIN_ANGLE_DEG, MAX_ANGLE_DEG = 1.0, 20.0
"""Edges closer to the pixel grid have too few phases; farther, the rows no longer cross the edge alike."""
MIN_CONTRAST_TO_NOISE = 10.0
"""The step across the edge must exceed this many noise standard deviations to be called an edge."""
MAX_FIT_RMS_PX = 1.0
"""Edge locations scattered more than this about their line mean there is no straight edge."""
MIN_ROWS, MIN_SIDE_PX = 16, 8
"""Rows needed along the edge, and px the edge must keep from the window's sides in every row."""
DERIVATIVE_CORRECTION_MAX = 10.0
"""sfrmat3's ceiling on the central-difference correction."""
MAX_FREQUENCY = 1.0
"""MTF is returned up to this frequency, cycles/px (twice Nyquist)."""
NYQUIST = 0.5
"""cycles/px: the limiting resolution is capped here, as finer detail aliases."""
PAPER_PICTURE_HEIGHT_MM = 200.0
"""The picture height of the paper's LW/PH figures (4905 LW/PH for its scanner)."""


@dataclass(frozen=True)
class EdgeSFR:
    """The e-SFR of one edge.

    ``freq`` (cycles/px along the edge normal) and ``mtf`` up to ``MAX_FREQUENCY``; ``esf`` the
    oversampled edge spread (bins of 1/4 px, centres ``esf_x``); ``angle_deg`` the edge's angle to the
    columns (``vertical``) or rows; ``rows_used`` after cutting to whole phase cycles.
    """

    freq: np.ndarray
    mtf: np.ndarray
    esf_x: np.ndarray
    esf: np.ndarray
    angle_deg: float
    vertical: bool
    rows_used: int

    def crossing(self, level: float) -> float:
        """The frequency where the MTF first falls to ``level``; NaN if it stays above it."""
        return mtf_crossing(self.freq, self.mtf, level)

    @property
    def mtf50(self) -> float:
        return self.crossing(0.5)

    @property
    def mtf10(self) -> float:
        return self.crossing(0.1)


def mtf_crossing(freq: np.ndarray, mtf: np.ndarray, level: float) -> float:
    """The first frequency where ``mtf`` reaches ``level`` from above, by linear interpolation; NaN if never."""
    below = np.flatnonzero(mtf <= level)
    if below.size == 0 or below[0] == 0:
        return float("nan")
    k = below[0]
    f0, f1, m0, m1 = freq[k - 1], freq[k], mtf[k - 1], mtf[k]
    return float(f0 + (m0 - level) * (f1 - f0) / (m0 - m1))


def edge_sfr(image: np.ndarray) -> EdgeSFR:
    """The e-SFR (ISO 12233:2017 Annex D) of a 2-D array holding one straight, slanted edge.

    Parameters
    ----------
    image : ndarray (rows, cols)
        Linear signal (a raw scan channel: no gamma), one edge 1 to 20 degrees off the columns or
        the rows, with flat regions on both sides. A near-horizontal edge is measured on the transpose.

    Returns
    -------
    EdgeSFR

    Raises
    ------
    ChartError
        No edge (too little contrast for the noise), no straight edge, an edge too close to the
        pixel grid or too steep, or an edge leaving the array.
    """
    values = np.asarray(image, dtype=np.float64)
    if values.ndim != 2 or min(values.shape) < MIN_ROWS:
        raise ChartError(f"needs a 2-D window of at least {MIN_ROWS} x {MIN_ROWS} px, got {values.shape}")
    vertical = np.abs(np.diff(values, axis=1)).mean() >= np.abs(np.diff(values, axis=0)).mean()
    if not vertical:
        values = values.T
    _check_contrast(values)
    location, slope = _edge_line(values)
    rows, cols = values.shape
    phases = int(np.floor(rows * abs(slope)))
    rows_used = min(rows, int(np.floor(phases / abs(slope)))) if phases >= 1 else rows
    values = values[:rows_used]
    edge = location + slope * np.arange(rows_used)
    angle = np.degrees(np.arctan(slope))
    if not MIN_ANGLE_DEG <= abs(angle) <= MAX_ANGLE_DEG:
        raise ChartError(f"the edge is {abs(angle):.2f} degrees off the {'columns' if vertical else 'rows'}; "
                         f"e-SFR needs {MIN_ANGLE_DEG:g} to {MAX_ANGLE_DEG:g} degrees")
    side = min(edge.min(), cols - 1 - edge.max())
    if side < MIN_SIDE_PX:
        raise ChartError(f"the edge comes within {max(side, 0):.0f} px of the window's side; "
                         f"keep at least {MIN_SIDE_PX} px of flat field on both sides in every row")
    cos = np.cos(np.arctan(slope))
    esf_x, esf = _binned_esf(values, edge, cos, half_width=side * cos)
    freq, mtf = _mtf(esf)
    return EdgeSFR(freq=freq, mtf=mtf, esf_x=esf_x, esf=esf, angle_deg=float(angle), vertical=bool(vertical),
                   rows_used=rows_used)


def _check_contrast(values: np.ndarray) -> None:
    """Refuse a window whose step across it is lost in its noise (robust noise from row-to-row differences)."""
    quarter = max(1, values.shape[1] // 4)
    step = abs(np.median(values[:, -quarter:]) - np.median(values[:, :quarter]))
    noise = 1.4826 * np.median(np.abs(np.diff(values, axis=0))) / np.sqrt(2)
    if not step > MIN_CONTRAST_TO_NOISE * max(noise, 1e-12 * np.abs(values).max(), np.finfo(float).tiny):
        ratio = step / noise if noise > 0 else 0.0
        raise ChartError(f"no edge found: the step across the window is {ratio:.1f} times its noise "
                         f"(an edge needs {MIN_CONTRAST_TO_NOISE:g})")


def _edge_line(values: np.ndarray) -> tuple[float, float]:
    """The edge as ``col = location + slope * row``: derivative centroids per row, Hamming-weighted, fitted twice."""
    rows, cols = values.shape
    derivative = np.diff(values, axis=1)
    derivative *= np.sign(derivative.sum())  # dark-to-light or light-to-dark, the peak is positive
    x = np.arange(cols - 1) + 0.5
    r = np.arange(rows)
    centre = np.full(rows, (cols - 1) / 2)
    for _ in range(2):
        weights = derivative * _hamming(x, centre[:, None], cols)
        total = weights.sum(axis=1)
        if np.any(total <= 0):
            raise ChartError("no edge found: some rows have no step across them")
        location = (weights * x).sum(axis=1) / total
        slope, intercept = np.polyfit(r, location, 1)
        centre = intercept + slope * r
    rms = np.sqrt(np.mean((location - centre) ** 2))
    if rms > MAX_FIT_RMS_PX:
        raise ChartError(f"no straight edge found: edge locations scatter {rms:.1f} px about their line "
                         f"(at most {MAX_FIT_RMS_PX:g})")
    return float(intercept), float(slope)


def _hamming(x, centre, n):
    """sfrmat3's asymmetric Hamming window over ``n`` samples, peaking at ``centre`` (0.08 at the farther end)."""
    half = np.maximum(centre, n - 1 - centre) + 1
    return 0.54 + 0.46 * np.cos(np.pi * (x - centre) / half)


def _binned_esf(values, edge, cos, *, half_width):
    """Mean of the pixels in each 1/4 px bin of distance to the edge along its normal, within +-half_width."""
    step = 1.0 / OVERSAMPLING
    n_bins = 2 * int(np.floor(half_width / step))
    distance = (np.arange(values.shape[1])[None, :] - edge[:, None]) * cos
    index = np.floor((distance + n_bins * step / 2) / step).astype(np.int64).ravel()
    keep = (index >= 0) & (index < n_bins)
    counts = np.bincount(index[keep], minlength=n_bins)
    sums = np.bincount(index[keep], weights=values.ravel()[keep], minlength=n_bins)
    centres = (np.arange(n_bins) + 0.5) * step - n_bins * step / 2
    filled = counts > 0
    esf = np.interp(centres, centres[filled], sums[filled] / counts[filled])  # sfrmat3 fills empty bins too
    return centres, esf


def _mtf(esf):
    """MTF (up to MAX_FREQUENCY) of an oversampled ESF: windowed central-difference LSF, |FFT|, corrections."""
    step = 1.0 / OVERSAMPLING
    lsf = np.gradient(esf, step)
    lsf[0] = lsf[-1] = 0.0
    x = np.arange(lsf.size)
    weights = np.abs(lsf)
    centroid = (x * weights).sum() / weights.sum()
    windowed = lsf * _hamming(x, centroid, lsf.size)
    spectrum = np.abs(np.fft.rfft(windowed, n=max(FFT_LENGTH, lsf.size)))
    freq = np.fft.rfftfreq(max(FFT_LENGTH, lsf.size), d=step)
    keep = freq <= MAX_FREQUENCY
    freq, mtf = freq[keep], spectrum[keep] / spectrum[0]
    arg = 2 * np.pi * freq * step
    difference = np.ones_like(freq)
    difference[1:] = np.sin(arg[1:]) / arg[1:]  # central difference over +-1 bin
    correction = np.minimum(1.0 / (difference * np.sinc(freq * step)), DERIVATIVE_CORRECTION_MAX)
    return freq, mtf * correction


def lw_per_ph(freq_cy_px: float, *, picture_height_mm: float, pixel_pitch_mm: float) -> float:
    """Line widths per picture height of a frequency in cycles/px: ``2 f PH / pitch``."""
    return 2.0 * freq_cy_px * picture_height_mm / pixel_pitch_mm


@dataclass(frozen=True)
class Resolution:
    """The e-SFR of a chart scan and what it means at a picture height."""

    path: Path
    channel: str
    sfr: EdgeSFR
    picture_height_mm: float
    pixel_pitch_mm: float

    @property
    def mtf50_cy_px(self) -> float:
        return self.sfr.mtf50

    @property
    def mtf10_cy_px(self) -> float:
        return self.sfr.mtf10

    @property
    def limiting_lw_ph(self) -> float:
        """LW/PH at MTF 10 %, capped at Nyquist (an MTF that never falls to 10 % is capped too)."""
        f10 = self.mtf10_cy_px
        return lw_per_ph(min(f10, NYQUIST) if np.isfinite(f10) else NYQUIST,
                         picture_height_mm=self.picture_height_mm, pixel_pitch_mm=self.pixel_pitch_mm)

    def summary(self) -> str:
        """One line: the edge, MTF50, MTF10 and the limiting resolution."""
        axis = "columns" if self.sfr.vertical else "rows"
        capped = " (capped at Nyquist)" if not self.mtf10_cy_px <= NYQUIST else ""
        return (f"slanted edge {self.path} ({self.channel}): edge {abs(self.sfr.angle_deg):.2f} deg off the {axis}, "
                f"MTF50 {self.mtf50_cy_px:.4f} cycles/px, MTF10 {self.mtf10_cy_px:.4f} cycles/px; limiting "
                f"resolution {self.limiting_lw_ph:.0f} LW/PH{capped} (MTF 10 %, PH {self.picture_height_mm:g} mm, "
                f"pitch {self.pixel_pitch_mm:.5g} mm)")


def measure_resolution(path, *, picture_height_mm: float = PAPER_PICTURE_HEIGHT_MM, pixel_pitch_mm=None, dpi=None,
                       channel: str = "G", roi=None) -> Resolution:
    """The e-SFR of a slanted-edge chart scan (a 16-bit RGB TIFF): MTF50, MTF10 and LW/PH.

    Parameters
    ----------
    path : path
        The chart scan.
    picture_height_mm : float
        PH of ``LW/PH = 2 f PH / pitch``; the paper's 200 mm by default.
    pixel_pitch_mm, dpi : float, optional
        The scan's pixel pitch, or its resolution; by default from the TIFF's resolution tag.
    channel : {"R", "G", "B"}
        The channel measured.
    roi : (row0, row1, col0, col1), optional
        The window holding the edge (only it is read); the whole scan by default.

    Raises
    ------
    ChartError, ScanSetError
        Naming the file: not a 16-bit RGB TIFF, no edge, or an edge e-SFR cannot measure.
    """
    if not np.isfinite(picture_height_mm) or not picture_height_mm > 0:
        raise ChartError(f"the picture height must be a positive number of mm, got {picture_height_mm:g}")
    values, info = read_channel(path, channel=channel, window=roi)
    pitch = pixel_pitch(info, pixel_pitch_mm=pixel_pitch_mm, dpi=dpi)
    try:
        sfr = edge_sfr(values)
    except ChartError as exc:
        raise ChartError(f"{info.path}: {exc}") from None
    return Resolution(path=info.path, channel=channel, sfr=sfr, picture_height_mm=float(picture_height_mm),
                      pixel_pitch_mm=pitch)
