"""Laser fusion on the coarse grid: the low frequencies of the height from the laser points.

The laser points (x_mm, y_mm, height_um in the painting frame, docs/scanset.md) measure the true
height at a few places. ``coarse_target`` turns them into the coarse target that the pinned
windows take their low frequencies from (``kernels.integration.pinned_window``):

- *Residual fusion* (default): the misfits ``h_i - z(x_i)`` of the integrated map at the points
  are interpolated by a thin-plate spline S (``S ~ H - z``, H the true height), low-passed and
  added: ``z + LP(S) ~ HP(z) + LP(H)``, the map's high frequencies and the measurements' low ones.
  *Direct fusion* (the paper) interpolates the heights themselves and takes the low-passed coarse
  map off: ``z + LP(S_h) - LP(z)``.
- *Low-pass* LP: the ISO 16610-21 Gaussian, ``sigma = sqrt(ln 2 / 2) / pi * lambda_c = 0.187
  lambda_c`` (50 % transmission at the cut-off wavelength lambda_c), applied to the field less its
  least-squares plane, so a tilt passes unchanged (``gaussian_lowpass``).
- *Cut-off* (``laser_cutoff_mm``): points d apart resolve wavelengths down to their Nyquist
  wavelength 2d, while the normals' integration error grows with wavelength, so the laser takes
  over at ``lambda_c = cutoff_factor * d``, ``cutoff_factor = 2`` and d the mean nearest-neighbour
  distance of the points (21 points over 76 % of a 107 mm painting: d ~ 20 mm, lambda_c ~ 40 mm).
  Clustered points need a larger factor (their mean spacing understates the gaps).
- *Relief gain* (``fit_relief_gain``): the observations of a stroke wall average its normals over
  about a pixel, and the mean of n is flatter than the mean of the slope, so the relief comes out
  too shallow (walls ~15 % at slopes above 45 degrees, median). The misfits at the points are
  fitted as ``a + b x + c y + (g - 1) HP(z)(x_i)``, ``HP(z) = z - LP(z)``, and the map becomes
  ``LP(z) + g HP(z)`` before the laser correction; g = 1 where the points do not determine it.
  On simulated paintings g is 1.08-1.15 (standard errors 0.02-0.05) and lowers the mean height
  error by 8-38 % (docs/accuracy.md).

References
----------
ISO 16610-21:2011, Geometrical product specifications - Filtration - Linear profile filters:
Gaussian filters.
Tominaga et al., "Estimation of surface properties for art paintings using a six-band scanner"
(direct fusion).
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy import fft

from paintscan_dask.kernels.integration import bilinear_at

GAUSSIAN_SIGMA_PER_CUTOFF = float(np.sqrt(np.log(2.0) / 2.0) / np.pi)
"""sigma / lambda_c of the Gaussian low-pass with 50 % transmission at lambda_c (0.1874)."""

RELIEF_GAIN_MIN_POINTS = 8
"""Twice the four unknowns of the gain fit (offset, tilt in x and y, gain)."""
RELIEF_GAIN_MAX_SE = 0.1
"""A gain known to worse than 10 % is not applied (a flat painting: no relief to measure it on)."""

LASER_FUSIONS = ("residual", "direct")


def laser_cutoff_mm(points_mm, *, cutoff_factor: float = 2.0) -> float:
    """Cut-off wavelength lambda_c (mm): ``cutoff_factor`` x the mean nearest-neighbour spacing.

    Parameters
    ----------
    points_mm : (n, 2) array_like
        Laser point positions (x_mm, y_mm), n >= 2.

    Examples
    --------
    >>> pts = [(x, y) for x in (0, 10, 20) for y in (0, 10, 20)]
    >>> laser_cutoff_mm(pts)
    20.0
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(points_mm, dtype=np.float64)[:, :2]
    if len(pts) < 2:
        raise ValueError("the cut-off needs at least 2 laser points")
    dist, _ = cKDTree(pts).query(pts, k=2)
    return float(cutoff_factor * dist[:, 1].mean())


def _spline(points_mm, values, smoothing):
    """Thin-plate spline through (x_mm, y_mm) -> value; a constant for fewer than 3 points."""
    from scipy.interpolate import RBFInterpolator

    if len(values) < 3:
        mean = float(np.mean(values))
        return lambda xy: np.full(len(xy), mean)
    return RBFInterpolator(points_mm, values, kernel="thin_plate_spline", smoothing=smoothing, degree=1)


