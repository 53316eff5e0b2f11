"""A PLY mesh (binary little endian) of a height field, streamed in three passes over row strips: count
the known vertices and quads (the header needs both counts first), write the vertices, write the faces.

Frame: x = the painting's x (mm, right), y = minus the painting's y (mm, up), z = height / 1000 (mm,
toward the viewer): right-handed, as mesh viewers expect. One vertex per pixel with a height, two
triangles per pixel quad whose four corners all have one, wound counter-clockwise seen from +z.

Memory: one strip of rows (a row of the archive's chunks) of height (and colour), and the vertex and face
records of ``FACE_ROWS`` rows at a time; per row of the grid, one count (O(rows)).
"""

from __future__ import annotations

import numpy as np

from paintscan_dask.errors import PaintscanError
from paintscan_dask.exports.blocks import strips

FACE_ROWS = 64
"""Rows of quads turned into face records at a time: 26 bytes a quad, 13 MiB for 64 rows of 8192 px."""
FACE_DTYPE = np.dtype([("count", "u1"), ("vertices", "<i4", (3,))])
MAX_VERTICES = 2 ** 31 - 1
"""Vertex indices are PLY ``int`` (32-bit signed), the type every reader takes."""


def _vertex_dtype(coloured: bool) -> np.dtype:
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    return np.dtype(fields + ([("red", "u1"), ("green", "u1"), ("blue", "u1")] if coloured else []))


def _header(vertices: int, faces: int, coloured: bool, comments) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0", *(f"comment {c}" for c in comments),
             f"element vertex {vertices}", "property float x", "property float y", "property float z"]
    if coloured:
        lines += ["property uchar red", "property uchar green", "property uchar blue"]
    lines += [f"element face {faces}", "property list uchar int vertex_indices", "end_header"]
    return ("\n".join(lines) + "\n").encode("ascii")


def _quads(upper: np.ndarray, lower: np.ndarray) -> np.ndarray:
    """Boolean (n, width - 1): the quads between rows ``upper`` and ``lower`` (n, width) whose four corners
    are known."""
    return upper[:, :-1] & upper[:, 1:] & lower[:, :-1] & lower[:, 1:]


def _known_rows(height):
    """``(first_row, known)`` strips of the height's finite mask."""
    for start, rows in strips(height):
        yield start, np.isfinite(rows)


def _count(height) -> tuple[np.ndarray, int]:
    """Known vertices per row, and the number of quads with four known corners."""
    per_row, quads, previous = [], 0, None
    for _, known in _known_rows(height):
        per_row.append(known.sum(axis=1))
        stacked = known if previous is None else np.vstack([previous, known])
        quads += int(_quads(stacked[:-1], stacked[1:]).sum())
        previous = known[-1:]
    return np.concatenate(per_row), quads


def _vertices(height, colour, x_mm, y_mm, dtype):
    """The vertex records of each strip, row by row, known pixels only."""
    colours = strips(colour) if colour is not None else None
    for start, rows in strips(height):
        known = np.isfinite(rows)
        r, c = np.nonzero(known)
        records = np.empty(r.size, dtype)
        records["x"], records["y"], records["z"] = x_mm[c], -y_mm[start + r], rows[known] / 1000.0
        if colours is not None:
            rgb = next(colours)[1][known]
            records["red"], records["green"], records["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
        yield records


def _faces(height, first_index: np.ndarray):
    """The face records (two triangles a quad) strip by strip; ``first_index[r]`` is the index of row r's
    first known vertex."""
    previous = None  # (row number, known mask) of the last row of the strip before
    for start, known in _known_rows(height):
        if previous is not None:
            known, start = np.vstack([previous[1], known]), previous[0]
        index = first_index[start:start + known.shape[0], None] + np.cumsum(known, axis=1) - 1
        for top in range(0, known.shape[0] - 1, FACE_ROWS):
            rows = slice(top, min(top + FACE_ROWS, known.shape[0] - 1) + 1)
            yield _quad_faces(known[rows], index[rows])
        previous = (start + known.shape[0] - 1, known[-1:])


def _quad_faces(known: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Face records of the quads between consecutive rows of ``known`` / ``index`` (n, width)."""
    r, c = np.nonzero(_quads(known[:-1], known[1:]))
    a, b = index[r, c], index[r, c + 1]          # top left, top right
    d, e = index[r + 1, c], index[r + 1, c + 1]  # bottom left, bottom right
    records = np.empty(2 * r.size, FACE_DTYPE)
    records["count"] = 3
    records["vertices"][0::2] = np.column_stack([a, d, e])
    records["vertices"][1::2] = np.column_stack([a, e, b])
    return records


def write_ply_mesh(path, height, x_mm, y_mm, *, colour=None, comments=()) -> tuple[int, int]:
    """Write the mesh of ``height`` (y, x) float32 um, NaN where unknown, at pixel centres ``x_mm``,
    ``y_mm``; ``colour`` (y, x, 3) uint8 gives per-vertex red, green, blue. Returns the counts of vertices
    and faces."""
    height = getattr(height, "data", height)
    colour = getattr(colour, "data", colour)
    if colour is not None:
        colour = colour.rechunk({0: height.chunks[0]})
    per_row, quads = _count(height)
    vertices = int(per_row.sum())
    if vertices > MAX_VERTICES:
        raise PaintscanError(f"mesh of {vertices} vertices: more than PLY int indices hold; give a --scale")
    first_index = np.concatenate([[0], np.cumsum(per_row)[:-1]])
    dtype = _vertex_dtype(colour is not None)
    with open(path, "wb") as file:
        file.write(_header(vertices, 2 * quads, colour is not None, comments))
        for records in _vertices(height, colour, np.asarray(x_mm, np.float64), np.asarray(y_mm, np.float64),
                                 dtype):
            file.write(records.tobytes())
        for records in _faces(height, first_index):
            file.write(records.tobytes())
    return vertices, 2 * quads
