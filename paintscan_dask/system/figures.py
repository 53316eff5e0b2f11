"""Figures of the system evaluation: the MTF of a slanted edge, and the corner shifts like the paper's Fig. 6."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from paintscan_dask.system.esfr import NYQUIST, Resolution
from paintscan_dask.system.distortion import Distortion

ARROW_LENGTH = 0.8
"""The largest shift is drawn this long on the chart, as a fraction of the corner spacing."""


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def mtf_figure(resolution: Resolution, path, *, reference=None) -> Path:
    """A PNG of the MTF (and the edge spread inset) with MTF50, MTF10 and Nyquist marked.

    ``reference(freq)``, if given, is drawn too (e.g. the simulated system's analytic MTF).
    """
    plt = _pyplot()
    sfr = resolution.sfr
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=110)
    ax.plot(sfr.freq, sfr.mtf, label=f"e-SFR ({resolution.channel})")
    if reference is not None:
        ax.plot(sfr.freq, reference(sfr.freq), "k--", lw=1, label="reference")
    for level, f in ((0.5, resolution.mtf50_cy_px), (0.1, resolution.mtf10_cy_px)):
        if np.isfinite(f):
            ax.plot([f], [level], "o", color="C3")
            ax.annotate(f"MTF{int(level * 100)} {f:.3f}", (f, level), textcoords="offset points", xytext=(6, 4))
    ax.axvline(NYQUIST, color="0.6", lw=0.8)
    ax.set(xlabel="cycles / px (along the edge normal)", ylabel="MTF", xlim=(0, 1), ylim=(0, 1.05),
           title=f"{resolution.limiting_lw_ph:.0f} LW/PH at PH {resolution.picture_height_mm:g} mm")
    ax.legend(loc="upper right")
    inset = ax.inset_axes([0.55, 0.35, 0.4, 0.3])
    inset.plot(sfr.esf_x, sfr.esf, lw=0.8)
    inset.set_xlim(-8, 8)
    inset.set_title("edge spread (px)", fontsize=8)
    inset.tick_params(labelsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)


def distortion_figure(distortion: Distortion, path) -> Path:
    """A PNG like the paper's Fig. 6: the chart with each corner's shift (drawn enlarged), and a 3-D graph
    of the shift's length at every corner."""
    plt = _pyplot()
    grid = distortion.grid
    magnitude = grid.magnitude
    fig = plt.figure(figsize=(11, 4.6), dpi=110)
    left = fig.add_subplot(1, 2, 1)
    step = distortion.preview_step
    left.imshow(distortion.preview, cmap="gray", extent=(-0.5, distortion.shape[1] - 0.5,
                                                          distortion.shape[0] - 0.5, -0.5))
    corners, shifts = grid.corners.reshape(-1, 2), grid.shifts.reshape(-1, 2)
    spacing = np.median(np.linalg.norm(np.diff(grid.ideal, axis=1), axis=-1))
    gain = ARROW_LENGTH * spacing / max(distortion.max_px, 1e-9)
    left.quiver(corners[:, 0], corners[:, 1], shifts[:, 0] * gain, shifts[:, 1] * gain, color="C3",
                angles="xy", scale_units="xy", scale=1, width=0.004)
    left.set_title(f"corner shifts, drawn x{gain:.3g} (preview 1:{step})", fontsize=9)
    left.set_axis_off()
    right = fig.add_subplot(1, 2, 2, projection="3d")
    ny, nx = magnitude.shape
    i, j = np.meshgrid(np.arange(nx), np.arange(ny))
    right.plot_surface(i, j, magnitude, cmap="viridis", linewidth=0.2, edgecolor="k")
    right.set(xlabel="corner column", ylabel="corner row", zlabel="shift (px)")
    right.set_title(f"mean {distortion.mean_px:.3f} px, largest {distortion.max_px:.3f} px ({grid.fit})", fontsize=9)
    right.invert_yaxis()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)
