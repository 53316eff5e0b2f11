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


def plot_normal_map(normal, extent_mm, *, max_slant_deg: float = 45.0):
    """The normal map of unit normals (3, y, x) on the painting, in mm, with its key beside it: the
    hemisphere of ``normal_map_legend`` seen from above, rings at 15, 30 and 45 degrees of slant
    (radius sin(slant)) and the +x and +y directions of ``docs/conventions.md``."""
    from matplotlib.patches import Circle

    from paintscan_dask.evaluation.map_figure import FONT_PT, MAP_WIDTH_IN, figure, show_map

    left, right, bottom, top = extent_mm
    fig = figure(MAP_WIDTH_IN + 2.4, MAP_WIDTH_IN * (bottom - top) / (right - left) + 0.3)
    map_ax, key_ax = fig.subplots(1, 2, width_ratios=[MAP_WIDTH_IN, 2.4])
    show_map(map_ax, normal_map_rgb(normal, max_slant_deg=max_slant_deg), extent_mm)
    key = normal_map_legend(257, max_slant_deg=max_slant_deg)
    u = np.linspace(-1, 1, key.shape[0])
    disc = (u[:, None] ** 2 + u[None, :] ** 2 <= 1).astype(float)
    key_ax.imshow(np.dstack([key, disc]), extent=(-1, 1, 1, -1))  # transparent outside the hemisphere
    for slant in (15, 30, 45):
        radius = np.sin(np.radians(slant))
        key_ax.add_patch(Circle((0, 0), radius, fill=False, color="black", lw=0.6, ls=":"))
        key_ax.annotate(f"{slant}°", (radius * np.cos(np.pi / 4), -radius * np.sin(np.pi / 4)),
                        fontsize=FONT_PT, ha="left", va="bottom")
    key_ax.annotate("", (1.0, 0), (0, 0), arrowprops={"arrowstyle": "->", "lw": 1.0})
    key_ax.annotate("", (0, 1.0), (0, 0), arrowprops={"arrowstyle": "->", "lw": 1.0})
    key_ax.text(1.05, 0, "+x", fontsize=FONT_PT, va="center")
    key_ax.text(0, 1.08, "+y", fontsize=FONT_PT, ha="center", va="top")
    key_ax.set_xlim(-1.05, 1.3)
    key_ax.set_ylim(1.25, -1.05)
    key_ax.set_axis_off()
    key_ax.set_title("key", fontsize=FONT_PT + 1)
    return fig
