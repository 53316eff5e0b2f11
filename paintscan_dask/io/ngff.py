"""OME-Zarr (NGFF 0.5) multiscale images inside an archive: their levels, metadata and declaration.

An image is a Zarr v3 group whose ``ome`` attribute holds the ``multiscales`` metadata (axes, and
per level a ``scale`` and a ``translation``) and whose arrays ``0``, ``1``, ... are the levels,
finest first, each half the size of the one before (rounded up) until the image fits in one chunk.

Level k is the area mean of 2 x 2 px blocks of level k - 1, so its pixel i averages level-0 pixels
``2^k i .. 2^k (i + 1) - 1``: with level-0 pixel centres at ``origin + i pitch``, level k's centres
are at ``origin + pitch (2^k - 1) / 2 + i pitch 2^k``, which is its ``translation`` and ``scale``
(mm). The last pixel of a level built from an odd side averages one pixel, not two, and lies a
quarter of its own pixel before where the metadata puts it (NGFF has one regular grid per level).

References
----------
OME-NGFF 0.5 specification, https://ngff.openmicroscopy.org/0.5/ (Moore et al. 2023,
doi:10.1007/s00418-023-02209-1).
"""

from __future__ import annotations

import numpy as np
import zarr

from paintscan_dask.chunking import regular
from paintscan_dask.io.archive import jsonable
from paintscan_dask.io.blockstore import compressors, reset_progress

NGFF_VERSION = "0.5"
UNIT = "millimeter"
DOWNSCALING = "area_mean"
"""The multiscale ``type``: each level the NaN-aware 2 x 2 px area mean of the level before."""


def level_shapes(shape: tuple[int, int], chunk: int) -> list[tuple[int, int]]:
    """(y, x) shapes of the levels: halved (rounded up) until both sides fit in ``chunk`` px."""
    shapes = [tuple(int(s) for s in shape)]
    while max(shapes[-1]) > chunk:
        shapes.append(tuple(-(-s // 2) for s in shapes[-1]))
    return shapes


def level_transforms(level: int, *, pitch_mm: float, origin_mm: tuple[float, float], channels: int | None):
    """The ``coordinateTransformations`` of ``level``: scale then translation, (c,) y, x, in mm.

    Examples
    --------
    >>> level_transforms(1, pitch_mm=0.5, origin_mm=(0.0, 0.0), channels=None)
    [{'type': 'scale', 'scale': [1.0, 1.0]}, {'type': 'translation', 'translation': [0.25, 0.25]}]
    """
    factor = 2 ** level
    scale = [pitch_mm * factor] * 2
    translation = [o + pitch_mm * (factor - 1) / 2 for o in origin_mm]
    if channels is not None:
        scale, translation = [1.0] + scale, [0.0] + translation
    return [{"type": "scale", "scale": scale}, {"type": "translation", "translation": translation}]


def axes(channels: int | None) -> list[dict]:
    space = [{"name": name, "type": "space", "unit": UNIT} for name in ("y", "x")]
    return ([{"name": "c", "type": "channel"}] if channels is not None else []) + space


def multiscales_attrs(name: str, shapes, *, pitch_mm: float, origin_mm, channels: int | None,
                      metadata: dict, omero: dict | None = None) -> dict:
    """The ``ome`` attribute of an image group of ``len(shapes)`` levels."""
    datasets = [{"path": str(k), "coordinateTransformations": level_transforms(
        k, pitch_mm=pitch_mm, origin_mm=origin_mm, channels=channels)} for k in range(len(shapes))]
    ome = {"version": NGFF_VERSION, "multiscales": [{
        "name": name, "axes": axes(channels), "datasets": datasets, "type": DOWNSCALING, "metadata": metadata}]}
    if omero is not None:
        ome["omero"] = omero
    return ome


def declare_levels(archive, path: str, shapes, *, dtype, chunk: int, channels: int | None) -> None:
    """Create (or keep) the group ``path`` of the archive and its level arrays.

    A level array that exists with the same shape, dtype and chunks keeps its data and progress
    markers (a resumed stage); any other is created afresh, its markers reset.
    """
    root = zarr.open_group(str(archive), mode="r+", use_consolidated=False)
    group = root.require_group(path)
    dtype = np.dtype(dtype)
    lead = (channels,) if channels is not None else ()
    names = ("c", "y", "x") if channels is not None else ("y", "x")
    for level, shape in enumerate(shapes):
        full_shape, chunks = lead + tuple(shape), lead + (chunk, chunk)
        if str(level) in group:
            old = group[str(level)]
            if old.shape == full_shape and old.dtype == dtype and old.chunks == chunks:
                continue
        reset_progress(archive, f"{path}/{level}")
        group.create_array(str(level), shape=full_shape, chunks=chunks, dtype=dtype,
                           fill_value=np.nan if dtype.kind == "f" else 0, dimension_names=names,
                           compressors=compressors(), overwrite=True)


def set_attributes(archive, path: str, attributes: dict) -> None:
    """Replace the attributes of group ``path`` (``ome`` and any others) in one write."""
    zarr.open_group(str(archive), path=path, mode="r+", use_consolidated=False).attrs.put(jsonable(attributes))


def level_chunks(shape, chunk: int, channels: int | None) -> tuple:
    """Dask chunks of a level of ``shape`` (y, x) stored in ``chunk`` px chunks."""
    lead = ((channels,),) if channels is not None else ()
    return lead + tuple(regular(s, chunk) for s in shape)
