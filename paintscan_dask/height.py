"""Surface height from normals, out of core, fused with sparse laser heights.

Kernels (NumPy, one tile) and a dask layer:

- ``gradients_from_normals``: ``p = dz/dx = -nx/nz``, ``q = dz/dy = -ny/nz``
  (REFERENCE section 3); NaN marks a hole (no normal, or one too steep to trust).
- ``dct_poisson``: least-squares integration with Neumann boundaries.
- ``robust_poisson``: the same, with links that disagree with the rest down-weighted.
- ``laser_cutoff_mm``, ``laser_correction``: the low frequencies of the laser heights.
- ``height_dask``: seamless tiled integration (two-level: coarse global solve +
  overlapping fine tiles + raised-cosine blend); ``height_global`` is the same
  problem solved in memory in one piece (the reference of the exactness check).

Integration (``dct_poisson``)
-----------------------------
The height z (um) at the pixel centres minimises
``sum (z[r, c+1] - z[r, c] - gx)^2 + sum (z[r+1, c] - z[r, c] - gy)^2`` with the
slopes averaged onto the links between pixels, ``gx = h (p[r, c] + p[r, c+1]) / 2``
(h the pitch in um). Its normal equations are the 5-point Poisson equation with
the natural (Neumann) boundary, which the DCT-II diagonalises exactly: no
periodic wrap (Frankot-Chellappa's FFT assumes a periodic tile) and an exact
answer, up to a constant, for any integrable field. The mean of z is 0.

Robust integration (``robust_poisson``, the default)
--------------------------------------------------
A few percent of photometric normals are wrong (a highlight selection missed, a pixel the
relief changes within), some by tens of degrees; least squares spreads each into a bump of
up to a few hundred um around it. One round of a Cauchy M-estimator (iteratively reweighted
least squares) gives every link the weight ``1 / (1 + (r / 2.385 s)^2)`` of its residual r
in the least-squares solution, with s the painting's robust residual scale (1.4826 MAD of the
links of the central ``DEFAULT_SCALE_SAMPLE_PX`` square, one s for all tiles), and solves
again. Measured on a 2048 px painting (seed 8513): mean / max height error 13.2 / 184 um
with least squares, 10.7 / 160 um with one round, 10.0 / 159 with three (three times the
time). ``robust_iterations=0`` is plain least squares. Weights are floored at
``DEFAULT_WEIGHT_FLOOR`` (1e-5), for the conditioning of the conjugate gradients only: a
higher floor lets a wrong normal pull its neighbours (seed 8621 with the linear warp, largest
height error same side / opposite: 162 / 126 um at 1e-3, 151 / 119 at 1e-4, 142 / 117 at
1e-5, means unchanged; about twice the time of 1e-3).

Holes
-----
A pixel without a normal, or with one steeper than ``max_slope_deg`` (80 degrees), is a hole:
its slope is unknown, not zero. Least squares (and the coarse solve) still integrate it as
flat, but the robust round gives every link that touches a hole the floor weight, so the
hole's height comes from the paths around it. Until session 6 a steeper normal was clipped
to 85 degrees instead: a slope of 11.4, 480 um over one 42 um pixel (600 dpi), which the
pixels next to it followed (the largest height errors of the same-side paintings, up to
218 um). The slope of a normal off by a given angle is off by ``1 / cos^2`` of its slant
(33x the flat one's at 80 degrees), and the normals estimated that steep are mostly wrong
ones: on 14 simulated paintings (0.002-0.015 % of each) the median of their true slants was
52-68 degrees, their median error 19-38 degrees. A limit of 85 degrees gave lower mean errors
(by 0.01-0.28 um) but let through the spikes of normals fitted 75-85 degrees steep: largest
error 169 um against 108 um at 80 on a fresh painting (``docs/accuracy.md``, "Session 6").

Tiling: why the tiles agree
---------------------------
A tile solved alone differs from the global solution by a harmonic field
driven by the non-integrable part of the data on the tile's border: rough
near the border, smooth (tilt, bowl, ...) inside. Both parts are removed:

1. *Coarse global solve.* The slopes are block-averaged by ``coarse_factor`` f
   (a power of two; the coarse grid of a gigapixel painting is a few
   megapixels) and integrated in memory: ``z_c``.
2. *Fine tiles.* Each chunk is solved on its window (the chunk plus
   ``overlap`` px each side, ``map_overlap`` with ``boundary="none"``). Its low
   frequencies are replaced by the coarse ones: the window's own
   block-averaged slopes are integrated on the coarse grid too (``z_cw``) and
   the bilinear upsampling of ``z_c - z_cw`` is added. The same coarse
   operator runs on the same coarse data in both, so its discretisation
   error cancels and only the window's missing global context is added.
   With robust integration the window's own solve is weighted but the coarse one is not,
   so the coarse correction no longer cancels exactly: the tiles agree with a global
   robust solve to 0.35 um RMS at 4k x 4k px (``benchmarks/height_tiling.py``), against
   0.007 um for least squares. (A window solved with the global solve's own weights
   agrees worse, 0.82 against 0.30 um RMS on a 640 px window: the weights are not it.)
3. *Blend.* Each pinned tile is kept on its chunk plus ``overlap/2`` px; across
   every chunk border a raised-cosine ramp ``w(t) = (1 + sin(pi t / overlap)) / 2``
   (t: signed distance from the border, |t| <= overlap/2) fades one tile into
   the next: a partition of unity, so no seam, and the rough border zone of
   each tile (the outer ``overlap/2`` px of its window) is never used.

Laser fusion and the cut-off
----------------------------
The laser points measure the true height at a few places (REFERENCE section
2). With ``laser_fusion="residual"`` (default) the misfits ``h_i - z(x_i)`` of
the integrated map at the points (``z(x_i)`` from small pinned windows around
each point) are interpolated by a thin-plate spline, ``"direct"`` (the paper)
interpolates the heights themselves and takes the misfit to the coarse map.
The spline is low-passed with a Gaussian (ISO 16610-21 weighting function,
``sigma = sqrt(ln 2 / 2) / pi * lambda_c = 0.187 lambda_c``: 50 % transmission at
the cut-off wavelength lambda_c) and added: the result keeps the integrated
map's high frequencies and takes its low frequencies from the measurements
(``z + LP(S - z) = HP(z) + LP(S)``). All of it is done on the coarse grid and
enters the tiles through step 2.

The cut-off: points d apart sample the height at a Nyquist wavelength of 2d;
longer waves are resolved by the points, shorter ones only by the normals,
while the normals' integration error grows with wavelength. So the laser
takes over at the shortest wavelength it resolves,
``lambda_c = cutoff_factor * d``, ``cutoff_factor = 2`` and d the mean
nearest-neighbour distance of the points (``laser_cutoff_mm``). For 21
points on a jittered 5 x 5 grid over 76 % of a 107 mm painting, d ~ 20 mm and
lambda_c ~ 40 mm. Raise the factor for clustered points (the mean
nearest-neighbour distance then understates the gaps).

Relief gain
-----------
The resampled observations of a stroke wall average its normals over about a pixel, and the
mean of n is flatter than the mean of the slope: walls come out ~15 % too shallow (median, at
slopes above 45 degrees), and the relief between the laser points with them. The laser points
measure that gain. With ``relief_gain=None`` (default, residual fusion) the misfits at the
points are fitted by least squares as ``a + b x + c y + (g - 1) HP(z)(x_i)``, ``HP(z) = z - LP(z)``
(the relief shorter than the cut-off, LP the Gaussian above, on the coarse grid), and the map
becomes ``LP(z) + g HP(z)`` before the laser correction. The gain is applied only where the
points determine it: at least ``RELIEF_GAIN_MIN_POINTS`` points and a standard error of at most
``RELIEF_GAIN_MAX_SE``; else g = 1. On simulated paintings it came out 1.08-1.15 (standard errors
0.02-0.05) and lowered the mean height error by 8-38 % (``docs/accuracy.md``).

References
----------
Simchony, T., Chellappa, R., Shao, M. (1990), "Direct analytical methods for
solving Poisson equations in computer vision problems", IEEE TPAMI 12(5),
doi:10.1109/34.55103.
Queau, Y., Durou, J.-D., Aujol, J.-F. (2018), "Normal integration: a survey",
J. Math. Imaging Vis. 60, doi:10.1007/s10851-017-0773-x.
ISO 16610-21:2011, Geometrical product specifications - Filtration - Linear
profile filters: Gaussian filters.
"""

