"""Stage ``reflectance``: see ``run``."""

from __future__ import annotations

import numpy as np
from paintscan_dask.chunking import stored_chunks
from paintscan_dask.model.conventions import CHANNELS
from paintscan_dask.model.priors import as_prior
from paintscan_dask.parameters import Choice
from paintscan_dask.parameters import Number
from paintscan_dask.parameters import Numbers
from paintscan_dask.reflectance import MIN_SHADING, noise_or_measured, reflectance, reflectance_attrs, rgb_preview
from paintscan_dask.wiener import DEFAULT_METHOD
from paintscan_dask.wiener import METHODS
from paintscan_dask.wiener import check_method


# ----------------------------------------------------------------------------- stage

PARAMETERS = {"method": Choice(*METHODS), "noise": Numbers(optional=True, scalar=True),
              "noise_dof": Numbers(optional=True, scalar=True, infinite=True),
              "min_shading": Number(minimum=0, below=1)}


def run(scanset, archive, *, progress=None, method: str = DEFAULT_METHOD, noise=None,
                      noise_dof=None, min_shading: float = MIN_SHADING) -> None:
    """Stage ``reflectance``: ``reflectance`` (wavelength, y, x) and its sRGB preview ``rgb`` (y, x, rgb).

    The prior is the scan set's ``reflectance_prior`` when it has one, else ``priors.default_prior()``.
    ``noise`` (sigma^2 per band) and ``noise_dof`` (d0; ``inf``: no per-pixel moderation) are
    measured on the painting unless given (``noise_model_dask``).
    """
    import xarray as xr
    import zarr

    from paintscan_dask.io import archive as archive_io
    from paintscan_dask.io.blockstore import store_blocks
    from paintscan_dask.stages.observations import observations, stored
    from paintscan_dask.model.priors import Prior

    check_method(method)
    obs = observations(archive)
    group = zarr.open_group(str(archive), mode="r", use_consolidated=False)
    normal = stored(group, "normal").rechunk({1: obs.aligned.chunks[3], 2: obs.aligned.chunks[4]})
    prior = (Prior(np.asarray(group["prior_reflectance"][...]), name="scan set reflectance_prior")
             if "prior_reflectance" in group else None)
    prior = as_prior(prior)
    noise, noise_dof = noise_or_measured(noise, noise_dof, obs.aligned, obs.valid, normal, obs.light,
                                         obs.incidence_deg, min_shading=min_shading)
    estimate = reflectance(obs.aligned, obs.valid, normal, obs.light, obs.H, incidence_deg=obs.incidence_deg,
                           method=method, prior=prior, noise=noise, noise_dof=noise_dof, min_shading=min_shading)
    template = xr.Dataset({"reflectance": (("wavelength", "y", "x"), estimate,
                                           reflectance_attrs(method, prior, noise, noise_dof))})
    archive_io.declare(archive, template, {"reflectance": stored_chunks(estimate.chunks)})
    store_blocks(estimate, archive, "reflectance", progress=progress)

    preview = rgb_preview(stored(zarr.open_group(str(archive), mode="r", use_consolidated=False), "reflectance"))
    template = xr.Dataset(
        {"rgb": (("y", "x", "rgb_channel"), preview,
                 {"units": "1", "long_name": "sRGB preview under D65 (CIE 1931 2 degree), 8-bit"})},
        coords={"rgb_channel": ("rgb_channel", np.array(CHANNELS, dtype=object), {"long_name": "sRGB channel"})},
    )
    archive_io.declare(archive, template, {"rgb": stored_chunks(preview.chunks)})
    store_blocks(preview, archive, "rgb", progress=progress)
