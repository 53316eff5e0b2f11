"""Warp: white-normalised values resampled into the painting frame, one output chunk at a time.

White normalisation happens in the scanner frame (REFERENCE section 2), where the white
paper lies: ``rho = raw / white * (H s_white)`` per band. Each painting-frame output chunk
then maps its corners through the direction's affine (reference pixel -> scan pixel) and
reads only that window of ``raw`` and ``white_raw`` (a rotated footprint for a 45-degree
scan, never whole rows), which it resamples with ``cv2.warpAffine``.

Output ``aligned`` (direction, lamp, channel, y, x) holds NaN where a direction does not
cover a pixel; ``saturated`` (direction, lamp, y, x) flags pixels whose bilinear footprint touches a
scan pixel with a channel at full scale.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import dask.array as da
import numpy as np
import zarr
from scipy import ndimage

from paintscan_dask.chunking import regular
from paintscan_dask.model.instrument import response_matrix, white_signal
from paintscan_dask.model.conventions import FULL_SCALE

KERNELS = {"linear": 1, "cubic": 3, "quintic": 5}
"""Interpolation kernels by name: the order of the ``scipy.ndimage.map_coordinates`` spline.

Not ``cv2.warpAffine``: it rounds source positions to 1/32 px in fixed point, so its
result depends on where a chunk starts (chunked != unchunked) and adds up to 1/64 px of
position error."""
SUPPORT_PX = {"linear": 1, "cubic": 12, "quintic": 16}
"""Margin (px) read around a window: the kernel's reach, or for the splines the decay of
their prefilter (pole 0.27 for cubic: 0.27^12 < 1e-6), so that chunks agree to float32."""
DEFAULT_KERNEL = "linear"
"""The default: photometric stereo needs each resampled observation to be a convex mixture of the
scan pixels around it. The cubic spline is the more accurate interpolator of smooth images, but its
negative lobes ring at stroke walls, where the shading changes within a pixel, into mixtures no
normal explains: on the 2048 px development paintings (seeds 8513, 8601) linear lowered the mean
normal error from 1.57 / 2.22 to 1.26 / 1.52 degrees and the mean height error from 11.6 / 18.3 to
9.2 / 12.1 um (``docs/method.md``)."""
DTYPES = ("float32", "float16")
DEFAULT_DTYPE = "float16"
"""Dtype of ``aligned``. float16 keeps 11 significant bits (relative rounding <= 2.4e-4, against ~1 % of
noise in one observation): on a 2048 px painting every Table 1 figure agreed with float32 to the 4th
digit, ``aligned`` took 222 instead of 511 MB and the run was as fast (docs/performance.md). The stages
that read it compute in float32 or float64."""
SATURATED_WEIGHT = 1e-3
"""An output pixel is saturated when saturated scan pixels carry more than this share of its bilinear weight
(that is: any; a clipped neighbour biases the interpolated value)."""
DEFAULT_CHUNK = 512


def check_kernel(kernel: str) -> str:
    if kernel not in KERNELS:
        raise ValueError(f"kernel {kernel!r}: choose one of {', '.join(KERNELS)}")
    return kernel


# ---- kernels ---------------------------------------------------------------------------
def white_normalise(raw, white, signal):
    """Eq. (white normalisation): ``rho = raw / white * (H s_white)``, float32.

    Parameters
    ----------
    raw, white : (L, 3, h, w) array_like
        Scanner counts of the painting and of the white paper (same scanner-frame pixels).
    signal : (L, 3) array_like
        ``H s_white`` per band (``instrument.white_signal``), in the units of ``H s``.
    """
    white = np.asarray(white, dtype=np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = np.asarray(raw, dtype=np.float32) / white * np.asarray(signal, np.float32)[..., None, None]
    return np.where(white > 0, rho, np.nan).astype(np.float32)


def source_window(affine, rows, cols, scan_shape, margin):
    """Scan rows/cols ``(r0, r1, c0, c1)`` that output rows ``rows`` and cols ``cols`` (slices) map into.

    The four corners of the output block go through ``affine`` (2, 3); the box around
    them grows by ``margin`` px and is clipped to the scan. ``None`` when empty.
    """
    corners = np.array([[cols.start, rows.start], [cols.stop - 1, rows.start],
                        [cols.start, rows.stop - 1], [cols.stop - 1, rows.stop - 1]], float)
    scan = corners @ np.asarray(affine)[:, :2].T + np.asarray(affine)[:, 2]
    c0, r0 = np.floor(scan.min(axis=0)).astype(int) - margin
    c1, r1 = np.ceil(scan.max(axis=0)).astype(int) + margin + 1
    r0, c0 = max(r0, 0), max(c0, 0)
    r1, c1 = min(r1, scan_shape[0]), min(c1, scan_shape[1])
    return None if r0 >= r1 or c0 >= c1 else (r0, r1, c0, c1)


def coverage(affine, rows, cols, scan_shape):
    """(h, w) bool: output pixels whose scan position lies on the scan (within its pixel centres)."""
    r, c = np.mgrid[rows, cols]
    x = affine[0, 0] * c + affine[0, 1] * r + affine[0, 2]
    y = affine[1, 0] * c + affine[1, 1] * r + affine[1, 2]
    return (x >= 0) & (x <= scan_shape[1] - 1) & (y >= 0) & (y <= scan_shape[0] - 1)


def resample(values, matrix, shape, *, kernel=DEFAULT_KERNEL):
    """Resample planes ``values`` (..., h, w) at ``matrix`` (output pixel (x, y) -> input pixel), float32.

    Source positions are computed in float64; outside the input, the nearest edge value.
    """
    lead = values.shape[:-2]
    flat = np.asarray(values, dtype=np.float64).reshape(-1, *values.shape[-2:])
    r, c = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float64)
    coords = np.stack([matrix[1, 0] * c + matrix[1, 1] * r + matrix[1, 2],
                       matrix[0, 0] * c + matrix[0, 1] * r + matrix[0, 2]])
    out = [ndimage.map_coordinates(np.nan_to_num(plane), coords, order=KERNELS[kernel], mode="nearest")
           for plane in flat]
    return np.stack(out).astype(np.float32).reshape(*lead, *shape)


def warp_block(raw, white, signal, affine, rows, cols, scan_shape, *, kernel=DEFAULT_KERNEL):
    """White-normalised values and saturation of one direction on one painting-frame block.

    Parameters
    ----------
    raw, white : callables ``(r0, r1, c0, c1) -> (L, 3, h, w)`` counts of the scan / white paper
    signal : (L, 3)
        ``H s_white``.
    affine : (2, 3)
        Reference pixel (c, r, 1) -> scan pixel (c, r) of this direction.
    rows, cols : slice
        The block in the painting frame (reference pixels).

    Returns
    -------
    rho : (L, 3, h, w) float32, NaN where uncovered
    saturated : (L, h, w) bool
    """
    shape = (rows.stop - rows.start, cols.stop - cols.start)
    n_lamp = len(signal)
    rho = np.full((n_lamp, 3) + shape, np.nan, np.float32)
    saturated = np.zeros((n_lamp,) + shape, bool)
    window = source_window(affine, rows, cols, scan_shape, SUPPORT_PX[kernel] + 1)
    if window is None:
        return rho, saturated
    r0, r1, c0, c1 = window
    counts = raw(r0, r1, c0, c1)
    matrix = np.array(affine, dtype=np.float64)
    matrix[:, 2] += matrix[:, :2] @ [cols.start, rows.start] - [c0, r0]
    values = resample(white_normalise(counts, white(r0, r1, c0, c1), signal), matrix, shape, kernel=kernel)
    full = (counts >= FULL_SCALE).any(axis=1).astype(np.float32)
    touched = resample(full, matrix, shape, kernel="linear") > SATURATED_WEIGHT
    inside = coverage(affine, rows, cols, scan_shape)
    rho[:] = np.where(inside, values, np.nan)
    saturated[:] = touched & inside
    return rho, saturated


# ---- the dask layer --------------------------------------------------------------------
def _archive_inputs(archive):
    archive = str(Path(archive))
    group = zarr.open_group(archive, mode="r", use_consolidated=False)
    if "affine" not in group:
        raise ValueError(f"{archive}: no affine; run the register stage first")
    H = response_matrix(np.asarray(group["responses"][...]))
    signal = white_signal(H, np.asarray(group["white_reflectance"][...]))
    n_dir, n_lamp, _, rows, cols = group["raw"].shape
    return archive, np.asarray(group["affine"][...]), signal.reshape(n_lamp, 3), (n_dir, n_lamp, rows, cols)


def _block_function(archive, affines, signal, scan_shape, kernel, dtype, what):
    def block(block_info=None):
        (y0, y1), (x0, x1) = block_info[None]["array-location"][-2:]
        raw = zarr.open_array(archive, path="raw", mode="r")
        white = zarr.open_array(archive, path="white_raw", mode="r")
        per_direction = white.ndim == 5
        rhos, sats = [], []
        for j, affine in enumerate(affines):
            def read_raw(r0, r1, c0, c1, j=j):
                return raw[j, :, :, r0:r1, c0:c1]

            def read_white(r0, r1, c0, c1, j=j):
                return white[j, :, :, r0:r1, c0:c1] if per_direction else white[:, :, r0:r1, c0:c1]

            rho, sat = warp_block(read_raw, read_white, signal, affine, slice(y0, y1), slice(x0, x1),
                                  scan_shape, kernel=kernel)
            rhos.append(rho)
            sats.append(sat)
        if what == "aligned":
            return np.stack(rhos).astype(dtype)
        if what == "saturated":
            return np.stack(sats)
        # "warped": both in one cube, saturation (exactly 0 or 1) as channel 3
        return np.concatenate([np.stack(rhos), np.stack(sats)[:, :, None]], axis=2).astype(dtype)
    return block


def _cube(archive, what, kernel, chunk, dtype):
    archive, affines, signal, (n_dir, n_lamp, rows, cols) = _archive_inputs(archive)
    check_kernel(kernel)
    if dtype not in DTYPES:
        raise ValueError(f"dtype {dtype!r}: choose one of {', '.join(DTYPES)}")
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




def to_painting_frame(mask, affine, shape):
    """Nearest-neighbour warp of a scanner-frame image (rows, cols) into the painting frame ``shape``.

    For truth masks and other labels; pixels that map off the scan read 0.
    """
    matrix = np.asarray(affine, dtype=np.float64)
    return cv2.warpAffine(np.asarray(mask).astype(np.uint8), matrix, (shape[1], shape[0]),
                          flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=0) > 0