from __future__ import annotations

import functools
import warnings

import dask
import dask.array as da
import numpy as np
from scipy import fft, ndimage

from paintscan_dask.chunking import axis_depths, with_halo_blocks
from paintscan_dask.model.conventions import UM_PER_MM

GAUSSIAN_SIGMA_PER_CUTOFF = float(np.sqrt(np.log(2.0) / 2.0) / np.pi)
"""sigma / lambda_c of the Gaussian low-pass with 50 % transmission at lambda_c (0.1874)."""

RELIEF_GAIN_MIN_POINTS = 8
"""Twice the four unknowns of the gain fit (offset, tilt in x and y, gain)."""
RELIEF_GAIN_MAX_SE = 0.1
"""A gain known to worse than 10 % is not applied (a flat painting: no relief to measure it on)."""

LASER_FUSIONS = ("residual", "direct")
INTEGRATORS = ("dct_poisson",)
DEFAULT_OVERLAP = 128
DEFAULT_COARSE_MAX_PX = 2048
DEFAULT_MAX_SLOPE_DEG = 80.0
DEFAULT_ROBUST_ITERATIONS = 1
DEFAULT_WEIGHT_FLOOR = 1e-5
DEFAULT_SCALE_SAMPLE_PX = 1024


def _check_choice(name, value, choices):
    if value not in choices:
        raise ValueError(f"{name}={value!r}: choose one of {', '.join(map(repr, choices))}")


# ---- kernels -------------------------------------------------------------------------------

