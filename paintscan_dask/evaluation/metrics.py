"""Accuracy of an archive against ground truth and measurements: the rows of the paper's Table 1.

Every figure is computed chunk by chunk with dask, so a gigapixel painting is
evaluated in bounded memory. ``truth`` is a dataset on the painting frame
like the simulator's ``truth.zarr`` (``paint``, ``normal``, ``height``,
``affine``); it is optional everywhere but in the shape rows.
"""

from __future__ import annotations

import dask
import dask.array as da
import numpy as np
import xarray as xr
from scipy import ndimage

from paintscan_dask.chunking import with_halo_blocks
from paintscan_dask.evaluation.spectro import sample_discs, spectro_point_errors
from paintscan_dask.model.conventions import WAVELENGTHS

LID_PAINT = 0
"""Paint index of the bed's lid in the simulator's truth: not part of the painting."""


def truth_on_grid(truth: xr.Dataset, factor: int) -> xr.Dataset:
    """The truth on the grid of an archive ingested with ``bin`` = ``factor`` (the quicklook).

    Binned pixel (r, c) is centred on full-resolution pixel (N r, N c) (``ingest.bin_window``), so the
    truth is read there (every N-th pixel of the painting frame and of the scanner frame), and the
    affines become ``S^-1 A S`` with ``S = diag(N, N, 1)``: the same linear part, the translation / N.
    """
    if factor == 1:
        return truth
    every = slice(None, None, factor)
    out = truth.isel({dim: every for dim in ("y", "x", "row", "col") if dim in truth.dims})
    if "affine" in out:
        out = out.assign(affine=out.affine.copy(data=np.concatenate(
            [out.affine.values[..., :2], out.affine.values[..., 2:] / factor], axis=-1)))
    return out.assign_attrs(pixel_pitch_mm=truth.attrs.get("pixel_pitch_mm", np.nan) * factor, bin=factor)


def painting_mask(truth: xr.Dataset, *, edge_px: int) -> da.Array:
    """(y, x) bool: the painting, ``edge_px`` away from its edge (the scored area)."""
    return interior(da.asarray(truth.paint.data) != LID_PAINT, edge_px=edge_px)


def interior(inside: da.Array, *, edge_px: int) -> da.Array:
    """(y, x) bool: the pixels of ``inside`` at least ``edge_px`` (square distance) from its outside and the
    image border; chunk by chunk, with a halo of ``edge_px`` (``chunking.halo_blocks``)."""
    inside = with_halo_blocks(inside, {0: edge_px, 1: edge_px})
    return da.map_overlap(lambda block: ndimage.binary_erosion(block, iterations=edge_px, border_value=0),
                          inside, depth=edge_px, boundary=False, dtype=bool)


def default_edge_px(shape) -> int:
    """The edge band left out of the scores: 2 % of the painting's size, at least 8 px."""
    return max(8, int(round(0.02 * min(shape))))


def registration_errors(affine, true_affine, mask, *, step: int = 16) -> list[dict]:
    """Reprojection error (px) per direction: mean and max over painting points on a grid."""
    sampled = np.asarray(mask[::step, ::step])
    rows, cols = np.nonzero(sampled)
    points = np.column_stack([cols * step, rows * step])
    out = []
    for estimate, truth in zip(np.asarray(affine), np.asarray(true_affine)):
        error = reprojection_error(estimate, truth, points)
        out.append({"mean": float(error.mean()), "max": float(error.max())})
    return out


def normal_errors(normal, true_normal, mask) -> dict:
    """Angular error (degrees) mean / max / min over ``mask``, and the share of it with a normal."""
    n = da.asarray(normal).rechunk({0: 3})
    angle = da.map_blocks(angle_between_deg, n, da.asarray(true_normal).rechunk(n.chunks), drop_axis=0, dtype=float)
    mask = da.asarray(mask).rechunk(angle.chunks)
    present = da.isfinite(angle) & mask
    scored = da.where(present, angle, np.nan)
    mean, worst, best, n_present, n_mask = dask.compute(
        da.nanmean(scored), da.nanmax(scored), da.nanmin(scored), present.sum(), da.asarray(mask).sum())
    return {"mean": float(mean), "max": float(worst), "min": float(best), "present": float(n_present / n_mask)}


