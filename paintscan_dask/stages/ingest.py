"""Stage ``ingest``: the TIFF scans of a scan set into the archive's ``raw`` and ``white_raw``.

Each task reads one window of at most ``chunk`` rows and ``TASK_COLUMNS``
columns of one scan (``tiffio.read_window``) and writes the whole chunks it
covers, so peak memory is a few windows whatever the size of the scans.

With ``bin`` N > 1 (the quicklook workflow) every archive pixel is the area
average of the N x N px square of the scan centred on scan pixel (N r, N c)
(``bin_window``), read a window of about the same size at a time. The archive's
pixel pitch is then N times the scan set's (root attribute ``pixel_pitch_mm``,
with ``scan_pixel_pitch_mm`` and ``bin`` beside it), so that the convention
``x = c * pitch`` (docs/conventions.md) holds on the binned grid and every
point given in mm (laser heights, spectro points) falls where it does at full
resolution.
"""

from __future__ import annotations

import dask.array as da
import numpy as np
import xarray as xr

from paintscan_dask.io import archive as archive_io
from paintscan_dask.io.blockstore import store_blocks
from paintscan_dask.chunking import regular
from paintscan_dask.model.conventions import CHANNELS, FULL_SCALE, WAVELENGTHS, pixel_centres_mm
from paintscan_dask.errors import PaintscanError
from paintscan_dask.parameters import Integer
from paintscan_dask.io.scanset import ScanSet
from paintscan_dask.io.tiff import read_window

RAW_CHUNK = 512
"""Rows and columns of one chunk of ``raw``. The estimate stage decodes every chunk its rotated windows
touch: on a 2048 px painting, 512 px chunks against 1024 took its median time from 42.5 to 38.1 s and
the run's peak RSS from 1.64 to 1.44 GB, the same archive bit for bit (docs/performance.md)."""

TASK_CHUNKS = 4
"""Chunks along a row that one ingest task reads and writes (a window of 512 x 2048 px is 6 MiB)."""


SATURATED_SHARE = 0.25
"""A binned pixel reads ``FULL_SCALE`` (saturated, so dropped by data selection) when more than this share
of its area is at full scale; below it, it is the mean with the clipped pixels at full scale (a bright,
usually highlight, value that selection judges like any other). Measured on simulated paintings of
256 and 384 px binned by 2 and of 1024 px binned by 4: flagging any clipped pixel flagged 35-39 % of
the observations (9 % at full resolution, where a highlight is its own few pixels) and left 28-32 % of
the painting without a normal; more than 1/4 flagged 7-8 %, gave normals on 97-98 % and the lowest
normal and reflectance errors; more than 1/2 kept highlights (reflectance RMSE 0.054-0.066 against
0.032-0.041). See docs/workflows.md."""


def check_bin(factor) -> int:
    """The binning factor N of ``ingest`` as an int >= 1; a ``PaintscanError`` for anything else.

    >>> check_bin(0)
    Traceback (most recent call last):
    ...
    paintscan_dask.errors.PaintscanError: ingest bin 0: give a whole number of scan pixels >= 1 (1 keeps full resolution)
    """
    if isinstance(factor, bool) or not isinstance(factor, (int, np.integer)) or factor < 1:
        raise PaintscanError(f"ingest bin {factor!r}: give a whole number of scan pixels >= 1 "
                             "(1 keeps full resolution)")
    return int(factor)


def binned_length(length: int, factor: int) -> int:
    """Pixels along an axis of ``length`` scan pixels binned by ``factor``: centres at 0, N, 2N, ... <= length - 1."""
    return (length - 1) // factor + 1


def bin_taps(factor: int) -> np.ndarray:
    """Weights of the scan pixels at offsets ``-(N // 2) .. N // 2`` in one binned pixel.

    The share of each pixel in the N px interval centred on the middle one: all 1 for odd N;
    for even N the two end pixels lie half inside (0.5). They sum to N.
    """
    half = factor // 2
    taps = np.ones(2 * half + 1)
    if factor % 2 == 0:
        taps[0] = taps[-1] = 0.5
    return taps


def _bin_axis(values, inside, factor, axis):
    """Weighted sums along ``axis`` of ``values`` (padded by N // 2 each side) at every N-th pixel."""
    taps = bin_taps(factor)
    n_out = (values.shape[axis] - len(taps)) // factor + 1
    stop = factor * (n_out - 1) + 1
    index = [slice(None)] * values.ndim
    total = np.zeros(values.shape[:axis] + (n_out,) + values.shape[axis + 1:])
    weight = np.zeros(n_out)
    for k, tap in enumerate(taps):
        index[axis] = slice(k, k + stop, factor)
        total += tap * values[tuple(index)]
        weight += tap * inside[k:k + stop:factor]
    return total, weight