def laser_correction(misfit_points, shape, *, pitch_mm: float, cutoff_mm: float,
                     smoothing: float = 0.0) -> np.ndarray:
    """Low-passed thin-plate spline of misfits (x_mm, y_mm, um) on a grid of pitch ``pitch_mm``.

    Returns the (rows, cols) field ``LP(spline)`` in um, where LP is the
    Gaussian of ``sigma = 0.187 cutoff_mm`` (``gaussian_lowpass``: a plane passes unchanged).
    """
    pts = np.asarray(misfit_points, dtype=np.float64)
    rows, cols = shape
    yy, xx = np.meshgrid(np.arange(rows) * pitch_mm, np.arange(cols) * pitch_mm, indexing="ij")
    spline = _spline(pts[:, :2], pts[:, 2], smoothing)
    field = spline(np.column_stack([xx.ravel(), yy.ravel()])).reshape(shape)
    sigma_px = GAUSSIAN_SIGMA_PER_CUTOFF * cutoff_mm / pitch_mm
    return gaussian_lowpass(field, sigma_px)


def gaussian_lowpass(field, sigma_px: float) -> np.ndarray:
    """Gaussian low-pass that keeps a plane exactly: the LS plane is taken out, the rest filtered
    (reflecting at the edges) and the plane put back, so edges do not bend a tilt.

    The plane is fitted on coordinates -1..1 along each axis (``_least_squares_plane``), the rest
    filtered by ``_gaussian_filter_fft``; memory: a few copies of the field (in the stage the coarse
    grid, at most 2048 cells a side: ``stages.height``).
    """
    field = np.asarray(field, dtype=np.float64)
    plane = _least_squares_plane(field)
    return plane + _gaussian_filter_fft(field - plane, sigma_px)


def _least_squares_plane(field) -> np.ndarray:
    """The least-squares plane ``c0 + c1 x + c2 y`` of a (rows, cols) field, x and y from -1 to 1.

    Solved from the 3 x 3 normal equations, whose sums separate over the rows and columns (the
    design matrix of every cell is never built): the plane of ``np.linalg.lstsq`` on that matrix to
    rounding, in 0.02 instead of 0.3 CPU-s on a 2048 x 2048 grid.
    """
    field = np.asarray(field, dtype=np.float64)
    rows, cols = field.shape
    xs, ys = np.linspace(-1, 1, cols), np.linspace(-1, 1, rows)
    sx, sy = xs.sum(), ys.sum()
    normal = np.array([[rows * cols, rows * sx, cols * sy],
                       [rows * sx, rows * (xs @ xs), sx * sy],
                       [cols * sy, sx * sy, cols * (ys @ ys)]])
    moments = np.array([field.sum(), xs @ field.sum(axis=0), ys @ field.sum(axis=1)])
    c0, c1, c2 = np.linalg.lstsq(normal, moments, rcond=None)[0]
    return c0 + c1 * xs[None, :] + c2 * ys[:, None]


def _gaussian_filter_fft(field, sigma_px: float) -> np.ndarray:
    """``scipy.ndimage.gaussian_filter(field, sigma_px, mode="reflect", truncate=4.0)`` by FFT.

    The same separable kernel (``exp(-x^2 / 2 sigma^2)`` on ``|x| <= int(4 sigma + 0.5)``,
    normalised) and the same reflected edges (``np.pad`` mode "symmetric"), applied along each axis
    as a product of real FFTs: equal to scipy's direct sums to rounding, and its cost does not grow
    with the kernel (0.4 against 2.1 CPU-s for sigma 72 px on a 2048 x 2048 grid, 0.16 against 0.19 s
    for sigma 6 px).
    """
    out = np.asarray(field, dtype=np.float64)
    radius = int(4.0 * float(sigma_px) + 0.5)
    if radius < 1:
        return out.copy()
    taps = np.arange(-radius, radius + 1)
    kernel = np.exp(-0.5 / float(sigma_px) ** 2 * taps ** 2)
    kernel /= kernel.sum()
    for axis in range(out.ndim):
        lines = np.moveaxis(out, axis, -1)
        padded = np.pad(lines, [(0, 0)] * (out.ndim - 1) + [(radius, radius)], mode="symmetric")
        size = fft.next_fast_len(padded.shape[-1] + 2 * radius, real=True)
        full = fft.irfft(fft.rfft(padded, size, axis=-1) * fft.rfft(kernel, size), size, axis=-1)
        out = np.moveaxis(full[..., 2 * radius:2 * radius + lines.shape[-1]], -1, axis)
    return out


def _laser_points(laser, shape, pitch_mm):
    """The finite laser rows inside a painting of ``shape`` px, and their (row, col) in px."""
    laser = np.asarray(laser, dtype=np.float64)
    if laser.ndim != 2 or laser.shape[1] != 3:
        raise ValueError(f"laser heights must be (n, 3) rows of x_mm, y_mm, height_um, got {laser.shape}")
    rc = laser[:, [1, 0]] / pitch_mm  # (row, col) in px
    inside = np.all(np.isfinite(laser), axis=1) & (rc[:, 0] >= 0) & (rc[:, 0] <= shape[0] - 1) \
        & (rc[:, 1] >= 0) & (rc[:, 1] <= shape[1] - 1)
    if not inside.all():
        warnings.warn(f"{int((~inside).sum())} laser point(s) outside the painting or not finite: ignored",
                      stacklevel=3)
    return laser[inside], rc[inside]


