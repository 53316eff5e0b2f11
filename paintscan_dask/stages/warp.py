"""Stage ``warp``: white-normalised values resampled into the painting frame, one output chunk at a time.

Each painting-frame chunk runs ``paintscan_dask.kernels.resampling.warp_block`` for every direction,
reading only the windows of ``raw`` and ``white_raw`` its corners map to.

Output ``aligned`` (direction, lamp, channel, y, x) holds NaN where a direction does not cover a
pixel; ``saturated`` (direction, lamp, y, x) flags pixels whose bilinear footprint touches a scan
pixel with a channel at full scale.
"""

from __future__ import annotations

from pathlib import Path

import dask.array as da
import numpy as np
import xarray as xr
import zarr

from paintscan_dask.chunking import regular, stored_chunks
from paintscan_dask.io import archive as archive_io
from paintscan_dask.io.blockstore import store_parts
from paintscan_dask.kernels.resampling import DEFAULT_KERNEL, KERNELS, warp_block
from paintscan_dask.model.instrument import response_matrix, white_signal
from paintscan_dask.parameters import Choice, Integer, check_choice

DTYPES = ("float32", "float16")
DEFAULT_DTYPE = "float16"
"""Dtype of ``aligned``. float16 keeps 11 significant bits (relative rounding <= 2.4e-4, against ~1 % of
noise in one observation): on a 2048 px painting every Table 1 figure agrees with float32 to the 4th
digit, and ``aligned`` takes 222 instead of 511 MB at the same speed (docs/performance.md). The stages
that read it compute in float32 or float64."""
DEFAULT_CHUNK = 512

ALIGNED_DIMS = ("direction", "lamp", "channel", "y", "x")
SATURATED_DIMS = ("direction", "lamp", "y", "x")
SATURATED_ATTRS = {"units": "1", "long_name": "the warp touched a scan pixel at full scale"}


def aligned_attrs(kernel: str) -> dict:
    return {"units": "1", "long_name": "white-normalised values (units of H s), painting frame; NaN where uncovered",
            "interpolation": kernel}


PARAMETERS = {"kernel": Choice(*KERNELS), "chunk": Integer(minimum=1, maximum=16384), "dtype": Choice(*DTYPES)}


def _archive_inputs(archive):
    archive = str(Path(archive))
    group = zarr.open_group(archive, mode="r", use_consolidated=False)
    if "affine" not in group:
        raise ValueError(f"{archive}: no affine; run the register stage first")
    H = response_matrix(np.asarray(group["responses"][...]))
    signal = white_signal(H, np.asarray(group["white_reflectance"][...]))
    n_dir, n_lamp, _, rows, cols = group["raw"].shape
    return archive, np.asarray(group["affine"][...]), signal.reshape(n_lamp, 3), (n_dir, n_lamp, rows, cols)


def warped_window(archive, affines, signal, scan_shape, rows: slice, cols: slice, kernel=DEFAULT_KERNEL):
    """``aligned`` (D, L, 3, h, w) float32 and ``saturated`` (D, L, h, w) of one painting-frame window.

    Reads only the windows of ``raw`` and ``white_raw`` the window's corners map to; the inputs are
    those of ``_archive_inputs``. Each output pixel depends on its own coordinates only, so any
    window gives the same values at the same pixels.
    """
    raw = zarr.open_array(archive, path="raw", mode="r")
    white = zarr.open_array(archive, path="white_raw", mode="r")
    per_direction = white.ndim == 5
    rhos, sats = [], []
    for j, affine in enumerate(affines):
        def read_raw(r0, r1, c0, c1, j=j):
            return raw[j, :, :, r0:r1, c0:c1]

        def read_white(r0, r1, c0, c1, j=j):
            return white[j, :, :, r0:r1, c0:c1] if per_direction else white[:, :, r0:r1, c0:c1]

        rho, sat = warp_block(read_raw, read_white, signal, affine, rows, cols, scan_shape, kernel=kernel)
        rhos.append(rho)
        sats.append(sat)
    return np.stack(rhos), np.stack(sats)


