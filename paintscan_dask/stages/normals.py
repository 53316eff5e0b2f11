"""Stage ``normals``: see ``run``."""

from __future__ import annotations

import numpy as np
from paintscan_dask.normals import ALBEDO_MODELS, DEFAULT_MIN_RCOND, luminance_weights, normals_dask
from paintscan_dask.parameters import Choice
from paintscan_dask.parameters import Integer
from paintscan_dask.parameters import Number


PARAMETERS = {"albedo_model": Choice(*ALBEDO_MODELS), "min_rcond": Number(above=0, below=1),
              "refine": Integer(minimum=0, maximum=20)}


def run(scanset, archive, *, progress=None, albedo_model: str = "per_lamp",
                  min_rcond: float = DEFAULT_MIN_RCOND, refine: int = 3) -> None:
    """Stage ``normals``: ``normal`` (component, y, x) and ``albedo`` (y, x) from the selected observations."""
    import dask.array as da
    import xarray as xr

    from paintscan_dask.io import archive as archive_io
    from paintscan_dask.io.blockstore import store_parts
    from paintscan_dask.chunking import stored_chunks
    from paintscan_dask.model.conventions import COMPONENTS
    from paintscan_dask.stages.observations import observations

    obs = observations(archive)
    weights = luminance_weights(obs.H, n_lamps=obs.light.shape[1])
    normal, albedo = normals_dask(obs.aligned, obs.valid, obs.light, weights=weights, albedo_model=albedo_model,
                                  min_rcond=min_rcond, refine=refine)
    template = xr.Dataset(
        {
            "normal": (("component", "y", "x"), normal,
                       {"units": "1", "long_name": "unit surface normal (x right, y down, z toward the sensor)",
                        "albedo_model": albedo_model}),
            "albedo": (("y", "x"), albedo, {"units": "1", "long_name": "photometric-stereo albedo (white lamp)"}),
        },
        coords={"component": ("component", np.array(COMPONENTS, dtype=object), {"long_name": "vector component"})},
    )
    archive_io.declare(archive, template, {"normal": stored_chunks(normal.chunks),
                                           "albedo": stored_chunks(albedo.chunks)})
    store_parts(da.concatenate([normal, albedo[None]], axis=0).rechunk({0: 4}), archive,
                {"normal": slice(0, 3), "albedo": 3},
                progress=progress)
