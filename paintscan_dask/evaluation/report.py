"""``paintscan report``: one self-contained HTML page about an archive, fit to publish.

The maps show the painting's extent (``products.painting_extent``) as area-averaged previews of at most
``preview.PREVIEW_PX`` a side, computed block by block (``evaluation/preview.py``), so a report of a
gigapixel painting needs little memory; the scores (``metrics.table1``) use every pixel, chunk by chunk.
Figures are inline PNGs shown at their own size (``DPI`` image pixels per 96 CSS px), so the fonts a
reader sees are the points the figures were drawn with.
"""

from __future__ import annotations

import base64
import html
import io
import json
import tempfile
from pathlib import Path

import numpy as np
import xarray as xr

from paintscan_dask.evaluation import metrics as evaluate
from paintscan_dask.errors import ArchiveError

DPI = 144
"""Image pixels per inch of a figure: 1.5 per CSS px (96 per inch), sharp on most laptop screens."""
HEIGHT_PERCENTILE = 99.0
"""The height map's colour limits: this percentile and its complement of the previewed heights."""
ERROR_PERCENTILE = 99.0
"""The error map's symmetric limits: this percentile of |estimate - truth| over the preview."""
PAPER_TABLE1 = {  # the seed paper's Table 1, scanner column (Tominaga et al., Table 1)
    "reflectance_rmse": 0.0275, "normal_mean_deg": 9.77, "normal_max_deg": 86.55, "normal_min_deg": 0.0017,
    "height_mean_um": 14.33, "height_max_um": 164.6,
}
HOLDOUT_PERCENTILE = 99.0
"""The held-out error map's colour limit: this percentile of the previewed errors."""
CLOSE_UP_PX = 384
"""Side (px) of the full-resolution close-up render, the paper's Fig. 12; shown for paintings at least
twice as large."""
PAPER_SYSTEM = {"limiting_resolution_lw_ph": 4905, "distortion_mean_px": 0.0, "distortion_max_px": 0.0}
"""The paper's system evaluation of its scanner: 4905 LW/PH at a picture height of 200 mm, no distortion."""
ROW_NAMES = {
    "reflectance_rmse": "spectral reflectance RMSE (spectro points)",
    "reflectance_de2000": "CIE DE2000 (spectro points)",
    "registration_mean_px": "registration: worst direction's mean reprojection error (px)",
    "registration_max_px": "registration: largest reprojection error (px)",
    "normal_mean_deg": "normal error mean (deg)",
    "normal_max_deg": "normal error max (deg)",
    "normal_min_deg": "normal error min (deg)",
    "normal_present": "share of the painting with a normal (%)",
    "height_mean_um": "height error mean (um)",
    "height_max_um": "height error max (um)",
    "reflectance_sd_coverage_all": "true reflectance within +-1 sd (% of pixels x wavelengths)",
    "reflectance_sd_coverage_ends": "... at 400-425 and 675-700 nm (%)",
    "reflectance_sd_coverage_middle": "... at 450-650 nm (%)",
}
STYLE = """
body{font-family:system-ui,sans-serif;font-size:16px;line-height:1.45;max-width:1040px;margin:1.5em auto;
padding:0 1em;color:#222}
h1{font-size:1.7em;margin-bottom:.2em}h2{margin-top:1.8em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:.6em 0;font-size:.92em}
td,th{border:1px solid #bbb;padding:2px 8px;text-align:right}th{background:#f2f2f2}
td:first-child,th:first-child{text-align:left}table.facts td{text-align:left}
figure{margin:1em 0;max-width:100%}img{max-width:100%;height:auto}p{max-width:48em}
figcaption{font-size:.92em;color:#333;margin-top:.3em;max-width:48em}
.note{color:#444}.side{display:flex;flex-wrap:wrap;gap:0 1.5em;align-items:flex-start}
.side figure{margin-top:.6em}
"""


