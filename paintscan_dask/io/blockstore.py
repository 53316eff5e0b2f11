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
from zarr.codecs import BloscCodec, Crc32cCodec

PROGRESS_GROUP = "paintscan_progress"
MAX_BLOCKS_PER_COMPUTE = 256


def compressors():
    """The codecs of every archive array: blosc-lz4 with bit shuffle, chosen by measurement
    (docs/performance.md), then a CRC-32C checksum of each chunk, so that ``verify`` finds a flipped byte."""
    return [BloscCodec(cname="lz4", clevel=5, shuffle="bitshuffle"), Crc32cCodec()]


def _marker_path(name: str) -> str:
    return f"{PROGRESS_GROUP}/{name}"


def reset_progress(archive, name: str) -> None:
    """Forget which blocks of ``name`` were written (before it is declared anew)."""
    root = zarr.open_group(str(archive), mode="r+", use_consolidated=False)
    group = root.require_group(PROGRESS_GROUP)
    if name in group:
        del group[name]


def block_edges(chunks) -> list[list[int]]:
    """Where the blocks of dask ``chunks`` start and end along each axis (px), as stored with the markers."""
    return [np.cumsum((0,) + tuple(int(s) for s in sizes)).tolist() for sizes in chunks]


def finished_blocks(archive, name: str, chunks) -> np.ndarray:
    """Which blocks of ``name``, blocked by dask ``chunks``, are written: bool, one entry per block.

    The markers record the blocks' edges (attribute ``edges``); markers of another blocking are
    started afresh.
    """
    root = zarr.open_group(str(archive), mode="r+", use_consolidated=False)
    group = root.require_group(PROGRESS_GROUP)
    numblocks = tuple(len(sizes) for sizes in chunks)
    edges = block_edges(chunks)
    if name in group and group[name].shape == numblocks and group[name].attrs.get("edges", edges) == edges:
        return np.asarray(group[name][...], dtype=bool)
    marker = group.create_array(name, shape=numblocks, chunks=(1,) * len(numblocks), dtype=bool, fill_value=False,
                                overwrite=True, attributes={"edges": edges}, compressors=compressors())
    return np.zeros(marker.shape, dtype=bool)


def check_alignment(chunks, target: zarr.Array) -> None:
    """Refuse dask chunks that do not cover whole Zarr chunks of ``target``."""
    for axis, (sizes, zchunk, length) in enumerate(zip(chunks, target.chunks, target.shape)):
        edges = np.cumsum((0,) + tuple(sizes))
        if edges[-1] != length or np.any((edges[1:-1] % zchunk) != 0):
            raise ValueError(f"dask chunks {sizes} along axis {axis} do not align with "
                             f"Zarr chunks of {zchunk} in an array of {length}")


def _writable(archive: str, path: str) -> zarr.Array:
    """An archive array opened for writing every chunk, fill-valued ones too: a chunk missing from
    the store then always means damage (``verify``), never "all fill value"."""
    return zarr.open_array(archive, path=path, mode="r+").with_config({"write_empty_chunks": True})


def _write_block(block, *, archive: str, parts: tuple, block_info=None):
    info = block_info[0]
    region = tuple(slice(a, b) for a, b in info["array-location"])
    for variable, index in parts:
        target = _writable(archive, variable)
        target[_part_region(region, index)] = np.asarray(block[index]).astype(target.dtype, copy=False)
    for variable, index in parts:  # only once every part is written
        done = _writable(archive, _marker_path(variable))
        done[_part_region(tuple(slice(i, i + 1) for i in info["chunk-location"]), index)] = True
    return np.ones((1,) * block.ndim, dtype=bool)


def _part_index(index) -> tuple:
    """``index`` as a tuple of ints and slices over the leading axes (a bare int or slice: axis 0)."""
    index = index if isinstance(index, tuple) else (index,)
    for item in index:
        if not isinstance(item, (int, np.integer, slice)) or isinstance(item, bool):
            raise TypeError(f"part index {index!r}: only ints and slices, one per leading axis")
    return tuple(int(item) if isinstance(item, (int, np.integer)) else item for item in index)


def _part_region(region: tuple, index: tuple) -> tuple:
    """The target region of part ``index`` of a block at ``region`` (slices of the source).

    An axis indexed by ``slice(None)`` (or not indexed) keeps the block's region; any other
    slice of an axis that lies whole in the block covers the part's whole axis; an int drops it.
    """
    out = []
    for axis, where in enumerate(region):
        item = index[axis] if axis < len(index) else slice(None)
        if item == slice(None):
            out.append(where)
        elif isinstance(item, slice):
            out.append(slice(None))
    return tuple(out)


def _part_layout(source: da.Array, index: tuple) -> tuple[tuple, tuple]:
    """Shape and chunks of part ``index`` of ``source``; refuses an index cutting through chunks."""
    if len(index) > source.ndim:
        raise IndexError(f"part index {index!r} has more entries than the source's {source.ndim} axes")
    shape, chunks = [], []
    for axis, (size, sizes) in enumerate(zip(source.shape, source.chunks)):
        item = index[axis] if axis < len(index) else slice(None)
        if item == slice(None):
            shape.append(size)
            chunks.append(sizes)
            continue
        if len(sizes) != 1:
            raise ValueError(f"part index {index!r} indexes axis {axis}, which spans {len(sizes)} chunks "
                             f"of the source; an indexed axis must lie whole in one chunk")
        if isinstance(item, slice):
            n = len(range(*item.indices(size)))
            shape.append(n)
            chunks.append((n,))
        elif not -size <= item < size:
            raise IndexError(f"part index {index!r}: {item} is out of range for axis {axis} of {size}")
    return tuple(shape), tuple(chunks)


