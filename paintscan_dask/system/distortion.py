"""Lens distortion from a checkerboard: corner shifts from the best ideal grid, as in the paper's Fig. 6.

``find_corners`` detects the inner corners of a checkerboard with OpenCV's sector-based detector
(``cv2.findChessboardCornersSB``) and refines them to sub-pixel accuracy (``cv2.cornerSubPix``, the
saddle point of the intensity in a window smaller than a square). ``grid_shifts`` is the NumPy
kernel: it fits the ideal corner lattice ``(i, j)`` to the corners by least squares, through a
homography (Zhang's model of a planar target seen by an ideal pinhole camera: what remains is lens
distortion) or an affine map (a target flat on a scanner bed), and returns each corner's shift
from its place on the fitted grid. Their mean and largest length are the paper's "average and
maximum distortion" (10.85 and 16.11 px for its camera, 0 for its scanner). ``measure_distortion``
is the driver on a chart scan; it holds one channel of the whole scan as float32 and its stretched
copy (8 bytes per pixel: OpenCV needs the whole board at once); the detector searches a copy of at
most ``DETECTION_SIDE`` px a side (220 MB of OpenCV's own at 1600 px).

References
----------
Z. Zhang, "A flexible new technique for camera calibration", IEEE Trans. PAMI 22 (11), 1330-1334,
2000. doi:10.1109/34.888718
D. C. Brown, "Decentering distortion of lenses", Photogrammetric Engineering 32 (3), 444-462, 1966.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import optimize

from paintscan_dask.errors import ChartError, ChoiceError
from paintscan_dask.system.scan import read_channel

CORNERS = (23, 17)
"""Inner corners (columns, rows) of the paper's checkerboard (Fig. 6)."""
GRID_FITS = ("homography", "affine")
SUBPIX_CRITERIA = (100, 1e-4)
"""cornerSubPix stops after 100 iterations or when a corner moves less than 1e-4 px."""
DETECTION_SIDE = 1600
"""Longest side, px, of the copy the corner detector searches; cornerSubPix then works at full resolution.
On a 3606 x 4944 px scan the search at full size took 20.7 s of CPU and 4.0 GB, on the copy reduced 4x
1.7 s, and the refined corners agreed to 5e-4 px."""


@dataclass(frozen=True)
class GridShifts:
    """Detected corners (ny, nx, 2) in (x, y) px, their places on the fitted ideal grid, and the shifts."""

    corners: np.ndarray
    ideal: np.ndarray
    fit: str

    @property
    def shifts(self) -> np.ndarray:
        """(ny, nx, 2) detected minus ideal, px."""
        return self.corners - self.ideal

    @property
    def magnitude(self) -> np.ndarray:
        """(ny, nx) length of each corner's shift, px."""
        return np.linalg.norm(self.shifts, axis=-1)

    @property
    def mean_px(self) -> float:
        return float(self.magnitude.mean())

    @property
    def max_px(self) -> float:
        return float(self.magnitude.max())


def grid_shifts(corners_xy, pattern, *, fit: str = "homography") -> GridShifts:
    """Shifts of checkerboard corners from the ideal lattice fitted to them by least squares.

    Parameters
    ----------
    corners_xy : array (nx * ny, 2)
        Corner positions (x = column, y = row, px), row by row of the board as OpenCV returns them.
    pattern : (int, int)
        Inner corners (nx, ny) along the board's rows and columns.
    fit : {"homography", "affine"}
        The ideal grid: ``H (i, j, 1)`` with a homography fitted by the normalised DLT, then refined
        to the least squares of the corners' distances (Levenberg-Marquardt); or an affine map,
        whose least squares is linear.

    Returns
    -------
    GridShifts
    """
    if fit not in GRID_FITS:
        raise ChoiceError(f"unknown grid fit {fit!r}; choose one of: {', '.join(GRID_FITS)}")
    nx, ny = pattern
    points = np.asarray(corners_xy, dtype=np.float64).reshape(ny * nx, 2)
    i, j = np.meshgrid(np.arange(nx, dtype=np.float64), np.arange(ny, dtype=np.float64))
    lattice = np.column_stack([i.ravel(), j.ravel()])
    if fit == "affine":
        design = np.column_stack([lattice, np.ones(len(lattice))])
        coefficients, *_ = np.linalg.lstsq(design, points, rcond=None)
        ideal = design @ coefficients
    else:
        h = _homography_dlt(lattice, points)
        refined = optimize.least_squares(lambda p: (_apply(np.append(p, 1.0), lattice) - points).ravel(),
                                         (h / h[2, 2]).ravel()[:8], method="lm", xtol=1e-12, ftol=1e-12)
        ideal = _apply(np.append(refined.x, 1.0), lattice)
    return GridShifts(corners=points.reshape(ny, nx, 2), ideal=ideal.reshape(ny, nx, 2), fit=fit)


def _apply(h, points):
    h = np.asarray(h).reshape(3, 3)
    mapped = np.column_stack([points, np.ones(len(points))]) @ h.T
    return mapped[:, :2] / mapped[:, 2:]


def _normaliser(points):
    """Hartley's similarity moving ``points`` to mean 0, mean distance sqrt 2."""
    mean = points.mean(axis=0)
    scale = np.sqrt(2) / np.mean(np.linalg.norm(points - mean, axis=1))
    return np.array([[scale, 0, -scale * mean[0]], [0, scale, -scale * mean[1]], [0, 0, 1]])