def _figure(fig, caption: str, alt: str) -> str:
    """The figure as an inline PNG shown at its own size, with a caption."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI)
    return _inline_png(buffer.getvalue(), caption, alt)


def _inline_png(data: bytes, caption: str, alt: str) -> str:
    """A PNG drawn at ``DPI``, inline and shown at its own size, with a caption."""
    width, height = (int.from_bytes(data[offset:offset + 4], "big") for offset in (16, 20))  # PNG IHDR
    css = 96 / DPI
    shown = round(width * css)
    return (f'<figure style="width:{shown}px"><img src="data:image/png;base64,{base64.b64encode(data).decode()}" '
            f'width="{shown}" height="{round(height * css)}" alt="{html.escape(alt)}">'
            f"<figcaption>{caption}</figcaption></figure>")


def _table(header, rows, *, css: str = "") -> str:
    head = "<tr>" + "".join(f"<th>{html.escape(str(h))}</th>" for h in header) + "</tr>" if header else ""
    body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(v))}</td>" for v in row) + "</tr>" for row in rows)
    return f"<table{f' class={css!r}' if css else ''}>{head}{body}</table>"


def _fmt(value) -> str:
    if isinstance(value, (float, np.floating)):
        return "" if np.isnan(value) else f"{value:.4g}"
    return str(value)


def _fixed(values, decimals: int) -> list[str]:
    return [f"{v:.{decimals}f}" for v in values]


def _percent(share) -> str:
    """A share as a percentage with the digits that tell 99.99 % from 100 % (4 significant would not)."""
    return f"{100 * share:.3f}"


def _points_xy(ds, kind: str):
    """(n, 2) x, y in mm of the ``kind`` ("spectro" or "laser") points, or None if there are none."""
    if f"{kind}_x" not in ds:
        return None
    return np.column_stack([ds[f"{kind}_x"].values, ds[f"{kind}_y"].values])


def _about(ds: xr.Dataset, grid) -> str:
    pitch = float(ds.attrs["pixel_pitch_mm"])
    rows = [["painting", ds.attrs.get("painting", "")],
            ["painting frame", f"{ds.sizes['x']} x {ds.sizes['y']} px, "
                               f"{ds.sizes['x'] * pitch:.1f} x {ds.sizes['y'] * pitch:.1f} mm"],
            ["pixel pitch", f"{1000 * pitch:.2f} µm ({25.4 / pitch:.0f} dpi)"],
            ["workflow", f"{ds.attrs.get('workflow', '')}, bin {ds.attrs.get('bin', 1)}"],
            ["created", ds.attrs.get("created", "")], ["completed", ds.attrs.get("completed", "")],
            ["paintscan", ds.attrs.get("software", {}).get("paintscan_dask", "")]]
    stages = ds.attrs.get("paintscan_stages", {})
    run = [[s, r.get("status"), r.get("finished", ""), r.get("seconds", "")] for s, r in stages.items()]
    left, right, bottom, top = grid.extent_mm
    return ("<h2>Archive and run</h2><div class='side'>" + _table(None, rows, css="facts")
            + _table(["stage", "status", "finished", "seconds"], run) + "</div>"
            + f"<p class='note'>The maps below show x {left:.2f} to {right:.2f} mm and y {top:.2f} to "
              f"{bottom:.2f} mm (x to the right, y down; "
            + ("the painting's extent, the largest rectangle that every direction's scan covers" if "affine" in ds
               else "the whole frame: the archive is not registered")
            + f"), as means over {grid.factor} x {grid.factor} archive pixels "
              f"({1000 * grid.preview_pitch_mm:.1f} µm a preview pixel).</p>")


def _system(ds) -> tuple[dict, str]:
    """The system evaluation's rows (resolution, distortion) and figures, from the charts the archive's scan
    set names (``system.system_rows``); nothing if it names none or is not where the archive says."""
    from paintscan_dask.errors import PaintscanError
    from paintscan_dask.io.scanset import load_scanset
    from paintscan_dask.system import system_rows

    try:
        scanset = load_scanset(ds.attrs.get("scanset_path", ""))
    except PaintscanError:
        return {}, ""
    if scanset.charts is None:
        return {}, ""
    with tempfile.TemporaryDirectory() as folder:
        rows = system_rows(scanset, figures=folder)
        figures = [_inline_png(Path(rows.pop(key)).read_bytes(), caption, alt)
                   for key, caption, alt in (
                       ("mtf_figure", "MTF of the slanted-edge scan (ISO 12233 e-SFR, docs/system.md)", "MTF"),
                       ("distortion_figure", "Corner shifts of the checkerboard scan from the fitted ideal grid "
                                             "(arrows magnified; Fig. 6)", "distortion"))
                   if rows.get(key)]
    height = rows.get("picture_height_mm")
    names = {"mtf50_cy_px": "resolution: MTF50 (cycles/px, slanted edge)",
             "limiting_resolution_lw_ph": f"resolution at MTF 10 % (LW/PH, picture height {height:g} mm)"
             if height else None,
             "distortion_mean_px": "distortion: mean corner shift (px)",
             "distortion_max_px": "distortion: largest corner shift (px)"}
    table = {names[key]: (value, PAPER_SYSTEM.get(key, "")) for key, value in rows.items()
             if key in names and value is not None}
    section = ("<h2>The scanner (system evaluation)</h2>" + "".join(figures)) if figures else ""
    return table, section


def _renders(ds, grid) -> str:
    """The painting relit as in the paper's Figs. 11-12: the whole extent, and a close-up of its middle
    at full resolution (``render.Scene``'s defaults: the paper's light at 80 degrees incidence)."""
    from paintscan_dask.evaluation.map_figure import plot_colour_map
    from paintscan_dask.render import Scene

    scene = Scene()
    pitch = grid.pitch_mm
    whole = (grid.x0 * pitch, grid.y0 * pitch, (grid.x1 - 1) * pitch, (grid.y1 - 1) * pitch)
    side = CLOSE_UP_PX * pitch / 2
    cx, cy = (whole[0] + whole[2]) / 2, (whole[1] + whole[3]) / 2
    views = [(whole, grid.factor, "The painting")]
    if min(grid.x1 - grid.x0, grid.y1 - grid.y0) >= 2 * CLOSE_UP_PX:  # else the whole is shown at full size
        views.append(((cx - side, cy - side, cx + side, cy + side), 1, "Its middle at full resolution"))
    figures = []
    for region, scale, what in views:
        image = ds.paintscan.render(region_mm=region, scale=scale)
        step = pitch * scale
        extent = (float(image.x[0]) - step / 2, float(image.x[-1]) + step / 2,
                  float(image.y[-1]) + step / 2, float(image.y[0]) - step / 2)
        figures.append(_figure(plot_colour_map(np.nan_to_num(image.values), extent),
                               f"{what}, rendered from the estimated reflectance and height (spectral "
                               f"Cook-Torrance, roughness {scene.roughness}, Fresnel index {scene.fresnel_index}, "
                               f"c<sub>s</sub>/c<sub>d</sub> {scene.specular_ratio}; cast shadows) under "
                               f"{scene.illuminant} at {scene.incidence_deg:g} degrees incidence from azimuth "
                               f"{scene.azimuth_deg:g} degrees (docs/render.md).", what.lower()))
    return "<h2>Relit (Figs. 11-12)</h2><div class='side'>" + "".join(figures) + "</div>"


def _holdout(path, grid) -> str:
    """The held-out-direction check's scores and error map (``paintscan holdout``, ``evaluation/holdout.py``)."""
    import dask.array as da

    from paintscan_dask.evaluation.holdout import ERROR_MAP
    from paintscan_dask.evaluation.map_figure import colour_bar, figure, show_map

    scores_file = Path(path) / "holdout.json"
    if not scores_file.is_file():
        raise ArchiveError(f"{path}: no holdout.json here; give the output folder of `paintscan holdout`")
    scores = json.loads(scores_file.read_text())
    error_figure = ""
    if (Path(path) / ERROR_MAP).is_dir():
        errors = 100 * grid.mean(xr.DataArray(da.from_zarr(str(Path(path) / ERROR_MAP)), dims=("y", "x")))
        left, right, bottom, top = grid.extent_mm
        fig = figure(6.5, 5.6 * (bottom - top) / (right - left) + 0.5)
        ax = fig.add_subplot()
        limit = float(np.nanpercentile(errors, HOLDOUT_PERCENTILE)) if np.isfinite(errors).any() else 1.0
        colour_bar(fig, show_map(ax, errors, grid.extent_mm, cmap="magma", vmin=0, vmax=limit), ax,
                   "mean |relative error| (%)")
        error_figure = _figure(fig, f"Per pixel, the mean |relative error| of the predicted scans over the lamps "
                                    f"and bands compared (%); colour limit the {HOLDOUT_PERCENTILE:g}th percentile, "
                                    f"{limit:.1f} %. White: nothing compared (shadows, highlights, beyond the extent).",
                               "held-out error map")
    return ("<h2>A scan predicted without it (held-out direction)</h2><p>The scan set was run again without "
            "one direction; from that run's reflectance and normals the instrument model predicted what the "
            "held-out direction recorded, <i>(H<sub>i</sub> &middot; s) (n &middot; l) / cos i</i>, compared here "
            "with its scans where the whole run's selection kept them (no cast shadow or highlight, which the "
            "model lacks), inside the rectangle every direction covers. Relative error: "
            "|predicted &minus; measured| / measured over the three bands of each lamp.</p>"
            + _table(["direction (deg)", "lamp", "median relative error (%)", "90th percentile (%)",
                      "median signed error (%)", "observations"],
                     [[f"{s['direction']:g}", s["lamp"], f"{100 * s['median_relative_error']:.1f}",
                       f"{100 * s['p90_relative_error']:.1f}", f"{100 * s['median_signed_error']:+.1f}",
                       s["observations"]] for s in scores]) + error_figure)


