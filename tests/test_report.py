"""The report: previews with bounded memory, the figures' legibility, and the page in headless Chromium."""

from __future__ import annotations

import base64
import io
import re
import shutil
import tracemalloc

import dask.array as da
import numpy as np
import pytest
import xarray as xr
from matplotlib.text import Text
from PIL import Image

from paintscan_dask import products
from paintscan_dask.cli import main
from paintscan_dask.errors import ArchiveError
from paintscan_dask.evaluation import preview
from paintscan_dask.evaluation.height_figure import laser_row, plot_height_maps, plot_height_profile
from paintscan_dask.evaluation.map_figure import FONT_PT, plot_colour_map, scale_bar_length
from paintscan_dask.evaluation.normal_map import plot_normal_map
from paintscan_dask.evaluation.report import DPI, ERROR_PERCENTILE, write_report
from paintscan_dask.evaluation.spectro import SpectroComparison, plot_spectro_points
from paintscan_dask.model.conventions import WAVELENGTHS
from paintscan_dask.model.colour import srgb_encode

VIEWPORT = (1280, 4000)


@pytest.mark.parametrize("factor", [1, 2, 3, 7, 64])
def test_block_means_are_the_area_means_on_ragged_chunks(factor):
    rng = np.random.default_rng(3)
    values = rng.normal(size=(263, 300, 3))
    values[rng.random(values.shape) < 0.3] = np.nan
    values[:20, :25] = np.nan  # blocks with no value at all
    lazy = da.from_array(values, chunks=(131, 131, 3))
    expected = products.area_mean(xr.DataArray(values, dims=("y", "x", "c")), factor).values
    np.testing.assert_allclose(preview.block_means(lazy, factor), expected, rtol=1e-12, atol=1e-14)


def test_normal_and_colour_previews_average_what_they_should():
    rng = np.random.default_rng(4)
    normal = rng.normal(size=(3, 9, 10)) + [[[0]], [[0]], [[3]]]
    normal /= np.linalg.norm(normal, axis=0)
    normal[:, 0, 0] = np.nan
    checker = np.where((np.add.outer(np.arange(9), np.arange(10)) % 2)[..., None], 255, 0).astype(np.uint8)
    ds = xr.Dataset({"normal": (("component", "y", "x"), da.from_array(normal, chunks=(3, 4, 3))),
                     "rgb": (("y", "x", "rgb_channel"), da.from_array(np.repeat(checker, 3, -1), chunks=(4, 3, 3)))},
                    coords={"y": np.arange(9) * 0.1, "x": np.arange(10) * 0.1}, attrs={"pixel_pitch_mm": 0.1})
    grid = preview.PreviewGrid.of(ds, max_px=4)  # unregistered: the whole frame, factor 3, trimmed to 9 x 9 px
    assert (grid.y0, grid.y1, grid.x0, grid.x1, grid.factor) == (0, 9, 0, 9, 3)
    assert grid.extent_mm == pytest.approx((-0.05, 0.85, 0.85, -0.05))
    grid = preview.PreviewGrid(y0=1, y1=7, x0=3, x1=9, factor=2, pitch_mm=0.1)  # a crop off the corner
    got = preview.normal_preview(grid, ds.normal)
    blocks = np.nanmean(normal[:, 1:7, 3:9].reshape(3, 3, 2, 3, 2), axis=(2, 4))
    np.testing.assert_allclose(got, blocks / np.linalg.norm(blocks, axis=0), rtol=1e-12)
    # a 2 x 2 block of a checkerboard is half white: its mean is taken in linear light, then encoded
    np.testing.assert_allclose(preview.colour_preview(grid, ds.rgb), srgb_encode(0.5), atol=1e-6)
    assert srgb_encode(0.5) > 0.7  # not the mean of the code values, 0.5


def test_previews_of_a_large_lazy_painting_stay_within_a_few_chunks():
    def normals(rows, cols):
        data = da.ones((3, rows, cols), chunks=(3, 256, 256), dtype=np.float32)
        return xr.Dataset({"normal": (("component", "y", "x"), data)},
                          coords={"y": np.arange(rows) * 0.05, "x": np.arange(cols) * 0.05},
                          attrs={"pixel_pitch_mm": 0.05})

    small = normals(300, 200)
    preview.normal_preview(preview.PreviewGrid.of(small, max_px=32), small.normal)  # dask's first-call caches
    ds = normals(2048, 1536)
    grid = preview.PreviewGrid.of(ds, max_px=128)
    tracemalloc.start()
    try:
        result = preview.normal_preview(grid, ds.normal)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert result.shape == (3, 128, 96)
    np.testing.assert_allclose(result, 3 ** -0.5)  # (1, 1, 1) renormalised
    full_float64 = 3 * 2048 * 1536 * 8
    assert peak < full_float64 / 8, f"{peak / 1e6:.1f} MB"


