"""``paintscan report``: one self-contained HTML page about an archive.

Figures are computed on a thinned copy of each map (at most ``PREVIEW_PX`` a
side), so a report of a gigapixel painting needs little memory; the scores
(``evaluate``) use every pixel.
"""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path

import numpy as np
import xarray as xr

from paintscan_dask.evaluation import metrics as evaluate
from paintscan_dask.errors import ArchiveError

PREVIEW_PX = 1024
PAPER_TABLE1 = {  # the seed paper's Table 1, scanner column (Tominaga et al., Table 1)
    "reflectance_rmse": 0.0275, "normal_mean_deg": 9.77, "normal_max_deg": 86.55, "normal_min_deg": 0.0017,
    "height_mean_um": 14.33, "height_max_um": 164.6,
}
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
}


def _thinned(array: xr.DataArray) -> np.ndarray:
    step = max(1, -(-max(array.sizes["y"], array.sizes["x"]) // PREVIEW_PX))
    return array.isel(y=slice(None, None, step), x=slice(None, None, step)).values


def _png(figure) -> str:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110, bbox_inches="tight")
    return f'<img src="data:image/png;base64,{base64.b64encode(buffer.getvalue()).decode()}">'


def _image(rgb: np.ndarray, title: str) -> str:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 6 * rgb.shape[0] / rgb.shape[1]))
    ax = fig.add_subplot()
    ax.imshow(rgb, interpolation="nearest")
    ax.set_title(title, fontsize=9)
    ax.set_axis_off()
    return _png(fig)


def _table(header, rows) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(v))}</td>" for v in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _fmt(value) -> str:
    if isinstance(value, (float, np.floating)):
        return f"{value:.4g}"
    return str(value)


def _percent(share) -> str:
    """A share as a percentage with the digits that tell 99.99 % from 100 % (4 significant would not)."""
    return f"{100 * share:.3f}"


def _sections(ds: xr.Dataset, truth: xr.Dataset | None) -> list[str]:
    from paintscan_dask.evaluation.height_figure import plot_height
    from paintscan_dask.evaluation.normal_map import normal_map_rgb
    from paintscan_dask.evaluation.spectro import plot_spectro_points

    out = []
    stages = ds.attrs.get("paintscan_stages", {})
    out.append("<h2>Run</h2>" + _table(["stage", "status", "seconds"],
                                       [[s, r.get("status"), r.get("seconds", "")] for s, r in stages.items()]))
    rows = evaluate.table1(ds, truth)
    out.append("<h2>Table 1</h2><p>Scores over the painting, away from its edge; the paper's figures are "
               "those of its scanner on the oil painting <i>River</i>.</p>"
               + _table(["quantity", "this archive", "paper (scanner)"],
                        [[ROW_NAMES[k], _percent(v) if k == "normal_present" else v, PAPER_TABLE1.get(k, "")]
                         for k, v in rows.items()]))
    if "rgb" in ds:
        out.append("<h2>Colour (sRGB, D65)</h2>" + _image(_thinned(ds.rgb), "reflectance rendered under D65"))
    spectro = evaluate.spectro_errors(ds)
    if spectro is not None:
        per_point = [[i + 1, x, y, r, e] for i, ((x, y), r, e) in
                     enumerate(zip(spectro.xy_mm, spectro.rmse, spectro.de2000))]
        out.append("<h2>Spectro points (Fig. 8)</h2>" + _png(plot_spectro_points(spectro))
                   + _table(["point", "x (mm)", "y (mm)", "RMSE", "DE2000"], per_point)
                   + f"<p>mean RMSE {spectro.mean_rmse:.4f}, mean DE2000 {spectro.mean_de2000:.2f}</p>")
    if "normal" in ds:
        out.append("<h2>Surface normals (Fig. 9)</h2><p>Vertical is white; the hue gives the direction of "
                   "the tilt (red toward +x, then around toward +y), the saturation its slant (full at "
                   "45 degrees); black: no normal.</p>" + _image(normal_map_rgb(_thinned(ds.normal)), "normals"))
    if "height" in ds:
        height = _thinned(ds.height)
        step = -(-max(ds.sizes["y"], ds.sizes["x"]) // PREVIEW_PX)
        laser = None
        if "laser_height" in ds:
            laser = np.column_stack([ds.laser_x.values, ds.laser_y.values, ds.laser_height.values])
        fig = plot_height(height, pitch_mm=float(ds.attrs["pixel_pitch_mm"]) * max(1, step),
                          truth=_thinned(truth.height) if truth is not None else None, laser=laser)
        out.append("<h2>Surface height (Fig. 10)</h2><p>Red: estimated; black: truth; blue: laser points.</p>"
                   + _png(fig))
    return out


def write_report(archive, output, *, truth=None) -> Path:
    """Write the HTML report of ``archive`` to ``output``; ``truth`` defaults to the scan set's."""
    from paintscan_dask.io.archive import open_archive

    ds = open_archive(archive)
    if truth is None:
        candidate = Path(ds.attrs.get("scanset_path", "")) / "truth.zarr"
        truth = candidate if candidate.is_dir() else None
    truth_ds = xr.open_zarr(truth) if truth is not None else None
    factor = int(ds.attrs.get("bin", 1))
    if truth_ds is not None and factor > 1 and truth_ds.paint.shape != (ds.sizes["y"], ds.sizes["x"]):
        truth_ds = evaluate.truth_on_grid(truth_ds, factor)  # a quicklook of the truth's scan set
    if truth_ds is not None and truth_ds.paint.shape != (ds.sizes["y"], ds.sizes["x"]):
        raise ArchiveError(f"{truth}: its grid {truth_ds.paint.shape} is not the archive's painting frame")
    title = f"paintscan report: {ds.attrs.get('painting', Path(archive).name)}"
    style = ("body{font-family:sans-serif;max-width:60em;margin:2em auto}table{border-collapse:collapse}"
             "td,th{border:1px solid #bbb;padding:2px 8px;text-align:right}img{max-width:100%}")
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{style}</style></head><body><h1>{html.escape(title)}</h1>"
            f"<p>archive <code>{html.escape(str(archive))}</code>"
            + (f", truth <code>{html.escape(str(truth))}</code>" if truth is not None else "") + "</p>"
            + "".join(_sections(ds, truth_ds)) + "</body></html>")
    output = Path(output)
    output.write_text(page)
    return output
