"""Stage ``height``: the height of the whole painting, integrated tile by tile and fused with the laser.

``height_dask`` maps the kernels of ``kernels.integration`` and ``kernels.laser_fusion`` over the
painting; ``height_global`` solves the same problem in memory in one piece (the reference the tiles
are checked against); ``run`` reads ``normal`` and the laser points from the archive and stores
``height``.

A tile solved alone differs from the global solution by a harmonic field driven by the
non-integrable part of the slopes on its border: rough near the border, smooth (tilt, bowl) inside.
Four steps remove both parts:

1. *Coarse global solve.* The slopes are block-averaged by ``coarse_factor`` f (a power of two; the
   grid at most ``DEFAULT_COARSE_MAX_PX`` a side) and integrated in memory: ``z_c``.
2. *Fine tiles.* Each chunk is solved on its window (the chunk plus ``overlap`` px each side,
   ``map_overlap`` with ``boundary="none"``) and keeps what its solve holds beyond the solve of its
   own block-averaged slopes (``kernels.integration.window_fine_part``): the window's block-averaged
   slopes go through the same coarse operator as the painting's, so its discretisation error cancels
   and only the window's missing global context is left to the target; with robust integration the
   window's solve is weighted and the coarse one is not, so the cancellation is no longer exact.
3. *Blend.* Each tile is kept on its chunk plus ``overlap/2`` px; across every chunk border the
   raised cosine ``w(t) = (1 + sin(pi t / overlap)) / 2`` (t the signed distance from the border,
   ``|t| <= overlap/2``) fades one tile into the next: a partition of unity, so no seam, and the
   rough outer ``overlap/2`` px of each window is never used.
4. *Coarse target.* The laser fusion (``kernels.laser_fusion.coarse_target``) compares the laser
   heights with the tiled solution ``blend(fine) + up(z_c)`` at the points (only the tiles that
   hold them are solved for it, and kept) and gives the coarse target and the relief gain g; the
   height is ``g blend(fine) + up(target)``, the same as blending the pinned windows of
   ``kernels.integration.pinned_window`` (the blend is linear and its weights sum to 1).
"""

from __future__ import annotations

import dask
import dask.array as da
import numpy as np
import xarray as xr
import zarr
from dask.base import tokenize

from paintscan_dask.chunking import axis_depths, stored_chunks, with_halo_blocks
from paintscan_dask.io import archive as archive_io
from paintscan_dask.io.blockstore import store_blocks
from paintscan_dask.kernels.integration import (DEFAULT_MAX_SLOPE_DEG, DEFAULT_ROBUST_ITERATIONS,
                                                DEFAULT_WEIGHT_FLOOR, bilinear_at, block_mean, coarse_height,
                                                dct_poisson, fine_part, gradients_from_normals, hole_free,
                                                residual_scale_um, robust_poisson, upsample, window_fine_part)
from paintscan_dask.kernels.laser_fusion import LASER_FUSIONS, coarse_target
from paintscan_dask.parameters import Choice, Integer, Number, check_choice
from paintscan_dask.stages.observations import stored

DEFAULT_OVERLAP = 128
"""Halo of every tile (px): at 4096 x 4096 px in chunks of 1024 the tiles agree with one global solve
to 0.007 um RMS by least squares and 0.35 um RMS with one robust round (``benchmarks/height_tiling.py``)."""
DEFAULT_COARSE_MAX_PX = 2048
"""Largest side of the coarse grid: a few megapixels, solved in memory."""
DEFAULT_SCALE_SAMPLE_PX = 1024
"""Side of the central square whose residuals give the one robust scale of all tiles."""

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


def default_coarse_factor(shape, *, coarse_max_px: int = DEFAULT_COARSE_MAX_PX) -> int:
    """The smallest power of two (>= 2) that brings the coarse grid within ``coarse_max_px`` a side."""
    f = 2
    while max(shape) / f > coarse_max_px:
        f *= 2
    return f


