"""Stage ``ingest``: the TIFF scans of a scan set into the archive's ``raw`` and ``white_raw``.

Each task reads one window of at most ``chunk`` rows and ``TASK_COLUMNS``
columns of one scan (``tiffio.read_window``) and writes the whole chunks it
covers, so peak memory is a few windows whatever the size of the scans.
"""

from __future__ import annotations

import dask.array as da
import numpy as np
import xarray as xr

from . import archive as archive_io
from .blockstore import store_blocks
from .conventions import CHANNELS, WAVELENGTHS, pixel_centres_mm
from .scanset import ScanSet
from .tiffio import read_window

RAW_CHUNK = 1024
"""Rows and columns of one chunk of ``raw`` (see docs/performance.md for the choice)."""

TASK_CHUNKS = 4
"""Chunks along a row that one ingest task reads and writes (a window of 1024 x 4096 px is 24 MiB)."""


def _split(length: int, step: int) -> tuple[int, ...]:
    return tuple(min(step, length - start) for start in range(0, length, step))


def scan_cube(infos, leading_shape, chunk: int) -> da.Array:
    """A lazy uint16 cube ``(*leading_shape, 3, rows, cols)`` of the scans ``infos``.

    ``infos`` is a nested list (of shape ``leading_shape``) of ``ScanInfo``;
    each dask block is a window of ``chunk`` rows and ``TASK_CHUNKS * chunk``
    columns of one scan: whole Zarr chunks of ``chunk`` x ``chunk``.
    """
    infos = np.asarray(infos, dtype=object).reshape(leading_shape)
    rows, cols = infos.flat[0].shape
    chunks = tuple((1,) * n for n in leading_shape) + ((3,), _split(rows, chunk), _split(cols, TASK_CHUNKS * chunk))

    def read_block(block_info=None):
        location = block_info[None]["array-location"]
        index = tuple(start for start, _ in location[: len(leading_shape)])
        window = read_window(infos[index], location[-2], location[-1])
        return window.reshape((1,) * len(leading_shape) + window.shape)

    return da.map_blocks(read_block, dtype=np.uint16, chunks=chunks,
                         meta=np.empty((0,) * (len(leading_shape) + 3), dtype=np.uint16),
                         name=f"read-scans-{da.core.tokenize([str(i.path) for i in infos.flat], chunk)}")


def _scan_infos(scanset: ScanSet):
    return [[scanset.scans[(d, lamp)] for lamp in scanset.lamp_names] for d in scanset.directions_deg]


def _white_infos(scanset: ScanSet):
    directions = scanset.directions_deg if scanset.white_per_direction else [None]
    infos = [[scanset.whites[(d, lamp)] for lamp in scanset.lamp_names] for d in directions]
    return infos if scanset.white_per_direction else infos[0]


def _strings(values) -> np.ndarray:
    """Object arrays of str: xarray stores them as Zarr v3 variable-length UTF-8."""
    return np.array(list(values), dtype=object)


def coordinates(scanset: ScanSet) -> dict:
    """The archive's coordinates (REFERENCE section 5)."""
    rows, cols = scanset.shape
    pitch = scanset.pixel_pitch_mm
    return {
        "direction": ("direction", np.asarray(scanset.directions_deg),
                      {"units": "degree", "long_name": "nominal rotation of the painting on the bed"}),
        "lamp": ("lamp", _strings(scanset.lamp_names), {"long_name": "scanner lamp"}),
        "lamp_azimuth_deg": ("lamp", np.array([l.azimuth_deg for l in scanset.lamps]),
                             {"units": "degree", "long_name": "lamp azimuth in the scanner frame"}),
        "lamp_incidence_deg": ("lamp", np.array([l.incidence_deg for l in scanset.lamps]),
                               {"units": "degree", "long_name": "lamp incidence angle"}),
        "channel": ("channel", _strings(CHANNELS), {"long_name": "sensor channel"}),
        "band": ("band", _strings(scanset.bands), {"long_name": "scanner band, lamp-major"}),
        "wavelength": ("wavelength", WAVELENGTHS, {"units": "nm", "long_name": "wavelength"}),
        "row": ("row", np.arange(rows), {"units": "1", "long_name": "scan pixel row (scanner frame)"}),
        "col": ("col", np.arange(cols), {"units": "1", "long_name": "scan pixel column (scanner frame)"}),
        "y": ("y", pixel_centres_mm(rows, pitch), {"units": "mm", "long_name": "y, painting frame (down)"}),
        "x": ("x", pixel_centres_mm(cols, pitch), {"units": "mm", "long_name": "x, painting frame (right)"}),
    }


