"""Relighting one tile of an archive: spectral Cook-Torrance radiance, as CIE XYZ.

The paper renders its painting "using the estimated surface-spectral reflectances and surface heights"
with the Cook-Torrance model, m = 0.06, c_s / c_d = 76.9, n = 2.5 (section "Image rendering"), without
writing the model out. This is the form the simulated scanner makes its scans with
(``kernels.cook_torrance``): under a distant light of spectral power E(lambda) from the unit direction
l, seen from v, a pixel of reflectance s(lambda) and unit normal n sends

    L(lambda) = (c_d / pi) E(lambda) S [ s(lambda) max(n . l, 0) + (c_s / c_d) F D G / (n . v) ],

S = 0 in cast shadow (``kernels.cast_shadow``), 1 elsewhere: the Cook-Torrance BRDF
``c_d s / pi + c_s F D G / (pi (n.l)(n.v))`` times the irradiance ``E (n . l)``. The specular term is
spectrally flat (a dielectric varnish: F does not depend on wavelength). Its CIE 1931 2 degree
tristimulus values, ``XYZ = k sum_j L_j xbar_j`` with ``k`` such that the perfect diffuser (s = 1) lit
at normal incidence has Y = 1, are

    XYZ = S [ max(n . l, 0) (s @ W) + (c_s / c_d) F D G / (n . v) W.sum(0) ],   W = E xbar / sum E ybar,

the weights of ``model.colour.spectrum_xyz_weights``. Nothing here knows about dask or files.
"""

from __future__ import annotations

import numpy as np

from paintscan_dask.kernels.cast_shadow import march_shadow, shadow_reach_px, shadow_rise_um
from paintscan_dask.kernels.cook_torrance import (CS_OVER_CD, REFRACTIVE_INDEX, ROUGHNESS_M, STRAIGHT_ABOVE,
                                                  cook_torrance_specular)
from paintscan_dask.model.conventions import UM_PER_MM, normals_from_height

DIFFUSE_BLOCK_ROWS = 64
"""Rows of reflectance spectra reduced at a time: 8 MiB of float32 at 512 px wide."""


def tile_normals(height_um, origin, shape, *, pitch_mm: float) -> np.ndarray:
    """Unit normals (3, rows, cols) of the tile at ``origin`` (row, col) of a height window, by central
    differences (``normals_from_height``).

    The window holds the tile and at least 1 px of its neighbours on every side that has one (it is cut
    at the painting's edges), so the tile's pixels get the differences they get in the whole painting:
    central inside, one-sided on the painting's edges.
    """
    (r0, c0), (rows, cols) = origin, shape
    top, left = max(r0 - 1, 0), max(c0 - 1, 0)
    around = height_um[top:r0 + rows + 1, left:c0 + cols + 1]
    normal = normals_from_height(around, pitch_mm)
    return normal[:, r0 - top:r0 - top + rows, c0 - left:c0 - left + cols]


def tile_cast_shadow(height_um, origin, shape, *, light, halo: int, pitch_mm: float) -> np.ndarray:
    """Cast shadow (bool, rows x cols) of the tile at ``origin`` of a height window under ``light``.

    The window holds the tile and what there is of ``halo`` px around it (cut at the painting's edges;
    beyond them nothing casts a shadow). The march goes as far as the window's relief above the tile's
    lowest point can shade, at most ``halo`` px (``kernels.cast_shadow``).
    """
    (r0, c0), (rows, cols) = origin, shape
    horizontal = float(np.hypot(light[0], light[1]))
    tile = height_um[r0:r0 + rows, c0:c0 + cols]
    if halo == 0 or horizontal == 0 or not np.isfinite(tile).any():
        return np.zeros(shape, dtype=bool)
    pitch_um = pitch_mm * UM_PER_MM
    incidence_deg = float(np.rad2deg(np.arctan2(horizontal, light[2])))
    relief = float(np.nanmax(height_um) - np.nanmin(tile))
    steps = min(shadow_reach_px(relief, pitch_um=pitch_um, incidence_deg=incidence_deg), halo)
    padded = np.full((rows + 2 * halo, cols + 2 * halo), np.nan)
    padded[halo - r0:halo - r0 + height_um.shape[0], halo - c0:halo - c0 + height_um.shape[1]] = height_um
    return march_shadow(padded, (light[0] / horizontal, light[1] / horizontal), halo,
                        rise_um=shadow_rise_um(pitch_um=pitch_um, incidence_deg=incidence_deg), steps=steps)