def sample_residual_scale(p, q, *, pitch_mm: float, size: int = DEFAULT_SCALE_SAMPLE_PX) -> float:
    """``residual_scale_um`` of the central ``size`` x ``size`` px of the slope maps (NumPy or dask)."""
    rows, cols = p.shape
    r0, c0 = max(0, (rows - size) // 2), max(0, (cols - size) // 2)
    window = (slice(r0, r0 + size), slice(c0, c0 + size))
    pw, qw = da.compute(p[window], q[window]) if isinstance(p, da.Array) else (p[window], q[window])
    return residual_scale_um(pw, qw, pitch_mm=pitch_mm)


def height_global(p, q, *, pitch_mm: float, laser=None, coarse_factor: int | None = None,
                  laser_fusion: str = "residual", cutoff_mm: float | None = None, cutoff_factor: float = 2.0,
                  smoothing: float = 0.0, robust_iterations: int = DEFAULT_ROBUST_ITERATIONS, scale_um: float | None = None,
                  weight_floor: float = DEFAULT_WEIGHT_FLOOR, relief_gain: float | None = None):
    """The reference: the whole painting solved in memory in one piece, fused like ``height_dask``.

    Parameters as in ``height_dask`` (p, q as NumPy arrays). The laser
    correction is built on the same coarse grid as the tiled path.

    Returns
    -------
    height : ndarray (rows, cols) float64, um
    info : dict
        ``coarse_factor``, ``cutoff_mm``, ``relief_gain``, ``relief_gain_se``, ``robust_scale_um``.
    """
    check_choice("laser_fusion", laser_fusion, LASER_FUSIONS)
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    f = coarse_factor or default_coarse_factor(p.shape)
    if robust_iterations and scale_um is None:
        scale_um = sample_residual_scale(p, q, pitch_mm=pitch_mm)
    z = robust_poisson(p, q, pitch_mm=pitch_mm, scale_um=scale_um, iterations=robust_iterations,
                       weight_floor=weight_floor)
    z_c = coarse_height(p, q, pitch_mm=pitch_mm, factor=f)
    target, fusion = coarse_target(z_c, laser, pitch_mm=pitch_mm, coarse_factor=f, fine_shape=p.shape,
                                   fusion=laser_fusion, cutoff_mm=cutoff_mm, cutoff_factor=cutoff_factor,
                                   smoothing=smoothing, fine_heights_at=lambda rc: bilinear_at(z, rc),
                                   relief_gain=relief_gain)
    if target is not z_c:
        z = fusion["relief_gain"] * fine_part(z, z_c, f) + upsample(target, f, z.shape)
    return z, {"coarse_factor": f, **fusion, "robust_scale_um": scale_um}


def _ramp(n, b, has_lo, has_hi):
    """Own weight (n,) over a core of n px: raised cosine over b px at each shared border."""
    w = np.ones(n)
    if b:
        t = np.arange(b) + 0.5
        up = 0.5 + 0.5 * np.sin(np.pi * t / (2 * b))
        if has_lo:
            w[:b] = up
        if has_hi:
            w[n - b:] = up[::-1]
    return w


def _stage_fine(p, q, *, pitch_mm, coarse_factor, halo, blend, core_chunks, window, block_info=None):
    """map_overlap stage 1: ``window_fine_part`` of the window, kept on the chunk + ``blend`` px (float32)."""
    info = block_info[0]
    loc, nblocks = info["chunk-location"], info["num-chunks"]
    fine = window_fine_part(p, q, pitch_mm=pitch_mm, coarse_factor=coarse_factor, **window)
    lo = [loc[a] > 0 for a in range(2)]
    hi = [loc[a] < nblocks[a] - 1 for a in range(2)]
    core = [core_chunks[a][loc[a]] for a in range(2)]
    sl = tuple(slice(halo * lo[a] - blend * lo[a], halo * lo[a] + core[a] + blend * hi[a]) for a in range(2))
    return fine[sl].astype(np.float32)


def _tile_weights(x, sizes, blend):
    """The tiles (block index, weight, index in the tile) that the blend gives pixel ``x`` of one axis.

    The same weights as ``_stage_blend``: the own tile ``_ramp``, a neighbour the rest within ``blend``
    px of a shared border; tile k starts ``blend`` px before its block unless it is the first.
    """
    starts = np.concatenate([[0], np.cumsum(sizes)])
    k = int(np.searchsorted(starts, x, side="right") - 1)
    last = len(sizes) - 1
    local = x - starts[k]
    own = float(_ramp(sizes[k], blend, k > 0, k < last)[local])

    def index(j):
        return int(x - starts[j] + blend * (j > 0))
    out = [(k, own, index(k))]
    if k > 0 and local < blend:
        out.append((k - 1, 1.0 - own, index(k - 1)))
    if k < last and local >= sizes[k] - blend:
        out.append((k + 1, 1.0 - own, index(k + 1)))
    return out


def _bilinear_nodes(coords, n):
    """Lower node, upper node and weight of the upper one of ``bilinear_at`` (edges extended) on an axis of n px."""
    c = np.clip(coords, 0, n - 1)
    lower = np.clip(np.floor(c).astype(int), 0, max(n - 2, 0))
    return lower, np.minimum(lower + 1, n - 1), c - lower


def _tiled_at(rc, tiles, coarse, *, core_chunks, blend, coarse_factor):
    """Bilinear value at points (row, col) px of the blended fine tiles (``_stage_blend``) plus
    ``upsample(coarse, coarse_factor)``: the tiled height before the laser fusion.

    Computes only the tiles that hold the points' nodes. Returns the values (n,) and those tiles,
    ``{(i, j): ndarray}``.
    """
    rc = np.asarray(rc, dtype=np.float64)
    shape = tuple(sum(sizes) for sizes in core_chunks)
    nodes = [_bilinear_nodes(rc[:, a], shape[a]) for a in range(2)]
    weights = [{int(v): _tile_weights(int(v), core_chunks[a], blend) for v in np.concatenate(nodes[a][:2])}
               for a in range(2)]
    pixels = [(int(r), int(c)) for lr, lc in ((0, 0), (0, 1), (1, 0), (1, 1))
              for r, c in zip(nodes[0][lr], nodes[1][lc])]
    needed = sorted({(ti, tj) for r, c in pixels for ti, _, _ in weights[0][r] for tj, _, _ in weights[1][c]})
    computed = dict(zip(needed, dask.compute(*[tiles.blocks[key] for key in needed])))

    def value(r, c):
        up = bilinear_at(coarse, (np.array([[r, c]], dtype=np.float64) - (coarse_factor - 1) / 2.0) / coarse_factor)
        return float(up[0]) + sum(wr * wc * float(computed[ti, tj][li, lj])
                                  for ti, wr, li in weights[0][r] for tj, wc, lj in weights[1][c])
    out = np.empty(len(rc))
    for k in range(len(rc)):
        (r0, r1, tr), (c0, c1, tc) = ((nodes[a][0][k], nodes[a][1][k], nodes[a][2][k]) for a in range(2))
        out[k] = ((1 - tr) * ((1 - tc) * value(r0, c0) + tc * value(r0, c1))
                  + tr * ((1 - tc) * value(r1, c0) + tc * value(r1, c1)))
    return out, computed


def _with_blocks(array, computed):
    """``array`` with the blocks in ``computed`` ({block index: ndarray}) taken as given, not recomputed."""
    if not computed:
        return array
    rows, cols = array.numblocks
    return da.block([[da.from_array(computed[i, j], chunks=-1) if (i, j) in computed else array.blocks[i, j]
                      for j in range(cols)] for i in range(rows)])


def _stage_height(fine, target, *, coarse_factor, gain, halo, block_info=None):
    """``gain fine + upsample(target)`` on one block; ``target`` holds its coarse cells and ``halo[a]`` (0 or 1)
    cells beyond each border along axis a that the block shares with another."""
    loc = block_info[0]["chunk-location"]
    origin = [coarse_factor * halo[a] * (loc[a] > 0) for a in range(2)]
    return (gain * fine + upsample(target, coarse_factor, fine.shape, origin_px=origin)).astype(np.float32)


def _stage_blend(x, *, blend, core_chunks, block_info=None):
    """map_overlap stage 2: raised-cosine blend of a chunk's own and its neighbours' pinned tiles."""
    info = block_info[0]
    loc, nblocks = info["chunk-location"], info["num-chunks"]
    b = blend
    per_axis = []
    for a in range(2):
        n = core_chunks[a][loc[a]]
        lo, hi = loc[a] > 0, loc[a] < nblocks[a] - 1
        own = _ramp(n, b, lo, hi)
        start = 2 * b * lo
        sources = [(slice(start, start + n), slice(0, n), own)]
        if lo:
            sources.append((slice(0, b), slice(0, b), 1.0 - own[:b]))
        if hi:
            length = x.shape[a]
            sources.append((slice(length - b, length), slice(n - b, n), 1.0 - own[n - b:]))
        per_axis.append((n, sources))
    out = np.zeros((per_axis[0][0], per_axis[1][0]))
    for xs_r, core_r, w_r in per_axis[0][1]:
        for xs_c, core_c, w_c in per_axis[1][1]:
            out[core_r, core_c] += w_r[:, None] * w_c[None, :] * x[xs_r, xs_c]
    return out.astype(np.float32)


def _slopes_block(normal, *, max_slope_deg):
    """``gradients_from_normals`` of one block, stacked (2, y, x)."""
    return np.stack(gradients_from_normals(normal, max_slope_deg=max_slope_deg))


def height_dask(normal=None, *, pitch_mm: float, gradients=None, laser=None, overlap: int = DEFAULT_OVERLAP,
                coarse_factor: int | None = None, coarse_max_px: int = DEFAULT_COARSE_MAX_PX,
                laser_fusion: str = "residual", cutoff_mm: float | None = None, cutoff_factor: float = 2.0,
                smoothing: float = 0.0, max_slope_deg: float = DEFAULT_MAX_SLOPE_DEG,
                robust_iterations: int = DEFAULT_ROBUST_ITERATIONS, weight_floor: float = DEFAULT_WEIGHT_FLOOR,
                scale_um: float | None = None, relief_gain: float | None = None, return_info: bool = False):
    """Dask layer: seamless tiled height (um) of a whole painting, fused with laser heights.

    Parameters
    ----------
    normal : dask.array.Array (3, y, x), optional
        Unit normals (``normals.normals_dask``); holes as in ``gradients_from_normals``.
    pitch_mm : float
        Pixel pitch.
    gradients : (p, q) pair of dask arrays (y, x), optional
        Slopes dz/dx, dz/dy instead of ``normal``.
    laser : (n, 3) array_like, optional
        Laser points: x_mm, y_mm, height_um (painting frame). Without it the
        height has mean ~0.
    overlap : int
        Halo of every tile (px), rounded up to an even number of coarse cells; tiles are
        blended over ``overlap`` px centred on each block border. Blocks narrower than
        it are merged with their neighbour (``chunking.halo_blocks``), so any chunking works.
    coarse_factor : int, optional
        Block size of the coarse global solve (power of two); default: the
        smallest one whose grid fits ``coarse_max_px`` a side.
    laser_fusion : {"residual", "direct"}
        See ``kernels.laser_fusion``.
    cutoff_mm : float, optional
        Cut-off wavelength lambda_c; default ``laser_cutoff_mm(points, cutoff_factor)``.
    smoothing : float
        Smoothing of the thin-plate spline (scipy ``RBFInterpolator``); 0 interpolates.
    max_slope_deg : float
        See ``gradients_from_normals``.
    robust_iterations : int
        Rounds of ``robust_poisson`` in every tile (0: plain least squares).
    weight_floor : float
        See ``robust_poisson``.
    scale_um : float, optional
        Residual scale of the robust weights; default ``residual_scale_um`` of the
        central ``DEFAULT_SCALE_SAMPLE_PX`` square, one scale for every tile.
    relief_gain : float, optional
        Gain of the relief shorter than the cut-off (``kernels.laser_fusion``); default: fitted
        to the laser points (residual fusion), 1 where they do not determine it.
    return_info : bool
        Also return a dict (coarse factor, cut-off, relief gain and its standard error,
        overlap, blend, robust scale).

    Returns
    -------
    dask.array.Array (y, x) float32
        Height in um, in the blocks of ``chunking.halo_blocks``. Building it runs the coarse
        global solve (a small computation: block means of the slopes) now, and with laser points
        the tiles that hold them (module notes, step 4), which the array then holds in memory.
    """
    check_choice("laser_fusion", laser_fusion, LASER_FUSIONS)
    if (normal is None) == (gradients is None):
        raise ValueError("give either normal (3, y, x) or gradients=(p, q)")
    if normal is not None:
        normal = da.asarray(normal)
        if normal.ndim != 3 or normal.shape[0] != 3:
            raise ValueError(f"normal must be (3, y, x), got {normal.shape}")
        normal = normal.rechunk({0: 3})
        pq = da.map_blocks(_slopes_block, normal, chunks=((2,),) + normal.chunks[1:], dtype=np.float64,
                           max_slope_deg=max_slope_deg, name="paintscan-slopes-" + tokenize(normal, max_slope_deg))
        p, q = pq[0], pq[1]
    else:
        p, q = (da.asarray(g).astype(np.float64) for g in gradients)
        q = q.rechunk(p.chunks)
    if p.ndim != 2 or p.shape != q.shape:
        raise ValueError(f"slopes must be one (y, x) shape, got {p.shape}, {q.shape}")
    f = int(coarse_factor or default_coarse_factor(p.shape, coarse_max_px=coarse_max_px))
    if f < 1 or f & (f - 1):
        raise ValueError(f"coarse_factor={f} must be a power of two")
    depth = int(overlap)
    if depth < 0:
        raise ValueError(f"overlap={overlap} must not be negative")
    depth = 2 * f * -(-depth // (2 * f))  # an even number of coarse cells
    blend = depth // 2
    p = with_halo_blocks(p, {0: depth, 1: depth}, multiple=f)
    q = q.rechunk(p.chunks)

    # the coarse global solve (computed now: a few megapixels at most)
    coarse_chunks = tuple(tuple(-(-s // f) for s in sizes) for sizes in p.chunks)

    def bmean(a):
        return block_mean(hole_free(a), f)
    pc, qc = da.compute(p.map_blocks(bmean, chunks=coarse_chunks, dtype=np.float64),
                        q.map_blocks(bmean, chunks=coarse_chunks, dtype=np.float64))
    z_c = dct_poisson(pc, qc, pitch_mm=pitch_mm * f)
    if robust_iterations and scale_um is None:
        scale_um = sample_residual_scale(p, q, pitch_mm=pitch_mm)
    robust = {"scale_um": scale_um, "iterations": int(robust_iterations), "weight_floor": float(weight_floor)}

    ext_chunks = tuple(tuple(s + blend * (i > 0) + blend * (i < len(sizes) - 1) for i, s in enumerate(sizes))
                       for sizes in p.chunks)
    fine_depth = axis_depths(p.chunks, depth)
    tiles = da.map_overlap(
        _stage_fine, p, q, depth=[fine_depth] * 2, boundary="none", trim=False, chunks=ext_chunks,
        dtype=np.float32, pitch_mm=pitch_mm, coarse_factor=f, halo=depth, blend=blend, core_chunks=p.chunks,
        window=robust, name="paintscan-height-fine-" + tokenize(p, q, pitch_mm, f, depth, robust))
    computed = {}

    def heights_at(rc):
        """``_tiled_at``; the tiles it computes are kept for the height itself."""
        values, tiles_done = _tiled_at(rc, tiles, z_c, core_chunks=p.chunks, blend=blend, coarse_factor=f)
        computed.update(tiles_done)
        return values

    target, fusion = coarse_target(z_c, laser, pitch_mm=pitch_mm, coarse_factor=f, fine_shape=p.shape,
                                   fusion=laser_fusion, cutoff_mm=cutoff_mm, cutoff_factor=cutoff_factor,
                                   smoothing=smoothing, fine_heights_at=heights_at, relief_gain=relief_gain)
    target_da = da.from_array(target, chunks=coarse_chunks, name="paintscan-coarse-height-" + tokenize(target))
    gain = float(fusion["relief_gain"])
    fine = da.map_overlap(
        _stage_blend, _with_blocks(tiles, computed), depth=axis_depths(p.chunks, blend), boundary="none",
        trim=False, chunks=p.chunks, dtype=np.float32, blend=blend, core_chunks=p.chunks,
        name="paintscan-height-blend-" + tokenize(tiles.name, blend))
    coarse_depth = axis_depths(coarse_chunks, 1 if depth else 0)  # without a halo each tile extends its own cells
    height = da.map_overlap(
        _stage_height, fine, target_da, depth=[{0: 0, 1: 0}, coarse_depth], boundary="none", trim=False,
        chunks=p.chunks, dtype=np.float32, align_arrays=False, coarse_factor=f, gain=gain,
        halo=(coarse_depth[0], coarse_depth[1]), name="paintscan-height-" + tokenize(fine.name, target, gain))
    if return_info:
        return height, {"coarse_factor": f, **fusion, "overlap": depth, "blend_px": 2 * blend,
                        "robust_iterations": int(robust_iterations), "robust_scale_um": scale_um,
                        "weight_floor": float(weight_floor)}
    return height
