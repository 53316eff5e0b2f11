"""Writing dask arrays into an archive block by block, recording each finished block.

A Zarr chunk that was never written reads back as the fill value, so data
alone cannot tell a finished block from a missing one. Every block written
here is followed by a marker in ``paintscan_progress/<variable>`` (one Zarr
key per block, each written atomically by the local store). A rerun reads
the markers and computes only the blocks still missing.

Each dask block must cover whole Zarr chunks (or end at the array's edge):
then no two tasks ever write one chunk, the trap behind the known silent-loss
bugs of concurrent partial-chunk writes.
"""

from __future__ import annotations

from pathlib import Path

import dask
import dask.array as da
import numpy as np
import zarr

PROGRESS_GROUP = "paintscan_progress"
MAX_BLOCKS_PER_COMPUTE = 256


def _marker_path(name: str) -> str:
    return f"{PROGRESS_GROUP}/{name}"


def reset_progress(archive, name: str) -> None:
    """Forget which blocks of ``name`` were written (before it is declared anew)."""
    root = zarr.open_group(str(archive), mode="r+", use_consolidated=False)
    group = root.require_group(PROGRESS_GROUP)
    if name in group:
        del group[name]


def finished_blocks(archive, name: str, numblocks) -> np.ndarray:
    """Boolean array of shape ``numblocks``: which blocks of ``name`` are written."""
    root = zarr.open_group(str(archive), mode="r+", use_consolidated=False)
    group = root.require_group(PROGRESS_GROUP)
    numblocks = tuple(int(n) for n in numblocks)
    if name in group and group[name].shape == numblocks:
        return np.asarray(group[name][...], dtype=bool)
    marker = group.create_array(name, shape=numblocks, chunks=(1,) * len(numblocks), dtype=bool,
                                fill_value=False, overwrite=True)
    return np.zeros(marker.shape, dtype=bool)


def check_alignment(chunks, target: zarr.Array) -> None:
    """Refuse dask chunks that do not cover whole Zarr chunks of ``target``."""
    for axis, (sizes, zchunk, length) in enumerate(zip(chunks, target.chunks, target.shape)):
        edges = np.cumsum((0,) + tuple(sizes))
        if edges[-1] != length or np.any((edges[1:-1] % zchunk) != 0):
            raise ValueError(f"dask chunks {sizes} along axis {axis} do not align with "
                             f"Zarr chunks of {zchunk} in an array of {length}")


def _write_block(block, *, archive: str, parts: tuple, block_info=None):
    info = block_info[0]
    region = tuple(slice(a, b) for a, b in info["array-location"])
    for variable, index in parts:
        zarr.open_array(archive, path=variable, mode="r+")[_part_region(region, index)] = block[index]
    for variable, _ in parts:  # only once every part is written
        done = zarr.open_array(archive, path=_marker_path(variable), mode="r+")
        done[tuple(slice(i, i + 1) for i in info["chunk-location"])] = True
    return np.ones((1,) * block.ndim, dtype=bool)


def _part_region(region: tuple, index) -> tuple:
    """The target region of part ``index`` along axis 0 of a block at ``region``."""
    if index == slice(None):
        return region
    if isinstance(index, int):
        return region[1:]
    return (slice(None),) + region[1:]  # axis 0 lies whole in the block


def _part_layout(source: da.Array, index) -> tuple[tuple, tuple]:
    """Shape and chunks of part ``index`` along axis 0 of ``source``."""
    if index == slice(None):
        return tuple(source.shape), source.chunks
    if isinstance(index, int):
        return tuple(source.shape[1:]), source.chunks[1:]
    n = len(range(*index.indices(source.shape[0])))
    return (n,) + tuple(source.shape[1:]), ((n,),) + source.chunks[1:]


def store_blocks(source: da.Array, archive, name: str, *, progress=None) -> int:
    """Compute ``source`` into the declared archive variable ``name``, skipping finished blocks.

    Parameters
    ----------
    source : dask.array.Array
        Same shape as the target; each block covers whole Zarr chunks.
    archive : path
        The archive's Zarr store.
    progress : callable, optional
        A context manager factory wrapped around each compute (a progress bar).

    Returns
    -------
    int
        How many blocks were computed (0 when all were finished already).
    """
    return store_parts(source, archive, {name: slice(None)}, progress=progress)


def store_parts(source: da.Array, archive, parts: dict, *, progress=None) -> int:
    """Like ``store_blocks``, writing parts of each block along axis 0 to several variables.

    ``parts`` maps a variable to an index along axis 0 of ``source``: ``slice(None)``
    (the whole block), a slice, or an int (that axis dropped). One computation
    of a block feeds every part, e.g. ``{"normal": slice(0, 3), "albedo": 3}``.
    """
    archive = str(Path(archive).resolve())  # workers of a cluster may start elsewhere
    if len(parts) > 1 and (source.numblocks[0] != 1 or slice(None) in parts.values()):
        raise ValueError("several parts need a source kept in one chunk along axis 0, each part a piece of it")
    for variable, index in parts.items():
        target = zarr.open_array(archive, path=variable, mode="r")
        shape, chunks = _part_layout(source, index)
        if shape != tuple(target.shape):
            raise ValueError(f"{variable}: source shape {shape} differs from the archive's {target.shape}")
        check_alignment(chunks, target)
    done = np.logical_and.reduce([finished_blocks(archive, variable, source.numblocks) for variable in parts])
    written = da.map_blocks(_write_block, source, archive=archive, parts=tuple(parts.items()), dtype=bool, chunks=tuple((1,) * n for n in source.numblocks),
                            meta=np.empty((0,) * source.ndim, dtype=bool))
    tasks = written.to_delayed()
    todo = [tasks[index] for index in zip(*np.nonzero(~done))]
    for start in range(0, len(todo), MAX_BLOCKS_PER_COMPUTE):
        batch = todo[start:start + MAX_BLOCKS_PER_COMPUTE]
        if progress is None:
            dask.compute(*batch)
        else:
            with progress():
                dask.compute(*batch)
    return len(todo)