def gradients_from_normals(normal, *, max_slope_deg: float = DEFAULT_MAX_SLOPE_DEG):
    """Slopes ``p = dz/dx = -nx/nz`` and ``q = dz/dy = -ny/nz`` (dimensionless) of normals.

    Parameters
    ----------
    normal : (3, ...) array_like
        Unit normals (x, y, z), section 3 axes; NaN (or nz <= 0) marks a hole.
    max_slope_deg : float
        Steeper facets are holes too. A slope's error grows as ``1 / cos^2`` of the slant
        (33x the flat one's at 80 degrees), and the few normals estimated that steep are
        mostly wrong ones (module notes, "Holes").

    Returns
    -------
    p, q : ndarray (...) float64
        NaN at the holes. The integrators give a hole a zero slope, and the robust round
        gives its links the floor weight (``robust_poisson``).

    Examples
    --------
    >>> n = np.array([-0.6, 0.0, 0.8])[:, None, None]   # leans toward -x: the surface rises toward +x
    >>> p, q = gradients_from_normals(n)
    >>> round(float(p[0, 0]), 12), abs(float(q[0, 0]))
    (0.75, 0.0)
    """
    n = np.asarray(normal, dtype=np.float64)
    if n.shape[0] != 3:
        raise ValueError(f"normal must be (3, ...), got {n.shape}")
    nx, ny, nz = n
    with np.errstate(invalid="ignore"):
        good = np.isfinite(nx) & np.isfinite(ny) & (nz >= np.cos(np.deg2rad(max_slope_deg))) & (nz > 0)
    nz_safe = np.where(good, nz, 1.0)
    return np.where(good, -nx / nz_safe, np.nan), np.where(good, -ny / nz_safe, np.nan)


def _hole_free(a):
    """Slopes with the holes (NaN) at zero: what least squares integrates."""
    return np.nan_to_num(np.asarray(a, dtype=np.float64), nan=0.0)


def dct_poisson(p, q, *, pitch_mm: float) -> np.ndarray:
    """Least-squares height (um, mean 0) of slopes p = dz/dx, q = dz/dy by a DCT Poisson solve.

    Parameters
    ----------
    p, q : (rows, cols) array_like
        Dimensionless slopes at the pixel centres (x along columns, y along rows).
    pitch_mm : float
        Pixel pitch.

    Returns
    -------
    ndarray (rows, cols) float64
        Heights in um; exact (up to a constant) for an integrable field.

    Examples
    --------
    >>> p = np.full((4, 5), 0.01); q = np.zeros((4, 5))          # rising 1 % toward +x
    >>> z = dct_poisson(p, q, pitch_mm=0.1)
    >>> np.round(z[0], 6).tolist()                               # 1 um per 0.1 mm column
    [-2.0, -1.0, 0.0, 1.0, 2.0]
    """
    return _inverse_laplacian(_adjoint_difference(*_links(p, q, pitch_mm)))


def _links(p, q, pitch_mm):
    """The slopes averaged onto the links between pixels, in um: ``z[:, c+1] - z[:, c]``, ``z[r+1] - z[r]``."""
    p, q = _hole_free(p), _hole_free(q)
    if p.ndim != 2 or p.shape != q.shape:
        raise ValueError(f"p and q must be one 2-D shape, got {p.shape} and {q.shape}")
    h = float(pitch_mm) * UM_PER_MM
    return 0.5 * h * (p[:, 1:] + p[:, :-1]), 0.5 * h * (q[1:, :] + q[:-1, :])


def _differences(z):
    return z[:, 1:] - z[:, :-1], z[1:, :] - z[:-1, :]


def _adjoint_difference(gx, gy):
    """``D^T g`` of link values: the (negative) divergence on the pixel grid."""
    rows, cols = gy.shape[0] + 1, gx.shape[1] + 1
    div = np.zeros((rows, cols))
    div[:, :-1] -= gx
    div[:, 1:] += gx
    div[:-1, :] -= gy
    div[1:, :] += gy
    return div


def _inverse_laplacian(div, dtype=np.float64):
    """Solve ``D^T D z = div`` with the natural boundary by the DCT-II; the mean of z is 0.

    ``dtype`` float32 halves the cost of the transforms (the conjugate gradients' preconditioner,
    which need not be exact); the result is float64 either way.
    """
    spectrum = fft.dctn(np.asarray(div, dtype=dtype), type=2, norm="ortho", workers=1)
    spectrum *= _inverse_eigenvalues(div.shape, np.dtype(dtype))
    return fft.idctn(spectrum, type=2, norm="ortho", workers=1).astype(np.float64, copy=False)


@functools.lru_cache(maxsize=8)
def _inverse_eigenvalues(shape, dtype):
    """1 / the eigenvalues of ``D^T D`` on the DCT-II basis of ``shape``, 0 for the constant (read-only)."""
    rows, cols = shape
    ky = 4.0 * np.sin(np.pi * np.arange(rows) / (2 * rows)) ** 2
    kx = 4.0 * np.sin(np.pi * np.arange(cols) / (2 * cols)) ** 2
    lam = ky[:, None] + kx[None, :]
    lam[0, 0] = np.inf
    inverse = (1.0 / lam).astype(dtype)
    inverse.setflags(write=False)
    return inverse


def residual_scale_um(p, q, *, pitch_mm: float) -> float:
    """Robust sigma (um) of the link residuals ``D z - g`` of the least-squares height: 1.4826 MAD."""
    gx, gy = _links(p, q, pitch_mm)
    rx, ry = _differences(dct_poisson(p, q, pitch_mm=pitch_mm))
    return float(1.4826 * np.median(np.abs(np.concatenate([(rx - gx).ravel(), (ry - gy).ravel()]))))