def _block_function(archive, affines, signal, scan_shape, kernel, dtype, what):
    def block(block_info=None):
        (y0, y1), (x0, x1) = block_info[None]["array-location"][-2:]
        rho, sat = warped_window(archive, affines, signal, scan_shape, slice(y0, y1), slice(x0, x1), kernel)
        if what == "aligned":
            return rho.astype(dtype)
        if what == "saturated":
            return sat
        # "warped": both in one cube, saturation (exactly 0 or 1) as channel 3, cast as it is copied in
        both = np.empty(rho.shape[:2] + (4,) + rho.shape[3:], dtype)
        both[:, :, :3], both[:, :, 3] = rho, sat
        return both
    return block


def _cube(archive, what, kernel, chunk, dtype):
    archive, affines, signal, (n_dir, n_lamp, rows, cols) = _archive_inputs(archive)
    check_choice("kernel", kernel, KERNELS)
    check_choice("dtype", dtype, DTYPES)
    spatial = (regular(rows, chunk), regular(cols, chunk))
    lead = {"aligned": ((n_dir,), (n_lamp,), (3,)), "saturated": ((n_dir,), (n_lamp,)),
            "warped": ((n_dir,), (n_lamp,), (4,))}[what]
    out_dtype = np.dtype(bool) if what == "saturated" else np.dtype(dtype)
    name = f"{what}-{da.core.tokenize(archive, affines, signal, kernel, chunk, dtype)}"
    return da.map_blocks(_block_function(archive, affines, signal, (rows, cols), kernel, dtype, what),
                         chunks=lead + spatial, dtype=out_dtype, name=name,
                         meta=np.empty((0,) * (len(lead) + 2), dtype=out_dtype))


def aligned_cube(archive, *, kernel=DEFAULT_KERNEL, chunk=DEFAULT_CHUNK, dtype=DEFAULT_DTYPE) -> da.Array:
    """The lazy ``aligned`` cube (direction, lamp, channel, y, x) of an archive with ``affine``.

    Parameters
    ----------
    archive : path
        Holds ``raw``, ``white_raw``, ``responses``, ``white_reflectance`` and ``affine``.
    kernel : {"linear", "cubic", "quintic"}
        Interpolation kernel (``KERNELS``; ``DEFAULT_KERNEL``).
    chunk : int
        Side (px) of a painting-frame chunk; each chunk holds every direction, lamp and channel.
    dtype : {"float16", "float32"}
        ``DEFAULT_DTYPE``: float16.

    Returns
    -------
    dask.array.Array
        White-normalised values in the units of ``H s``, NaN where uncovered.
    """
    return _cube(archive, "aligned", kernel, chunk, dtype)


def saturated_cube(archive, *, kernel=DEFAULT_KERNEL, chunk=DEFAULT_CHUNK) -> da.Array:
    """The lazy bool cube (direction, lamp, y, x): the warp of that pixel touched a saturated scan pixel."""
    return _cube(archive, "saturated", kernel, chunk, "float32")


def run(scanset, archive, *, progress=None, kernel: str = DEFAULT_KERNEL, chunk: int = DEFAULT_CHUNK,
        dtype: str = DEFAULT_DTYPE) -> None:
    """Stage ``warp``: store ``aligned`` and ``saturated`` (painting frame), block by block, resumably.

    Each block is resampled once: a cube of both (``saturated`` as a fourth channel of
    ``aligned``'s dtype) feeds the two variables through ``store_parts``.
    """
    check_choice("kernel", kernel, KERNELS)
    aligned = aligned_cube(archive, kernel=kernel, chunk=chunk, dtype=dtype)
    saturated = saturated_cube(archive, kernel=kernel, chunk=chunk)
    template = xr.Dataset({"aligned": (ALIGNED_DIMS, aligned, aligned_attrs(kernel)),
                           "saturated": (SATURATED_DIMS, saturated, SATURATED_ATTRS)})
    archive_io.declare(archive, template, {"aligned": stored_chunks(aligned.chunks),
                                           "saturated": stored_chunks(saturated.chunks)})
    both = _cube(archive, "warped", kernel, chunk, dtype)
    store_parts(both, archive, {"aligned": (slice(None), slice(None), slice(0, 3)),
                                "saturated": (slice(None), slice(None), 3)}, progress=progress)
