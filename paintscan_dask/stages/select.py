"""Stage ``select``: see ``run``."""

from __future__ import annotations

import inspect
import numpy as np
import xarray as xr
from paintscan_dask.chunking import stored_chunks
from paintscan_dask.io import archive as archive_io
from paintscan_dask.io.blockstore import store_blocks
from paintscan_dask.stages.observations import stored_with_halo
from paintscan_dask.parameters import Choice
from paintscan_dask.parameters import Integer
from paintscan_dask.parameters import Number
from paintscan_dask.select import DEFAULT_METHOD, METHODS, _inputs, central_block, check_method, estimate_noise, halo_px, valid_cube, valid_of_haloed
from paintscan_dask.warp import DEFAULT_KERNEL
from paintscan_dask.warp import KERNELS


PARAMETERS = {"method": Choice(*METHODS), "threshold": Number(above=0, optional=True),
              "dark": Number(minimum=0, maximum=1), "halo": Number(minimum=0, optional=True),
              "kernel": Choice(*KERNELS), "chunk": Integer(minimum=1, maximum=16384),
              "noise_sample_px": Integer(minimum=16)}


def run(scanset, archive, *, progress=None, method: str = DEFAULT_METHOD, threshold: float | None = None,
           dark: float = 0.25, halo: float | None = 1.0, kernel: str = DEFAULT_KERNEL, chunk: int = 512,
           noise_sample_px: int = 256) -> None:
    """Stage ``select``: store ``valid`` (direction, lamp, y, x).

    Reads the stored ``aligned`` if the warp stage finished (each block its own haloed
    window, ``stored_with_halo``), else computes it lazily (``kernel``, ``chunk``). For ``"lambertian"`` the noise sigma is measured once on the
    central ``noise_sample_px`` square (so every chunk uses the same threshold).
    """
    aligned, saturated, light, from_store = _inputs(archive, kernel, chunk)
    if method == "lambertian":
        a, s = (np.asarray(x) for x in (central_block(aligned, noise_sample_px), central_block(saturated, noise_sample_px)))
        params = {"noise": estimate_noise(a, light, s, dark=dark), "dark": dark, "halo": halo,
                  **({} if threshold is None else {"threshold": threshold})}
    else:
        params = {} if threshold is None else {"threshold": threshold}
    check_method(method, params)
    depth = halo_px(method, params)
    if from_store and aligned.chunks[3:] == saturated.chunks[2:]:
        valid = valid_of_haloed(stored_with_halo(archive, "aligned", depth), stored_with_halo(archive, "saturated", depth),
                                light, depth, method=method, **params)
    else:
        valid = valid_cube(aligned, light, saturated, method=method, **params)
    effective = {name: p.default for name, p in inspect.signature(METHODS[method]).parameters.items()
                 if p.kind is p.KEYWORD_ONLY} | params
    attrs = {"units": "1", "long_name": "observation kept by data selection", "method": method,
             **{k: v if isinstance(v, str) else float(v) for k, v in effective.items() if v is not None}}
    template = xr.Dataset({"valid": (("direction", "lamp", "y", "x"), valid, attrs)})
    archive_io.declare(archive, template, {"valid": stored_chunks(valid.chunks)})
    store_blocks(valid, archive, "valid", progress=progress)
