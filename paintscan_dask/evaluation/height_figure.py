"""The paper's Fig. 10 as maps: the estimated height, its error against the truth, and one profile.

The paper draws the height as a 3-D mesh; a 2-D map with a colour bar reads better in print and shows
where the error is. The profile runs through a row of laser points, so the estimate, the truth and the
laser heights meet on one plot.

References
----------
Tominaga et al., "Estimation of surface properties for art paintings using a six-band scanner",
Fig. 10.
"""

from __future__ import annotations

import numpy as np

from paintscan_dask.evaluation.map_figure import FONT_PT, colour_bar, figure, show_map

HEIGHT_CMAP = "viridis"
ERROR_CMAP = "RdBu_r"  # diverging: blue too low, red too high, white right


def plot_height_maps(height, extent_mm, *, limits_um, error=None, error_limit_um=None, path_mm=None):
    """The height (y, x) in um as a map with a colour bar over ``limits_um``; beside it (or below, for a
    landscape painting) ``error`` (estimate - truth, um) with symmetric limits +-``error_limit_um``.

    ``path_mm`` (x, y arrays) draws the profile's path on the height map.
    """
    left, right, bottom, top = extent_mm
    aspect = (bottom - top) / (right - left)
    side_by_side = error is not None and aspect >= 0.7
    panels = 1 if error is None else 2
    if side_by_side:
        fig = figure(9.8, 4.6 * aspect + 0.5)
        axes = fig.subplots(1, 2)
    else:
        width = 9.8 if aspect < 0.7 else 6.5
        fig = figure(width, panels * ((width - 1.2) * aspect + 0.4))
        axes = fig.subplots(panels, 1, squeeze=False)[:, 0]
    shown = show_map(axes[0], height, extent_mm, cmap=HEIGHT_CMAP, vmin=limits_um[0], vmax=limits_um[1])
    colour_bar(fig, shown, axes[0], "height (µm)")
    axes[0].set_title("estimated height", fontsize=FONT_PT + 1)
    if path_mm is not None:
        axes[0].plot(*path_mm, color="white", lw=1.2, ls="--")
        axes[0].set_xlim(left, right)
        axes[0].set_ylim(bottom, top)
    if error is not None:
        shown = show_map(axes[1], error, extent_mm, cmap=ERROR_CMAP, vmin=-error_limit_um, vmax=error_limit_um)
        colour_bar(fig, shown, axes[1], "estimate − truth (µm)")
        axes[1].set_title("height error", fontsize=FONT_PT + 1)
    return fig


def laser_row(laser_xy, extent_mm) -> np.ndarray:
    """Indices, sorted by x, of the largest set of laser points inside ``extent_mm`` that lie within 5 % of
    its height of one point's y (a row of the operator's grid); empty if no point is inside."""
    left, right, bottom, top = extent_mm
    xy = np.asarray(laser_xy, dtype=np.float64).reshape(-1, 2)
    inside = np.flatnonzero((xy[:, 0] >= left) & (xy[:, 0] <= right) & (xy[:, 1] >= top) & (xy[:, 1] <= bottom))
    if not inside.size:
        return inside
    near = np.abs(xy[inside, 1][:, None] - xy[inside, 1][None, :]) <= 0.05 * (bottom - top)
    centre = (top + bottom) / 2
    best = max(range(inside.size), key=lambda k: (near[k].sum(), -abs(xy[inside[k], 1] - centre)))
    row = inside[near[best]]
    return row[np.argsort(xy[row, 0])]


def plot_height_profile(x_mm, estimated_um, *, truth_um=None, laser=None):
    """Height along a path against x: the estimate (red), the truth (black) and ``laser`` points
    (labels, x_mm, height_um) as numbered blue dots."""
    fig = figure(9.8, 3.0)
    ax = fig.add_subplot()
    if truth_um is not None:
        ax.plot(x_mm, truth_um, color="black", lw=1.0, label="truth")
    ax.plot(x_mm, estimated_um, color="red", lw=1.0, label="estimated")
    if laser is not None:
        labels, xs, heights = laser
        ax.plot(xs, heights, "o", color="tab:blue", markersize=6, label="laser")
        for label, x, h in zip(labels, xs, heights):
            ax.annotate(label, (x, h), xytext=(4, 4), textcoords="offset points", fontsize=FONT_PT,
                        color="tab:blue")
    ax.set_xlabel("x (mm)", fontsize=FONT_PT + 1)
    ax.set_ylabel("height (µm)", fontsize=FONT_PT + 1)
    ax.tick_params(labelsize=FONT_PT)
    ax.legend(fontsize=FONT_PT, loc="best", ncols=3)
    ax.grid(alpha=0.3)
    return fig