def bin_window(pixels, factor: int, *, inside_rows, inside_cols,
               saturated_share: float = SATURATED_SHARE) -> np.ndarray:
    """Area-average a padded window of counts by ``factor``: (C, h, w) uint16 -> (C, h', w') uint16.

    Parameters
    ----------
    pixels : (C, (h' - 1) N + 2 (N // 2) + 1, (w' - 1) N + 2 (N // 2) + 1) array_like
        Counts around the binned pixels' centres, every N-th pixel from the (N // 2)-th;
        any value where the scan has no pixel (the padding).
    factor : int
        N.
    inside_rows, inside_cols : 1-D bool array_like
        Which rows / columns of ``pixels`` lie on the scan.
    saturated_share : float
        Share of a square's area at full scale above which the binned pixel is saturated.

    Returns
    -------
    (C, h', w') uint16
        The mean over the N x N px square centred on each binned pixel's centre, of the part
        of it that lies on the scan, rounded (at most ``FULL_SCALE - 1``); ``FULL_SCALE``
        (saturated) where more than ``saturated_share`` of that square's area, in that
        channel, is at full scale, so that later stages still see the clip.
    """
    pixels = np.asarray(pixels)
    inside_rows = np.asarray(inside_rows, dtype=np.float64)
    inside_cols = np.asarray(inside_cols, dtype=np.float64)
    out = []
    for plane in pixels:  # one channel at a time: float64 windows stay small
        plane = np.where(inside_rows[:, None] * inside_cols[None, :] > 0, plane, 0).astype(np.float64)
        sums, row_weight = _bin_axis(plane, inside_rows, factor, 0)
        sums, col_weight = _bin_axis(sums, inside_cols, factor, 1)
        area = row_weight[:, None] * col_weight[None, :]
        clipped, _ = _bin_axis((plane >= FULL_SCALE).astype(np.float64), inside_rows, factor, 0)
        clipped, _ = _bin_axis(clipped, inside_cols, factor, 1)
        share = clipped / area
        flagged = (share > saturated_share) | (share >= 1)
        out.append(np.where(flagged, FULL_SCALE, np.minimum(np.rint(sums / area), FULL_SCALE - 1)))
    return np.stack(out).astype(np.uint16)


def read_binned_window(info, rows: tuple[int, int], cols: tuple[int, int], factor: int) -> np.ndarray:
    """Binned pixels ``rows[0]:rows[1]``, ``cols[0]:cols[1]`` of a scan as ``(3, h, w)`` uint16.

    Reads the scan window those pixels' squares cover (clipped to the scan), so memory
    follows the output window times N squared; ``scan_cube`` keeps that to one unbinned window.
    """
    half = factor // 2
    (r0, r1), (c0, c1) = rows, cols
    lo_r, hi_r = factor * r0 - half, factor * (r1 - 1) + half + 1
    lo_c, hi_c = factor * c0 - half, factor * (c1 - 1) + half + 1
    read_r = (max(lo_r, 0), min(hi_r, info.rows))
    read_c = (max(lo_c, 0), min(hi_c, info.cols))
    window = np.zeros((3, hi_r - lo_r, hi_c - lo_c), dtype=np.uint16)
    window[:, read_r[0] - lo_r:read_r[1] - lo_r, read_c[0] - lo_c:read_c[1] - lo_c] = read_window(info, read_r, read_c)
    row_index, col_index = np.arange(lo_r, hi_r), np.arange(lo_c, hi_c)
    return bin_window(window, factor, inside_rows=(row_index >= 0) & (row_index < info.rows),
                      inside_cols=(col_index >= 0) & (col_index < info.cols))


