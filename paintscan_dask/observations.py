"""The painting-frame observations of an archive, for the stages that come after selection.

``aligned`` is read from the archive when the warp stage stored it (every
block finished), and otherwise recomputed lazily from ``raw`` through the
registered affines, so a workflow may leave it unstored.
"""

from __future__ import annotations

from dataclasses import dataclass

import dask.array as da
import numpy as np
import zarr

from .blockstore import PROGRESS_GROUP
from .errors import ArchiveError
from .instrument import response_matrix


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


def observations(archive, *, chunk: int | None = None) -> Observations:
    """The inputs of the normals, reflectance and height stages.

    ``chunk`` is the painting-frame chunk of a lazily recomputed ``aligned``;
    by default that of ``valid``.
    """
    from .warp import aligned_cube

    group = zarr.open_group(str(archive), mode="r", use_consolidated=False)
    valid = stored(group, "valid")
    if is_stored(group, "aligned"):
        aligned = da.from_zarr(group["aligned"]).rechunk(valid.chunks[:2] + ((3,),) + valid.chunks[2:])
    else:
        aligned = aligned_cube(archive, chunk=chunk or valid.chunksize[-1])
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