def height_errors(height, true_height, mask) -> dict:
    """|height - truth| (um) mean and max over ``mask``."""
    height = da.asarray(height)
    error = da.where(da.asarray(mask).rechunk(height.chunks),
                     abs(height - da.asarray(true_height).rechunk(height.chunks)), np.nan)
    mean, worst = dask.compute(da.nanmean(error), da.nanmax(error))
    return {"mean": float(mean), "max": float(worst)}


def spectro_errors(archive: xr.Dataset, *, radius_mm: float | None = None):
    """The reflectance at the spectro points against the measurements (``SpectroComparison``).

    Where the archive holds ``spectro_held_out`` (the reflectance stage adapted its prior to the
    points), each point is scored by the estimate that did not use its reading; else by the
    archive's reflectance over the point's disc. With ``reflectance_sd``, its disc mean comes along.
    """
    if "spectro_reflectance" not in archive or "reflectance" not in archive:
        return None
    radius = radius_mm or archive.spectro_reflectance.attrs.get("spot_radius_mm", 0.5)
    xy = np.column_stack([archive.spectro_x.values, archive.spectro_y.values])
    pitch = float(archive.attrs["pixel_pitch_mm"])
    held_out = archive.spectro_held_out.values if "spectro_held_out" in archive else None
    sd = None
    if "reflectance_sd" in archive:
        sd = sample_discs(archive.reflectance_sd.data, xy, pitch_mm=pitch, radius_mm=float(radius))
        sd = np.array([np.interp(WAVELENGTHS, archive.sd_wavelength.values, row) for row in sd])
    return spectro_point_errors(archive.reflectance.data, xy, archive.spectro_reflectance.values,
                                pitch_mm=pitch, radius_mm=float(radius), estimate=held_out, sd=sd)


def sd_coverage(archive: xr.Dataset, truth: xr.Dataset, mask) -> dict:
    """Fraction of (pixel, wavelength) samples whose true reflectance lies within +-1 ``reflectance_sd``.

    At the wavelengths ``reflectance_sd`` is stored at, over ``mask`` (y, x); the truth is
    ``paint_reflectance[paint]`` of the simulator. ``all``, ``ends`` (400-425 and 675-700 nm) and
    ``middle`` (450-650 nm).
    """
    nm = archive.sd_wavelength.values
    index = np.searchsorted(WAVELENGTHS, nm)
    table = np.asarray(truth.paint_reflectance.values[:, index].T, dtype=np.float32)  # (k, paints)
    sd = da.asarray(archive.reflectance_sd.data)
    estimate = da.asarray(archive.reflectance.isel(wavelength=index).data).rechunk(sd.chunks)
    paint = da.asarray(truth.paint.data).rechunk(sd.chunks[1:])
    true = da.map_blocks(lambda p: table[:, p], paint, new_axis=0, chunks=((len(nm),),) + paint.chunks,
                         dtype=np.float32)
    scored = da.asarray(mask).rechunk(sd.chunks[1:])[None] & da.isfinite(estimate) & da.isfinite(sd)
    inside = scored & (abs(estimate - true) <= sd)
    hits, total = dask.compute(inside.sum(axis=(1, 2)), scored.sum(axis=(1, 2)))
    ends, middle = (nm <= 425) | (nm >= 675), (nm >= 450) & (nm <= 650)
    return {name: float(hits[sel].sum() / max(total[sel].sum(), 1))
            for name, sel in (("all", slice(None)), ("ends", ends), ("middle", middle))}


