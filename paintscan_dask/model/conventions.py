"""The conventions every stage shares: axes, angles, units and grids.

This is the one place that defines them (docs/conventions.md); import from here
rather than restating a sign.

- Pixel (row r, column c) of the reference scan has its centre at
  ``x = c * pitch``, ``y = r * pitch`` (mm). The painting frame is the
  reference direction's scan frame.
- x runs right (columns), y down (rows), z out of the painting toward the
  sensor. A visible surface has ``nz > 0`` and ``n ~ (-dz/dx, -dz/dy, 1)``.
- Angles run from +x toward +y. Direction ``theta`` rotates the painting's
  content by ``theta`` in its scan: painting point p appears in scan j at
  ``R(theta_j) (p - c) + c + t_j``.
- A lamp fixed in the scanner at azimuth ``phi`` lights the painting from
  azimuth ``phi - theta_j``.
- Heights in micrometres, positive toward the sensor; wavelengths in nm.
"""

from __future__ import annotations

import numpy as np

WAVELENGTHS = np.arange(400, 701, 5, dtype=np.float64)
"""The spectral grid in nm: 400..700 in 5 nm steps (61 samples)."""

WAVELENGTH_STEP_NM = 5.0
CHANNELS = ("R", "G", "B")
COMPONENTS = ("x", "y", "z")
DEFAULT_INCIDENCE_DEG = 45.0
UM_PER_MM = 1000.0
FULL_SCALE = 65535
"""A scan sample at this value is clipped (16-bit unsigned scans, docs/scanset.md)."""


def band_names(lamps) -> list[str]:
    """Band names in the scanner's band order, lamp-major: ``white_R, ..., blue_B``."""
    return [f"{lamp}_{channel}" for lamp in lamps for channel in CHANNELS]


def pixel_centres_mm(n: int, pitch_mm: float) -> np.ndarray:
    """Coordinates (mm) of the centres of ``n`` pixels along one axis."""
    return np.arange(n, dtype=np.float64) * pitch_mm


def rotation_matrix(theta_deg: float) -> np.ndarray:
    """2 x 2 matrix turning (x, y) from +x toward +y by ``theta_deg``."""
    t = np.deg2rad(theta_deg)
    return np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])


def placement_affine(theta_deg: float, translation_px, centre_px) -> np.ndarray:
    """2 x 3 affine mapping painting pixel (c, r, 1) to scan pixel (c, r).

    ``R(theta) (p - centre) + centre + translation``, all in pixels of (c, r).
    """
    rot = rotation_matrix(theta_deg)
    centre = np.asarray(centre_px, dtype=np.float64)
    offset = centre - rot @ centre + np.asarray(translation_px, dtype=np.float64)
    return np.hstack([rot, offset[:, None]])


def affine_rotation_deg(affine) -> float:
    """Rotation (degrees, in (-180, 180]) of the linear part of a 2 x 3 affine."""
    a = np.asarray(affine, dtype=np.float64)
    return float(np.rad2deg(np.arctan2(a[1, 0] - a[0, 1], a[0, 0] + a[1, 1])))


def compose_affines(outer, inner) -> np.ndarray:
    """The 2 x 3 affine ``outer(inner(p))``."""
    def full(a):
        return np.vstack([np.asarray(a, dtype=np.float64), [0.0, 0.0, 1.0]])

    return (full(outer) @ full(inner))[:2]


def invert_affine(affine) -> np.ndarray:
    """The inverse of a 2 x 3 affine."""
    a = np.asarray(affine, dtype=np.float64)
    lin_inv = np.linalg.inv(a[:, :2])
    return np.hstack([lin_inv, -(lin_inv @ a[:, 2])[:, None]])


def light_vector(azimuth_deg, incidence_deg=DEFAULT_INCIDENCE_DEG) -> np.ndarray:
    """Unit vector(s) toward a distant lamp, shape ``(..., 3)``.

    ``(sin i cos a, sin i sin a, cos i)`` with azimuth a from +x toward +y and
    incidence i from the surface normal of the flat painting.
    """
    a = np.deg2rad(np.asarray(azimuth_deg, dtype=np.float64))
    i = np.deg2rad(np.asarray(incidence_deg, dtype=np.float64))
    a, i = np.broadcast_arrays(a, i)
    return np.stack([np.sin(i) * np.cos(a), np.sin(i) * np.sin(a), np.cos(i)], axis=-1)


def painting_light_vector(lamp_azimuth_deg, incidence_deg, rotation_deg) -> np.ndarray:
    """Light vector in the painting frame of a lamp fixed in the scanner.

    ``rotation_deg`` is the rotation of the painting in that scan (the
    registered one, not the nominal one).
    """
    return light_vector(np.asarray(lamp_azimuth_deg) - np.asarray(rotation_deg), incidence_deg)


def normals_from_height(height_um, pitch_mm: float) -> np.ndarray:
    """Unit normals ``(3, rows, cols)`` of a height map (um) by central differences."""
    pitch_um = pitch_mm * UM_PER_MM
    dz_dy, dz_dx = np.gradient(np.asarray(height_um, dtype=np.float64), pitch_um)
    return normals_from_gradients(dz_dx, dz_dy)


def normals_from_gradients(dz_dx, dz_dy) -> np.ndarray:
    """Unit normals ``(3, ...)`` from dimensionless slopes dz/dx, dz/dy."""
    n = np.stack([-np.asarray(dz_dx), -np.asarray(dz_dy), np.ones_like(dz_dx)])
    return n / np.linalg.norm(n, axis=0, keepdims=True)