def robust_poisson(p, q, *, pitch_mm: float, scale_um: float | None, iterations: int = DEFAULT_ROBUST_ITERATIONS,
                   weight_floor: float = DEFAULT_WEIGHT_FLOOR, rtol: float = 1e-4,
                   maxiter: int = 1000) -> np.ndarray:
    """Height (um, mean 0) that gives links which disagree with the rest a lower weight (Cauchy M-estimator).

    Starts from ``dct_poisson``; each of ``iterations`` rounds weights every link by
    ``w = 1 / (1 + (r / (2.385 scale_um))^2)`` (r its residual ``D z - g``; 2.385 gives 95 %
    efficiency on Gaussian residuals), floored at ``weight_floor`` (the conditioning of the solve),
    and solves the weighted least squares by conjugate gradients preconditioned with the DCT
    solver, warm-started from the last round. A wrong slope that the others contradict (curl) is
    then bridged by its neighbours instead of being spread into a bump; a consistent wall keeps
    its weight. A link to a hole (NaN in p or q) has no measured slope: it gets the floor weight.
    See Durou, Aujol, Courteille (2009) and Queau et al. (2018).
    """
    from scipy.sparse.linalg import LinearOperator, cg

    gx, gy = _links(p, q, pitch_mm)
    z = _inverse_laplacian(_adjoint_difference(gx, gy))
    shape = z.shape
    if iterations <= 0 or scale_um is None or not scale_um > 0:
        return z
    hole = ~(np.isfinite(p) & np.isfinite(q))
    hole_x, hole_y = hole[:, 1:] | hole[:, :-1], hole[1:, :] | hole[:-1, :]
    c = 2.385 * float(scale_um)
    operator = (shape[0] * shape[1],) * 2
    precondition = LinearOperator(operator, matvec=lambda r: _inverse_laplacian(r.reshape(shape), np.float32).ravel())
    for _ in range(int(iterations)):
        dx, dy = _differences(z)
        wx = np.maximum(np.where(hole_x, 0.0, 1.0 / (1.0 + ((dx - gx) / c) ** 2)), weight_floor)
        wy = np.maximum(np.where(hole_y, 0.0, 1.0 / (1.0 + ((dy - gy) / c) ** 2)), weight_floor)

        def normal_matrix(v, wx=wx, wy=wy):
            vx, vy = _differences(v.reshape(shape))
            return _adjoint_difference(wx * vx, wy * vy).ravel()

        z, info = cg(LinearOperator(operator, matvec=normal_matrix), _adjoint_difference(wx * gx, wy * gy).ravel(),
                     x0=z.ravel(), rtol=rtol, maxiter=maxiter, M=precondition)
        if info > 0:
            warnings.warn(f"robust integration: conjugate gradients stopped after {info} iterations "
                          f"short of rtol={rtol}", RuntimeWarning, stacklevel=2)
        z = z.reshape(shape)
    return z - z.mean()


def integrate(p, q, *, pitch_mm: float, method: str = "dct_poisson") -> np.ndarray:
    """Front door of the integrators (``INTEGRATORS``); see ``dct_poisson``."""
    _check_choice("method", method, INTEGRATORS)
    return dct_poisson(p, q, pitch_mm=pitch_mm)


