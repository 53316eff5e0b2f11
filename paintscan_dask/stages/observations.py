"""The painting-frame observations of an archive, for the stages that come after selection.

``aligned`` is read from the archive when a stage stored it (every block
finished), and otherwise recomputed lazily from ``raw`` through the registered
affines, so a workflow may leave it unstored (the default one does).
"""

from __future__ import annotations

from dataclasses import dataclass

import dask.array as da
import numpy as np
import zarr

from paintscan_dask.io.blockstore import PROGRESS_GROUP
from paintscan_dask.chunking import halo_blocks
from paintscan_dask.errors import ArchiveError
from paintscan_dask.kernels.resampling import DEFAULT_KERNEL
from paintscan_dask.model.instrument import response_matrix
from paintscan_dask.stages.warp import DEFAULT_DTYPE, aligned_cube


@dataclass(frozen=True)
class Observations:
    aligned: da.Array  # (direction, lamp, channel, y, x) white-normalised, NaN where uncovered
    valid: da.Array  # (direction, lamp, y, x) bool
    light: np.ndarray  # (direction, lamp, 3) unit light vectors, painting frame
    incidence_deg: np.ndarray  # (lamp,)
    H: np.ndarray  # (bands, 61)
    pitch_mm: float


def is_stored(group: zarr.Group, name: str) -> bool:
    """Whether ``name`` is in the archive with every block's completion marker set."""
    markers = f"{PROGRESS_GROUP}/{name}"
    return name in group and markers in group and bool(np.all(group[markers][...]))


def stored(group: zarr.Group, name: str) -> da.Array:
    """A finished archive variable as a dask array chunked like its Zarr chunks."""
    if not is_stored(group, name):
        raise ArchiveError(f"{group.store}: {name} is missing or unfinished; run the stage that writes it first")
    return da.from_zarr(group[name])


def observations(archive, *, chunk: int | None = None, dtype: str = DEFAULT_DTYPE) -> Observations:
    """The inputs of the normals, reflectance and height stages.

    ``chunk`` is the painting-frame chunk of a lazily recomputed ``aligned``;
    by default that of ``valid``. It is interpolated with the kernel ``valid`` records, into ``dtype``
    (the warp's default, float16, as the stored cube).
    """

    group = zarr.open_group(str(archive), mode="r", use_consolidated=False)
    valid = stored(group, "valid")
    if is_stored(group, "aligned"):
        aligned = da.from_zarr(group["aligned"]).rechunk(valid.chunks[:2] + ((3,),) + valid.chunks[2:])
    else:
        aligned = aligned_cube(archive, chunk=chunk or valid.chunksize[-1],
                               kernel=group["valid"].attrs.get("interpolation", DEFAULT_KERNEL), dtype=dtype)
    if aligned.chunks[-2:] != valid.chunks[-2:]:
        valid = valid.rechunk(aligned.chunks[:2] + aligned.chunks[3:])
    return Observations(
        aligned=aligned,
        valid=valid,
        light=np.asarray(group["light"][...]),
        incidence_deg=np.asarray(group["lamp_incidence_deg"][...]),
        H=response_matrix(np.asarray(group["responses"][...])),
        pitch_mm=float(group.attrs["pixel_pitch_mm"]),
    )


def stored_with_halo(archive, name: str, depth: int) -> da.Array:
    """A finished variable whose blocks are its Zarr chunks (``chunking.halo_blocks``: none narrower
    than ``depth``) plus ``depth`` px of the neighbours.

    Like ``da.overlap.overlap(stored(...), depth on the last two axes, boundary="none")``, so
    ``da.overlap.trim_internal`` undoes it, but every block reads its own window straight from
    the store. Overlap instead slices neighbouring chunks in memory, and the scheduler then keeps
    rows of whole chunks alive until every neighbour has taken its slice (measured at 8k:
    select's peak RSS passed 2.8 GiB that way).
    """
    archive = str(archive)
    group = zarr.open_group(archive, mode="r", use_consolidated=False)
    array = stored(group, name)
    spatial = array.ndim - 2
    blocks = [halo_blocks(array.chunks[axis], depth=depth) for axis in (spatial, spatial + 1)]
    chunks = list(array.chunks[:spatial])
    for sizes in blocks:
        n = len(sizes)
        chunks.append(tuple(c + depth * ((i > 0) + (i < n - 1)) for i, c in enumerate(sizes)))
    edges = [np.cumsum((0,) + sizes) for sizes in blocks]

    def read(block_info=None):
        location = block_info[None]["chunk-location"]
        window = [slice(None)] * spatial
        for edge, index in zip(edges, location[spatial:]):
            window.append(slice(max(edge[index] - depth, 0), min(edge[index + 1] + depth, edge[-1])))
        return zarr.open_array(archive, path=name, mode="r")[tuple(window)]

    return da.map_blocks(read, chunks=tuple(chunks), dtype=array.dtype,
                         meta=np.empty((0,) * array.ndim, dtype=array.dtype),
                         name=f"{name}-halo{depth}-{da.core.tokenize(archive, name, depth)}")
