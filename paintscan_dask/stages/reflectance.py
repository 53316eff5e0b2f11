"""Stage ``reflectance``: the spectral reflectance of every pixel and its sRGB preview, with dask.

``reflectance`` maps ``kernels.shading.reflectance_kernel`` over a cube chunked (direction, lamp,
channel, ty, tx), whole stacks per chunk; ``noise_model_dask`` measures sigma^2 and d0 of the
painting on a few of its chunks; ``rgb_preview`` maps the sRGB preview over the estimate; ``run``
is the pipeline's stage (docs/method.md, "reflectance").
"""

from __future__ import annotations

from typing import NamedTuple

import dask
import dask.array as da
import numpy as np
import xarray as xr
import zarr
from dask.base import tokenize

from paintscan_dask.chunking import stored_chunks
from paintscan_dask.errors import PaintscanError
from paintscan_dask.io import archive as archive_io
from paintscan_dask.io.blockstore import store_blocks
from paintscan_dask.kernels.estimation import (DEFAULT_METHOD, METHODS, check_method, check_noise,
                                               check_response_matrix)
from paintscan_dask.kernels.shading import (MIN_SHADING, REFLECTANCE_DTYPE, noise_variance_of, prior_dof_of,
                                            reflectance_kernel, reflectance_sd_kernel, residual_variances)
from paintscan_dask.model.colour import RGB_DTYPE, srgb_preview_kernel
from paintscan_dask.model.conventions import CHANNELS, DEFAULT_INCIDENCE_DEG, WAVELENGTHS
from paintscan_dask.model.priors import Prior, as_prior
from paintscan_dask.parameters import Choice, Flag, Number, Numbers
from paintscan_dask.stages.observations import observations, stored
from paintscan_dask.stages.spectro_points import (SD_WAVELENGTH_INDEX, adapt_to_points, declare_sd, read_points,
                                                  write_point_products)


def reflectance_attrs(method: str, prior: Prior, noise, noise_dof, adapted_to_points: int = 0) -> dict:
    """``units``, ``long_name`` and provenance attrs of the archive's ``reflectance`` variable."""
    return {
        "adapted_to_points": int(adapted_to_points),
        "units": "1",
        "long_name": "spectral reflectance factor",
        "estimator": method,
        "prior": prior.name,
        "prior_samples": int(len(prior)),
        "noise_variance": [float(v) for v in np.atleast_1d(noise)],
        # d0 = inf (no moderation) as a string: JSON has no infinity
        "noise_dof": [float(v) if np.isfinite(v) else "inf"
                      for v in np.broadcast_to(np.asarray(noise_dof, dtype=np.float64), np.shape(np.atleast_1d(noise)))],
    }


def _spatial_chunks(aligned):
    aligned = da.asarray(aligned)
    if aligned.ndim != 5:
        raise PaintscanError(f"aligned must be (direction, lamp, channel, y, x), got {aligned.shape}")
    whole = [len(c) == 1 for c in aligned.chunks[:3]]
    if not all(whole):
        raise PaintscanError("aligned: direction, lamp and channel must each be one chunk "
                             f"(whole stacks per chunk), got chunks {aligned.chunks[:3]}")
    return aligned, aligned.chunks[3:]


def _stack_inputs(aligned, valid, normal):
    """aligned, valid[:, :, None] and normal[None, None] as 5-D dask arrays on aligned's spatial chunks."""
    aligned, (ych, xch) = _spatial_chunks(aligned)
    d, l, c, y, x = aligned.shape
    valid = da.asarray(valid)
    if valid.shape != (d, l, y, x):
        raise PaintscanError(f"valid must be {(d, l, y, x)} to match aligned, got {valid.shape}")
    valid = valid.rechunk((d, l, ych, xch))[:, :, None]
    if normal is None:
        normal = da.broadcast_to(da.from_array(np.array([0.0, 0.0, 1.0]))[:, None, None], (3, y, x))
    normal = da.asarray(normal)
    if normal.shape != (3, y, x):
        raise PaintscanError(f"normal must be {(3, y, x)}, got {normal.shape}")
    normal = normal.rechunk((3, ych, xch))[None, None]
    return aligned, valid, normal, ych, xch


class NoiseModel(NamedTuple):
    """The noise of one observation, measured on a painting (``noise_model_dask``)."""

    variance: np.ndarray
    """sigma^2 per band (``noise_variance_of``)."""
    dof: np.ndarray
    """d0 per band (``prior_dof_of``): the weight of sigma^2 against a pixel's own spread."""


NOISE_WINDOWS_PER_SIDE = 4
NOISE_WINDOW_PX = 128
"""The noise model is measured on ``NOISE_WINDOWS_PER_SIDE``^2 windows of this side, evenly spread
(``sample_windows``): 262 144 pixels. At 2048 px (seed 4242) sigma^2 came within 5 % of that of all
4.2 Mpx, d0 at 3.9-5.3 instead of 2.7-3.0, and every Table 1 figure within 0.5 %."""


