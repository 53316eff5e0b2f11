"""Surface height from slopes on one tile: least squares by DCT, a robust reweighting, pinned windows.

Slopes (``gradients_from_normals``): ``p = dz/dx = -nx/nz``, ``q = dz/dy = -ny/nz`` in the axes of
docs/conventions.md; NaN marks a hole.

Least squares (``dct_poisson``). The height z (um) at the pixel centres minimises
``sum (z[r, c+1] - z[r, c] - gx)^2 + sum (z[r+1, c] - z[r, c] - gy)^2``, the slopes averaged onto
the links between pixels, ``gx = h (p[r, c] + p[r, c+1]) / 2`` (h the pitch in um). Its normal
equations ``D^T D z = D^T g`` are the 5-point Poisson equation with the natural (Neumann) boundary,
which the DCT-II diagonalises: no periodic wrap, and exact (up to a constant) for an integrable
field. The mean of z is 0. A hole is integrated as a zero slope.

Robust reweighting (``robust_poisson``). Each round gives every link the Cauchy weight
``w = 1 / (1 + (r / 2.385 s)^2)`` of its residual ``r = D z - g`` (s the robust residual scale,
1.4826 MAD of the residuals, ``residual_scale_um``), the floor weight on a link that touches a hole,
and solves ``D^T W D z = D^T W g`` by conjugate gradients preconditioned with the DCT solver. A slope
that the others contradict is then bridged by its neighbours instead of spread into a bump; a hole's
height comes from the paths around it.

Pinned windows (``pinned_window``). A window solved alone lacks the painting's low frequencies; they
come from a coarse target on ``f x f`` blocks: ``z = g fine + up(target)``, ``fine = z_w - up(z_cw)``
less its mean, with z_w the window's own solve, z_cw the least-squares solve of its block-averaged
slopes (``coarse_height``), ``up`` bilinear upsampling and g the relief gain
(``kernels.laser_fusion``). The stage (``stages.height``) builds the target and blends the windows.

References
----------
Simchony, T., Chellappa, R., Shao, M. (1990), "Direct analytical methods for solving Poisson
equations in computer vision problems", IEEE TPAMI 12(5), doi:10.1109/34.55103.
Durou, J.-D., Aujol, J.-F., Courteille, F. (2009), "Integrating the normal field of a surface in
the presence of discontinuities", EMMCVPR 2009, LNCS 5681.
Queau, Y., Durou, J.-D., Aujol, J.-F. (2018), "Normal integration: a survey", J. Math. Imaging
Vis. 60, doi:10.1007/s10851-017-0773-x.
"""

from __future__ import annotations

import functools
import warnings

import numba
import numpy as np
from scipy import fft, ndimage

from paintscan_dask.model.conventions import UM_PER_MM

DEFAULT_MAX_SLOPE_DEG = 80.0
"""Steeper normals are holes: the few estimated that steep are mostly wrong ones (median error
19-38 degrees on 14 simulated paintings, docs/accuracy.md), and a slope's error grows as
``1 / cos^2`` of the slant (33x the flat one's at 80 degrees)."""

DEFAULT_ROBUST_ITERATIONS = 1
"""One reweighting round: mean / largest height error 10.7 / 160 um against 13.2 / 184 um by least
squares on a 2048 px painting (seed 8513); three rounds give 10.0 / 159 um in three times the time."""

DEFAULT_CG_RTOL = 1e-3
"""Relative residual at which the robust round's conjugate gradients stop: 19 iterations on a 768 px
window against 67 at 1e-4, and the same height error on a 2048 px painting (seed 4242: mean / largest
9.17 / 109 um against 9.18 / 111 um)."""

DEFAULT_WEIGHT_FLOOR = 1e-5
"""Floor of the robust weights, for the conditioning of the conjugate gradients; a higher one lets
a wrong normal pull its neighbours: largest height error 142 / 117 um (lamps same side / opposite,
seed 8621) against 162 / 126 um at 1e-3, the means unchanged, in twice the time."""


