"""Stage ``warp``: see ``run``."""

from __future__ import annotations

import xarray as xr
from paintscan_dask.chunking import stored_chunks
from paintscan_dask.io import archive as archive_io
from paintscan_dask.io.blockstore import store_parts
from paintscan_dask.parameters import Choice
from paintscan_dask.parameters import Integer
from paintscan_dask.warp import DEFAULT_CHUNK, DEFAULT_DTYPE, DEFAULT_KERNEL, DTYPES, KERNELS, _cube, aligned_cube, check_kernel, saturated_cube


PARAMETERS = {"kernel": Choice(*KERNELS), "chunk": Integer(minimum=1, maximum=16384), "dtype": Choice(*DTYPES)}


def run(scanset, archive, *, progress=None, kernel: str = DEFAULT_KERNEL, chunk: int = DEFAULT_CHUNK,
         dtype: str = DEFAULT_DTYPE) -> None:
    """Stage ``warp``: store ``aligned`` and ``saturated`` (painting frame), block by block, resumably.

    Each block is resampled once: a cube of both (``saturated`` as a fourth channel of
    ``aligned``'s dtype) feeds the two variables through ``store_parts``.
    """
    check_kernel(kernel)
    aligned = aligned_cube(archive, kernel=kernel, chunk=chunk, dtype=dtype)
    saturated = saturated_cube(archive, kernel=kernel, chunk=chunk)
    template = xr.Dataset({
        "aligned": (("direction", "lamp", "channel", "y", "x"), aligned,
                    {"units": "1", "long_name": "white-normalised values (units of H s), painting frame; "
                                                "NaN where uncovered", "interpolation": kernel}),
        "saturated": (("direction", "lamp", "y", "x"), saturated,
                      {"units": "1", "long_name": "the warp touched a scan pixel at full scale"}),
    })
    archive_io.declare(archive, template, {"aligned": stored_chunks(aligned.chunks),
                                           "saturated": stored_chunks(saturated.chunks)})
    both = _cube(archive, "warped", kernel, chunk, dtype)
    store_parts(both, archive, {"aligned": (slice(None), slice(None), slice(0, 3)),
                                "saturated": (slice(None), slice(None), 3)}, progress=progress)
