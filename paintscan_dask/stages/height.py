"""Stage ``height``: see ``run``."""

from __future__ import annotations

import numpy as np
from paintscan_dask.chunking import stored_chunks
from paintscan_dask.height import DEFAULT_MAX_SLOPE_DEG, DEFAULT_OVERLAP, DEFAULT_ROBUST_ITERATIONS, DEFAULT_WEIGHT_FLOOR, LASER_FUSIONS, height_dask
from paintscan_dask.parameters import Choice
from paintscan_dask.parameters import Integer
from paintscan_dask.parameters import Number


PARAMETERS = {"overlap": Integer(minimum=0, maximum=4096, even=True), "laser_fusion": Choice(*LASER_FUSIONS),
              "cutoff_factor": Number(above=0), "smoothing": Number(minimum=0),
              "max_slope_deg": Number(above=0, below=90), "robust_iterations": Integer(minimum=0, maximum=20),
              "weight_floor": Number(above=0, maximum=1), "relief_gain": Number(above=0, optional=True)}
PARAMETER_RULES = ((lambda p: p["relief_gain"] in (None, 1.0) or p["laser_fusion"] == "residual",
                    "relief_gain applies to laser_fusion 'residual' only; drop it or use that fusion"),)


def run(scanset, archive, *, progress=None, overlap: int = DEFAULT_OVERLAP,
                 laser_fusion: str = "residual", cutoff_factor: float = 2.0, smoothing: float = 0.0,
                 max_slope_deg: float = DEFAULT_MAX_SLOPE_DEG, robust_iterations: int = DEFAULT_ROBUST_ITERATIONS,
                 weight_floor: float = DEFAULT_WEIGHT_FLOOR, relief_gain: float | None = None) -> None:
    """Stage ``height``: ``height`` (y, x) um, integrated from ``normal`` and fused with the laser points."""
    import xarray as xr
    import zarr

    from paintscan_dask.io import archive as archive_io
    from paintscan_dask.io.blockstore import store_blocks
    from paintscan_dask.stages.observations import stored

    group = zarr.open_group(str(archive), mode="r", use_consolidated=False)
    normal = stored(group, "normal")
    laser = None
    if "laser_height" in group:
        laser = np.column_stack([group[k][...] for k in ("laser_x", "laser_y", "laser_height")])
    height, info = height_dask(normal, pitch_mm=float(group.attrs["pixel_pitch_mm"]), laser=laser,
                               overlap=overlap, laser_fusion=laser_fusion, cutoff_factor=cutoff_factor,
                               smoothing=smoothing, max_slope_deg=max_slope_deg, robust_iterations=robust_iterations,
                               weight_floor=weight_floor, relief_gain=relief_gain, return_info=True)
    attrs = {"units": "um", "long_name": "surface height toward the sensor",
             **{k: v for k, v in info.items() if isinstance(v, (int, float, str))}}
    template = xr.Dataset({"height": (("y", "x"), height, attrs)})
    archive_io.declare(archive, template, {"height": stored_chunks(height.chunks)})
    store_blocks(height, archive, "height", progress=progress)