def _read_binned_block(info, rows, cols, factor, chunk):
    """A block of binned pixels, read in pieces whose scan windows are at most about one unbinned task's."""
    step_r, step_c = max(1, chunk // factor), max(1, TASK_CHUNKS * chunk // factor)
    out = np.empty((3, rows[1] - rows[0], cols[1] - cols[0]), dtype=np.uint16)
    for r in range(rows[0], rows[1], step_r):
        for c in range(cols[0], cols[1], step_c):
            piece = (r, min(r + step_r, rows[1])), (c, min(c + step_c, cols[1]))
            out[:, piece[0][0] - rows[0]:piece[0][1] - rows[0], piece[1][0] - cols[0]:piece[1][1] - cols[0]] = \
                read_binned_window(info, *piece, factor)
    return out


def scan_cube(infos, leading_shape, chunk: int, bin: int = 1) -> da.Array:
    """A lazy uint16 cube ``(*leading_shape, 3, rows, cols)`` of the scans ``infos``, binned by ``bin``.

    ``infos`` is a nested list (of shape ``leading_shape``) of ``ScanInfo``;
    each dask block is a window of ``chunk`` rows and ``TASK_CHUNKS * chunk``
    columns of the (binned) cube: whole Zarr chunks of ``chunk`` x ``chunk``.
    With ``bin`` N > 1, ``rows`` and ``cols`` are ``binned_length`` of the scan's.
    """
    factor = check_bin(bin)
    infos = np.asarray(infos, dtype=object).reshape(leading_shape)
    rows, cols = (binned_length(n, factor) for n in infos.flat[0].shape)
    chunks = tuple((1,) * n for n in leading_shape) + ((3,), regular(rows, chunk), regular(cols, TASK_CHUNKS * chunk))

    def read_block(block_info=None):
        location = block_info[None]["array-location"]
        index = tuple(start for start, _ in location[: len(leading_shape)])
        if factor == 1:
            window = read_window(infos[index], location[-2], location[-1])
        else:
            window = _read_binned_block(infos[index], location[-2], location[-1], factor, chunk)
        return window.reshape((1,) * len(leading_shape) + window.shape)

    token = da.core.tokenize([str(i.path) for i in infos.flat], chunk, *([factor] if factor > 1 else []))
    return da.map_blocks(read_block, dtype=np.uint16, chunks=chunks,
                         meta=np.empty((0,) * (len(leading_shape) + 3), dtype=np.uint16),
                         name=f"read-scans-{token}")


def _scan_infos(scanset: ScanSet):
    return [[scanset.scans[(d, lamp)] for lamp in scanset.lamp_names] for d in scanset.directions_deg]


def _white_infos(scanset: ScanSet):
    directions = scanset.directions_deg if scanset.white_per_direction else [None]
    infos = [[scanset.whites[(d, lamp)] for lamp in scanset.lamp_names] for d in directions]
    return infos if scanset.white_per_direction else infos[0]


def _strings(values) -> np.ndarray:
    """Object arrays of str: xarray stores them as Zarr v3 variable-length UTF-8."""
    return np.array(list(values), dtype=object)


def coordinates(scanset: ScanSet, bin: int = 1) -> dict:
    """The archive's coordinates (docs/archive.md), on the grid of scan pixels binned by ``bin``."""
    factor = check_bin(bin)
    rows, cols = (binned_length(n, factor) for n in scanset.shape)
    pitch = scanset.pixel_pitch_mm * factor
    binned = f" binned by {factor} (scan pixel {factor} x this)" if factor > 1 else ""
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
        "row": ("row", np.arange(rows), {"units": "1", "long_name": f"scan pixel row (scanner frame){binned}"}),
        "col": ("col", np.arange(cols), {"units": "1", "long_name": f"scan pixel column (scanner frame){binned}"}),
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


PARAMETERS = {"chunk": Integer(minimum=1, maximum=16384), "bin": Integer(minimum=1)}


def run(scanset: ScanSet, archive, *, chunk: int = RAW_CHUNK, bin: int = 1, progress=None) -> None:
    """Write ``raw`` and ``white_raw`` (and the calibration tables) into ``archive``.

    Parameters
    ----------
    chunk : int
        Rows and columns of a Zarr chunk of ``raw`` (archive pixels).
    bin : int
        N >= 1: each archive pixel is the area average of N x N scan pixels (``bin_window``)
        and the archive's ``pixel_pitch_mm`` is N times the scan set's. 1 ingests the scans
        bit for bit.

    Resumable: blocks written by an interrupted earlier call are not read again.
    """
    factor = check_bin(bin)
    # the archive's grid before any variable on it: every later stage reads its pitch from here
    archive_io.update_attrs(archive, pixel_pitch_mm=scanset.pixel_pitch_mm * factor,
                            scan_pixel_pitch_mm=scanset.pixel_pitch_mm, bin=factor)
    raw = scan_cube(_scan_infos(scanset), (len(scanset.directions_deg), len(scanset.lamps)), chunk, factor)
    white_dims = ("lamp", "channel", "row", "col")
    white_leading = (len(scanset.lamps),)
    if scanset.white_per_direction:
        white_dims = ("direction",) + white_dims
        white_leading = (len(scanset.directions_deg),) + white_leading
    white = scan_cube(_white_infos(scanset), white_leading, chunk, factor)

    attrs = {"units": "DN", "long_name": "scanner counts as ingested, scanner frame"}
    white_attrs = {**attrs, "long_name": "white-paper scanner counts, scanner frame"}
    if factor > 1:
        binned = f", area mean of {factor} x {factor} px ({FULL_SCALE} where any of them was)"
        attrs = {"units": "DN", "bin": factor, "long_name": "scanner counts, scanner frame" + binned}
        white_attrs = {**attrs, "long_name": "white-paper scanner counts, scanner frame" + binned}
    template = xr.Dataset(
        {
            "raw": (("direction", "lamp", "channel", "row", "col"), raw, attrs),
            "white_raw": (white_dims, white, white_attrs),
        },
        coords=coordinates(scanset, factor),
    )
    spatial = (chunk, chunk)
    archive_io.declare(archive, template, {
        "raw": (1, 1, 3) + spatial,
        "white_raw": (1,) * len(white_leading) + (3,) + spatial,
    })
    archive_io.write_variables(archive, calibration_variables(scanset))
    store_blocks(raw, archive, "raw", progress=progress)
    store_blocks(white, archive, "white_raw", progress=progress)
