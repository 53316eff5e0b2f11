"""Stage ``estimate``: warp, selection, normals and reflectance in one pass, one task per painting chunk.

Each task warps its chunk plus the selection's halo from ``raw`` (``warp.warped_window``), selects
the observations (``kernels.selection``), drops the halo, fits the normals
(``kernels.photometric_stereo``), estimates the reflectance and its sd from one shading fit
(``kernels.shading.reflectance_and_sd_kernel``) and the sRGB preview, and writes ``valid``, ``normal``,
``albedo``, ``reflectance``, ``reflectance_sd`` and ``rgb`` (with ``store_aligned``, also ``aligned``
and ``saturated``). The observation cube never leaves its
task. The stages ``warp``, ``select``, ``normals`` and ``reflectance`` compute the same values one
after the other, storing ``aligned`` in between (``tests/test_estimate.py`` checks that they agree).

Two statistics of the whole painting are measured first, on samples: the selection's noise sigma
on the central ``noise_sample_px`` square (as ``select`` does) and the reflectance noise model on
the windows of ``reflectance.sample_windows`` (as ``reflectance`` does).
"""

from __future__ import annotations

import dask
import dask.array as da
import numpy as np
import xarray as xr
import zarr

from paintscan_dask.chunking import regular
from paintscan_dask.io import archive as archive_io
from paintscan_dask.io.blockstore import store_windows
from paintscan_dask.kernels.photometric_stereo import DEFAULT_MIN_RCOND, luminance_weights, normals_from_observations
from paintscan_dask.kernels.resampling import DEFAULT_KERNEL
from paintscan_dask.kernels.selection import DEFAULT_METHOD as DEFAULT_SELECTION
from paintscan_dask.kernels.selection import check_method, estimate_noise, halo_px, select_observations
from paintscan_dask.kernels.estimation import DEFAULT_METHOD as DEFAULT_ESTIMATOR
from paintscan_dask.kernels.estimation import check_method as check_estimator, check_noise
from paintscan_dask.kernels.shading import MIN_SHADING, reflectance_and_sd_kernel, residual_variances
from paintscan_dask.model.colour import srgb_preview_kernel
from paintscan_dask.model.conventions import WAVELENGTHS
from paintscan_dask.model.instrument import response_matrix
from paintscan_dask.model.priors import Prior, as_prior
from paintscan_dask.parameters import Flag
from paintscan_dask.stages import normals as normals_stage, reflectance as reflectance_stage
from paintscan_dask.stages import select as select_stage, warp as warp_stage
from paintscan_dask.stages.spectro_points import (SD_WAVELENGTH_INDEX, adapt_to_points, declare_sd, read_points,
                                                  write_point_products)

PARAMETERS = {
    "chunk": warp_stage.PARAMETERS["chunk"], "kernel": warp_stage.PARAMETERS["kernel"],
    "store_aligned": Flag(), "aligned_dtype": warp_stage.PARAMETERS["dtype"],
    "selection": select_stage.PARAMETERS["method"],
    **{k: v for k, v in select_stage.PARAMETERS.items() if k != "method"},
    **normals_stage.PARAMETERS,
    "estimator": reflectance_stage.PARAMETERS["method"],
    **{k: v for k, v in reflectance_stage.PARAMETERS.items() if k != "method"},
}


class _Painting:
    """What every task of the stage reads: the warp's inputs, the geometry and the calibration."""

    def __init__(self, archive, kernel):
        self.archive, self.affines, self.signal, (self.n_dir, self.n_lamp, self.rows, self.cols) = \
            warp_stage._archive_inputs(archive)
        group = zarr.open_group(self.archive, mode="r", use_consolidated=False)
        self.kernel = kernel
        self.light = np.asarray(group["light"][...], dtype=np.float64)
        self.incidence_deg = np.asarray(group["lamp_incidence_deg"][...])
        self.H = response_matrix(np.asarray(group["responses"][...]))
        self.prior = as_prior(Prior(np.asarray(group["prior_reflectance"][...]), name="scan set reflectance_prior")
                              if "prior_reflectance" in group else None)

    def warped(self, ys: slice, xs: slice):
        """aligned (D, L, 3, h, w) float32 and saturated (D, L, h, w) of a window."""
        return warp_stage.warped_window(self.archive, self.affines, self.signal, (self.rows, self.cols), ys, xs,
                                        self.kernel)

    def selected(self, ys: slice, xs: slice, depth: int, selection: dict):
        """aligned, saturated and valid of a window, selected on the window plus ``depth`` px of context."""
        y0, y1 = max(ys.start - depth, 0), min(ys.stop + depth, self.rows)
        x0, x1 = max(xs.start - depth, 0), min(xs.stop + depth, self.cols)
        aligned, saturated = self.warped(slice(y0, y1), slice(x0, x1))
        valid = select_observations(aligned, self.light, saturated, **selection)
        inner = (Ellipsis, slice(ys.start - y0, ys.stop - y0), slice(xs.start - x0, xs.stop - x0))
        return aligned[inner], saturated[inner], valid[inner]