def table1(archive: xr.Dataset, truth: xr.Dataset | None = None) -> dict:
    """The measurable rows of Table 1 for an archive, as a dict of plain numbers."""
    rows = {}
    spectro = spectro_errors(archive)
    if spectro is not None:
        rows["reflectance_rmse"] = float(spectro.mean_rmse)
        rows["reflectance_de2000"] = float(spectro.mean_de2000)
    if truth is None:
        return rows
    mask = painting_mask(truth, edge_px=default_edge_px(truth.paint.shape))
    if "affine" in archive:
        per_direction = registration_errors(archive.affine.values, truth.affine.values, mask)
        rows["registration_mean_px"] = max(d["mean"] for d in per_direction)
        rows["registration_max_px"] = max(d["max"] for d in per_direction)
    if "normal" in archive:
        errors = normal_errors(archive.normal.data, truth.normal.data, mask)
        rows.update({f"normal_{k}_deg" if k != "present" else "normal_present": v for k, v in errors.items()})
    if "height" in archive:
        rows.update({f"height_{k}_um": v for k, v in height_errors(archive.height.data, truth.height.data,
                                                                    mask).items()})
    if "reflectance_sd" in archive and "paint_reflectance" in truth:
        rows.update({f"reflectance_sd_coverage_{k}": v for k, v in sd_coverage(archive, truth, mask).items()})
    return rows


# ---- per-tile summaries (NumPy, for tests and small tiles) ---------------------------------

def _finite_within(values, mask):
    """The finite entries of ``values`` inside ``mask`` (everywhere if None), as a flat array."""
    values = np.asarray(values, dtype=np.float64)
    keep = np.isfinite(values)
    if mask is not None:
        keep &= np.asarray(mask, dtype=bool)
    return values[keep]


def angular_error_deg(normal, truth, mask=None) -> dict:
    """Angle (degrees) between estimated and true unit normals (3, ...): mean, max, min over a mask.

    Pixels where either is NaN are left out; ``mask`` (bool, ...) restricts
    further. Returns ``{"mean", "max", "min", "count"}`` (Table 1's normal rows).
    """
    a = _finite_within(angle_between_deg(normal, truth), mask)
    if not a.size:
        return {"mean": np.nan, "max": np.nan, "min": np.nan, "count": 0}
    return {"mean": float(a.mean()), "max": float(a.max()), "min": float(a.min()), "count": int(a.size)}


def height_error_um(height, truth, mask=None, *, remove_mean: bool = False) -> dict:
    """|dz| (um) between estimated and true heights: ``{"mean", "max", "rms", "count"}`` over a mask.

    ``remove_mean`` first removes the mean difference (for heights known only
    up to a constant, i.e. without laser points).
    """
    d = _finite_within(np.asarray(height, dtype=np.float64) - np.asarray(truth, dtype=np.float64), mask)
    if not d.size:
        return {"mean": np.nan, "max": np.nan, "rms": np.nan, "count": 0}
    if remove_mean:
        d = d - d.mean()
    a = np.abs(d)
    return {"mean": float(a.mean()), "max": float(a.max()), "rms": float(np.sqrt((d * d).mean())),
            "count": int(a.size)}


def reprojection_error(estimated, true, points):
    """Distances (px) between ``points`` (n, 2: reference (c, r)) mapped by two 2 x 3 affines."""
    points = np.column_stack([np.asarray(points, dtype=np.float64), np.ones(len(points))])
    return np.linalg.norm(points @ np.asarray(estimated).T - points @ np.asarray(true).T, axis=1)


def angle_between_deg(n, t) -> np.ndarray:
    """Angle (degrees) between vectors along axis 0 of ``n`` and ``t``; NaN where either is NaN.

    atan2 of |n x t| and n.t keeps precision at small angles, where arccos of n.t loses it.
    """
    n = np.asarray(n, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    cross = np.linalg.norm(np.cross(n, t, axis=0), axis=0)
    return np.degrees(np.arctan2(cross, np.sum(n * t, axis=0)))