def fit_relief_gain(misfit, relief, xy_mm):
    """Least-squares gain g and its standard error from misfits at the laser points (module notes).

    ``misfit`` (n,) = laser height - integrated height, ``relief`` (n,) = HP(z) there, ``xy_mm`` (n, 2):
    the model ``misfit = a + b x + c y + (g - 1) relief``. Returns ``(1.0, nan)`` with fewer than
    ``RELIEF_GAIN_MIN_POINTS`` points.
    """
    misfit, relief, xy = (np.asarray(a, dtype=np.float64) for a in (misfit, relief, xy_mm))
    if len(misfit) < RELIEF_GAIN_MIN_POINTS:
        return 1.0, float("nan")
    design = np.column_stack([np.ones(len(misfit)), xy - xy.mean(axis=0), relief])
    coef, *_ = np.linalg.lstsq(design, misfit, rcond=None)
    dof = len(misfit) - design.shape[1]
    sigma2 = float(np.sum((misfit - design @ coef) ** 2)) / dof
    covariance = sigma2 * np.linalg.pinv(design.T @ design)
    return 1.0 + float(coef[-1]), float(np.sqrt(max(covariance[-1, -1], 0.0)))


def coarse_target(z_coarse, laser, *, pitch_mm, coarse_factor, fine_shape, fusion, cutoff_mm,
                  cutoff_factor, smoothing, fine_heights_at, relief_gain=None):
    """The coarse target (module notes) and ``{"cutoff_mm", "relief_gain"[, "relief_gain_se"]}``.

    ``fine_heights_at(rc)`` gives the integrated fine height at points (row, col) px. With a relief
    gain g the target is ``g z_c + (1 - g) LP(z_c)`` plus the laser correction, for windows pinned
    with ``pinned_window(..., gain=g)``. ``relief_gain=None`` fits g from the points (residual
    fusion; direct fusion keeps g = 1). Without laser points the target is ``z_coarse`` itself.
    """
    info = {"cutoff_mm": None, "relief_gain": 1.0 if relief_gain is None else float(relief_gain)}
    if laser is None or len(laser) == 0:
        return z_coarse, info
    pts, rc = _laser_points(laser, fine_shape, pitch_mm)
    if len(pts) == 0:
        return z_coarse, info
    if cutoff_mm is None:
        cutoff_mm = laser_cutoff_mm(pts[:, :2], cutoff_factor=cutoff_factor) if len(pts) >= 2 else np.inf
    info["cutoff_mm"] = cutoff_mm
    f = coarse_factor
    coarse_pitch = pitch_mm * f
    if fusion == "residual":
        fine = fine_heights_at(rc)
        misfit = pts[:, 2] - fine
        if np.isfinite(cutoff_mm):
            low = gaussian_lowpass(z_coarse, GAUSSIAN_SIGMA_PER_CUTOFF * cutoff_mm / coarse_pitch)
            low_at = bilinear_at(low, (rc - (f - 1) / 2.0) / f)
            if relief_gain is None:
                gain, se = fit_relief_gain(misfit, fine - low_at, pts[:, :2])
                if np.isfinite(se):
                    info["relief_gain_se"] = se
                info["relief_gain"] = gain if gain > 0 and se <= RELIEF_GAIN_MAX_SE else 1.0
            gain = info["relief_gain"]
            misfit = misfit - (gain - 1.0) * (fine - low_at)
            z_coarse = gain * z_coarse + (1.0 - gain) * low
    else:  # direct: spline of the heights, minus the coarse map (both low-passed)
        if relief_gain not in (None, 1.0):
            raise ValueError("relief_gain applies to laser_fusion='residual' only")
        misfit = pts[:, 2]
        base = z_coarse
    # coarse cell centres sit at fine (f - 1) / 2 + k f: shift the points into coarse-grid mm
    origin_mm = (f - 1) / 2.0 * pitch_mm
    cpts = np.column_stack([pts[:, 0] - origin_mm, pts[:, 1] - origin_mm, misfit])
    if not np.isfinite(cutoff_mm):
        correction = np.full(z_coarse.shape, float(np.mean(misfit)))
    else:
        correction = laser_correction(cpts, z_coarse.shape, pitch_mm=coarse_pitch, cutoff_mm=cutoff_mm,
                                      smoothing=smoothing)
    if fusion == "direct":
        sigma_px = GAUSSIAN_SIGMA_PER_CUTOFF * cutoff_mm / coarse_pitch if np.isfinite(cutoff_mm) else None
        low = (gaussian_lowpass(base, sigma_px) if sigma_px else
               np.full(base.shape, base.mean()))
        correction = correction - low
    return z_coarse + correction, info
