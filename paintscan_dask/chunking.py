"""How arrays are cut into blocks: the one place that handles ragged edges.

A stored variable is cut into regular Zarr chunks, one size per axis; where a side is not a
multiple of that size the last chunk is shorter, down to 1 px. Kernels that read a halo of
their neighbours (``map_overlap``: height, selection, evaluation) need every block at least
as wide as the halo, and a block that is written back must cover whole Zarr chunks (the rule
of ``blockstore``). ``halo_blocks`` merges a block narrower than the halo into the one before
it, which keeps both rules: the merged block still covers whole chunks, ragged one included.

Examples
--------
>>> regular(1112, 512)
(512, 512, 88)
>>> merge_small_blocks((512, 512, 88), 128)
(512, 600)
>>> halo_blocks((512, 1), depth=3)
(513,)
"""

from __future__ import annotations

import math


def regular(length: int, chunk: int) -> tuple[int, ...]:
    """Block sizes of ``length`` px cut every ``chunk`` px: the last one holds what is left."""
    if chunk < 1:
        raise ValueError(f"chunk {chunk} must be at least 1 px")
    return tuple(min(chunk, length - start) for start in range(0, length, chunk)) or (0,)


def merge_small_blocks(sizes, minimum: int) -> tuple[int, ...]:
    """``sizes`` with every run of blocks narrower than ``minimum`` merged until it is not.

    Blocks are only ever joined whole, left to right; a narrow remainder at the end joins the
    block before it. An axis shorter than ``minimum`` becomes one block.
    """
    out, pending = [], 0
    for size in sizes:
        pending += int(size)
        if pending >= minimum:
            out.append(pending)
            pending = 0
    if pending:
        if out:
            out[-1] += pending
        else:
            out.append(pending)
    return tuple(out)


def halo_blocks(sizes, *, depth: int, multiple: int = 1) -> tuple[int, ...]:
    """Block sizes along one axis for a kernel that reads ``depth`` px of each neighbour.

    Every block is at least ``depth`` px wide (or the axis is one block) and, but for the last,
    a multiple of ``multiple`` px (the cell of a coarse grid). Blocks that already are stay as
    they are, narrow ones merged (``merge_small_blocks``); otherwise the axis is cut afresh into
    blocks of the largest one, rounded up to that multiple.
    """
    sizes = tuple(int(s) for s in sizes)
    if len(sizes) > 1 and any(s % multiple for s in sizes[:-1]):
        sizes = regular(sum(sizes), multiple * math.ceil(max(sizes) / multiple))
    return merge_small_blocks(sizes, max(int(depth), 1))


def with_halo_blocks(array, depth: dict, *, multiple: int = 1):
    """A dask array rechunked so that ``halo_blocks`` holds along every axis of ``depth`` ({axis: px})."""
    chunks = {axis: halo_blocks(array.chunks[axis], depth=d, multiple=multiple) for axis, d in depth.items()}
    if all(chunks[axis] == array.chunks[axis] for axis in chunks):
        return array
    return array.rechunk(chunks)


def axis_depths(chunks, depth: int) -> dict:
    """``{axis: depth}`` for the axes of ``chunks`` cut into several blocks, 0 for a single block
    (no neighbour to read, and a halo wider than the axis itself is refused by dask)."""
    return {axis: (int(depth) if len(sizes) > 1 else 0) for axis, sizes in enumerate(chunks)}


def stored_chunks(chunks) -> tuple[int, ...]:
    """The Zarr chunk shape a variable blocked by ``chunks`` is declared with: the first block's.

    Blocks from ``halo_blocks`` of a regular grid then cover whole chunks of it (the merged last
    block covers its chunk and the ragged one after).
    """
    return tuple(max(int(sizes[0]), 1) for sizes in chunks)