def _table1(ds, truth, system_rows) -> str:
    rows = evaluate.table1(ds, truth)
    return ("<h2>Table 1: accuracy</h2><p>Scores over the painting 2 % of its size (at least 8 px) away from "
            "its edge, every pixel; the paper's figures are those of its scanner on the oil painting "
            "<i>River</i> (Tominaga et al., Table 1)." + ("" if truth is not None else
            " Without a ground truth only the spectro points can be scored.") + "</p>"
            + _table(["quantity", "this archive", "paper (scanner)"],
                     [[ROW_NAMES[k], _percent(v) if k == "normal_present" or "coverage" in k else v, PAPER_TABLE1.get(k, "")]
                      for k, v in rows.items()] + [[name, *values] for name, values in system_rows.items()]))


def _colour(ds, grid, spectro) -> str:
    """The colour image with the points marked, beside the spectro points' table."""
    from paintscan_dask.evaluation.map_figure import plot_colour_map
    from paintscan_dask.evaluation.preview import colour_preview

    figure = _figure(
        plot_colour_map(colour_preview(grid, ds.rgb), grid.extent_mm, spectro_xy=_points_xy(ds, "spectro"),
                        laser_xy=_points_xy(ds, "laser")),
        "The estimated reflectance rendered in sRGB under CIE D65 (2 degree observer), averaged in linear "
        "light. Circles: the spectro points, numbered as in the table and the spectra; triangles: the laser "
        "points L1, L2, ... of the laser table.", "colour image with the measurement points")
    table = ""
    if spectro is not None:
        table = _table(["point", "x (mm)", "y (mm)", "RMSE", "DE2000"],
                       [[i + 1, f"{x:.2f}", f"{y:.2f}", f"{r:.4f}", f"{e:.2f}"] for i, ((x, y), r, e) in
                        enumerate(zip(spectro.xy_mm, spectro.rmse, spectro.de2000))])
        table += f"<p>mean RMSE {spectro.mean_rmse:.4f},<br>mean DE2000 {spectro.mean_de2000:.2f}</p>"
        if spectro.held_out:
            table += ("<p>Each point scored by the estimate without its own reading (leave-one-out): the "
                      "reflectance stage adapted its prior to the other points.</p>")
    return f"<h2>Colour and measurement points</h2><div class='side'>{figure}<div>{table}</div></div>"


