"""Stage ``select``: see ``run``; the dask layer of data selection (``kernels.selection``)."""

from __future__ import annotations

import inspect

import dask.array as da
import numpy as np
import xarray as xr
import zarr

from paintscan_dask.chunking import stored_chunks, with_halo_blocks
from paintscan_dask.io import archive as archive_io
from paintscan_dask.io.blockstore import store_blocks
from paintscan_dask.kernels.selection import (DEFAULT_METHOD, METHODS, check_method, estimate_noise, halo_px,
                                              select_observations)
from paintscan_dask.kernels.resampling import DEFAULT_KERNEL
from paintscan_dask.parameters import Choice, Integer, Number
from paintscan_dask.stages.observations import is_stored, stored_with_halo
from paintscan_dask.stages.warp import aligned_cube, saturated_cube

PARAMETERS = {"method": Choice(*METHODS), "threshold": Number(above=0, optional=True),
              "dark": Number(minimum=0, maximum=1), "halo": Number(minimum=0, optional=True),
              "noise_sample_px": Integer(minimum=16)}


def run(scanset, archive, *, progress=None, method: str = DEFAULT_METHOD, threshold: float | None = None,
        dark: float = 0.25, halo: float | None = 1.0, noise_sample_px: int = 256) -> None:
    """Stage ``select``: store ``valid`` (direction, lamp, y, x).

    Reads the stored ``aligned`` if the warp stage finished (each block its own haloed window,
    ``stored_with_halo``), else computes it lazily with the warp's defaults, as the normals and
    reflectance stages do (``stages.observations``). For ``"lambertian"`` the noise sigma is measured
    once on the central ``noise_sample_px`` square (so every chunk uses the same threshold).
    """
    aligned, saturated, light, from_store = _aligned_and_saturated(archive)
    if method == "lambertian":
        a, s = (np.asarray(x) for x in (central_block(aligned, noise_sample_px), central_block(saturated, noise_sample_px)))
        params = {"noise": estimate_noise(a, light, s, dark=dark), "dark": dark, "halo": halo,
                  **({} if threshold is None else {"threshold": threshold})}
    else:
        params = {} if threshold is None else {"threshold": threshold}
    check_method(method, params)
    depth = halo_px(method, params)
    if from_store and aligned.chunks[3:] == saturated.chunks[2:]:
        valid = valid_of_haloed(stored_with_halo(archive, "aligned", depth), stored_with_halo(archive, "saturated", depth),
                                light, depth, method=method, **params)
    else:
        valid = valid_cube(aligned, light, saturated, method=method, **params)
    interpolation = zarr.open_array(str(archive), path="aligned", mode="r").attrs["interpolation"] if from_store \
        else DEFAULT_KERNEL
    template = xr.Dataset({"valid": (DIMS, valid, valid_attrs(method, params, interpolation))})
    archive_io.declare(archive, template, {"valid": stored_chunks(valid.chunks)})
    store_blocks(valid, archive, "valid", progress=progress)


DIMS = ("direction", "lamp", "y", "x")


def valid_attrs(method: str, params: dict, interpolation: str) -> dict:
    """Attributes of ``valid``: the method and every parameter it ran with, defaults included, and the
    interpolation kernel of the observations it selected (``observations`` recomputes them with it)."""
    effective = {name: p.default for name, p in inspect.signature(METHODS[method]).parameters.items()
                 if p.kind is p.KEYWORD_ONLY} | params
    return {"units": "1", "long_name": "observation kept by data selection", "interpolation": interpolation,
            "method": method,
            **{k: v if isinstance(v, str) else float(v) for k, v in effective.items() if v is not None}}


def valid_cube(aligned, light, saturated=None, *, method=DEFAULT_METHOD, **params) -> da.Array:
    """Lazy ``valid`` (direction, lamp, y, x) from a dask ``aligned`` cube, chunk by chunk.

    Each chunk of ``aligned`` must hold whole direction/lamp/channel stacks. Chunks read a
    halo of their neighbours (``halo_px``), so the result does not depend on the chunking.
    """
    check_method(method, params)
    if aligned.numblocks[:3] != (1, 1, 1):
        raise ValueError("aligned must keep whole direction/lamp/channel stacks in one chunk")
    light = np.asarray(light, np.float64)
    if saturated is None:
        saturated = da.zeros(aligned.shape[:2] + aligned.shape[3:], dtype=bool,
                             chunks=aligned.chunks[:2] + aligned.chunks[3:])
    saturated = saturated.rechunk(aligned.chunks[:2] + aligned.chunks[3:])
    depth = halo_px(method, params)
    aligned = with_halo_blocks(aligned, {3: depth, 4: depth})
    saturated = saturated.rechunk(aligned.chunks[:2] + aligned.chunks[3:])
    a = da.overlap.overlap(aligned, depth={3: depth, 4: depth}, boundary="none")
    s = da.overlap.overlap(saturated, depth={2: depth, 3: depth}, boundary="none")
    return valid_of_haloed(a, s, light, depth, method=method, **params)


def valid_of_haloed(aligned, saturated, light, depth, *, method=DEFAULT_METHOD, **params) -> da.Array:
    """``valid_cube`` on blocks that already carry ``depth`` px of their neighbours (boundary "none")."""
    light = np.asarray(light, np.float64)

    def block(a_block, s_block):
        return select_observations(a_block, light, s_block[:, :, 0], method=method, **params)

    out = da.map_blocks(block, aligned, saturated[:, :, None], drop_axis=2, dtype=bool,
                        meta=np.empty((0, 0, 0, 0), dtype=bool))
    return da.overlap.trim_internal(out, {2: depth, 3: depth}, boundary="none")


def _aligned_and_saturated(archive):
    """aligned, saturated (dask), light, and whether the first two are stored (else the warp's defaults)."""

    group = zarr.open_group(str(archive), mode="r", use_consolidated=False)
    light = np.asarray(group["light"][...])
    if is_stored(group, "aligned") and is_stored(group, "saturated"):
        return da.from_zarr(group["aligned"]), da.from_zarr(group["saturated"]), light, True
    return aligned_cube(archive), saturated_cube(archive), light, False


def central_block(cube, size):
    """The (..., size, size) window at the middle of a dask cube's last two axes (for sampling)."""
    rows, cols = cube.shape[-2:]
    r0, c0 = max((rows - size) // 2, 0), max((cols - size) // 2, 0)
    return cube[..., r0:r0 + size, c0:c0 + size]
