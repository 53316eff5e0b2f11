"""Pieces of a lazy (y, x, ...) array computed one at a time, so that a writer never holds the whole
painting: tiles in row-major order, strips along the array's own row chunks, or its dask blocks in any
order. Each piece is one ``compute`` of the dask graph, which reads only the Zarr chunks under it."""

from __future__ import annotations

import math

import numpy as np

TILE_MAX = 512
"""The largest tile side (px). A tile follows the array's chunks (rounded up to the 16 px that TIFF
requires), so a tile of an archive with 512 px chunks is one chunk: each chunk is decoded once, and a
reflectance tile holds 512 x 512 x 61 float32 = 64 MiB."""


def tile_side(data) -> int:
    """Side (px) of square tiles for ``data`` (y, x, ...): its largest chunk along y or x, rounded up to a
    multiple of 16, at most ``TILE_MAX``."""
    largest = max(max(data.chunks[0]), max(data.chunks[1]))
    return min(TILE_MAX, 16 * math.ceil(largest / 16))


def tiles(data, side: int):
    """The ``side`` x ``side`` px tiles of ``data`` (y, x, ...) as numpy arrays, row by row of tiles, each
    computed on its own (those at the far edges are smaller)."""
    rows, cols = data.shape[:2]
    for r0 in range(0, rows, side):
        for c0 in range(0, cols, side):
            yield np.asarray(data[r0:r0 + side, c0:c0 + side].compute())


def strips(data):
    """``(first_row, rows)`` for each row of chunks of ``data`` (y, x, ...), top to bottom, each computed on
    its own: every chunk is computed once, and a strip holds one row of chunks."""
    start = 0
    for height in data.chunks[0]:
        yield start, np.asarray(data[start:start + height].compute())
        start += height


def blocks(data):
    """``((first_row, first_col), block)`` for every dask block of ``data`` (y, x, ...), each computed on
    its own, for writers that can place a block anywhere in their file."""
    row_starts = np.cumsum((0,) + data.chunks[0][:-1])
    col_starts = np.cumsum((0,) + data.chunks[1][:-1])
    for i, r0 in enumerate(row_starts):
        for j, c0 in enumerate(col_starts):
            yield (int(r0), int(c0)), np.asarray(data.blocks[i, j].compute())