def _compute_in_batches(todo: list, progress) -> int:
    """Compute delayed block writes ``MAX_BLOCKS_PER_COMPUTE`` at a time (a small graph each); how many."""
    for start in range(0, len(todo), MAX_BLOCKS_PER_COMPUTE):
        batch = todo[start:start + MAX_BLOCKS_PER_COMPUTE]
        if progress is None:
            dask.compute(*batch)
        else:
            with progress():
                dask.compute(*batch)
    return len(todo)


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
    """Like ``store_blocks``, writing parts of each computed block to several variables.

    ``parts`` maps a variable to an index applied to each block of ``source``: an int,
    a slice, or a tuple of them over the leading axes (missing trailing axes whole).
    ``slice(None)`` keeps an axis as it is chunked; any other slice or an int indexes
    it, and an indexed axis must lie whole in one chunk of ``source`` (an int drops
    the axis). Each part is cast to its variable's dtype. One computation of a block
    feeds every part, e.g. ``{"normal": slice(0, 3), "albedo": 3}`` or
    ``{"aligned": (slice(None), slice(None), slice(0, 3)), "saturated": (slice(None), slice(None), 3)}``.

    Each variable's progress markers have the shape of its own block grid; a block's
    markers of every variable are set only once all its parts are written, and a block
    is recomputed unless every variable marks it finished.
    """
    archive = str(Path(archive).resolve())  # workers of a cluster may start elsewhere
    parts = {variable: _part_index(index) for variable, index in parts.items()}
    layouts = {}
    for variable, index in parts.items():
        target = zarr.open_array(archive, path=variable, mode="r")
        shape, chunks = _part_layout(source, index)
        if shape != tuple(target.shape):
            raise ValueError(f"{variable}: source shape {shape} differs from the archive's {target.shape}")
        check_alignment(chunks, target)
        layouts[variable] = chunks
    done = np.ones(source.numblocks, dtype=bool)
    for variable in parts:
        # indexed axes hold one block: the part's grid is the source's without some axes of length 1
        done &= finished_blocks(archive, variable, layouts[variable]).reshape(source.numblocks)
    written = da.map_blocks(_write_block, source, archive=archive, parts=tuple(parts.items()), dtype=bool,
                            chunks=tuple((1,) * n for n in source.numblocks),
                            meta=np.empty((0,) * source.ndim, dtype=bool))
    tasks = written.to_delayed()
    todo = [tasks[index] for index in zip(*np.nonzero(~done))]
    return _compute_in_batches(todo, progress)


def _write_window(compute, archive: str, ys: slice, xs: slice, index: tuple, y_axes: dict) -> bool:
    outputs = compute(ys, xs)
    for variable, axis in y_axes.items():
        target = _writable(archive, variable)
        target[(slice(None),) * axis + (ys, xs)] = np.asarray(outputs[variable]).astype(target.dtype, copy=False)
    for variable, axis in y_axes.items():  # only once every variable is written
        done = _writable(archive, _marker_path(variable))
        done[(slice(None),) * axis + tuple(slice(i, i + 1) for i in index)] = True
    return True


def store_windows(compute, archive, y_axes: dict, spatial_chunks, *, progress=None) -> int:
    """Run ``compute(ys, xs)`` on every block of a (y, x) grid, writing what it returns; skips finished blocks.

    For a stage whose one task per block makes several variables of different dtypes and
    shapes. ``y_axes`` maps each variable to the index of its y axis (x follows it; every other
    axis is written whole); ``compute`` returns ``{variable: block}`` for each of them.
    ``spatial_chunks`` are the (y, x) block sizes, aligned with every variable's Zarr chunks. The
    markers have each variable's block grid (its other axes one block), as after ``store_parts``.

    Returns
    -------
    int
        How many blocks were computed.
    """
    archive = str(Path(archive).resolve())
    done = np.ones(tuple(len(c) for c in spatial_chunks), dtype=bool)
    for variable, axis in y_axes.items():
        target = zarr.open_array(archive, path=variable, mode="r")
        chunks = tuple((n,) for n in target.shape)
        chunks = chunks[:axis] + tuple(spatial_chunks) + chunks[axis + 2:]
        check_alignment(chunks, target)
        done &= finished_blocks(archive, variable, chunks).reshape(done.shape)
    edges = block_edges(spatial_chunks)
    shared = dask.delayed(compute, pure=True)  # one key for the function and what it holds (a prior, ...)
    todo = [dask.delayed(_write_window, pure=False)(shared, archive, slice(edges[0][i], edges[0][i + 1]),
                                                    slice(edges[1][j], edges[1][j + 1]), (i, j), dict(y_axes))
            for i, j in zip(*np.nonzero(~done))]
    return _compute_in_batches(todo, progress)
