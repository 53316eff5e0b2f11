"""The paper's Fig. 10: the estimated height as a 3-D mesh, with the truth and the laser points.

References
----------
Tominaga et al., "Estimation of surface properties for art paintings using a six-band scanner",
Fig. 10.
"""

from __future__ import annotations

import numpy as np


def plot_height(height, *, pitch_mm: float, truth=None, laser=None, stride: int | None = None, path=None):
    """A figure like the paper's Fig. 10: the height as a 3-D mesh (red), truth (black) if given.

    ``stride`` thins the mesh (default: ~60 lines a side); ``laser`` points are
    drawn as dots. Returns the matplotlib Figure; saved to ``path`` if given.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    z = np.asarray(height, dtype=np.float64)
    stride = stride or max(1, max(z.shape) // 60)
    rows, cols = np.mgrid[0:z.shape[0]:stride, 0:z.shape[1]:stride]
    fig = plt.figure(figsize=(7, 5))
    ax = fig.add_subplot(projection="3d")
    ax.plot_wireframe(cols * pitch_mm, rows * pitch_mm, z[::stride, ::stride], color="red", linewidth=0.4,
                      label="estimated")
    if truth is not None:
        t = np.asarray(truth, dtype=np.float64)
        ax.plot_wireframe(cols * pitch_mm, rows * pitch_mm, t[::stride, ::stride], color="black",
                          linewidth=0.3, label="truth")
    if laser is not None:
        pts = np.asarray(laser)
        ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], color="blue", s=12, label="laser")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("height (um)")
    ax.invert_yaxis()  # y runs down the painting (docs/conventions.md)
    ax.legend(loc="upper left")
    if path is not None:
        fig.savefig(path, dpi=120, bbox_inches="tight")
    return fig