def _spectra(ds, spectro) -> str:
    from paintscan_dask.evaluation.spectro import plot_spectro_points

    radius = ds.spectro_reflectance.attrs.get("spot_radius_mm", 0.5)
    estimate = ("the estimate that did not use the point's reading (leave-one-out; red)" if spectro.held_out
                else f"the estimate averaged over the spot, radius {radius:g} mm (red)")
    band = (f"; the band: +-1 sd of the estimate (reflectance_sd, {ds.reflectance_sd.attrs.get('calibrated_on')})"
            if spectro.sd is not None else "")
    return "<h2>Spectro points (Fig. 8)</h2>" + _figure(
        plot_spectro_points(spectro),
        f"Reflectance factor against wavelength (nm) at each spectro point: the spectrophotometer's reading "
        f"(black) and {estimate}{band}; RMSE over the 61 wavelengths and CIE DE2000 under D65.",
        "spectra at the spectro points")


def _laser_table(ds, truth) -> str:
    from paintscan_dask.evaluation.preview import values_at

    xy = _points_xy(ds, "laser")
    pitch = float(ds.attrs["pixel_pitch_mm"])
    columns = [[f"L{i + 1}" for i in range(len(xy))], _fixed(xy[:, 0], 2), _fixed(xy[:, 1], 2),
               _fixed(ds.laser_height.values, 1), _fixed(values_at(ds.height, xy, pitch_mm=pitch), 1)]
    header = ["point", "x (mm)", "y (mm)", "laser (µm)", "estimated (µm)"]
    if truth is not None:
        columns.append(_fixed(values_at(truth.height, xy, pitch_mm=pitch), 1))
        header.append("truth (µm)")
    return ("<p>The laser points: the laser's height reading and, at the nearest pixel, the estimated height"
            + (" and the truth" if truth is not None else "") + " (µm, positive toward the sensor).</p>"
            + _table(header, zip(*columns)))