def sample_windows(rows: int, cols: int, *, per_side=NOISE_WINDOWS_PER_SIDE, size=NOISE_WINDOW_PX) -> list:
    """(ys, xs) slices of windows evenly spread over a painting; one window per axis if it is too short.

    >>> [(ys.start, ys.stop, xs.start, xs.stop) for ys, xs in sample_windows(150, 1000, per_side=2, size=100)]
    [(0, 150, 200, 300), (0, 150, 700, 800)]
    """
    def spans(length):
        if per_side * size >= length:
            return [slice(0, length)]
        centres = (np.arange(per_side) + 0.5) * length / per_side
        return [slice(int(s), int(s) + size) for s in np.clip(np.round(centres - size / 2), 0, length - size)]

    return [(ys, xs) for ys in spans(rows) for xs in spans(cols)]


def noise_model_of(parts) -> NoiseModel:
    """sigma^2 and d0 from ``residual_variances`` of some windows: a list of (s2, dof) pairs."""
    s2, dof = (np.concatenate([p[k] for p in parts], axis=1) for k in range(2))
    model = NoiseModel(noise_variance_of(s2, dof), prior_dof_of(s2, dof))
    if not np.all(np.isfinite(model.variance)):
        raise PaintscanError("noise: some band has no pixel with two usable observations in the sampled "
                             "windows; pass noise= (sigma^2 per band) explicitly")
    return model


def noise_model_dask(aligned, valid, normal=None, light=None, incidence_deg=DEFAULT_INCIDENCE_DEG, *,
                     min_shading=MIN_SHADING) -> NoiseModel:
    """sigma^2 and d0 of a dask cube from the windows of ``sample_windows`` (computes them).

    Both from the residual variances of all pixels of the windows: a painting's noise
    statistics do not need every pixel, and this keeps the pass to a few windows.
    """
    aligned, valid, normal, _, _ = _stack_inputs(aligned, valid, normal)
    light = np.asarray(light, dtype=np.float64)

    def part(a, v, n):
        return residual_variances(a, v[:, :, 0], n[0, 0], light, incidence_deg, min_shading=min_shading)

    tasks = [dask.delayed(part)(aligned[..., ys, xs], valid[..., ys, xs], normal[..., ys, xs])
             for ys, xs in sample_windows(*aligned.shape[-2:])]
    return noise_model_of(dask.compute(*tasks))


def noise_or_measured(noise, noise_dof, aligned, valid, normal, light, incidence_deg, *, min_shading=MIN_SHADING):
    """``noise`` and ``noise_dof`` as given, those that are None measured (``noise_model_dask``)."""
    if noise is None or noise_dof is None:
        measured = noise_model_dask(aligned, valid, normal, light, incidence_deg, min_shading=min_shading)
        noise = measured.variance if noise is None else noise
        noise_dof = measured.dof if noise_dof is None else noise_dof
    return noise, noise_dof


def checked_noise_dof(noise_dof, bands: int) -> np.ndarray:
    """d0 per band as a (bands,) float64 array, refusing what is not a number or list of numbers > 0."""
    try:
        noise_dof = np.broadcast_to(np.asarray(noise_dof, dtype=np.float64), (bands,))
    except ValueError:
        raise PaintscanError(f"noise_dof must be a number or {bands} numbers (inf: no moderation), "
                             f"got {noise_dof!r}") from None
    if np.any(np.isnan(noise_dof) | (noise_dof <= 0)):
        raise PaintscanError(f"noise_dof must be > 0 (inf: no moderation), got {noise_dof.tolist()}")
    return noise_dof


