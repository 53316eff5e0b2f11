"""The system evaluation's rows of Table 1 (resolution and distortion) from the charts a scan set names."""

from __future__ import annotations

from pathlib import Path

from paintscan_dask.io.scanset import ScanSet, load_scanset
from paintscan_dask.system.distortion import CORNERS, measure_distortion
from paintscan_dask.system.esfr import PAPER_PICTURE_HEIGHT_MM, measure_resolution

ROW_KEYS = ("mtf50_cy_px", "mtf10_cy_px", "limiting_resolution_lw_ph", "picture_height_mm", "pixel_pitch_mm",
            "distortion_mean_px", "distortion_max_px")


def system_rows(scanset, *, figures=None) -> dict:
    """Resolution and distortion of the scanner from the chart scans a scan set names (``charts``).

    Parameters
    ----------
    scanset : ScanSet or path
        A loaded scan set, or its folder.
    figures : path, optional
        A folder to write ``system_mtf.png`` and ``system_distortion.png`` into (Fig. 6).

    Returns
    -------
    dict
        ``ROW_KEYS``: MTF50 and MTF10 (cycles/px), the limiting resolution (LW/PH at MTF 10 %, capped
        at Nyquist) at ``picture_height_mm`` (the paper's 200 mm unless the scan set gives one), the
        scan set's pixel pitch, and the mean and largest corner shift (px) from the fitted ideal grid
        (homography). Values of a chart the scan set does not name are None. With ``figures``, also
        ``mtf_figure`` and ``distortion_figure``, the paths written.
    """
    if not isinstance(scanset, ScanSet):
        scanset = load_scanset(scanset)
    rows = dict.fromkeys(ROW_KEYS)
    charts = scanset.charts
    if charts is None:
        return rows
    folder = Path(figures) if figures is not None else None
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
        from paintscan_dask.system.figures import distortion_figure, mtf_figure
    if charts.slanted_edge is not None:
        height = charts.picture_height_mm or PAPER_PICTURE_HEIGHT_MM
        resolution = measure_resolution(charts.slanted_edge.path, picture_height_mm=height,
                                        pixel_pitch_mm=scanset.pixel_pitch_mm, roi=charts.slanted_edge_roi)
        rows.update(mtf50_cy_px=resolution.mtf50_cy_px, mtf10_cy_px=resolution.mtf10_cy_px,
                    limiting_resolution_lw_ph=resolution.limiting_lw_ph, picture_height_mm=height,
                    pixel_pitch_mm=scanset.pixel_pitch_mm)
        if folder is not None:
            rows["mtf_figure"] = mtf_figure(resolution, folder / "system_mtf.png")
    if charts.checkerboard is not None:
        distortion = measure_distortion(charts.checkerboard.path, corners=charts.checkerboard_corners or CORNERS)
        rows.update(distortion_mean_px=distortion.mean_px, distortion_max_px=distortion.max_px)
        if folder is not None:
            rows["distortion_figure"] = distortion_figure(distortion, folder / "system_distortion.png")
    return rows
