"""Surface normals and albedo by masked Lambertian photometric stereo (Eq. 7-10), on one tile.

- ``luminance``: each (direction, lamp) observation's RGB -> one luminance, with per-lamp weights
  from ``luminance_weights`` (Eq. 7-8);
- ``photometric_stereo``: per pixel, least squares over that pixel's valid observations only
  (Eq. 9), with one albedo per lamp (default) or one shared albedo (the paper's Eq. 9 as written);
- ``normals_from_observations``: both on one tile (D, L, 3, ty, tx) -> (4, ty, tx); the stage maps
  it over the painting (``stages.normals``).

How one lamp's RGB becomes a luminance
--------------------------------------
Eq. 8 sums all six bands, but the two lamps are different observations: in the *opposite*
geometry they light the pixel from opposite sides, and even in the *same* geometry one of them may
be spoiled (shadow, highlight) when the other is not. So every (direction, lamp) pair is its own
observation and its luminance uses that lamp's three bands only. Any fixed linear combination
``I = w_k . rho_k`` of lamp k's white-normalised bands is Lambertian with an albedo of its own,
``I_jk = a_k n . l_jk / cos(i_k)`` with ``a_k = w_k . (H_k s)`` (white normalisation divides by the
flat white paper's ``cos i``). The normal therefore never depends on the weights, as long as each
lamp has its own albedo ``a_k``. The weights decide only what the albedo means: V(lambda) fitted by
each lamp's own three responses (Eq. 7 per lamp), scaled by ``1 / sum V d_lambda`` (the ``w`` of
Eq. 8). Each lamp's albedo then approximates the paint's luminance factor (0..1); the blue lamp's
fit is rougher (little long-wave light), so the reported albedo is the first (white) lamp's by
default.

Photometric stereo with one albedo per lamp
-------------------------------------------
Per pixel, with lamp k's valid observations ``I_k`` (m_k values), light rows ``L_k`` (m_k x 3) and
0/1 weights ``W_k`` (the validity mask), accumulate ``A_k = L_k^T W_k L_k``, ``y_k = L_k^T W_k I_k``
and ``s_k = I_k^T W_k I_k``. The model is ``I_k = a_k L_k n`` with a common unit ``n``. Eliminating
each ``a_k`` from the scale-free (relative) misfit, i.e. the distance of ``L_k n`` from the line
spanned by ``I_k``, gives

    min_{|n|=1}  sum_k || (1 - e_k e_k^T) W_k L_k n ||^2,   e_k = W_k I_k / |W_k I_k|
      = n^T M n,   M = sum_k (A_k - y_k y_k^T / s_k),

so ``n`` is the eigenvector of the 3 x 3 matrix ``M`` with the smallest eigenvalue (exact on
noise-free data; it is the joint fit after normalising each lamp's luminance by its own albedo).
``refine`` alternating least-squares steps then minimise the absolute misfit
``sum_k |I_k - a_k L_k n|^2`` (given n: ``a_k = n.y_k / n^T A_k n``; given the a_k:
``(sum_k a_k^2 A_k) n = sum_k a_k y_k``), each step lowering it. With one lamp, or both lamps
sharing every light and mask, this is the plain Eq. 9 solution ``n ~ A^-1 y``.

Conditioning: a pixel is NaN unless its valid lights hold 3 non-coplanar ones
(``lambda_min / lambda_max`` of ``G = sum_k A_k`` at least ``min_rcond``) and the per-lamp albedos
leave ``n`` determined (the second eigenvalue of ``M``, over ``lambda_max(G)``, at least
``min_rcond``: two lights of one lamp and one of the other, say, are not enough). Normals facing
away from the sensor (nz <= 0) are NaN too, and so are normals that contradict their own data: a
valid observation that is not black says its light reaches the facet, so ``l . n > 0`` for it (a
normal estimated steeper than the truth, from the few lights left on a wall, breaks this).

References
----------
Woodham, R. J. (1980), "Photometric method for determining surface orientation from multiple
images", Opt. Eng. 19(1), doi:10.1117/12.7972479.
Tominaga et al., "Estimation of surface properties for art paintings using a six-band scanner",
Eq. 7-10.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from paintscan_dask.model.instrument import fit_luminance
from paintscan_dask.parameters import check_choice

ALBEDO_MODELS = ("per_lamp", "shared")
DEFAULT_MIN_RCOND = 1e-3
"""Smallest accepted eigenvalue ratio: three distinct Eq. 10 lights give >= 0.007 (0, 45, 90 deg), any coplanar set 0."""

_BATCH = 1 << 17  # pixels per vectorised batch: bounds the 3x3-per-pixel temporaries (~30 MB)


def luminance_weights(H, *, n_lamps: int = 2) -> np.ndarray:
    """Weights (lamps, 3) turning one lamp's white-normalised RGB into a luminance (Eq. 7-8).

    V(lambda) is fitted by each lamp's three responses alone. The scale (Eq. 8's ``w``) makes a
    perfect white diffuser, flat, read luminance 1 under each lamp: the albedo is then a luminance
    factor, exact for neutral greys. (``sum V d_lambda`` would not do: a lamp with a spiky spectrum
    fits V's shape but not its integral.)

    Parameters
    ----------
    H : (3 * n_lamps, 61) array_like
        Response matrix of ``instrument.response_matrix``, bands lamp-major.
    n_lamps : int
        Number of lamps.

    Returns
    -------
    ndarray (n_lamps, 3) float64
    """
    H = np.asarray(H, dtype=np.float64)
    if H.ndim != 2 or H.shape[0] != 3 * n_lamps:
        raise ValueError(f"H must be ({3 * n_lamps}, 61) for {n_lamps} lamps, got {H.shape}")
    ones = np.ones(H.shape[1])
    rows = []
    for k in range(n_lamps):
        Hk = H[3 * k:3 * k + 3]
        c = fit_luminance(Hk).weights
        rows.append(c / (c @ (Hk @ ones)))
    return np.stack(rows)


def luminance(aligned, weights) -> np.ndarray:
    """Luminance of every observation: ``I_jk = sum_c w_kc rho_jkc`` (Eq. 8, per lamp).

    Parameters
    ----------
    aligned : (D, L, 3, ...) array_like
        White-normalised values (direction, lamp, channel, y, x); NaN stays NaN.
    weights : (L, 3) array_like
        From ``luminance_weights``.

    Returns
    -------
    ndarray (D, L, ...) float64
    """
    aligned = np.asarray(aligned)
    weights = np.asarray(weights, dtype=np.float64)
    if aligned.ndim < 3 or aligned.shape[2] != 3 or weights.shape != (aligned.shape[1], 3):
        raise ValueError(f"aligned (D, L, 3, ...) and weights (L, 3) disagree: {aligned.shape}, {weights.shape}")
    if aligned.dtype not in (np.float16, np.float32, np.float64) or aligned.ndim < 4:
        return np.einsum("dlc...,lc->dl...", aligned.astype(np.float64, copy=False), weights)
    values = np.ascontiguousarray(aligned, np.float64 if aligned.dtype == np.float64 else np.float32)
    out = np.empty(aligned.shape[:2] + aligned.shape[3:])
    _luminance(values.reshape(*aligned.shape[:3], -1), weights, out.reshape(*aligned.shape[:2], -1))
    return out


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _luminance(values, weights, out):
    """``I = w_0 rho_0 + w_1 rho_1 + w_2 rho_2`` in float64, summed in ``np.einsum``'s order."""
    d, n_lamp, n_channel, n_pixels = values.shape
    for j in range(d):
        for k in range(n_lamp):
            for p in range(n_pixels):
                total = 0.0
                for c in range(n_channel):
                    total += weights[k, c] * np.float64(values[j, k, c, p])
                out[j, k, p] = total


def _solve3(B, c):
    """Batched 3x3 solve (Cramer's rule on (P,) rows) with a tiny ridge so that rejected pixels cannot raise."""
    B = B + (1e-12 * np.trace(B, axis1=-2, axis2=-1) + 1e-300)[..., None, None] * np.eye(3)
    cof = _cofactors(B)
    det = np.einsum("...j,...j->...", B[..., 0, :], cof[..., 0, :])
    with np.errstate(invalid="ignore", divide="ignore"):  # det 0: a pixel with no light, rejected anyway
        return np.einsum("...ij,...i->...j", cof, c) / det[..., None]


def _cofactors(B):
    """(..., 3, 3) cofactor matrices: ``B^-1 = cof^T / det`` (rows of cof are cross products of rows of B)."""
    r0, r1, r2 = B[..., 0, :], B[..., 1, :], B[..., 2, :]
    return np.stack([np.cross(r1, r2), np.cross(r2, r0), np.cross(r0, r1)], axis=-2)


def _eigenvalues3(S):
    """Ascending eigenvalues (..., 3) of symmetric 3x3 matrices, in closed form.

    Absolute error ~1e-16 of the largest eigenvalue: enough for the conditioning ratios here,
    which are tested at >= 1e-3; about 2x faster than ``np.linalg.eigvalsh`` on 10^5 matrices.
    Smith, O. K. (1961), "Eigenvalues of a symmetric 3 x 3 matrix", Commun. ACM 4(4), 168,
    doi:10.1145/355578.366316.
    """
    q = np.trace(S, axis1=-2, axis2=-1) / 3
    off = S[..., 0, 1] ** 2 + S[..., 0, 2] ** 2 + S[..., 1, 2] ** 2
    centred = S - q[..., None, None] * np.eye(3)
    p = np.sqrt((np.einsum("...ii->...i", centred) ** 2).sum(axis=-1) / 6 + off / 3)
    with np.errstate(invalid="ignore", divide="ignore"):
        half_det = np.linalg.det(centred / np.where(p > 0, p, 1.0)[..., None, None]) / 2
    phi = np.arccos(np.clip(half_det, -1.0, 1.0)) / 3
    largest = q + 2 * p * np.cos(phi)
    smallest = q + 2 * p * np.cos(phi + 2 * np.pi / 3)
    return np.stack([smallest, 3 * q - largest - smallest, largest], axis=-1)


def _null_vector3(S, value):
    """Unit eigenvectors (..., 3) of symmetric 3x3 matrices ``S`` for the eigenvalues ``value`` (...,):
    the longest cross product of two rows of ``S - value I`` (accurate when ``value`` is simple)."""
    cof = _cofactors(S - value[..., None, None] * np.eye(3))
    longest = np.argmax((cof * cof).sum(axis=-1), axis=-1)
    v = np.take_along_axis(cof, longest[..., None, None], axis=-2)[..., 0, :]
    return v / np.maximum(np.linalg.norm(v, axis=-1), 1e-300)[..., None]


def _ps_batch(I, w, light, albedo_model, min_rcond, refine):
    """Photometric stereo on P pixels: I, w (D, L, P); light (D, L, 3) -> n (P, 3), a (L, P), ok (P,)."""
    wI = w * I
    D, L, P = w.shape
    outer = (light[:, :, :, None] * light[:, :, None, :]).reshape(D, L, 9)
    # matrix products over the directions (BLAS) rather than einsum: 7x faster on 10^5 pixels
    A = np.stack([(w[:, k].T @ outer[:, k]).reshape(P, 3, 3) for k in range(L)])  # (L, P, 3, 3)
    y = np.stack([wI[:, k].T @ light[:, k] for k in range(L)])  # (L, P, 3)
    s = (wI * I).sum(axis=0)  # (L, P)
    lit = s > 0  # a lamp with no valid (or only black) observations says nothing about n
    A = np.where(lit[..., None, None], A, 0.0)
    y = np.where(lit[..., None], y, 0.0)
    G = A.sum(axis=0)
    g = _eigenvalues3(G)
    gmax = np.maximum(g[:, 2], 1e-300)
    ok = g[:, 0] / gmax >= min_rcond

    if albedo_model == "shared":
        m = _solve3(G, y.sum(axis=0))
        norm = np.linalg.norm(m, axis=1)
        n = m / np.maximum(norm, 1e-300)[:, None]
        a = np.broadcast_to(norm, (A.shape[0], norm.size)).copy()
        ok &= (norm > 0) & _lights_reach(n, light, wI)
        return n, a, ok

    M = (A - np.where(lit[..., None, None], y[..., :, None] * y[..., None, :]
                      / np.where(lit, s, 1.0)[..., None, None], 0.0)).sum(axis=0)
    mvals = _eigenvalues3(M)
    ok &= mvals[:, 1] / gmax >= min_rcond
    n = _null_vector3(M, mvals[:, 0])
    n *= np.where(np.einsum("kpa,pa->p", y, n) < 0, -1.0, 1.0)[:, None]

    def albedos(n):
        num = np.einsum("kpa,pa->kp", y, n)
        den = np.einsum("pa,kpab,pb->kp", n, A, n)
        return np.where(lit & (den > 0), num / np.where(den > 0, den, 1.0), 0.0)

    for _ in range(refine):
        a = albedos(n)
        m = _solve3(np.einsum("kp,kpab->pab", a * a, A), np.einsum("kp,kpa->pa", a, y))
        n = m / np.maximum(np.linalg.norm(m, axis=1), 1e-300)[:, None]
    a = albedos(n)
    ok &= (a.max(axis=0) > 0) & _lights_reach(n, light, wI)
    return n, a, ok


def _lights_reach(n, light, wI):
    """(P,) True where every valid, non-black observation's light faces the normal: ``l . n > 0``."""
    shading = np.einsum("dlc,pc->dlp", light, n)
    return ~((wI > 0) & (shading <= 0)).any(axis=(0, 1))


def photometric_stereo(luminance, valid, light, *, albedo_model: str = "per_lamp",
                       min_rcond: float = DEFAULT_MIN_RCOND, refine: int = 3, compiled: bool = True):
    """Unit normals and albedo by least squares over each pixel's valid observations (Eq. 9).

    Parameters
    ----------
    luminance : (D, L, ...) array_like
        Luminance of each (direction, lamp) observation (``luminance``);
        NaN counts as invalid.
    valid : (D, L, ...) array_like of bool
        Observations kept by data selection (W in the normal equations).
    light : (D, L, 3) array_like
        Unit light vectors l_jk in the painting frame (the columns of L in Eq. 10).
    albedo_model : {"per_lamp", "shared"}
        ``"per_lamp"``: each lamp has its own albedo a_k (see the module notes);
        ``"shared"``: one albedo for every observation, Eq. 9 as the paper writes it.
    min_rcond : float
        Conditioning threshold of the per-pixel light matrix (module notes).
    refine : int
        Alternating least-squares steps after the closed-form start (``"per_lamp"``).
    compiled : bool
        ``"per_lamp"`` by the compiled per-pixel kernel (``_ps_per_lamp``, the default) or by the
        vectorised NumPy one (``_ps_batch``, its reference); they agree to float32 rounding.

    Returns
    -------
    normal : ndarray (3, ...) float32
        Unit normal (x, y, z), nz > 0; NaN where rejected.
    albedo : ndarray (L, ...) float32
        Per-lamp albedo ``a_k cos(i_k)`` (i_k: the lamp's mean incidence), i.e. the
        luminance a flat facet of the same paint reads; NaN where rejected.

    Examples
    --------
    >>> from paintscan_dask.model.conventions import light_vector
    >>> l = light_vector([0, 90, 180, 270], 45)[:, None, :]          # (4 directions, 1 lamp, 3)
    >>> n_true = np.array([0.3, -0.2, 0.933]); n_true /= np.linalg.norm(n_true)
    >>> I = 0.5 * (l @ n_true)[..., None]                             # one pixel
    >>> n, a = photometric_stereo(I, np.ones_like(I, bool), l)
    >>> np.allclose(n[:, 0], n_true, atol=1e-6), round(float(a[0, 0]), 4)
    (True, 0.3536)
    """
    check_choice("albedo_model", albedo_model, ALBEDO_MODELS)
    I = np.asarray(luminance, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    light = np.asarray(light, dtype=np.float64)
    if I.ndim < 2 or valid.shape != I.shape or light.shape != I.shape[:2] + (3,):
        raise ValueError(f"luminance {I.shape}, valid {valid.shape} and light {light.shape} must be "
                         "(D, L, ...), (D, L, ...) and (D, L, 3)")
    D, L, *shape = I.shape
    P = int(np.prod(shape, dtype=np.int64))
    normal = np.full((3, P), np.nan, dtype=np.float32)
    albedo = np.full((L, P), np.nan, dtype=np.float32)
    cos_i = light[..., 2].mean(axis=0)  # (L,)
    if albedo_model == "per_lamp" and compiled:
        outer = (light[:, :, :, None] * light[:, :, None, :]).reshape(D, L, 9)
        _ps_per_lamp(I.reshape(D, L, P), valid.reshape(D, L, P), light, outer, float(min_rcond), int(refine), cos_i,
                     normal, albedo)
        return normal.reshape(3, *shape), albedo.reshape(L, *shape)
    w = (valid & np.isfinite(I)).reshape(D, L, P)
    I = np.where(w, I.reshape(D, L, P), 0.0)
    for start in range(0, P, _BATCH):
        sl = slice(start, min(start + _BATCH, P))
        n, a, ok = _ps_batch(I[:, :, sl], w[:, :, sl].astype(np.float64), light, albedo_model, min_rcond, refine)
        ok &= n[:, 2] > 0
        normal[:, sl] = np.where(ok, n.T, np.nan)
        albedo[:, sl] = np.where(ok, a * cos_i[:, None], np.nan)
    return normal.reshape(3, *shape), albedo.reshape(L, *shape)


_RCOND_MARGIN = 1e-9
"""Margin by which the compiled kernel's bounds on the eigenvalue ratios must clear ``min_rcond`` to
skip the eigenvalues of ``G``: their closed form is exact to ~1e-16 of ``lambda_max``."""


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _eigenvalues3_pixel(s00, s01, s02, s11, s12, s22):
    """``_eigenvalues3`` of one symmetric matrix (ascending)."""
    q = (s00 + s11 + s22) / 3
    off = s01 ** 2 + s02 ** 2 + s12 ** 2
    c00, c11, c22 = s00 - q, s11 - q, s22 - q
    p = math.sqrt((c00 ** 2 + c11 ** 2 + c22 ** 2) / 6 + off / 3)
    scale = p if p > 0 else 1.0
    b00, b11, b22, b01, b02, b12 = c00 / scale, c11 / scale, c22 / scale, s01 / scale, s02 / scale, s12 / scale
    half_det = (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)) / 2
    phi = math.acos(min(max(half_det, -1.0), 1.0)) / 3
    largest = q + 2 * p * math.cos(phi)
    smallest = q + 2 * p * math.cos(phi + 2 * math.pi / 3)
    return smallest, 3 * q - largest - smallest, largest


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _cross_rows(S, cof):
    """Cofactor rows of the 3x3 ``S`` (``_cofactors``) into ``cof`` (3, 3)."""
    for i in range(3):
        a, b = (i + 1) % 3, (i + 2) % 3
        cof[i, 0] = S[a, 1] * S[b, 2] - S[a, 2] * S[b, 1]
        cof[i, 1] = S[a, 2] * S[b, 0] - S[a, 0] * S[b, 2]
        cof[i, 2] = S[a, 0] * S[b, 1] - S[a, 1] * S[b, 0]


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _ps_per_lamp(I, valid, light, outer, min_rcond, refine, cos_i, normal, albedo):
    """``_ps_batch`` with ``albedo_model="per_lamp"``, pixel by pixel: fills ``normal`` (3, P) and
    ``albedo`` (L, P) (NaN stays where rejected); ``outer`` (D, L, 9) holds the ``l l^T``. Same
    equations (module notes), an observation counting where ``valid`` and finite, 3x3 algebra in
    closed form: 1.26 -> 0.30 s against ``_ps_batch`` on the 2048 px archive's central 512 px block,
    the same float32 outputs."""
    D, L, P = valid.shape
    A = np.zeros((L, 3, 3))
    y = np.zeros((L, 3))
    s = np.zeros(L)
    lit = np.zeros(L, np.bool_)
    M = np.zeros((3, 3))
    B = np.zeros((3, 3))
    cof = np.zeros((3, 3))
    G = np.zeros((3, 3))
    n = np.zeros(3)
    b = np.zeros(3)
    a = np.zeros(L)
    for p in range(P):
        A[:] = 0.0
        y[:] = 0.0
        s[:] = 0.0
        for k in range(L):
            for j in range(D):
                v = I[j, k, p]
                if valid[j, k, p] and np.isfinite(v):
                    for r in range(3):
                        y[k, r] += v * light[j, k, r]
                        for c in range(3):
                            A[k, r, c] += outer[j, k, 3 * r + c]
                    s[k] += v * v
            lit[k] = s[k] > 0
            if not lit[k]:
                A[k] = 0.0
                y[k] = 0.0
        G[:] = 0.0
        for k in range(L):
            for r in range(3):
                for c in range(3):
                    G[r, c] += A[k, r, c]
        trace = G[0, 0] + G[1, 1] + G[2, 2]
        det = (G[0, 0] * (G[1, 1] * G[2, 2] - G[1, 2] * G[1, 2]) - G[0, 1] * (G[0, 1] * G[2, 2] - G[1, 2] * G[0, 2])
               + G[0, 2] * (G[0, 1] * G[1, 2] - G[1, 1] * G[0, 2]))
        gmax = -1.0  # not computed: lambda_min / lambda_max >= 27 det / (4 trace^3) clears min_rcond
        if not (trace > 0 and 6.75 * det / trace ** 3 >= min_rcond + _RCOND_MARGIN):
            g0, _, g2 = _eigenvalues3_pixel(G[0, 0], G[0, 1], G[0, 2], G[1, 1], G[1, 2], G[2, 2])
            gmax = max(g2, 1e-300)
            if not g0 / gmax >= min_rcond:
                continue
        M[:] = 0.0
        for k in range(L):
            if lit[k]:
                for r in range(3):
                    for c in range(3):
                        M[r, c] += A[k, r, c] - y[k, r] * y[k, c] / s[k]
        m0, m1, _ = _eigenvalues3_pixel(M[0, 0], M[0, 1], M[0, 2], M[1, 1], M[1, 2], M[2, 2])
        if gmax < 0 and not m1 / trace >= min_rcond + _RCOND_MARGIN:  # lambda_max <= trace
            _, _, g2 = _eigenvalues3_pixel(G[0, 0], G[0, 1], G[0, 2], G[1, 1], G[1, 2], G[2, 2])
            gmax = max(g2, 1e-300)
        if gmax > 0 and not m1 / gmax >= min_rcond:
            continue
        for r in range(3):
            M[r, r] -= m0
        _cross_rows(M, cof)
        best, longest = 0, -1.0
        for r in range(3):
            length = cof[r, 0] ** 2 + cof[r, 1] ** 2 + cof[r, 2] ** 2
            if length > longest:
                best, longest = r, length
        norm = max(math.sqrt(longest), 1e-300)
        for c in range(3):
            n[c] = cof[best, c] / norm
        facing = 0.0
        for k in range(L):
            facing += y[k, 0] * n[0] + y[k, 1] * n[1] + y[k, 2] * n[2]
        if facing < 0:
            for c in range(3):
                n[c] = -n[c]
        for step in range(refine + 1):
            for k in range(L):
                num = y[k, 0] * n[0] + y[k, 1] * n[1] + y[k, 2] * n[2]
                den = 0.0
                for r in range(3):
                    for c in range(3):
                        den += n[r] * A[k, r, c] * n[c]
                a[k] = num / den if lit[k] and den > 0 else 0.0
            if step == refine:
                break
            B[:] = 0.0
            b[:] = 0.0
            for k in range(L):
                for r in range(3):
                    b[r] += a[k] * y[k, r]
                    for c in range(3):
                        B[r, c] += a[k] * a[k] * A[k, r, c]
            ridge = 1e-12 * (B[0, 0] + B[1, 1] + B[2, 2]) + 1e-300
            for r in range(3):
                B[r, r] += ridge
            _cross_rows(B, cof)
            det = B[0, 0] * cof[0, 0] + B[0, 1] * cof[0, 1] + B[0, 2] * cof[0, 2]
            for c in range(3):
                n[c] = (cof[0, c] * b[0] + cof[1, c] * b[1] + cof[2, c] * b[2]) / det
            norm = max(math.sqrt(n[0] ** 2 + n[1] ** 2 + n[2] ** 2), 1e-300)
            for c in range(3):
                n[c] /= norm
        if not (a.max() > 0 and n[2] > 0):
            continue
        reach = True
        for k in range(L):
            for j in range(D):
                if valid[j, k, p] and I[j, k, p] > 0 and np.isfinite(I[j, k, p]):
                    reach &= light[j, k, 0] * n[0] + light[j, k, 1] * n[1] + light[j, k, 2] * n[2] > 0
        if not reach:
            continue
        for c in range(3):
            normal[c, p] = n[c]
        for k in range(L):
            albedo[k, p] = a[k] * cos_i[k]


def normals_from_observations(aligned, valid, light, *, weights, albedo_lamp=0, **ps_options) -> np.ndarray:
    """Tile kernel: aligned (D, L, 3, ...) -> stacked ``[nx, ny, nz, albedo]`` (4, ...) float32.

    ``albedo_lamp`` is the index of the lamp whose albedo is reported. ``ps_options`` go to
    ``photometric_stereo``.
    """
    lum = luminance(aligned, weights)
    normal, albedo = photometric_stereo(lum, valid, light, **ps_options)
    return np.concatenate([normal, albedo[albedo_lamp][None]], axis=0)