def _normals(ds, grid) -> str:
    from paintscan_dask.evaluation.normal_map import plot_normal_map
    from paintscan_dask.evaluation.preview import normal_preview

    return "<h2>Surface normals (Fig. 9)</h2>" + _figure(
        plot_normal_map(normal_preview(grid, ds.normal), grid.extent_mm),
        "The estimated surface normals, averaged over each preview pixel and renormalised. White: facing the "
        "sensor; the hue gives the direction of the tilt (key, right: red toward +x, then around toward +y) "
        "and the saturation its slant, full at 45 degrees and beyond; black: no normal.", "normal map")


def _height(ds, truth, grid) -> str:
    from paintscan_dask.evaluation.height_figure import plot_height_maps
    from paintscan_dask.evaluation.preview import robust_limits

    height = grid.mean(ds.height)
    limits = robust_limits(height, HEIGHT_PERCENTILE)
    error = grid.mean(ds.height - truth.height) if truth is not None else None
    error_limit = float(np.nanpercentile(np.abs(error), ERROR_PERCENTILE)) if error is not None else None
    path_mm, profile = _profile(ds, truth, grid)
    caption = (f"Estimated height: µm, positive toward the sensor; colour limits {limits[0]:.0f} to "
               f"{limits[1]:.0f} µm, percentiles {100 - HEIGHT_PERCENTILE:g} and {HEIGHT_PERCENTILE:g} of the map. "
               f"The dashed line is the profile below.")
    if error is not None:
        caption += (f" Height error: estimate − truth (µm); colour limits ±{error_limit:.0f} µm, the "
                    f"percentile {ERROR_PERCENTILE:g} of |estimate − truth| over the map (Table 1 scores "
                    f"the painting away from its edge).")
    maps = _figure(plot_height_maps(height, grid.extent_mm, limits_um=limits, error=error,
                                    error_limit_um=error_limit, path_mm=path_mm), caption, "height maps")
    return ("<h2>Surface height (Fig. 10)</h2>" + maps + profile
            + (_laser_table(ds, truth) if "laser_x" in ds else ""))