def reflectance(aligned, valid, normal, light, H, *, incidence_deg=DEFAULT_INCIDENCE_DEG,
                method=DEFAULT_METHOD, prior=None, noise=None, noise_dof=None, min_shading=MIN_SHADING, shift=None):
    """Spectral reflectance (wavelength, y, x) float32 as a lazy dask array (the archive product).

    Parameters
    ----------
    aligned : dask or numpy array (D, L, 3, y, x)
        White-normalised observations, chunked (D, L, 3, ty, tx) (whole stacks per chunk).
    valid : array (D, L, y, x) bool
        Data selection; rechunked to aligned's spatial chunks.
    normal : array (3, y, x) or None
        Unit normals (photometric stereo); None for a flat painting.
    light : array_like (D, L, 3)
        Light vectors in the painting frame.
    H : array_like (L*3, 61)
        Response matrix (Eq. 5).
    incidence_deg : float or array_like (L,)
        Lamp incidence angles.
    method : str
        See ``estimation.estimate_reflectance``.
    prior : Prior or array or None
        Prior reflectances; None: ``priors.default_prior()``.
    noise : float or array_like (L*3,) or None
        sigma^2 per band of one observation; None: measured now with ``noise_model_dask``
        (this computes a few chunks while the graph is built).
    noise_dof : float or array_like (L*3,) or None
        d0 of ``moderated_count`` (each pixel's noise moderated by its own residuals); None:
        measured with ``noise_model_dask``; ``inf``: every pixel gets sigma^2.
    shift : array_like (61,) or None
        Added to every estimate (``spectro_points.adapt_to_points``).

    Returns
    -------
    dask.array.Array (61, y, x) float32, chunks ((61,), ty, tx)
    """
    check_method(method)
    aligned, valid, normal, ych, xch = _stack_inputs(aligned, valid, normal)
    d, l, c = aligned.shape[:3]
    light = np.asarray(light, dtype=np.float64)
    if light.shape != (d, l, 3):
        raise PaintscanError(f"light must be {(d, l, 3)}, got {light.shape}")
    H = check_response_matrix(H, l * c)
    noise, noise_dof = noise_or_measured(noise, noise_dof, aligned, valid[:, :, 0], normal[0, 0], light,
                                         incidence_deg, min_shading=min_shading)
    noise = check_noise(noise, l * c)
    noise_dof = checked_noise_dof(noise_dof, l * c)
    prior = as_prior(prior)

    metric_noise = noise / d  # a pixel seen in every direction: one set of local-wiener cells for all tiles

    def kernel(a, v, n):
        return reflectance_kernel(a, v[:, :, 0], n[0, 0], light, H, incidence_deg=incidence_deg,
                                  method=method, prior=prior, noise=noise, noise_dof=noise_dof,
                                  min_shading=min_shading, metric_noise=metric_noise, shift=shift)

    name = "reflectance-" + tokenize(aligned, valid, normal, light, H, incidence_deg, method,
                                     prior.samples, noise, noise_dof, min_shading, shift)
    return da.map_blocks(kernel, aligned, valid, normal, drop_axis=[0, 1], chunks=((WAVELENGTHS.size,), ych, xch),
                         dtype=REFLECTANCE_DTYPE, name=name, meta=np.empty((0, 0, 0), REFLECTANCE_DTYPE))


def reflectance_sd(aligned, valid, normal, light, H, *, covariance, scale=1.0, incidence_deg=DEFAULT_INCIDENCE_DEG,
                   noise, noise_dof, min_shading=MIN_SHADING):
    """The sd of the reflectance's error (sd_wavelength, y, x) float32 as a lazy dask array.

    ``shading.reflectance_sd_kernel`` on every chunk, at ``spectro_points.SD_WAVELENGTH_INDEX``;
    the arguments are those of ``reflectance`` (``noise`` and ``noise_dof`` measured already).
    """
    aligned, valid, normal, ych, xch = _stack_inputs(aligned, valid, normal)
    light = np.asarray(light, dtype=np.float64)
    k = len(SD_WAVELENGTH_INDEX)

    def kernel(a, v, n):
        return reflectance_sd_kernel(a, v[:, :, 0], n[0, 0], light, H, covariance=covariance, scale=scale,
                                     wavelength_index=SD_WAVELENGTH_INDEX, incidence_deg=incidence_deg,
                                     noise=noise, noise_dof=noise_dof, min_shading=min_shading)

    return da.map_blocks(kernel, aligned, valid, normal, drop_axis=[0, 1], chunks=((k,), ych, xch),
                         dtype=np.float32, meta=np.empty((0, 0, 0), np.float32))


def rgb_preview(reflectance_array):
    """8-bit sRGB preview (y, x, 3) uint8 under D65, CIE 1931 2 degree, of a (61, y, x) array (lazy).

    uint8 because it is a preview for viewers (and NGFF/PNG export), not data: the spectra are in
    ``reflectance``. Uncovered (NaN) pixels are black; colours outside sRGB are clipped.
    """
    refl = da.asarray(reflectance_array)
    if refl.ndim != 3 or refl.shape[0] != WAVELENGTHS.size:
        raise PaintscanError(f"reflectance must be ({WAVELENGTHS.size}, y, x), got {refl.shape}")
    if len(refl.chunks[0]) != 1:
        refl = refl.rechunk({0: -1})
    return da.map_blocks(srgb_preview_kernel, refl, drop_axis=0, new_axis=2,
                         chunks=(refl.chunks[1], refl.chunks[2], (3,)), dtype=RGB_DTYPE,
                         meta=np.empty((0, 0, 0), RGB_DTYPE))


# ----------------------------------------------------------------------------- stage