def block_mean(a, factor: int) -> np.ndarray:
    """Mean over ``factor x factor`` blocks; a partial last block averages the pixels it has."""
    a = np.asarray(a, dtype=np.float64)
    rows, cols = a.shape
    if rows % factor == 0 and cols % factor == 0:
        return a.reshape(rows // factor, factor, cols // factor, factor).mean(axis=(1, 3))
    cr, cc = -(-rows // factor), -(-cols // factor)
    pad = np.full((cr * factor, cc * factor), np.nan)
    pad[:rows, :cols] = a
    return np.nanmean(pad.reshape(cr, factor, cc, factor), axis=(1, 3))


def upsample(coarse, factor: int, shape) -> np.ndarray:
    """Bilinear value of a coarse-cell field at fine pixel centres (edge cells extended)."""
    rows = (np.arange(shape[0]) - (factor - 1) / 2.0) / factor
    cols = (np.arange(shape[1]) - (factor - 1) / 2.0) / factor
    coarse = np.asarray(coarse, dtype=np.float64)
    # separable linear interpolation: first along rows, then columns
    def along(values, coords, axis):
        n = values.shape[axis]
        c = np.clip(coords, 0, n - 1)
        i0 = np.clip(np.floor(c).astype(int), 0, max(n - 2, 0))
        t = c - i0
        i1 = np.minimum(i0 + 1, n - 1)
        v0, v1 = np.take(values, i0, axis=axis), np.take(values, i1, axis=axis)
        shape_t = [1, 1]
        shape_t[axis] = -1
        return v0 * (1 - t.reshape(shape_t)) + v1 * t.reshape(shape_t)
    return along(along(coarse, rows, 0), cols, 1)


def _coarse_height(p, q, *, pitch_mm, factor):
    """Least-squares height of the ``factor``-block means of the slopes (holes as zero slope)."""
    return dct_poisson(block_mean(_hole_free(p), factor), block_mean(_hole_free(q), factor), pitch_mm=pitch_mm * factor)


def pinned_window(p, q, target_coarse, *, pitch_mm: float, coarse_factor: int, scale_um: float | None = None,
                  iterations: int = 0, weight_floor: float = DEFAULT_WEIGHT_FLOOR, gain: float = 1.0) -> np.ndarray:
    """Tile kernel: integrate one window and take its low frequencies from the coarse target.

    Parameters
    ----------
    p, q : (rows, cols) array_like
        Slopes on the window; its top-left pixel sits on a coarse-cell corner.
    target_coarse : (ceil(rows/f), ceil(cols/f)) array_like
        The coarse global height (plus laser correction) on the window's cells.
    scale_um, iterations, weight_floor
        The window's own solve is ``robust_poisson`` with these (plain least squares
        without a scale or with 0 iterations); the coarse one stays least squares.
    gain : float
        Relief gain g of the fine part (module notes); the target then carries the rest.

    Returns
    -------
    ndarray (rows, cols) float64
        ``g fine + upsample(target)``, ``fine = fine_part(z_w, z_cw)``: see the module notes.
    """
    f = int(coarse_factor)
    z = robust_poisson(p, q, pitch_mm=pitch_mm, scale_um=scale_um, iterations=iterations, weight_floor=weight_floor)
    z_cw = _coarse_height(p, q, pitch_mm=pitch_mm, factor=f)
    target_coarse = np.asarray(target_coarse, dtype=np.float64)
    if target_coarse.shape != z_cw.shape:
        raise ValueError(f"coarse target {target_coarse.shape} does not cover the window's cells {z_cw.shape}")
    return gain * fine_part(z, z_cw, f) + upsample(target_coarse, f, z.shape)


def fine_part(z, z_coarse, factor: int) -> np.ndarray:
    """What ``z`` holds beyond its coarse solve: ``z - upsample(z_coarse)``, less its mean.

    The coarse solve has mean 0 over its cells, ``z`` over its pixels; where the grid's last cell
    is partial (a side not a multiple of the factor) the two means differ, by an amount that
    depends on the window. Setting the fine part's own mean to 0 leaves every window's level to
    the coarse target alone, so tiles with and without a partial cell agree.
    """
    fine = z - upsample(z_coarse, factor, z.shape)
    return fine - fine.mean()


def laser_cutoff_mm(points_mm, *, cutoff_factor: float = 2.0) -> float:
    """Cut-off wavelength lambda_c (mm): ``cutoff_factor`` x the mean nearest-neighbour spacing.

    Parameters
    ----------
    points_mm : (n, 2) array_like
        Laser point positions (x_mm, y_mm), n >= 2.

    Examples
    --------
    >>> pts = [(x, y) for x in (0, 10, 20) for y in (0, 10, 20)]
    >>> laser_cutoff_mm(pts)
    20.0
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(points_mm, dtype=np.float64)[:, :2]
    if len(pts) < 2:
        raise ValueError("the cut-off needs at least 2 laser points")
    dist, _ = cKDTree(pts).query(pts, k=2)
    return float(cutoff_factor * dist[:, 1].mean())


def _spline(points_mm, values, smoothing):
    """Thin-plate spline through (x_mm, y_mm) -> value; a constant for fewer than 3 points."""
    from scipy.interpolate import RBFInterpolator

    if len(values) < 3:
        mean = float(np.mean(values))
        return lambda xy: np.full(len(xy), mean)
    return RBFInterpolator(points_mm, values, kernel="thin_plate_spline", smoothing=smoothing, degree=1)


def laser_correction(misfit_points, shape, *, pitch_mm: float, cutoff_mm: float,
                     smoothing: float = 0.0) -> np.ndarray:
    """Low-passed thin-plate spline of misfits (x_mm, y_mm, um) on a grid of pitch ``pitch_mm``.

    Returns the (rows, cols) field ``LP(spline)`` in um, where LP is the
    Gaussian of ``sigma = 0.187 cutoff_mm`` (``gaussian_lowpass``: a plane passes unchanged).
    """
    pts = np.asarray(misfit_points, dtype=np.float64)
    rows, cols = shape
    yy, xx = np.meshgrid(np.arange(rows) * pitch_mm, np.arange(cols) * pitch_mm, indexing="ij")
    spline = _spline(pts[:, :2], pts[:, 2], smoothing)
    field = spline(np.column_stack([xx.ravel(), yy.ravel()])).reshape(shape)
    sigma_px = GAUSSIAN_SIGMA_PER_CUTOFF * cutoff_mm / pitch_mm
    return gaussian_lowpass(field, sigma_px)


def gaussian_lowpass(field, sigma_px: float) -> np.ndarray:
    """Gaussian low-pass that keeps a plane exactly: the LS plane is taken out, the rest filtered
    (reflecting at the edges) and the plane put back, so edges do not bend a tilt."""
    field = np.asarray(field, dtype=np.float64)
    rows, cols = field.shape
    yy, xx = np.meshgrid(np.linspace(-1, 1, rows), np.linspace(-1, 1, cols), indexing="ij")
    X = np.column_stack([np.ones(field.size), xx.ravel(), yy.ravel()])
    coef, *_ = np.linalg.lstsq(X, field.ravel(), rcond=None)
    plane = (X @ coef).reshape(field.shape)
    return plane + ndimage.gaussian_filter(field - plane, sigma_px, mode="reflect", truncate=4.0)


def _bilinear(z, rc):
    return ndimage.map_coordinates(z, [rc[:, 0], rc[:, 1]], order=1, mode="nearest")


def _laser_points(laser, shape, pitch_mm):
    laser = np.asarray(laser, dtype=np.float64)
    if laser.ndim != 2 or laser.shape[1] != 3:
        raise ValueError(f"laser heights must be (n, 3) rows of x_mm, y_mm, height_um, got {laser.shape}")
    rc = laser[:, [1, 0]] / pitch_mm  # (row, col) in px
    inside = np.all(np.isfinite(laser), axis=1) & (rc[:, 0] >= 0) & (rc[:, 0] <= shape[0] - 1) \
        & (rc[:, 1] >= 0) & (rc[:, 1] <= shape[1] - 1)
    if not inside.all():
        warnings.warn(f"{int((~inside).sum())} laser point(s) outside the painting or not finite: ignored",
                      stacklevel=3)
    return laser[inside], rc[inside]


def fit_relief_gain(misfit, relief, xy_mm):
    """Least-squares gain g and its standard error from misfits at the laser points (module notes).

    ``misfit`` (n,) = laser height - integrated height, ``relief`` (n,) = HP(z) there, ``xy_mm`` (n, 2):
    the model ``misfit = a + b x + c y + (g - 1) relief``. Returns ``(1.0, nan)`` with fewer than
    ``RELIEF_GAIN_MIN_POINTS`` points.
    """
    misfit, relief, xy = (np.asarray(a, dtype=np.float64) for a in (misfit, relief, xy_mm))
    if len(misfit) < RELIEF_GAIN_MIN_POINTS:
        return 1.0, float("nan")
    design = np.column_stack([np.ones(len(misfit)), xy - xy.mean(axis=0), relief])
    coef, *_ = np.linalg.lstsq(design, misfit, rcond=None)
    dof = len(misfit) - design.shape[1]
    sigma2 = float(np.sum((misfit - design @ coef) ** 2)) / dof
    covariance = sigma2 * np.linalg.pinv(design.T @ design)
    return 1.0 + float(coef[-1]), float(np.sqrt(max(covariance[-1, -1], 0.0)))


def coarse_target(z_coarse, laser, *, pitch_mm, coarse_factor, fine_shape, fusion, cutoff_mm,
                  cutoff_factor, smoothing, fine_heights_at, relief_gain=None):
    """The coarse target (module notes) and ``{"cutoff_mm", "relief_gain"[, "relief_gain_se"]}``.

    With a relief gain g the target is ``g z_c + (1 - g) LP(z_c)`` plus the laser correction, for
    windows pinned with ``pinned_window(..., gain=g)``. ``relief_gain=None`` fits g from the points
    (residual fusion; direct fusion keeps g = 1).
    """
    info = {"cutoff_mm": None, "relief_gain": 1.0 if relief_gain is None else float(relief_gain)}
    if laser is None or len(laser) == 0:
        return z_coarse, info
    pts, rc = _laser_points(laser, fine_shape, pitch_mm)
    if len(pts) == 0:
        return z_coarse, info
    if cutoff_mm is None:
        cutoff_mm = laser_cutoff_mm(pts[:, :2], cutoff_factor=cutoff_factor) if len(pts) >= 2 else np.inf
    info["cutoff_mm"] = cutoff_mm
    f = coarse_factor
    coarse_pitch = pitch_mm * f
    if fusion == "residual":
        fine = fine_heights_at(rc)
        misfit = pts[:, 2] - fine
        base = np.zeros_like(z_coarse)
        if np.isfinite(cutoff_mm):
            low = gaussian_lowpass(z_coarse, GAUSSIAN_SIGMA_PER_CUTOFF * cutoff_mm / coarse_pitch)
            low_at = _bilinear(low, (rc - (f - 1) / 2.0) / f)
            if relief_gain is None:
                gain, se = fit_relief_gain(misfit, fine - low_at, pts[:, :2])
                if np.isfinite(se):
                    info["relief_gain_se"] = se
                info["relief_gain"] = gain if gain > 0 and se <= RELIEF_GAIN_MAX_SE else 1.0
            gain = info["relief_gain"]
            misfit = misfit - (gain - 1.0) * (fine - low_at)
            z_coarse = gain * z_coarse + (1.0 - gain) * low
    else:  # direct: spline of the heights, minus the coarse map (both low-passed)
        if relief_gain not in (None, 1.0):
            raise ValueError("relief_gain applies to laser_fusion='residual' only")
        misfit = pts[:, 2]
        base = z_coarse
    # coarse cell centres sit at fine (f - 1) / 2 + k f: shift the points into coarse-grid mm
    origin_mm = (f - 1) / 2.0 * pitch_mm
    cpts = np.column_stack([pts[:, 0] - origin_mm, pts[:, 1] - origin_mm, misfit])
    if not np.isfinite(cutoff_mm):
        correction = np.full(z_coarse.shape, float(np.mean(misfit)))
    else:
        correction = laser_correction(cpts, z_coarse.shape, pitch_mm=coarse_pitch, cutoff_mm=cutoff_mm,
                                      smoothing=smoothing)
    if fusion == "direct":
        sigma_px = GAUSSIAN_SIGMA_PER_CUTOFF * cutoff_mm / coarse_pitch if np.isfinite(cutoff_mm) else None
        low = (gaussian_lowpass(base, sigma_px) if sigma_px else
               np.full(base.shape, base.mean()))
        correction = correction - low
    return z_coarse + correction, info


# ---- the whole painting --------------------------------------------------------------------

def default_coarse_factor(shape, *, coarse_max_px: int = DEFAULT_COARSE_MAX_PX) -> int:
    """The smallest power of two (>= 2) that brings the coarse grid within ``coarse_max_px`` a side."""
    f = 2
    while max(shape) / f > coarse_max_px:
        f *= 2
    return f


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
    _check_choice("laser_fusion", laser_fusion, LASER_FUSIONS)
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    f = coarse_factor or default_coarse_factor(p.shape)
    if robust_iterations and scale_um is None:
        scale_um = sample_residual_scale(p, q, pitch_mm=pitch_mm)
    z = robust_poisson(p, q, pitch_mm=pitch_mm, scale_um=scale_um, iterations=robust_iterations,
                       weight_floor=weight_floor)
    z_c = _coarse_height(p, q, pitch_mm=pitch_mm, factor=f)
    target, fusion = coarse_target(z_c, laser, pitch_mm=pitch_mm, coarse_factor=f, fine_shape=p.shape,
                                   fusion=laser_fusion, cutoff_mm=cutoff_mm, cutoff_factor=cutoff_factor,
                                   smoothing=smoothing, fine_heights_at=lambda rc: _bilinear(z, rc),
                                   relief_gain=relief_gain)
    if target is not z_c:
        z = fusion["relief_gain"] * fine_part(z, z_c, f) + upsample(target, f, z.shape)
    return z, {"coarse_factor": f, **fusion, "robust_scale_um": scale_um}


def sample_residual_scale(p, q, *, pitch_mm: float, size: int = DEFAULT_SCALE_SAMPLE_PX) -> float:
    """``residual_scale_um`` of the central ``size`` x ``size`` px of the slope maps (NumPy or dask)."""
    rows, cols = p.shape
    r0, c0 = max(0, (rows - size) // 2), max(0, (cols - size) // 2)
    window = (slice(r0, r0 + size), slice(c0, c0 + size))
    pw, qw = da.compute(p[window], q[window]) if isinstance(p, da.Array) else (p[window], q[window])
    return residual_scale_um(pw, qw, pitch_mm=pitch_mm)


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


def _stage_pinned(p, q, target, *, pitch_mm, coarse_factor, halo, blend, core_chunks, window, block_info=None):
    """map_overlap stage 1: pinned solution of the window, kept on the chunk + ``blend`` px."""
    info = block_info[0]
    loc, nblocks = info["chunk-location"], info["num-chunks"]
    z = pinned_window(p, q, target, pitch_mm=pitch_mm, coarse_factor=coarse_factor, **window)
    lo = [loc[a] > 0 for a in range(2)]
    hi = [loc[a] < nblocks[a] - 1 for a in range(2)]
    core = [core_chunks[a][loc[a]] for a in range(2)]
    sl = tuple(slice(halo * lo[a] - blend * lo[a], halo * lo[a] + core[a] + blend * hi[a]) for a in range(2))
    return z[sl]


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
        See the module notes.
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
        Gain of the relief shorter than the cut-off (module notes); default: fitted to the
        laser points (residual fusion), 1 where they do not determine it.
    return_info : bool
        Also return a dict (coarse factor, cut-off, relief gain and its standard error,
        overlap, blend, robust scale).

    Returns
    -------
    dask.array.Array (y, x) float32
        Height in um, in the blocks of ``chunking.halo_blocks``. Building it runs the coarse
        global solve (a small computation: block means of the slopes) now.
    """
    from dask.base import tokenize

    _check_choice("laser_fusion", laser_fusion, LASER_FUSIONS)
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
        return block_mean(_hole_free(a), f)
    pc, qc = da.compute(p.map_blocks(bmean, chunks=coarse_chunks, dtype=np.float64),
                        q.map_blocks(bmean, chunks=coarse_chunks, dtype=np.float64))
    z_c = dct_poisson(pc, qc, pitch_mm=pitch_mm * f)
    if robust_iterations and scale_um is None:
        scale_um = sample_residual_scale(p, q, pitch_mm=pitch_mm)
    robust = {"scale_um": scale_um, "iterations": int(robust_iterations), "weight_floor": float(weight_floor)}

    def heights_in(pw, qw, tw, rc):
        zw = pinned_window(pw, qw, tw, pitch_mm=pitch_mm, coarse_factor=f, **robust)
        return _bilinear(zw, np.asarray(rc, dtype=np.float64))

    def heights_at(rc):
        """The tiled solution at points (row, col), from pinned windows of 2 ``half`` px a side on a grid
        of step ``half``, clamped inside the painting: each point takes the window it sits nearest the
        middle of, at least ``half / 2 >= depth`` px from any edge inside the painting (the tiles' halo),
        and points share windows (on a painting of at most 2 ``half`` px a side, one for all)."""
        half = max(256, 2 * depth) // f * f

        def origin(v, size):
            last = max(0, size - 2 * half) // f * f
            return min(max(0, int(round((v - half) / half))) * half, last)

        windows = {}
        for i, (r, c) in enumerate(rc):
            r0, c0 = origin(r, p.shape[0]), origin(c, p.shape[1])
            key = (r0, min(p.shape[0], r0 + 2 * half), c0, min(p.shape[1], c0 + 2 * half))
            windows.setdefault(key, []).append(i)
        jobs = []
        for (r0, r1, c0, c1), members in windows.items():
            tw = z_c[r0 // f:-(-r1 // f), c0 // f:-(-c1 // f)]
            local = [(rc[i][0] - r0, rc[i][1] - c0) for i in members]
            jobs.append(dask.delayed(heights_in)(p[r0:r1, c0:c1], q[r0:r1, c0:c1], tw, local))
        out = np.empty(len(rc), dtype=np.float64)
        for members, values in zip(windows.values(), dask.compute(*jobs)):
            out[members] = values
        return out

    target, fusion = coarse_target(z_c, laser, pitch_mm=pitch_mm, coarse_factor=f, fine_shape=p.shape,
                                   fusion=laser_fusion, cutoff_mm=cutoff_mm, cutoff_factor=cutoff_factor,
                                   smoothing=smoothing, fine_heights_at=heights_at, relief_gain=relief_gain)
    target_da = da.from_array(target, chunks=coarse_chunks, name="paintscan-coarse-height-" + tokenize(target))
    pinning = {**robust, "gain": fusion["relief_gain"]}

    ext_chunks = tuple(tuple(s + blend * (i > 0) + blend * (i < len(sizes) - 1) for i, s in enumerate(sizes))
                       for sizes in p.chunks)
    token = tokenize(p, q, target, pitch_mm, f, depth, pinning)
    fine_depth = axis_depths(p.chunks, depth)
    pinned = da.map_overlap(
        _stage_pinned, p, q, target_da,
        depth=[fine_depth] * 2 + [{axis: d // f for axis, d in fine_depth.items()}],
        boundary="none", trim=False, chunks=ext_chunks, dtype=np.float64, align_arrays=False,
        pitch_mm=pitch_mm, coarse_factor=f, halo=depth, blend=blend, core_chunks=p.chunks, window=pinning,
        name="paintscan-height-tiles-" + token)
    height = da.map_overlap(
        _stage_blend, pinned, depth=axis_depths(p.chunks, blend), boundary="none", trim=False, chunks=p.chunks,
        dtype=np.float32, blend=blend, core_chunks=p.chunks, name="paintscan-height-" + token)
    if return_info:
        return height, {"coarse_factor": f, **fusion, "overlap": depth, "blend_px": 2 * blend,
                        "robust_iterations": int(robust_iterations), "robust_scale_um": scale_um,
                        "weight_floor": float(weight_floor)}
    return height


# ---- figures (Fig. 10) ----------------------------------------------------------------------

def plot_height(height, *, pitch_mm: float, truth=None, laser=None, stride: int | None = None, path=None):
    """A figure like the paper's Fig. 10: the height as a 3-D mesh (red), truth (black) if given.

    ``stride`` thins the mesh (default: ~60 lines a side); ``laser`` points are
    drawn as dots. Returns the matplotlib Figure; saved to ``path`` if given.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    z = np.asarray(height, dtype=np.float64)
    stride = stride or max(1, max(z.shape) // 60)
    rows, cols = np.mgrid[0:z.shape[0]:stride, 0:z.shape[1]:stride]
    fig = plt.figure(figsize=(7, 5))
    ax = fig.add_subplot(projection="3d")
    ax.plot_wireframe(cols * pitch_mm, rows * pitch_mm, z[::stride, ::stride], color="red", linewidth=0.4,
                      label="estimated")
    if truth is not None:
        t = np.asarray(truth, dtype=np.float64)
        ax.plot_wireframe(cols * pitch_mm, rows * pitch_mm, t[::stride, ::stride], color="black",
                          linewidth=0.3, label="truth")
    if laser is not None:
        pts = np.asarray(laser)
        ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], color="blue", s=12, label="laser")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("height (um)")
    ax.invert_yaxis()  # y runs down the painting (section 3)
    ax.legend(loc="upper left")
    if path is not None:
        fig.savefig(path, dpi=120, bbox_inches="tight")
    return fig


def synthetic_relief(shape, *, pitch_mm: float, seed: int = 0, n_strokes: int = 80) -> np.ndarray:
    """A procedural painting relief (um) for tests and benchmarks: sag + tilt + impasto strokes.

    A low-frequency canvas sag (~250 um) and tilt, and elongated strokes
    with ridges across them (up to ~200 um, walls a few px wide): several
    hundred um of relief, smooth enough that central differences give its
    exact normals. Deterministic in ``seed``.
    """
    rng = np.random.default_rng(seed)
    rows, cols = shape
    y = (np.arange(rows)[:, None] + 0.0) / max(rows, cols)
    x = (np.arange(cols)[None, :] + 0.0) / max(rows, cols)
    z = 250.0 * np.sin(np.pi * x) * np.sin(np.pi * y) + 60.0 * x - 30.0 * y
    scale_px = max(rows, cols)
    for _ in range(n_strokes):
        cx, cy = rng.uniform(0, 1, 2) * [cols / scale_px, rows / scale_px]
        angle = rng.uniform(0, np.pi)
        length = rng.uniform(0.03, 0.15)
        width = max(rng.uniform(0.004, 0.015), 6.0 / scale_px)
        amp = rng.uniform(30, 200)
        ridges = rng.integers(2, 6)
        reach = 0.75 * length + 2.5 * width  # beyond it the stroke is < 1e-6 of its height
        r0, r1 = (max(0, int((cy - reach) * scale_px)), min(rows, int((cy + reach) * scale_px) + 1))
        c0, c1 = (max(0, int((cx - reach) * scale_px)), min(cols, int((cx + reach) * scale_px) + 1))
        if r0 >= r1 or c0 >= c1:
            continue
        xs, ys = x[:, c0:c1], y[r0:r1]
        u = (xs - cx) * np.cos(angle) + (ys - cy) * np.sin(angle)
        v = -(xs - cx) * np.sin(angle) + (ys - cy) * np.cos(angle)
        body = np.exp(-0.5 * (u / (length / 2)) ** 8) * np.exp(-0.5 * (v / width) ** 4)
        ridge = 1.0 - 0.3 * (0.5 - 0.5 * np.cos(np.pi * ridges * v / width))
        z[r0:r1, c0:c1] += amp * body * ridge
    return z
