"""What the reflectance stages (``reflectance``, ``estimate``) take from the scan set's spectro points.

``adapt_to_points`` estimates the reflectance at each point's disc with the library prior, then
(``kernels.adaptation``) the shift of every estimate that moves the prior's mean to the painting
(``adapt``), each point's estimate with the shift of the *other* points (its held-out estimate,
which the report scores), and the factor that calibrates ``reflectance_sd`` on those held-out
errors. ``declare_sd`` and ``write_point_products`` put them in the archive (docs/archive.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import dask.array as da
import numpy as np
import xarray as xr
import zarr

from paintscan_dask.evaluation.spectro import disc_window, sample_discs
from paintscan_dask.io import archive as archive_io
from paintscan_dask.kernels.adaptation import (MIN_ADAPT_POINTS, coverage_scale, leave_one_out_shifts, mean_shift,
                                               null_space_projector)
from paintscan_dask.model.conventions import WAVELENGTHS

SD_WAVELENGTH_INDEX = np.searchsorted(WAVELENGTHS, archive_io.REFLECTANCE_SD_WAVELENGTHS)
"""Indices into ``conventions.WAVELENGTHS`` of the wavelengths ``reflectance_sd`` is stored at."""


@dataclass(frozen=True)
class PointAdaptation:
    """The shift of every estimate, the held-out estimates at the points and the sd's calibration."""

    shift: np.ndarray  # (61,), zeros when not adapted
    held_out: np.ndarray | None  # (points, 61): each point's estimate without its own reading
    sd_scale: float  # factor on the model's sd (1.0: not calibrated)
    points_used: int  # points with an estimate that the shift and the calibration used

    @property
    def adapted(self) -> bool:
        return bool(np.any(self.shift))


@dataclass(frozen=True)
class SpectroPoints:
    """The scan set's spectro points as the archive holds them."""

    xy_mm: np.ndarray  # (n, 2) x, y in the painting frame
    measured: np.ndarray  # (n, 61)
    radius_mm: float
    pitch_mm: float


def read_points(archive) -> SpectroPoints | None:
    """The archive's spectro points (``ingest``), or None if the scan set has none."""
    group = zarr.open_group(str(archive), mode="r", use_consolidated=False)
    if "spectro_reflectance" not in group:
        return None
    return SpectroPoints(np.column_stack([group["spectro_x"][...], group["spectro_y"][...]]).astype(np.float64),
                         np.asarray(group["spectro_reflectance"][...], dtype=np.float64),
                         float(group["spectro_reflectance"].attrs.get("spot_radius_mm", 0.5)),
                         float(group.attrs["pixel_pitch_mm"]))


def adapt_to_points(points: SpectroPoints | None, window, *, shape, H, covariance, noise, n_directions,
                    adapt: bool, bounded: bool) -> PointAdaptation:
    """The adaptation to the spectro points (``PointAdaptation``); none without points.

    ``shape``: (rows, cols) of the painting. ``window(ys, xs)`` returns the reflectance (61, h, w)
    of a window estimated with the library prior and the model's sd (k, h, w) at
    ``SD_WAVELENGTH_INDEX`` (``reflectance_sd_kernel`` with scale 1). The shift's projector takes
    the noise of a pixel seen in every direction (``noise / n_directions``) and the prior's
    ``covariance``. With fewer than ``MIN_ADAPT_POINTS`` points with an estimate, nothing is
    shifted or calibrated.
    """
    none = PointAdaptation(np.zeros(WAVELENGTHS.size), None, 1.0, 0)
    if points is None:
        return none
    xy, measured, radius, pitch = points.xy_mm, points.measured, points.radius_mm, points.pitch_mm
    estimate = np.full(measured.shape, np.nan)
    sd = np.full((len(xy), len(SD_WAVELENGTH_INDEX)), np.nan)
    for i, (x, y) in enumerate(xy):
        win = disc_window(x, y, pitch_mm=pitch, radius_mm=radius, shape=shape)
        if win is None:
            continue
        ys, xs = win
        local = [(xy[i, 0] - xs.start * pitch, xy[i, 1] - ys.start * pitch)]
        s, s_sd = window(ys, xs)
        estimate[i] = sample_discs(s, local, pitch_mm=pitch, radius_mm=radius)[0]
        sd[i] = sample_discs(s_sd, local, pitch_mm=pitch, radius_mm=radius)[0]
    residual = measured - estimate
    used = int(np.isfinite(residual).all(axis=1).sum())
    if used < MIN_ADAPT_POINTS:
        return none
    shift = np.zeros(WAVELENGTHS.size)
    held_out = estimate
    if adapt:
        projector = null_space_projector(H, covariance, noise / n_directions)
        shift = mean_shift(residual, projector)
        held_out = estimate + leave_one_out_shifts(residual, projector)
        if bounded:
            held_out = np.clip(held_out, 0.0, 1.0)
    scale = coverage_scale((measured - held_out)[:, SD_WAVELENGTH_INDEX], sd)
    return PointAdaptation(shift, held_out, scale, used)


def sd_attrs(adaptation: PointAdaptation) -> dict:
    """``units``, ``long_name`` and calibration attrs of the archive's ``reflectance_sd``."""
    return {
        "units": "1",
        "long_name": "standard deviation of the reflectance estimate's error",
        "calibration_scale": adaptation.sd_scale,
        "calibrated_on": (f"held-out errors at {adaptation.points_used} spectro points" if adaptation.points_used
                          else "none (no spectro points): the prior's and the noise's sd"),
    }


def declare_sd(archive, spatial_chunks, adaptation: PointAdaptation) -> None:
    """Declare ``reflectance_sd`` (sd_wavelength, y, x) of dtype ``archive.REFLECTANCE_SD_DTYPE``."""
    shape = tuple(sum(c) for c in spatial_chunks)
    k = len(SD_WAVELENGTH_INDEX)
    template = xr.Dataset(
        {"reflectance_sd": (("sd_wavelength", "y", "x"),
                            da.zeros((k,) + shape, dtype=archive_io.REFLECTANCE_SD_DTYPE,
                                     chunks=((k,),) + tuple(spatial_chunks)),
                            sd_attrs(adaptation))},
        coords={"sd_wavelength": ("sd_wavelength", archive_io.REFLECTANCE_SD_WAVELENGTHS,
                                  {"units": "nm", "long_name": "wavelength of reflectance_sd"})})
    chunks = (k,) + tuple(int(c[0]) for c in spatial_chunks)
    archive_io.declare(archive, template, {"reflectance_sd": chunks})


def write_point_products(archive, adaptation: PointAdaptation) -> None:
    """``prior_shift`` (wavelength) and, with points, ``spectro_held_out`` (spectro_point, wavelength)."""
    variables = {"prior_shift": (("wavelength",), adaptation.shift.astype(np.float32),
                                 {"units": "1", "long_name": "shift of every reflectance estimate toward the "
                                  "painting's spectro points (0: not adapted)"})}
    if adaptation.held_out is not None:
        variables["spectro_held_out"] = (("spectro_point", "wavelength"), adaptation.held_out.astype(np.float32),
                                         {"units": "1", "long_name": "reflectance at each spectro point estimated "
                                          "without its own reading (leave-one-out)"})
    archive_io.write_variables(archive, xr.Dataset(variables))