def test_preview_grid_is_the_painting_extent(full_run):
    ds = xr.open_zarr(full_run.archive)
    x0, y0, x1, y1 = products.painting_extent(ds)
    grid = preview.PreviewGrid.of(ds, max_px=50)
    pitch = float(ds.attrs["pixel_pitch_mm"])
    assert grid.factor == -(-max(round((y1 - y0) / pitch) + 1, round((x1 - x0) / pitch) + 1) // 50)
    assert (grid.y1 - grid.y0) % grid.factor == 0 and (grid.x1 - grid.x0) % grid.factor == 0
    assert ds.x.values[grid.x0] == x0 and ds.y.values[grid.y0] == y0
    assert 0 <= x1 - ds.x.values[grid.x1 - 1] < grid.factor * pitch
    assert max(grid.y1 - grid.y0, grid.x1 - grid.x0) // grid.factor <= 50


def test_laser_row_and_scale_bar():
    xy = [[1.0, 5.0], [3.0, 5.2], [2.0, 4.9], [1.5, 1.0], [9.0, 5.0], [2.5, 20.0]]
    np.testing.assert_array_equal(laser_row(xy, (0, 8, 10, 0)), [0, 2, 1])  # 4: off the map, 5: below it
    assert laser_row(xy, (20, 30, 10, 0)).size == 0
    assert [scale_bar_length(s) for s in (7.2, 12.0, 30.0, 0.7, 5.0)] == [1, 2, 5, 0.1, 1]


def _texts(fig):
    fig.draw_without_rendering()
    return [t for t in fig.findobj(Text) if t.get_visible() and t.get_text().strip()]


def test_every_text_of_every_figure_is_at_least_the_smallest_font():
    rng = np.random.default_rng(5)
    extent = (0.0, 8.0, 6.0, 0.0)
    spectra = rng.uniform(0.1, 0.9, (7, WAVELENGTHS.size))
    figures = {
        "spectra": plot_spectro_points(SpectroComparison(np.zeros((7, 2)), spectra * 0.9, spectra,
                                                         np.full(7, 0.01), np.full(7, 0.5))),
        "colour": plot_colour_map(rng.uniform(size=(30, 40, 3)), extent, spectro_xy=[[1, 1], [4, 3]],
                                  laser_xy=[[2, 2]]),
        "normals": plot_normal_map(np.stack([np.zeros((30, 40))] * 2 + [np.ones((30, 40))]), extent),
        "height": plot_height_maps(rng.normal(size=(30, 40)), extent, limits_um=(-2, 2),
                                   error=rng.normal(size=(30, 40)), error_limit_um=2.0,
                                   path_mm=([0, 8], [3, 3])),
        "profile": plot_height_profile(np.arange(40.0), rng.normal(size=40), truth_um=rng.normal(size=40),
                                       laser=(["L1"], [3.0], [0.5])),
    }
    for name, fig in figures.items():
        sizes = {t.get_text(): t.get_fontsize() for t in _texts(fig)}
        assert sizes and min(sizes.values()) >= FONT_PT, (name, {k: v for k, v in sizes.items() if v < FONT_PT})
    assert any(t.get_text() == "1 mm" for t in _texts(figures["colour"]))  # the scale bar
    assert any("µm" in t.get_text() for t in _texts(figures["height"]))  # the colour bars' unit


def test_a_truth_on_another_grid_is_refused_in_one_line(full_run, tmp_path, capsys):
    truth = tmp_path / "truth.zarr"
    xr.Dataset({"paint": (("y", "x"), np.ones((5, 6), np.uint16))}).to_zarr(truth)
    assert main(["report", str(full_run.archive), "-o", str(tmp_path / "r.html"), "--truth", str(truth)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and str(truth) in err and "(5, 6)" in err
    assert not (tmp_path / "r.html").exists()


@pytest.fixture(scope="module")
def page(full_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "report.html"
    return out, write_report(full_run.archive, out).read_text(encoding="utf-8")


def test_the_page_states_what_it_shows(full_run, page):
    _, text = page
    ds = xr.open_zarr(full_run.archive)
    assert re.search(r"<h1>paintscan report: [^<]+</h1>", text)
    for stage in ds.attrs["paintscan_stages"]:
        assert f"<td>{stage}</td><td>complete</td>" in text
    assert "normal error mean (deg)</td><td>" in text and "<td>9.77</td>" in text  # Table 1 beside the paper
    sources = re.findall(r'<img src="([^"]{0,30})', text)
    assert len(sources) == 6 and all(s.startswith("data:image/png;base64,") for s in sources)
    assert len(re.findall(r"<figcaption>", text)) == 6 and "µm" in text and "mm" in text
    assert "<h2>Relit (Figs. 11-12)</h2>" in text
    n_spectro, n_laser = ds.sizes["spectro_point"], ds.sizes["laser_point"]
    assert re.findall(r"<tr><td>(\d+)</td><td>[0-9.]+</td>", text) == [str(i + 1) for i in range(n_spectro)]
    assert re.findall(r"<tr><td>(L\d+)</td>", text) == [f"L{i + 1}" for i in range(n_laser)]
    # the error map's stated limit is the percentile of |estimate - truth| over the previewed extent
    truth = xr.open_zarr(full_run.scanset / "truth.zarr").assign_coords(y=ds.y, x=ds.x)
    grid = preview.PreviewGrid.of(ds)
    error = preview.block_means((grid.crop(ds.height) - grid.crop(truth.height)).data, grid.factor)
    stated = re.search(r"colour limits ±(\d+) µm, the percentile (\d+) of \|estimate − truth\|", text)
    assert float(stated.group(2)) == ERROR_PERCENTILE
    assert int(stated.group(1)) == round(np.nanpercentile(np.abs(error), ERROR_PERCENTILE))


def test_the_page_loads_in_headless_chromium(page, tmp_path):
    chromium = shutil.which("chromium")
    if chromium is None:
        pytest.skip("no `chromium` on PATH (Debian package chromium; .ci/run installs it where apt-get exists)")
    from playwright.sync_api import sync_playwright

    path, text = page
    problems, requests = [], []
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=chromium, args=["--no-sandbox", "--disable-gpu"])
        try:
            tab = browser.new_page(viewport={"width": VIEWPORT[0], "height": VIEWPORT[1]})
            tab.on("console", lambda m: problems.append(f"console {m.type}: {m.text}") if m.type in
                   ("error", "warning") else None)
            tab.on("pageerror", lambda e: problems.append(f"page error: {e}"))
            tab.on("requestfailed", lambda r: problems.append(f"failed: {r.url[:60]}"))
            tab.on("request", lambda r: requests.append(r.url.split(":")[0]))
            tab.goto(path.as_uri(), wait_until="load")
            images = tab.eval_on_selector_all(
                "img", "els => els.map(e => [e.complete, e.naturalWidth, e.naturalHeight, e.clientWidth, "
                       "e.getAttribute('width')])")
            scroll_width = tab.evaluate("document.documentElement.scrollWidth")
            shot = tmp_path / "report.png"
            tab.screenshot(path=str(shot))
        finally:
            browser.close()
    assert not problems, problems
    assert set(requests) <= {"file", "data"}  # self-contained
    assert len(images) == 6
    for complete, width, height, shown, declared in images:
        assert complete and width > 0 and height > 0  # decoded, not broken
        assert shown == int(declared) == round(width * 96 / DPI)  # at its own size: the fonts stay >= 9 pt
    assert scroll_width <= VIEWPORT[0]  # no sideways scrolling on a laptop
    screenshot = Image.open(shot)
    assert screenshot.format == "PNG" and screenshot.size == VIEWPORT
    grey = np.asarray(screenshot.convert("L"), dtype=float)
    assert grey.std() > 20 and (grey < 200).mean() > 0.1  # text, tables and figures, not a blank page
    embedded = base64.b64decode(re.search(r'src="data:image/png;base64,([^"]+)"', text).group(1))
    assert Image.open(io.BytesIO(embedded)).size[0] == images[0][1]


def test_the_report_shows_the_scanner_rows_and_the_held_out_check(full_run, tmp_path):
    """A copy of the scan set that names simulated charts, and the held-out check's scores of the archive
    against itself: both reach the page, with the numbers their own functions give."""
    import json
    from dataclasses import asdict

    from paintscan_dask.evaluation.holdout import compare
    from paintscan_dask.io import archive as archive_io
    from paintscan_dask.simulate.charts import name_charts_in_scanset, simulate_charts
    from paintscan_dask.system import system_rows

    scanset = tmp_path / "scanset"
    shutil.copytree(full_run.scanset, scanset, ignore=shutil.ignore_patterns("truth.zarr"))
    simulate_charts(scanset / "charts", edge_shape=(120, 90), board_shape=(150, 190), corners=(7, 5),
                    square_px=16, sigma_px=1.2, seed=3)
    name_charts_in_scanset(scanset, corners=(7, 5))
    archive = tmp_path / "archive.zarr"
    shutil.copytree(full_run.archive, archive)
    archive_io.update_attrs(archive, scanset_path=str(scanset))
    (tmp_path / "held").mkdir()
    scores = compare(full_run.archive, full_run.archive, 90.0, error_map=tmp_path / "held" / "relative_error.zarr")
    (tmp_path / "held" / "holdout.json").write_text(json.dumps([asdict(s) for s in scores]))

    text = write_report(archive, tmp_path / "r.html", truth=full_run.scanset / "truth.zarr",
                        holdout=tmp_path / "held").read_text(encoding="utf-8")
    rows = system_rows(scanset)
    assert f"resolution: MTF50 (cycles/px, slanted edge)</td><td>{rows['mtf50_cy_px']:.4g}</td>" in text
    assert f"mean corner shift (px)</td><td>{rows['distortion_mean_px']:.4g}</td><td>0</td>" in text
    assert "<td>4905</td>" in text and len(re.findall(r"<figcaption>", text)) == 9
    for score in scores:
        assert f"<td>90</td><td>{score.lamp}</td><td>{100 * score.median_relative_error:.1f}</td>" in text
    with pytest.raises(ArchiveError, match="no holdout.json"):
        write_report(archive, tmp_path / "r2.html", holdout=tmp_path)