def run(scanset, archive, *, progress=None, chunk: int = warp_stage.DEFAULT_CHUNK, kernel: str = DEFAULT_KERNEL,
        store_aligned: bool = False, aligned_dtype: str = warp_stage.DEFAULT_DTYPE,
        selection: str = DEFAULT_SELECTION, threshold: float | None = None, dark: float = 0.25,
        halo: float | None = 1.0, noise_sample_px: int = 256, albedo_model: str = "per_lamp",
        min_rcond: float = DEFAULT_MIN_RCOND, refine: int = 3, estimator: str = DEFAULT_ESTIMATOR,
        noise=None, noise_dof=None, min_shading: float = MIN_SHADING, adapt: bool = True) -> None:
    """Stage ``estimate``: ``valid``, ``normal``, ``albedo``, ``reflectance`` and ``rgb`` in one pass.

    The parameters are those of the stages it fuses: ``chunk``, ``kernel`` of ``warp``
    (``aligned_dtype`` is warp's ``dtype``, used only with ``store_aligned``); ``selection`` is
    select's ``method``, with its ``threshold``, ``dark``, ``halo`` and ``noise_sample_px``;
    ``albedo_model``, ``min_rcond``, ``refine`` of ``normals``; ``estimator`` is reflectance's
    ``method``, with its ``noise``, ``noise_dof``, ``min_shading`` and ``adapt``; it writes
    ``reflectance_sd`` too.
    """
    check_estimator(estimator)
    painting = _Painting(archive, kernel)
    rows, cols = painting.rows, painting.cols

    select_params = {} if threshold is None else {"threshold": threshold}
    if selection == "lambertian":
        r0, c0 = max((rows - noise_sample_px) // 2, 0), max((cols - noise_sample_px) // 2, 0)
        a, s = painting.warped(slice(r0, min(r0 + noise_sample_px, rows)), slice(c0, min(c0 + noise_sample_px, cols)))
        select_params |= {"noise": estimate_noise(a, painting.light, s, dark=dark), "dark": dark, "halo": halo}
    check_method(selection, select_params)
    selection_args = {"method": selection, **select_params}
    depth = halo_px(selection, select_params)
    weights = luminance_weights(painting.H, n_lamps=painting.n_lamp)
    normal_args = {"weights": weights, "albedo_model": albedo_model, "min_rcond": min_rcond, "refine": refine}

    def observed(ys, xs):
        aligned, saturated, valid = painting.selected(ys, xs, depth, selection_args)
        stacked = normals_from_observations(aligned, valid, painting.light, **normal_args)
        return aligned, saturated, valid, stacked

    if noise is None or noise_dof is None:
        def part(ys, xs):
            aligned, _, valid, stacked = observed(ys, xs)
            return residual_variances(aligned, valid, stacked[:3], painting.light, painting.incidence_deg,
                                      min_shading=min_shading)

        windows = reflectance_stage.sample_windows(rows, cols)
        measured = reflectance_stage.noise_model_of(dask.compute(*[dask.delayed(part)(ys, xs) for ys, xs in windows]))
        noise = measured.variance if noise is None else noise
        noise_dof = measured.dof if noise_dof is None else noise_dof
    bands = painting.n_lamp * 3
    noise = check_noise(noise, bands)
    noise_dof = reflectance_stage.checked_noise_dof(noise_dof, bands)
    metric_noise = noise / painting.n_dir  # as the reflectance stage: one set of local-wiener cells for all tiles
    shading = {"incidence_deg": painting.incidence_deg, "noise": noise, "noise_dof": noise_dof,
               "min_shading": min_shading}

    def estimated(ys, xs, shift=None, sd_scale=1.0):
        aligned, saturated, valid, stacked = observed(ys, xs)
        estimate, sd = reflectance_and_sd_kernel(
            aligned, valid, stacked[:3], painting.light, painting.H, covariance=painting.prior.covariance,
            scale=sd_scale, wavelength_index=SD_WAVELENGTH_INDEX, method=estimator, prior=painting.prior,
            metric_noise=metric_noise, shift=shift, **shading)
        return aligned, saturated, valid, stacked, estimate, sd

    adaptation = adapt_to_points(read_points(archive), lambda ys, xs: estimated(ys, xs)[-2:], shape=(rows, cols),
                                 H=painting.H, covariance=painting.prior.covariance, noise=noise,
                                 n_directions=painting.n_dir, adapt=adapt, bounded=check_estimator(estimator).bounded)
    shift = adaptation.shift if adaptation.adapted else None

    def compute(ys, xs):
        aligned, saturated, valid, stacked, estimate, sd = estimated(ys, xs, shift, adaptation.sd_scale)
        codes = archive_io.pack_reflectance(estimate)
        out = {"valid": valid, "normal": stacked[:3], "albedo": stacked[3], "reflectance": codes,
               "rgb": srgb_preview_kernel(archive_io.unpack_reflectance(codes)),  # the preview of what is stored
               "reflectance_sd": sd.astype(archive_io.REFLECTANCE_SD_DTYPE)}
        if store_aligned:
            out |= {"aligned": aligned.astype(aligned_dtype), "saturated": saturated}
        return out

    spatial = (regular(rows, chunk), regular(cols, chunk))
    _declare(archive, painting, spatial, store_aligned, aligned_dtype, kernel=kernel, selection=selection,
             select_params=select_params, albedo_model=albedo_model,
             reflectance_attrs=reflectance_stage.reflectance_attrs(
                 estimator, painting.prior, noise, noise_dof, adaptation.points_used if shift is not None else 0))
    declare_sd(archive, spatial, adaptation)
    y_axes = {"valid": 2, "normal": 1, "albedo": 0, "reflectance": 1, "rgb": 0, "reflectance_sd": 1}
    if store_aligned:
        y_axes |= {"aligned": 3, "saturated": 2}
    store_windows(compute, archive, y_axes, spatial, progress=progress)
    write_point_products(archive, adaptation)


def _declare(archive, painting, spatial, store_aligned, aligned_dtype, *, kernel, selection, select_params,
             albedo_model, reflectance_attrs):
    D, L = painting.n_dir, painting.n_lamp

    def lazy(lead, dtype):
        return da.zeros(lead + (painting.rows, painting.cols), dtype=dtype, chunks=tuple((n,) for n in lead) + spatial)

    variables = {
        "valid": (select_stage.DIMS, lazy((D, L), bool), select_stage.valid_attrs(selection, select_params, kernel)),
        "normal": (normals_stage.NORMAL_DIMS, lazy((3,), np.float32), normals_stage.normal_attrs(albedo_model)),
        "albedo": (("y", "x"), lazy((), np.float32), normals_stage.ALBEDO_ATTRS),
        "reflectance": (("wavelength", "y", "x"), lazy((WAVELENGTHS.size,), np.float32), reflectance_attrs),
    }
    if store_aligned:
        variables |= {"aligned": (warp_stage.ALIGNED_DIMS, lazy((D, L, 3), np.dtype(aligned_dtype)),
                                  warp_stage.aligned_attrs(kernel)),
                      "saturated": (warp_stage.SATURATED_DIMS, lazy((D, L), bool), warp_stage.SATURATED_ATTRS)}
    template = xr.Dataset(variables, coords=normals_stage.COORDS)
    chunks = {name: v[1].chunksize for name, v in variables.items()}
    chunks["reflectance"] = archive_io.reflectance_chunks(chunks["reflectance"][1:])
    archive_io.declare(archive, template, chunks, packing={"reflectance": archive_io.REFLECTANCE_PACKING})
    reflectance_stage.declare_rgb(archive, spatial)
