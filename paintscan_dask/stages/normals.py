"""Stage ``normals``: see ``run``; the dask layer of photometric stereo (``kernels.photometric_stereo``)."""

from __future__ import annotations

import dask.array as da
import numpy as np
import xarray as xr
from dask.base import tokenize

from paintscan_dask.chunking import stored_chunks
from paintscan_dask.io import archive as archive_io
from paintscan_dask.io.blockstore import store_parts
from paintscan_dask.kernels.photometric_stereo import (ALBEDO_MODELS, DEFAULT_MIN_RCOND, luminance_weights,
                                                       normals_from_observations)
from paintscan_dask.model.conventions import COMPONENTS
from paintscan_dask.parameters import Choice, Integer, Number, check_choice
from paintscan_dask.stages.observations import observations

PARAMETERS = {"albedo_model": Choice(*ALBEDO_MODELS), "min_rcond": Number(above=0, below=1),
              "refine": Integer(minimum=0, maximum=20)}

NORMAL_DIMS = ("component", "y", "x")
ALBEDO_ATTRS = {"units": "1", "long_name": "photometric-stereo albedo (white lamp)"}
COORDS = {"component": ("component", np.array(COMPONENTS, dtype=object), {"long_name": "vector component"})}


def normal_attrs(albedo_model: str) -> dict:
    return {"units": "1", "long_name": "unit surface normal (x right, y down, z toward the sensor)",
            "albedo_model": albedo_model}


def run(scanset, archive, *, progress=None, albedo_model: str = "per_lamp",
        min_rcond: float = DEFAULT_MIN_RCOND, refine: int = 3) -> None:
    """Stage ``normals``: ``normal`` (component, y, x) and ``albedo`` (y, x) from the selected observations."""
    obs = observations(archive)
    weights = luminance_weights(obs.H, n_lamps=obs.light.shape[1])
    normal, albedo = normals_dask(obs.aligned, obs.valid, obs.light, weights=weights, albedo_model=albedo_model,
                                  min_rcond=min_rcond, refine=refine)
    template = xr.Dataset({"normal": (NORMAL_DIMS, normal, normal_attrs(albedo_model)),
                           "albedo": (("y", "x"), albedo, ALBEDO_ATTRS)}, coords=COORDS)
    archive_io.declare(archive, template, {"normal": stored_chunks(normal.chunks),
                                           "albedo": stored_chunks(albedo.chunks)})
    store_parts(da.concatenate([normal, albedo[None]], axis=0).rechunk({0: 4}), archive,
                {"normal": slice(0, 3), "albedo": 3},
                progress=progress)


def normals_dask(aligned, valid, light, *, weights, albedo_lamp=0, albedo_model: str = "per_lamp",
                 min_rcond: float = DEFAULT_MIN_RCOND, refine: int = 3):
    """Dask layer: normals and albedo of a whole painting, chunk by chunk.

    Parameters
    ----------
    aligned : dask.array.Array (D, L, 3, y, x)
        White-normalised values; direction, lamp and channel axes are made
        one chunk each (the kernel needs whole stacks), y/x chunks are kept.
    valid : dask.array.Array or ndarray (D, L, y, x) bool
        Rechunked to ``aligned``'s spatial chunks.
    light : (D, L, 3) array_like
        Unit light vectors in the painting frame.
    weights : (L, 3) array_like
        ``luminance_weights``.
    albedo_lamp : int
        The lamp whose albedo is reported.
    albedo_model, min_rcond, refine
        As in ``photometric_stereo``; checked now, not during the compute.

    Returns
    -------
    normal : dask.array.Array (3, y, x) float32
    albedo : dask.array.Array (y, x) float32
        Both slices of one blockwise graph: compute or store them together
        (``dask.compute`` / one ``store``) to run each chunk once.
    """
    check_choice("albedo_model", albedo_model, ALBEDO_MODELS)
    aligned = da.asarray(aligned)
    if aligned.ndim != 5 or aligned.shape[2] != 3:
        raise ValueError(f"aligned must be (direction, lamp, channel=3, y, x), got {aligned.shape}")
    D, L = aligned.shape[:2]
    light = np.asarray(light, dtype=np.float64)
    weights = np.asarray(weights, dtype=np.float64)
    if light.shape != (D, L, 3) or weights.shape != (L, 3):
        raise ValueError(f"light must be {(D, L, 3)} and weights {(L, 3)}, got {light.shape}, {weights.shape}")
    if not (isinstance(albedo_lamp, (int, np.integer)) and 0 <= albedo_lamp < L):
        raise ValueError(f"albedo_lamp={albedo_lamp!r}: a lamp index 0..{L - 1}")
    valid = da.asarray(valid)
    if valid.shape != (D, L) + aligned.shape[3:]:
        raise ValueError(f"valid must be {(D, L) + aligned.shape[3:]}, got {valid.shape}")
    aligned = aligned.rechunk({0: D, 1: L, 2: 3})
    valid = valid.rechunk((D, L) + aligned.chunks[3:])
    stacked = da.blockwise(
        normals_from_observations, "cyx", aligned, "dlkyx", valid, "dlyx",
        new_axes={"c": 4}, concatenate=True, dtype=np.float32, light=light, weights=weights,
        albedo_lamp=albedo_lamp, albedo_model=albedo_model, min_rcond=min_rcond, refine=refine,
        name="paintscan-normals-" + tokenize(aligned, valid, light, weights, albedo_lamp,
                                                     albedo_model, min_rcond, refine))
    return stacked[:3], stacked[3]