def calibration_variables(scanset: ScanSet) -> xr.Dataset:
    """The scan set's small tables, stored so that the archive stands on its own."""
    variables = {
        "responses": (("band", "wavelength"), scanset.responses,
                      {"units": "1", "long_name": "band spectral responses H_i(lambda) as given"}),
        "white_reflectance": (("wavelength",), scanset.white_reflectance,
                              {"units": "1", "long_name": "reflectance factor of the white paper"}),
    }
    if scanset.laser is not None:
        variables["laser_x"] = (("laser_point",), scanset.laser[:, 0], {"units": "mm", "long_name": "laser point x"})
        variables["laser_y"] = (("laser_point",), scanset.laser[:, 1], {"units": "mm", "long_name": "laser point y"})
        variables["laser_height"] = (("laser_point",), scanset.laser[:, 2],
                                     {"units": "um", "long_name": "measured height at laser point"})
    if scanset.spectro is not None:
        xy = scanset.spectro_xy_mm
        variables["spectro_x"] = (("spectro_point",), xy[:, 0], {"units": "mm", "long_name": "spectro point x"})
        variables["spectro_y"] = (("spectro_point",), xy[:, 1], {"units": "mm", "long_name": "spectro point y"})
        variables["spectro_reflectance"] = (("spectro_point", "wavelength"), scanset.spectro,
                                            {"units": "1", "long_name": "measured reflectance factor",
                                             "spot_radius_mm": scanset.spectro_radius_mm})
    if scanset.prior is not None:
        variables["prior_reflectance"] = (("prior_sample", "wavelength"), scanset.prior,
                                          {"units": "1", "long_name": "reflectance prior of the scan set"})
    coords = coordinates(scanset)
    return xr.Dataset(variables, coords={k: coords[k] for k in ("band", "wavelength")})


def ingest(scanset: ScanSet, archive, *, chunk: int = RAW_CHUNK, progress=None) -> None:
    """Write ``raw`` and ``white_raw`` (and the calibration tables) into ``archive``.

    Resumable: blocks written by an interrupted earlier call are not read again.
    """
    raw = scan_cube(_scan_infos(scanset), (len(scanset.directions_deg), len(scanset.lamps)), chunk)
    white_dims = ("lamp", "channel", "row", "col")
    white_leading = (len(scanset.lamps),)
    if scanset.white_per_direction:
        white_dims = ("direction",) + white_dims
        white_leading = (len(scanset.directions_deg),) + white_leading
    white = scan_cube(_white_infos(scanset), white_leading, chunk)

    attrs = {"units": "DN", "long_name": "scanner counts as ingested, scanner frame"}
    template = xr.Dataset(
        {
            "raw": (("direction", "lamp", "channel", "row", "col"), raw, attrs),
            "white_raw": (white_dims, white, {**attrs, "long_name": "white-paper scanner counts, scanner frame"}),
        },
        coords=coordinates(scanset),
    )
    spatial = (chunk, chunk)
    archive_io.declare(archive, template, {
        "raw": (1, 1, 3) + spatial,
        "white_raw": (1,) * len(white_leading) + (3,) + spatial,
    })
    archive_io.write_variables(archive, calibration_variables(scanset))
    store_blocks(raw, archive, "raw", progress=progress)
    store_blocks(white, archive, "white_raw", progress=progress)