def gradients_from_normals(normal, *, max_slope_deg: float = DEFAULT_MAX_SLOPE_DEG):
    """Slopes ``p = dz/dx = -nx/nz`` and ``q = dz/dy = -ny/nz`` (dimensionless) of normals.

    Parameters
    ----------
    normal : (3, ...) array_like
        Unit normals (x, y, z), axes of docs/conventions.md; NaN (or nz <= 0) marks a hole.
    max_slope_deg : float
        Steeper facets are holes too (``DEFAULT_MAX_SLOPE_DEG``).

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


def hole_free(a):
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
    p, q = hole_free(p), hole_free(q)
    if p.ndim != 2 or p.shape != q.shape:
        raise ValueError(f"p and q must be one 2-D shape, got {p.shape} and {q.shape}")
    h = float(pitch_mm) * UM_PER_MM
    return 0.5 * h * (p[:, 1:] + p[:, :-1]), 0.5 * h * (q[1:, :] + q[:-1, :])


def _differences(z):
    """``D z``: the height change along every link, along rows and along columns."""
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
    values = np.array(div, dtype=dtype)
    spectrum = fft.dctn(values, type=2, norm="ortho", workers=1, overwrite_x=True)
    spectrum *= _inverse_eigenvalues(div.shape, np.dtype(dtype))
    return fft.idctn(spectrum, type=2, norm="ortho", workers=1, overwrite_x=True).astype(np.float64, copy=False)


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
                   weight_floor: float = DEFAULT_WEIGHT_FLOOR, rtol: float = DEFAULT_CG_RTOL,
                   maxiter: int = 1000, compiled: bool = True) -> np.ndarray:
    """Height (um, mean 0) that gives links which disagree with the rest a lower weight (Cauchy M-estimator).

    Starts from ``dct_poisson``; each of ``iterations`` rounds weights every link by
    ``w = 1 / (1 + (r / (2.385 scale_um))^2)`` (r its residual ``D z - g``; 2.385 gives 95 %
    efficiency on Gaussian residuals), floored at ``weight_floor`` (the conditioning of the solve),
    and solves the weighted least squares by conjugate gradients preconditioned with the DCT
    solver, warm-started from the last round, until ``|D^T W (g - D z)| <= rtol |D^T W g|``. A wrong
    slope that the others contradict (curl) is then bridged by its neighbours instead of being
    spread into a bump; a consistent wall keeps its weight. A link to a hole (NaN in p or q) has no
    measured slope: it gets the floor weight. Without a positive ``scale_um`` or with 0
    ``iterations``: ``dct_poisson``. ``compiled`` runs the conjugate gradients in fused numba loops
    (``_pcg``); ``False`` runs scipy's ``cg``, the reference (the same iterations, to rounding).
    See Durou, Aujol, Courteille (2009) and Queau et al. (2018).
    """
    gx, gy = _links(p, q, pitch_mm)
    z = _inverse_laplacian(_adjoint_difference(gx, gy))
    if iterations <= 0 or scale_um is None or not scale_um > 0:
        return z
    hole = ~(np.isfinite(p) & np.isfinite(q))
    hole_x, hole_y = hole[:, 1:] | hole[:, :-1], hole[1:, :] | hole[:-1, :]
    c = 2.385 * float(scale_um)
    solve = _pcg if compiled else _scipy_cg
    for _ in range(int(iterations)):
        dx, dy = _differences(z)
        wx = np.maximum(np.where(hole_x, 0.0, 1.0 / (1.0 + ((dx - gx) / c) ** 2)), weight_floor)
        wy = np.maximum(np.where(hole_y, 0.0, 1.0 / (1.0 + ((dy - gy) / c) ** 2)), weight_floor)
        z, info = solve(wx, wy, _adjoint_difference(wx * gx, wy * gy), z, rtol=rtol, maxiter=maxiter)
        if info > 0:
            warnings.warn(f"robust integration: conjugate gradients stopped after {info} iterations "
                          f"short of rtol={rtol}", RuntimeWarning, stacklevel=2)
    return z - z.mean()


def _scipy_cg(wx, wy, b, z, *, rtol, maxiter):
    """``D^T W D z = b`` (W the link weights wx, wy) by scipy's preconditioned conjugate gradients from z."""
    from scipy.sparse.linalg import LinearOperator, cg

    shape = z.shape
    operator = (z.size,) * 2

    def normal_matrix(v):
        vx, vy = _differences(v.reshape(shape))
        return _adjoint_difference(wx * vx, wy * vy).ravel()

    precondition = LinearOperator(operator, matvec=lambda r: _inverse_laplacian(r.reshape(shape), np.float32).ravel())
    z, info = cg(LinearOperator(operator, matvec=normal_matrix), b.ravel(), x0=z.ravel(), rtol=rtol, maxiter=maxiter,
                 M=precondition)
    return z.reshape(shape), info


def _pcg(wx, wy, b, z, *, rtol, maxiter):
    """``_scipy_cg``'s iterations (the same updates and stopping rule), each vector step one fused loop.

    Returns the solution and 0, or ``maxiter`` if it stopped short of ``rtol``.
    """
    z = np.array(z, dtype=np.float64)
    r = np.empty_like(z)
    _weighted_laplacian(z, wx, wy, r)
    r = b - r
    threshold = rtol * np.sqrt(_dot(b, b))
    if threshold == 0.0:
        return b.copy(), 0
    direction = np.zeros_like(z)
    product = np.empty_like(z)
    rho_prev = 1.0
    rr = _dot(r, r)
    for _ in range(int(maxiter)):
        if np.sqrt(rr) < threshold:
            return z, 0
        pre = _inverse_laplacian(r, np.float32)
        rho = _dot(r, pre)
        _update_direction(direction, pre, rho / rho_prev)
        alpha = rho / _weighted_laplacian(direction, wx, wy, product)
        rr = _step(z, r, direction, product, alpha)
        rho_prev = rho
    return z, int(maxiter)


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _weighted_laplacian(v, wx, wy, out):
    """``out = D^T W D v`` (the weighted 5-point Laplacian, natural boundary); returns ``v . out``."""
    rows, cols = v.shape
    total = 0.0
    for i in range(rows):
        for j in range(cols):
            x = v[i, j]
            s = 0.0
            if j > 0:
                s += wx[i, j - 1] * (x - v[i, j - 1])
            if j < cols - 1:
                s += wx[i, j] * (x - v[i, j + 1])
            if i > 0:
                s += wy[i - 1, j] * (x - v[i - 1, j])
            if i < rows - 1:
                s += wy[i, j] * (x - v[i + 1, j])
            out[i, j] = s
            total += x * s
    return total


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _dot(a, b):
    """``sum(a * b)`` of two arrays of one shape."""
    a, b = a.ravel(), b.ravel()
    total = 0.0
    for k in range(a.size):
        total += a[k] * b[k]
    return total


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _update_direction(direction, pre, beta):
    """``direction = pre + beta direction`` in place."""
    d, z = direction.ravel(), pre.ravel()
    for k in range(d.size):
        d[k] = z[k] + beta * d[k]


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _step(x, r, direction, product, alpha):
    """``x += alpha direction``, ``r -= alpha product`` in place; returns ``r . r``."""
    xs, rs, d, ad = x.ravel(), r.ravel(), direction.ravel(), product.ravel()
    total = 0.0
    for k in range(xs.size):
        xs[k] += alpha * d[k]
        rs[k] -= alpha * ad[k]
        total += rs[k] * rs[k]
    return total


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


