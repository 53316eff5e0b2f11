"""The Cook-Torrance specular reflection of a glossy paint layer, one tile at a time.

Shared by the simulated scanner (``simulate.scanner``) and the renderer (``kernels.rendering``), so a
render relights the surface with the physics the simulated scans were made with. With the unit
vectors n (surface normal), l (toward the light), v (toward the viewer) and h = (l + v) / |l + v|,
the specular factor is

    F D G / (n . v),

with the Beckmann distribution ``D = exp(-tan^2 a / m^2) / (pi m^2 cos^4 a)`` (a the angle between n
and h), the unpolarised Fresnel reflectance F of a dielectric of index n at the angle between h and l,
and the masking-shadowing term ``G = min(1, 2 (n.h)(n.v) / (v.h), 2 (n.h)(n.l) / (v.h))``. It enters
the radiance as ``(c_s / c_d) F D G / (n . v)`` beside the diffuse ``s(lambda) (n . l)``
(``kernels.rendering``): the Cook-Torrance BRDF ``c_d s / pi + c_s F D G / (pi (n.l)(n.v))`` times
the irradiance ``E (n . l)``, divided by ``c_d / pi``.

References
----------
Cook, R. L., Torrance, K. E. (1982), "A reflectance model for computer graphics", ACM Trans. Graph.
1(1), 7-24, doi:10.1145/357290.357293. The paper's values of m, n and c_s / c_d are in its section
"Image rendering" (Tominaga et al., "Estimation of surface properties for art paintings using a
six-band scanner").
"""

from __future__ import annotations

import numpy as np

ROUGHNESS_M = 0.06
"""Beckmann roughness m of the paper's renders ("Image rendering")."""
CS_OVER_CD = 76.9
"""Specular-to-diffuse ratio c_s / c_d of the paper's renders."""
REFRACTIVE_INDEX = 2.5
"""Refractive index n of the paper's renders."""
STRAIGHT_ABOVE = np.array([0.0, 0.0, 1.0])
"""The view of the scanner's sensor (and the renderer's default): straight down onto the painting."""


def beckmann(n_dot_h, m=ROUGHNESS_M):
    """Beckmann facet distribution ``D = exp(-tan^2 a / m^2) / (pi m^2 cos^4 a)``, ``cos a = n . h``."""
    cos2 = n_dot_h**2
    return np.exp(-(1 - cos2) / (cos2 * m**2)) / (np.pi * m**2 * cos2**2)


def fresnel_dielectric(c, ior=REFRACTIVE_INDEX):
    """Unpolarised Fresnel reflectance of a dielectric of index ``ior`` at ``cos = c`` (Cook-Torrance Eq. 9).

    With ``g = sqrt(n^2 + c^2 - 1)``: ``F = (g - c)^2 / (2 (g + c)^2) (1 + (c (g + c) - 1)^2 / (c (g - c) + 1)^2)``;
    ``((n - 1) / (n + 1))^2`` at normal incidence (c = 1).

    Examples
    --------
    >>> round(float(fresnel_dielectric(1.0, 2.5)), 6) == round((1.5 / 3.5) ** 2, 6)
    True
    """
    g = np.sqrt(ior**2 + c**2 - 1)
    return 0.5 * (g - c) ** 2 / (g + c) ** 2 * (1 + (c * (g + c) - 1) ** 2 / (c * (g - c) + 1) ** 2)


def cook_torrance_specular(normal, light, *, view=STRAIGHT_ABOVE, m=ROUGHNESS_M, ior=REFRACTIVE_INDEX):
    """Specular factor ``F D G / (n . v)`` of unit normals (3, ...) lit from ``light`` and seen from ``view``.

    ``light`` and ``view`` are unit vectors (3,) toward the lamp and the viewer (module notes). Zero where
    the lamp is behind the surface (n . l <= 0) or the viewer is (n . v <= 0).
    """
    view = np.asarray(view, dtype=np.float64)
    half = (light + view) / np.linalg.norm(light + view)
    n_dot_h = np.clip(np.tensordot(half, normal, 1), 1e-6, 1.0)
    n_dot_l = np.tensordot(light, normal, 1)
    facing = np.tensordot(view, normal, 1)
    n_dot_v = np.clip(facing, 1e-6, 1.0)
    v_dot_h = float(half @ view)
    d = beckmann(n_dot_h, m)
    g = np.minimum(1.0, np.minimum(2 * n_dot_h * n_dot_v / v_dot_h, 2 * n_dot_h * np.clip(n_dot_l, 0, None) / v_dot_h))
    f = fresnel_dielectric(float(half @ light), ior)
    return np.where((n_dot_l > 0) & (facing > 0), f * d * g / n_dot_v, 0.0)
