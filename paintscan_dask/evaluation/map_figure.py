"""Maps of the painting for the report: images in mm (x right, y down), scale bars, colour bars, points.

Fonts are set in points for the figure's own size; the report shows each figure at that size (96 CSS px
per inch), so ``FONT_PT`` is the smallest text a reader sees.
"""

from __future__ import annotations

import numpy as np

FONT_PT = 9.0
"""Smallest text in a figure (tick labels, point numbers): 12 CSS px at the displayed size."""
MAP_WIDTH_IN = 6.5
"""Width of a single map: 624 CSS px, with room beside it in the report's 1040 px column for a table."""


def figure(width_in: float, height_in: float, *, layout: str | None = "constrained"):
    """A matplotlib Figure (no pyplot state) of that size, with constrained layout unless told otherwise."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), layout=layout)
    if layout == "constrained":
        fig.get_layout_engine().set(w_pad=0.04, h_pad=0.04)
    return fig


def scale_bar_length(span_mm: float) -> float:
    """A round length (1, 2 or 5 x 10^k mm) of about a fifth of ``span_mm``, for a scale bar."""
    target = span_mm / 5
    power = 10.0 ** np.floor(np.log10(target))
    return float(max(m * power for m in (1, 2, 5) if m * power <= target))


def show_map(ax, image, extent_mm, **imshow):
    """Draw ``image`` on ``ax`` in mm with a scale bar and no axis ticks; returns the AxesImage."""
    from matplotlib.font_manager import FontProperties
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    shown = ax.imshow(image, extent=extent_mm, interpolation="antialiased", **imshow)
    ax.set_xticks([])
    ax.set_yticks([])
    left, right, bottom, top = extent_mm
    length = scale_bar_length(right - left)
    bar = AnchoredSizeBar(ax.transData, length, f"{length:g} mm", "lower right", pad=0.3, borderpad=0.4,
                          sep=3, size_vertical=(bottom - top) / 120, color="black", frameon=True,
                          fontproperties=FontProperties(size=FONT_PT))
    bar.patch.set_alpha(0.8)
    ax.add_artist(bar)
    return shown


def colour_bar(fig, shown, ax, label: str):
    """A colour bar of ``shown`` beside ``ax``, labelled with the quantity and its unit."""
    bar = fig.colorbar(shown, ax=ax, shrink=0.9, pad=0.02, fraction=0.05)
    bar.set_label(label, fontsize=FONT_PT + 1)
    bar.ax.tick_params(labelsize=FONT_PT)
    return bar


def mark_points(ax, xy_mm, labels, *, marker: str, colour: str, size: float = 7.0):
    """Hollow markers at ``xy_mm`` (n, 2) with their labels beside them, outlined to read on any paint."""
    from matplotlib import patheffects

    outline = [patheffects.withStroke(linewidth=2.5, foreground="black")]
    xy = np.asarray(xy_mm, dtype=np.float64).reshape(-1, 2)
    ax.plot(xy[:, 0], xy[:, 1], linestyle="none", marker=marker, markersize=size, markerfacecolor="none",
            markeredgecolor=colour, markeredgewidth=1.6, path_effects=outline)
    for (x, y), label in zip(xy, labels):
        ax.annotate(label, (x, y), xytext=(5, 4), textcoords="offset points", fontsize=FONT_PT, color=colour,
                    fontweight="bold", path_effects=outline)


def plot_colour_map(rgb, extent_mm, *, spectro_xy=None, laser_xy=None):
    """The colour preview (y, x, 3) with the spectro points (circles, numbered 1..) and laser points
    (triangles, L1..) at their positions in mm."""
    left, right, bottom, top = extent_mm
    fig = figure(MAP_WIDTH_IN, MAP_WIDTH_IN * (bottom - top) / (right - left) + 0.3)
    ax = fig.add_subplot()
    show_map(ax, rgb, extent_mm)
    if spectro_xy is not None and len(spectro_xy):
        mark_points(ax, spectro_xy, [str(i + 1) for i in range(len(spectro_xy))], marker="o", colour="white")
    if laser_xy is not None and len(laser_xy):
        mark_points(ax, laser_xy, [f"L{i + 1}" for i in range(len(laser_xy))], marker="^", colour="#7fffff")
    ax.set_xlim(left, right)
    ax.set_ylim(bottom, top)
    return fig
