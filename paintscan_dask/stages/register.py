"""Stage ``register``: see ``run``."""

from __future__ import annotations

import xarray as xr
from paintscan_dask.io import archive as archive_io
from paintscan_dask.model.instrument import light_vectors
from paintscan_dask.parameters import Choice
from paintscan_dask.parameters import Integer
from paintscan_dask.parameters import Number
from paintscan_dask.register import MODELS, SMALLEST_TILE_PX, register_archive


PARAMETERS = {
    "sift_size": Integer(minimum=64), "tile_px": Integer(minimum=SMALLEST_TILE_PX, optional=True),
    "max_tiles_per_side": Integer(minimum=2), "model": Choice(*MODELS), "ratio": Number(above=0, below=1),
    "dark": Number(minimum=0, below=1), "passes": Integer(minimum=1, maximum=10),
}


def run(scanset, archive, *, progress=None, sift_size: int = 1024, tile_px: int | None = None,
             max_tiles_per_side: int = 16, model: str = "affine", ratio: float = 0.75, dark: float = 0.02,
             passes: int = 2) -> None:
    """Stage ``register``: write ``affine``, ``rotation_deg``, ``light`` and ``registration_residual_px``.

    Parameters are those of ``register_archive``. The light vectors use the registered rotation.
    """
    reference_index = list(scanset.directions_deg).index(scanset.reference_direction)
    result = register_archive(archive, reference_index=reference_index, sift_size=sift_size, tile_px=tile_px,
                              max_tiles_per_side=max_tiles_per_side, model=model, ratio=ratio, dark=dark,
                              passes=passes)
    light = light_vectors(scanset.lamps, result["rotation_deg"])
    ds = xr.Dataset(
        {
            "affine": (("direction", "affine_row", "affine_col"), result["affine"],
                       {"units": "px", "long_name": "registered map reference pixel (c, r, 1) -> scan pixel (c, r)"}),
            "rotation_deg": (("direction",), result["rotation_deg"],
                             {"units": "degree", "long_name": "registered rotation of the painting in each scan"}),
            "light": (("direction", "lamp", "component"), light,
                      {"units": "1", "long_name": "unit light vector in the painting frame (registered rotation)"}),
            "registration_residual_px": (("direction",), result["residual_px"],
                                         {"units": "px", "long_name": "RMS residual of tile alignments about the affine"}),
            "registration_tiles": (("direction",), result["tiles"],
                                   {"units": "1", "long_name": "tiles kept in the affine fit"}),
        },
    )
    archive_io.write_variables(archive, ds)