def _profile(ds, truth, grid):
    """The profile's path (x, y in mm) and its figure: through the longest row of laser points in the
    extent (``laser_row``), straight between them and level beyond, else across the middle."""
    from paintscan_dask.evaluation.height_figure import laser_row, plot_height_profile
    from paintscan_dask.evaluation.preview import values_at

    x = ds.x.values[grid.x0:grid.x1]
    laser_xy = _points_xy(ds, "laser")
    row = laser_row(laser_xy, grid.extent_mm) if laser_xy is not None else np.array([], int)
    if row.size:
        y = np.interp(x, laser_xy[row, 0], laser_xy[row, 1])
        where = ("through the laser points " + ", ".join(f"L{i + 1}" for i in row)
                 + " (straight between them, level beyond)")
        laser = ([f"L{i + 1}" for i in row], laser_xy[row, 0], ds.laser_height.values[row])
    else:
        y = np.full_like(x, float(ds.y.values[(grid.y0 + grid.y1) // 2]))
        where, laser = f"along y = {y[0]:.2f} mm", None
    path, pitch = np.column_stack([x, y]), float(ds.attrs["pixel_pitch_mm"])
    figure = plot_height_profile(
        x, values_at(ds.height, path, pitch_mm=pitch),
        truth_um=values_at(truth.height, path, pitch_mm=pitch) if truth is not None else None, laser=laser)
    caption = (f"Height (µm) at every archive pixel of the profile {where}: estimated (red)"
               + (", truth (black)" if truth is not None else "") + (" and the laser readings (blue)" if
                                                                     laser else "") + ".")
    return (x, y), _figure(figure, caption, "height profile")


def _open_truth(ds: xr.Dataset, truth):
    """The truth dataset on the archive's grid (coordinates taken from the archive), or None."""
    if truth is None:
        candidate = Path(ds.attrs.get("scanset_path", "")) / "truth.zarr"
        truth = candidate if candidate.is_dir() else None
    if truth is None:
        return None, None
    truth_ds = xr.open_zarr(truth)
    factor = int(ds.attrs.get("bin", 1))
    if factor > 1 and truth_ds.paint.shape != (ds.sizes["y"], ds.sizes["x"]):
        truth_ds = evaluate.truth_on_grid(truth_ds, factor)  # a quicklook of the truth's scan set
    if truth_ds.paint.shape != (ds.sizes["y"], ds.sizes["x"]):
        raise ArchiveError(f"{truth}: its grid {truth_ds.paint.shape} is not the archive's painting frame "
                           f"{(ds.sizes['y'], ds.sizes['x'])}")
    return truth, truth_ds.assign_coords(y=ds.y, x=ds.x)


def write_report(archive, output, *, truth=None, holdout=None) -> Path:
    """Write the HTML report of ``archive`` to ``output``; ``truth`` defaults to the scan set's; ``holdout``
    is the folder of a ``paintscan holdout`` of the archive, whose scores the report then shows."""
    from paintscan_dask.evaluation.preview import PreviewGrid
    from paintscan_dask.io.archive import open_archive

    ds = open_archive(archive)
    truth, truth_ds = _open_truth(ds, truth)
    grid = PreviewGrid.of(ds)
    title = f"paintscan report: {ds.attrs.get('painting', Path(archive).name)}"
    spectro = evaluate.spectro_errors(ds)
    system_table, system_section = _system(ds)
    sections = [_about(ds, grid), _table1(ds, truth_ds, system_table), system_section]
    if "rgb" in ds:
        sections.append(_colour(ds, grid, spectro))
    if spectro is not None:
        sections.append(_spectra(ds, spectro))
    if "normal" in ds:
        sections.append(_normals(ds, grid))
    if "height" in ds:
        sections.append(_height(ds, truth_ds, grid))
    if "height" in ds and "reflectance" in ds:
        sections.append(_renders(ds, grid))
    if holdout is not None:
        sections.append(_holdout(holdout, grid))
    page = (f"<!doctype html><html lang='en'><head><meta charset='utf-8'>"
            f"<meta name='viewport' content='width=device-width, initial-scale=1'>"
            f"<title>{html.escape(title)}</title><style>{STYLE}</style></head><body>"
            f"<h1>{html.escape(title)}</h1><p>archive <code>{html.escape(str(archive))}</code>"
            + (f", ground truth <code>{html.escape(str(truth))}</code>" if truth is not None else "") + "</p>"
            + "".join(sections) + "</body></html>")
    output = Path(output)
    output.write_text(page, encoding="utf-8")
    return output
