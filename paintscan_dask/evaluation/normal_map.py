"""Figures of unit normals: the colour map of the paper's Fig. 9 and its key.

References
----------
Tominaga et al., "Estimation of surface properties for art paintings using a six-band scanner",
Fig. 9.
"""

from __future__ import annotations

import numpy as np

from paintscan_dask.parameters import check_choice

NORMAL_MAP_METHODS = ("hsv", "rgb")


def normal_map_rgb(normal, *, method: str = "hsv", max_slant_deg: float = 45.0) -> np.ndarray:
    """An RGB image (..., 3) in 0..1 of unit normals (3, ...), for figures like the paper's Fig. 9.

    ``"hsv"`` (default, as Fig. 9): the vertical normal is white; hue gives
    the azimuth of the tilt (0 deg, toward +x: red; 120 deg: green; 240 deg:
    blue, angles from +x toward +y as in ``docs/conventions.md``) and saturation
    the slant, full at ``max_slant_deg``. ``"rgb"``: ``(n + 1) / 2`` (vertical:
    light blue). NaN normals are black.
    """
    from matplotlib.colors import hsv_to_rgb

    check_choice("method", method, NORMAL_MAP_METHODS)
    n = np.asarray(normal, dtype=np.float64)
    if method == "rgb":
        rgb = np.moveaxis((n + 1.0) / 2.0, 0, -1)
    else:
        azimuth = np.mod(np.arctan2(n[1], n[0]), 2 * np.pi) / (2 * np.pi)
        slant = np.degrees(np.arccos(np.clip(n[2], -1.0, 1.0)))
        hsv = np.stack([np.nan_to_num(azimuth), np.clip(np.nan_to_num(slant) / max_slant_deg, 0, 1),
                        np.ones_like(azimuth)], axis=-1)
        rgb = hsv_to_rgb(hsv)
    rgb = np.where(np.isfinite(n).all(axis=0)[..., None], rgb, 0.0)
    return np.clip(rgb, 0.0, 1.0)


def normal_map_legend(size: int = 129, **options) -> np.ndarray:
    """The colour key of ``normal_map_rgb``: a hemisphere seen from above (size, size, 3)."""
    u = np.linspace(-1, 1, size)
    x, y = np.meshgrid(u, u)  # y down the image (docs/conventions.md)
    r2 = x * x + y * y
    n = np.stack([x, y, np.sqrt(np.clip(1 - r2, 0, 1))])
    n[:, r2 > 1] = np.nan
    return normal_map_rgb(n, **options)
