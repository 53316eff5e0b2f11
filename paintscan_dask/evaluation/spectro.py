"""Report helpers: an estimate against the spectro-radiometer readings at the spectro points.

``spectro_point_errors`` samples an estimate at the spectro points (``sample_discs``: the mean
over a disc around each) and scores it (RMSE, CIE DE2000); ``plot_spectro_points`` draws the
paper's Fig. 8.

References
----------
Tominaga, S. et al., "Estimation of surface properties for art paintings using a six-band
scanner" (the seed paper), Fig. 8.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from paintscan_dask.model.conventions import WAVELENGTHS
from paintscan_dask.errors import PaintscanError


@dataclass(frozen=True)
class SpectroComparison:
    """An estimate sampled at the spectro points and its errors (``spectro_point_errors``)."""

    xy_mm: np.ndarray  # (n, 2)
    estimate: np.ndarray  # (n, 61), NaN where the disc has no estimate
    measured: np.ndarray  # (n, 61)
    rmse: np.ndarray  # (n,)
    de2000: np.ndarray  # (n,)
    held_out: bool = False  # the estimates did not use the readings they are scored against
    sd: np.ndarray | None = None  # (n, 61) the estimate's sd, where the archive has one

    @property
    def mean_rmse(self) -> float:
        return float(np.nanmean(self.rmse))

    @property
    def mean_de2000(self) -> float:
        return float(np.nanmean(self.de2000))


def disc_window(x_mm, y_mm, *, pitch_mm, radius_mm, shape):
    """(ys, xs) slices of the pixels a disc of ``radius_mm`` around (x_mm, y_mm) can touch on a (rows, cols)
    grid (``sample_discs``), or None if it lies off the grid.

    >>> disc_window(1.0, 0.0, pitch_mm=0.1, radius_mm=0.2, shape=(50, 50))
    (slice(0, 3, None), slice(8, 13, None))
    """
    rows, cols = shape
    c, r, rad = x_mm / pitch_mm, y_mm / pitch_mm, radius_mm / pitch_mm
    r0, r1 = max(int(np.floor(r - rad)), 0), min(int(np.ceil(r + rad)) + 1, rows)
    c0, c1 = max(int(np.floor(c - rad)), 0), min(int(np.ceil(c + rad)) + 1, cols)
    return (slice(r0, r1), slice(c0, c1)) if r0 < r1 and c0 < c1 else None


def sample_discs(reflectance_array, xy_mm, *, pitch_mm, radius_mm=0.5) -> np.ndarray:
    """Mean spectrum (n, 61) of the pixels within ``radius_mm`` of each point (x_mm, y_mm).

    Pixel (r, c) is at ``x = c * pitch``, ``y = r * pitch`` (painting frame). Works on numpy,
    dask or xarray (wavelength, y, x) arrays; only each disc's window is read. NaN pixels are
    left out; a disc with none gives NaN (also for points off the painting).
    """
    data = reflectance_array.data if hasattr(reflectance_array, "dims") else reflectance_array  # xarray
    out = np.full((len(xy_mm), data.shape[0]), np.nan)
    rad_px = radius_mm / pitch_mm
    for i, (x, y) in enumerate(np.asarray(xy_mm, dtype=np.float64)):
        window = disc_window(x, y, pitch_mm=pitch_mm, radius_mm=radius_mm, shape=data.shape[1:])
        if window is None:
            continue
        (r0, r1), (c0, c1) = ((w.start, w.stop) for w in window)
        c, r = x / pitch_mm, y / pitch_mm
        rr, cc = np.mgrid[r0:r1, c0:c1]
        disc = (rr - r) ** 2 + (cc - c) ** 2 <= max(rad_px, 0.5) ** 2
        if not disc.any():
            continue
        window = np.asarray(data[:, r0:r1, c0:c1], dtype=np.float64)[:, disc]
        good = np.all(np.isfinite(window), axis=0)
        if good.any():
            out[i] = window[:, good].mean(axis=1)
    return out


def spectro_point_errors(reflectance_array, xy_mm, measured, *, pitch_mm, radius_mm=0.5, estimate=None,
                         sd=None) -> SpectroComparison:
    """Score an estimate at the spectro points: per-point RMSE and CIE DE2000 (D65, 2 degree).

    Parameters
    ----------
    reflectance_array : array (61, y, x)
        The archive's reflectance (numpy, dask or xarray).
    xy_mm : array_like (n, 2)
        Point positions (x_mm, y_mm) in the painting frame (scan set ``spectro_points``).
    measured : array_like (n, 61)
        Measured reflectances on ``conventions.WAVELENGTHS``.
    pitch_mm : float
        Pixel pitch.
    radius_mm : float
        Radius of the averaging disc: the spectro-radiometer's spot, no larger than the uniform
        paint area around the points (the simulator picks points whose disc of
        ``min(0.6, side / 60)`` mm holds one paint: ~0.17 mm on a 384 px test painting).
    estimate : array_like (n, 61) or None
        Held-out estimates at the points (``spectro_held_out``), scored instead of the discs.
    sd : array_like (n, 61) or None
        The estimate's sd at the points, carried along for the plot.
    """
    from paintscan_dask.model.colour import delta_e2000, rmse

    xy = np.asarray(xy_mm, dtype=np.float64).reshape(-1, 2)
    measured = np.asarray(measured, dtype=np.float64)
    if measured.shape != (len(xy), WAVELENGTHS.size):
        raise PaintscanError(f"measured must be ({len(xy)}, {WAVELENGTHS.size}), got {measured.shape}")
    held_out = estimate is not None
    est = (np.asarray(estimate, dtype=np.float64) if held_out
           else sample_discs(reflectance_array, xy, pitch_mm=pitch_mm, radius_mm=radius_mm))
    return SpectroComparison(xy, est, measured, rmse(est, measured), delta_e2000(est, measured), held_out,
                             None if sd is None else np.asarray(sd, dtype=np.float64))


def plot_spectro_points(comparison: SpectroComparison, *, columns=4, title=None):
    """A grid of small panels, estimate (red) vs measurement (black) per point, like the paper's Fig. 8.

    With the estimate's sd (``comparison.sd``), a red band of +-1 sd around it.
    Panels are numbered as the points (1, 2, ...); text is at least ``map_figure.FONT_PT`` at the figure's
    size. Returns a ``matplotlib.figure.Figure`` (not shown; save it with ``fig.savefig``).
    """
    from paintscan_dask.evaluation.map_figure import FONT_PT, figure

    n = len(comparison.xy_mm)
    columns = max(1, min(columns, n))
    rows = max(1, -(-n // columns))
    width, height = 2.4 * columns, 1.9 * rows + 0.9
    fig = figure(width, height, layout=None)  # fixed margins (inches): one draw instead of constrained layout's two
    axes = fig.subplots(rows, columns, sharex=True, sharey=True, squeeze=False, gridspec_kw={
        "left": 0.75 / width, "right": 1 - 0.1 / width, "bottom": 0.6 / height, "top": 1 - 0.55 / height,
        "wspace": 0.12, "hspace": 0.45})
    for i, ax in enumerate(axes.ravel()):
        if i >= n:
            ax.set_axis_off()
            axes.ravel()[i - columns].tick_params(labelbottom=True)  # the last panel of its column
            continue
        ax.plot(WAVELENGTHS, comparison.measured[i], color="black", lw=1.2, label="measured")
        label = "estimated (held out)" if comparison.held_out else "estimated"
        if comparison.sd is not None:
            ax.fill_between(WAVELENGTHS, comparison.estimate[i] - comparison.sd[i],
                            comparison.estimate[i] + comparison.sd[i], color="red", alpha=0.2, lw=0, label="±1 sd")
        ax.plot(WAVELENGTHS, comparison.estimate[i], color="red", lw=1.2, label=label)
        ax.set_title(f"{i + 1}: RMSE {comparison.rmse[i]:.3f}, ΔE₀₀ {comparison.de2000[i]:.2f}", fontsize=FONT_PT)
        ax.set_ylim(0, 1)
        ax.set_xticks([400, 500, 600, 700])
        ax.tick_params(labelsize=FONT_PT)
    fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="upper right", ncols=3, fontsize=FONT_PT,
               frameon=False, bbox_to_anchor=(1 - 0.1 / width, 1 - 0.02 / height))
    fig.supxlabel("wavelength (nm)", fontsize=FONT_PT + 1, y=0.1 / height, va="bottom")
    fig.supylabel("reflectance factor", fontsize=FONT_PT + 1, x=0.1 / width, ha="left")
    fig.suptitle(title or f"{n} spectro points: mean RMSE {comparison.mean_rmse:.4f}, "
                          f"mean ΔE₀₀ {comparison.mean_de2000:.2f}", fontsize=FONT_PT + 1, x=0.75 / width,
                 y=1 - 0.1 / height, ha="left", va="top")
    return fig