def upsample(coarse, factor: int, shape, *, origin_px=(0, 0)) -> np.ndarray:
    """Bilinear value of a coarse-cell field at fine pixel centres (edge cells extended).

    The fine pixel (i, j) sits at ``origin_px + (i, j)`` px from the corner of the first coarse cell:
    coarse coordinate ``(origin_px + i - (factor - 1) / 2) / factor``.
    """
    rows = (np.arange(shape[0]) + origin_px[0] - (factor - 1) / 2.0) / factor
    cols = (np.arange(shape[1]) + origin_px[1] - (factor - 1) / 2.0) / factor
    coarse = np.asarray(coarse, dtype=np.float64)

    # separable linear interpolation: first along rows, then columns
    def along(values, coords, axis):
        """Linear interpolation of ``values`` at ``coords`` along one axis."""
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


def bilinear_at(z, rc):
    """Bilinear value of ``z`` at points ``rc`` (n, 2) of (row, col) in px, edges extended."""
    return ndimage.map_coordinates(z, [rc[:, 0], rc[:, 1]], order=1, mode="nearest")


def coarse_height(p, q, *, pitch_mm, factor):
    """Least-squares height of the ``factor``-block means of the slopes (holes as zero slope)."""
    return dct_poisson(block_mean(hole_free(p), factor), block_mean(hole_free(q), factor), pitch_mm=pitch_mm * factor)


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
        As in ``window_fine_part``.
    gain : float
        Relief gain g of the fine part (``kernels.laser_fusion``); the target then carries the rest.

    Returns
    -------
    ndarray (rows, cols) float64
        ``g fine + upsample(target)``, ``fine = window_fine_part(p, q)`` (module notes).
    """
    f = int(coarse_factor)
    target_coarse = np.asarray(target_coarse, dtype=np.float64)
    cells = tuple(-(-n // f) for n in np.shape(p))
    if target_coarse.shape != cells:
        raise ValueError(f"coarse target {target_coarse.shape} does not cover the window's cells {cells}")
    fine = window_fine_part(p, q, pitch_mm=pitch_mm, coarse_factor=f, scale_um=scale_um, iterations=iterations,
                            weight_floor=weight_floor)
    return gain * fine + upsample(target_coarse, f, fine.shape)


def window_fine_part(p, q, *, pitch_mm: float, coarse_factor: int, scale_um: float | None = None,
                     iterations: int = 0, weight_floor: float = DEFAULT_WEIGHT_FLOOR) -> np.ndarray:
    """What one window's solve holds beyond its coarse solve: ``fine_part(z_w, z_cw)`` (module notes).

    ``z_w`` is ``robust_poisson`` of the window with ``scale_um``, ``iterations``, ``weight_floor``
    (plain least squares without a scale or with 0 iterations), ``z_cw`` the least-squares
    ``coarse_height`` of its ``coarse_factor`` blocks; the window's top-left pixel sits on a
    coarse-cell corner. Returns (rows, cols) float64 um, mean 0; it does not depend on the target.
    """
    f = int(coarse_factor)
    z = robust_poisson(p, q, pitch_mm=pitch_mm, scale_um=scale_um, iterations=iterations, weight_floor=weight_floor)
    return fine_part(z, coarse_height(p, q, pitch_mm=pitch_mm, factor=f), f)


def fine_part(z, z_coarse, factor: int) -> np.ndarray:
    """What ``z`` holds beyond its coarse solve: ``z - upsample(z_coarse)``, less its mean.

    The coarse solve has mean 0 over its cells, ``z`` over its pixels; where the grid's last cell
    is partial (a side not a multiple of the factor) the two means differ, by an amount that
    depends on the window. Setting the fine part's own mean to 0 leaves every window's level to
    the coarse target alone, so tiles with and without a partial cell agree.
    """
    fine = z - upsample(z_coarse, factor, z.shape)
    return fine - fine.mean()
