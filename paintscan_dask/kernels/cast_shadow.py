"""Cast shadows of a height field under a distant lamp, by ray marching toward the lamp, one tile at a time.

A pixel is in cast shadow when the height field rises above the ray that leaves it toward the lamp.
Along the lamp's horizontal direction the ray climbs ``rise = pitch / tan(i)`` um per pixel (i the
incidence from the vertical), so a relief of R um can shade at most ``ceil(R / rise)`` px away: the
halo a tile needs on every side. Shared by the simulated scanner and the renderer.
"""

from __future__ import annotations

import math

import numpy as np


def shadow_rise_um(*, pitch_um: float, incidence_deg: float) -> float:
    """How far (um) the ray toward the lamp climbs per pixel: ``pitch / tan(incidence)``."""
    return pitch_um / np.tan(np.deg2rad(incidence_deg))


def shadow_reach_px(relief_um: float, *, pitch_um: float, incidence_deg: float) -> int:
    """The longest shadow (px) that a relief of ``relief_um`` casts: ``ceil(relief / rise)``, 0 for light
    from straight above.

    Examples
    --------
    >>> shadow_reach_px(100.0, pitch_um=50.0, incidence_deg=45.0)
    2
    """
    if incidence_deg == 0 or not relief_um > 0:
        return 0
    return int(math.ceil(relief_um / shadow_rise_um(pitch_um=pitch_um, incidence_deg=incidence_deg)))


def march_shadow(height_um, direction_xy, halo: int, *, rise_um: float, steps: int):
    """Cast shadow of the interior of a haloed height tile, marching ``steps`` px toward the lamp.

    ``height_um`` holds the tile and ``halo >= steps`` px of its neighbours on every side;
    ``direction_xy`` is the lamp's horizontal unit direction in pixels (x along columns, y along rows).
    Samples between pixels are bilinear; NaN heights (no surface) cast no shadow and are never shaded.

    Returns a bool array of the interior (``halo`` trimmed from every side).
    """
    if steps > halo:
        raise ValueError(f"halo {halo} px is shorter than the shadow reach {steps} px")
    rows, cols = height_um.shape[0] - 2 * halo, height_um.shape[1] - 2 * halo
    base = height_um[halo:halo + rows, halo:halo + cols]
    shadow = np.zeros(base.shape, dtype=bool)
    for k in range(1, steps + 1):
        ox, oy = k * direction_xy[0], k * direction_xy[1]
        ix, iy = int(np.floor(ox)), int(np.floor(oy))
        fx, fy = ox - ix, oy - iy
        ahead = 0.0
        for dy, wy in ((0, 1 - fy), (1, fy)):
            for dx, wx in ((0, 1 - fx), (1, fx)):
                if wx * wy > 1e-9:
                    r, c = halo + iy + dy, halo + ix + dx
                    ahead = ahead + wx * wy * height_um[r:r + rows, c:c + cols]
        shadow |= ahead > base + k * rise_um
    return shadow


def cast_shadow(height_um, direction_xy, halo, *, pitch_um, incidence_deg, max_relief_um):
    """``march_shadow`` as far as a relief of ``max_relief_um`` can shade (``shadow_reach_px``)."""
    rise = shadow_rise_um(pitch_um=pitch_um, incidence_deg=incidence_deg)
    steps = shadow_reach_px(max_relief_um, pitch_um=pitch_um, incidence_deg=incidence_deg)
    return march_shadow(height_um, direction_xy, halo, rise_um=rise, steps=steps)