def _homography_dlt(source, target):
    """The homography source -> target of the normalised direct linear transform (Hartley and Zisserman, 4.4)."""
    ts, tt = _normaliser(source), _normaliser(target)
    s = np.column_stack([source, np.ones(len(source))]) @ ts.T
    t = np.column_stack([target, np.ones(len(target))]) @ tt.T
    zeros = np.zeros_like(s)
    rows = np.concatenate([np.hstack([zeros, -t[:, 2:] * s, t[:, 1:2] * s]),
                           np.hstack([t[:, 2:] * s, zeros, -t[:, 0:1] * s])])
    h = np.linalg.svd(rows)[2][-1].reshape(3, 3)
    return np.linalg.inv(tt) @ h @ ts


def find_corners(image: np.ndarray, pattern, *, detection_side: int = DETECTION_SIDE) -> np.ndarray:
    """Inner corners (nx * ny, 2) in (x, y) px of a checkerboard in a 2-D linear image.

    ``cv2.findChessboardCornersSB`` (exhaustive search, with its accuracy option) on a copy of the
    image stretched to 8 bits between its 1st and 99th percentiles (of about 1e6 of its pixels)
    and, if its longer side exceeds ``detection_side``, reduced by a whole factor (area means) to
    fit; then ``cv2.cornerSubPix`` on the full-resolution float32 image in a window of 0.4 of the
    median corner spacing (at least 2 px a side).

    Raises
    ------
    ChartError
        When no checkerboard of ``pattern`` inner corners is found.
    """
    import cv2

    values = np.asarray(image, dtype=np.float32)
    step = max(1, int(np.sqrt(values.size / 1e6)))  # percentiles of ~1e6 pixels
    low, high = np.percentile(values[::step, ::step], [1, 99])
    if not high > low:
        raise ChartError(f"no checkerboard of {pattern[0]} x {pattern[1]} inner corners found: the image is flat")
    stretched = values - np.float32(low)  # in place from here: one copy of the image
    stretched /= np.float32(high - low)
    np.clip(stretched, 0, 1, out=stretched)
    factor = max(1, int(np.ceil(max(values.shape) / detection_side)))
    reduced = stretched if factor == 1 else cv2.resize(
        stretched, (values.shape[1] // factor, values.shape[0] // factor), interpolation=cv2.INTER_AREA)
    flags = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
    found, corners = cv2.findChessboardCornersSB(np.round(reduced * 255).astype(np.uint8),
                                                 tuple(int(n) for n in pattern), flags=flags)
    if not found:
        raise ChartError(f"no checkerboard of {pattern[0]} x {pattern[1]} inner corners found "
                         "(check the count of inner corners, columns x rows, and that the board is whole)")
    corners = ((corners.reshape(-1, 2) + 0.5) * factor - 0.5).astype(np.float32)  # pixel centres of the reduced copy
    grid = corners.reshape(pattern[1], pattern[0], 2)
    spacing = np.median(np.concatenate([np.linalg.norm(np.diff(grid, axis=0), axis=-1).ravel(),
                                        np.linalg.norm(np.diff(grid, axis=1), axis=-1).ravel()]))
    half = max(2, int(0.4 * spacing))
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, *SUBPIX_CRITERIA)
    refined = cv2.cornerSubPix(stretched, corners.reshape(-1, 1, 2), (half, half), (-1, -1), criteria)
    return refined.reshape(-1, 2).astype(np.float64)


PREVIEW_SIDE = 800
"""Longest side, px, of the chart's copy kept for the figure."""


@dataclass(frozen=True)
class Distortion:
    """The corner shifts of a checkerboard scan, and a small copy of the scan for the figure."""

    path: Path
    channel: str
    grid: GridShifts
    shape: tuple[int, int]
    preview: np.ndarray  # (rows, cols) float32, every ``preview_step``-th pixel of the scan
    preview_step: int

    @property
    def mean_px(self) -> float:
        return self.grid.mean_px

    @property
    def max_px(self) -> float:
        return self.grid.max_px

    def summary(self) -> str:
        ny, nx = self.grid.magnitude.shape
        return (f"checkerboard {self.path} ({self.channel}): {nx} x {ny} corners, shift from the fitted ideal "
                f"grid ({self.grid.fit}): mean {self.mean_px:.3f} px, largest {self.max_px:.3f} px")


def measure_distortion(path, *, corners=CORNERS, channel: str = "G", fit: str = "homography") -> Distortion:
    """Corner shifts of a checkerboard scan (a 16-bit RGB TIFF) from the fitted ideal grid.

    Parameters
    ----------
    path : path
        The chart scan.
    corners : (int, int)
        Inner corners of the board (columns, rows); the paper's 23 x 17 by default.
    channel : {"R", "G", "B"}
        The channel measured.
    fit : {"homography", "affine"}
        The ideal grid (``grid_shifts``).

    Raises
    ------
    ChartError, ScanSetError
        Naming the file: not a 16-bit RGB TIFF, or no such checkerboard in it.
    """
    pattern = tuple(int(n) for n in corners)
    if len(pattern) != 2 or min(pattern) < 3:
        raise ChartError(f"the checkerboard needs at least 3 x 3 inner corners, got {corners}")
    values, info = read_channel(path, channel=channel)
    try:
        grid = grid_shifts(find_corners(values, pattern), pattern, fit=fit)
    except ChartError as exc:
        raise ChartError(f"{info.path}: {exc}") from None
    step = max(1, int(np.ceil(max(values.shape) / PREVIEW_SIDE)))
    return Distortion(path=info.path, channel=channel, grid=grid, shape=values.shape,
                      preview=values[::step, ::step].copy(), preview_step=step)