PARAMETERS = {"method": Choice(*METHODS), "noise": Numbers(optional=True, scalar=True),
              "noise_dof": Numbers(optional=True, scalar=True, infinite=True),
              "min_shading": Number(minimum=0, below=1), "adapt": Flag()}


def run(scanset, archive, *, progress=None, method: str = DEFAULT_METHOD, noise=None,
        noise_dof=None, min_shading: float = MIN_SHADING, adapt: bool = True) -> None:
    """Stage ``reflectance``: ``reflectance`` (wavelength, y, x), its sd ``reflectance_sd`` and sRGB ``rgb``.

    The prior is the scan set's ``reflectance_prior`` when it has one, else ``priors.default_prior()``.
    ``noise`` (sigma^2 per band) and ``noise_dof`` (d0; ``inf``: no per-pixel moderation) are
    measured on the painting unless given (``noise_model_dask``). With ``adapt`` the prior's mean
    moves to the scan set's spectro points (``spectro_points.adapt_to_points``); the sd is
    calibrated on the points' held-out errors either way.
    """
    check_method(method)
    obs = observations(archive)
    group = zarr.open_group(str(archive), mode="r", use_consolidated=False)
    normal = stored(group, "normal").rechunk({1: obs.aligned.chunks[3], 2: obs.aligned.chunks[4]})
    prior = (Prior(np.asarray(group["prior_reflectance"][...]), name="scan set reflectance_prior")
             if "prior_reflectance" in group else None)
    prior = as_prior(prior)
    noise, noise_dof = noise_or_measured(noise, noise_dof, obs.aligned, obs.valid, normal, obs.light,
                                         obs.incidence_deg, min_shading=min_shading)
    noise = check_noise(noise, len(obs.H))
    inputs = (obs.aligned, obs.valid, normal, obs.light, obs.H)
    common = {"incidence_deg": obs.incidence_deg, "noise": noise, "noise_dof": noise_dof, "min_shading": min_shading}

    def window(ys, xs):
        part = tuple(x[..., ys, xs] for x in inputs[:3]) + inputs[3:]
        return dask.compute(reflectance(*part, method=method, prior=prior, **common),
                            reflectance_sd(*part, covariance=prior.covariance, **common))

    adaptation = adapt_to_points(read_points(archive), window, shape=obs.aligned.shape[-2:], H=obs.H,
                                 covariance=prior.covariance, noise=noise, n_directions=obs.aligned.shape[0],
                                 adapt=adapt, bounded=check_method(method).bounded)
    estimate = reflectance(*inputs, method=method, prior=prior, shift=adaptation.shift if adaptation.adapted else None,
                           **common)
    template = xr.Dataset({"reflectance": (("wavelength", "y", "x"), estimate,
                                           reflectance_attrs(method, prior, noise, noise_dof,
                                                             adaptation.points_used if adaptation.adapted else 0))})
    chunks = archive_io.reflectance_chunks(stored_chunks(estimate.chunks)[1:])
    archive_io.declare(archive, template, {"reflectance": chunks},
                       packing={"reflectance": archive_io.REFLECTANCE_PACKING})
    codes = da.map_blocks(archive_io.pack_reflectance, estimate, dtype=np.uint16)
    store_blocks(codes, archive, "reflectance", progress=progress)

    stored_codes = stored(zarr.open_group(str(archive), mode="r", use_consolidated=False), "reflectance")
    preview = rgb_preview(da.map_blocks(archive_io.unpack_reflectance, stored_codes, dtype=np.float32))
    declare_rgb(archive, preview.chunks[:2])
    store_blocks(preview, archive, "rgb", progress=progress)

    sd = reflectance_sd(*inputs, covariance=prior.covariance, scale=adaptation.sd_scale, **common)
    declare_sd(archive, sd.chunks[1:], adaptation)
    store_blocks(sd.astype(archive_io.REFLECTANCE_SD_DTYPE), archive, "reflectance_sd", progress=progress)
    write_point_products(archive, adaptation)


def declare_rgb(archive, spatial_chunks) -> None:
    """Declare ``rgb`` (y, x, rgb_channel) uint8 of the painting, chunked ``spatial_chunks`` (y, x)."""
    shape = tuple(sum(c) for c in spatial_chunks) + (3,)
    preview = da.zeros(shape, dtype=RGB_DTYPE, chunks=tuple(spatial_chunks) + ((3,),))
    template = xr.Dataset(
        {"rgb": (("y", "x", "rgb_channel"), preview,
                 {"units": "1", "long_name": "sRGB preview under D65 (CIE 1931 2 degree), 8-bit"})},
        coords={"rgb_channel": ("rgb_channel", np.array(CHANNELS, dtype=object), {"long_name": "sRGB channel"})},
    )
    archive_io.declare(archive, template, {"rgb": stored_chunks(preview.chunks)})