def diffuse_colour(reflectance, weights, *, rows_per_block: int = DIFFUSE_BLOCK_ROWS) -> np.ndarray:
    """``s @ W`` (3, rows, cols) float64 of reflectance spectra (61, rows, cols), ``rows_per_block`` rows at a time.

    ``reflectance`` is an array or anything that gives one when sliced (``render.DecodedWindow``); each block
    is summed in its own precision (float32 for a float32 window) and never copied whole.
    """
    rows = reflectance.shape[1]
    out = np.empty((3,) + tuple(reflectance.shape[1:]))
    for r0 in range(0, rows, rows_per_block):
        block = np.asarray(reflectance[:, r0:r0 + rows_per_block])
        out[:, r0:r0 + rows_per_block] = np.tensordot(np.asarray(weights.T, dtype=block.dtype), block, 1)
    return out


def cook_torrance_xyz(reflectance, normal, weights, *, light, view=STRAIGHT_ABOVE, shadow=None,
                      roughness: float = ROUGHNESS_M, fresnel_index: float = REFRACTIVE_INDEX,
                      specular_ratio: float = CS_OVER_CD) -> np.ndarray:
    """CIE XYZ (3, rows, cols), Y = 1 for the perfect diffuser lit at normal incidence (module notes).

    Parameters
    ----------
    reflectance : ndarray (61, rows, cols), or anything sliced like one (``diffuse_colour``)
        s(lambda), reflectance factors; NaN where there is none (NaN out).
    normal : ndarray (3, rows, cols)
        Unit normals (``docs/conventions.md``).
    weights : ndarray (61, 3)
        W of the illuminant (``model.colour.spectrum_xyz_weights``).
    light, view : ndarray (3,)
        Unit vectors toward the light and toward the viewer.
    shadow : ndarray (rows, cols) bool, optional
        Cast shadow (S = 0).
    roughness, fresnel_index, specular_ratio : float
        m, n and c_s / c_d of the paper.

    Examples
    --------
    >>> from paintscan_dask.model.colour import xyz_weights
    >>> flat = np.zeros((3, 1, 1)); flat[2] = 1.0
    >>> xyz = cook_torrance_xyz(np.ones((61, 1, 1)), flat, xyz_weights("D65"), light=np.array([0.0, 0.0, 1.0]),
    ...                         specular_ratio=0.0)
    >>> round(float(xyz[1, 0, 0]), 12)
    1.0
    """
    light = np.asarray(light, dtype=np.float64)
    n_dot_l = np.clip(np.tensordot(light, normal, 1), 0.0, None)
    diffuse = diffuse_colour(reflectance, weights) * n_dot_l
    specular = specular_ratio * cook_torrance_specular(normal, light, view=view, m=roughness, ior=fresnel_index)
    xyz = diffuse + weights.sum(axis=0)[:, None, None] * specular
    if shadow is not None:
        xyz = np.where(shadow, 0.0, xyz)
    return xyz


def render_tile(reflectance, height_um, origin, *, pitch_mm: float, weights, light, view=STRAIGHT_ABOVE,
                halo: int = 0, normal=None, shadows: bool = True, roughness: float = ROUGHNESS_M,
                fresnel_index: float = REFRACTIVE_INDEX, specular_ratio: float = CS_OVER_CD) -> np.ndarray:
    """Kernel: one tile of reflectance and its height window -> the tile's CIE XYZ (3, rows, cols).

    ``height_um`` is the window of the height map (um) holding the tile at ``origin`` (row, col) and up to
    ``halo`` px around it, cut at the painting's edges; ``halo`` must reach the longest shadow the
    relief casts (``shadow_reach_px``). The normals are those of the height (``tile_normals``) unless
    ``normal`` (3, rows, cols) is given (the photometric ones). Other parameters as ``cook_torrance_xyz``.
    """
    shape = reflectance.shape[1:]
    height_um = np.asarray(height_um, dtype=np.float64)
    if normal is None:
        normal = tile_normals(height_um, origin, shape, pitch_mm=pitch_mm)
    shadow = (tile_cast_shadow(height_um, origin, shape, light=light, halo=halo, pitch_mm=pitch_mm)
              if shadows else None)
    return cook_torrance_xyz(reflectance, np.asarray(normal, dtype=np.float64),
                             weights, light=light, view=view, shadow=shadow, roughness=roughness,
                             fresnel_index=fresnel_index, specular_ratio=specular_ratio)
