"""The system evaluation on simulated chart scans: e-SFR against the simulated optics' analytic MTF, checkerboard
corner shifts against the known distortion, chart scans in any TIFF layout, the scan set's charts, bad input."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import tifffile
import yaml
from scipy.special import ndtr

from paintscan_dask.cli import main
from paintscan_dask.errors import ChartError, ScanSetError
from paintscan_dask.io.scanset import load_scanset
from paintscan_dask.simulate.charts import (analytic_mtf, analytic_mtf_crossing, distort, name_charts_in_scanset,
                                            simulate_charts, slanted_edge_reflectance, undistort)
from paintscan_dask.system import measure_distortion, measure_resolution, system_rows
from paintscan_dask.system.distortion import find_corners, grid_shifts
from paintscan_dask.system.esfr import edge_sfr, lw_per_ph, mtf_crossing

from conftest import TIFF_LAYOUTS, make_scanset, write_rgb

PITCH_MM = 25.4 / 600
EDGE_SHAPE = (180, 130)  # non-square, neither side a multiple of the 512 px TIFF tiles
SYSTEMS = {  # name: sigma (px), k1, k2: a scanner with two blur levels, the blurrier behind a camera lens
    "sharp scanner": (0.8, 0.0, 0.0),
    "blurred camera": (1.5, -0.04, 0.01),
}


def _simulate(tmp_path_factory, system):
    sigma, k1, k2 = SYSTEMS[system]
    folder = tmp_path_factory.mktemp("charts")
    return folder, simulate_charts(folder, edge_shape=EDGE_SHAPE, sigma_px=sigma, k1=k1, k2=k2, seed=3)


@pytest.fixture(scope="module")
def scanner_charts(tmp_path_factory):
    return _simulate(tmp_path_factory, "sharp scanner")


@pytest.fixture(scope="module")
def camera_charts(tmp_path_factory):
    return _simulate(tmp_path_factory, "blurred camera")


@pytest.fixture(params=["scanner_charts", "camera_charts"])
def charts(request):
    return request.getfixturevalue(request.param)


def test_mtf50_and_the_limiting_resolution_match_the_analytic_mtf_of_the_simulated_psf(charts):
    folder, truth = charts
    sigma, angle = truth["sigma_px"], truth["angle_deg"]
    result = measure_resolution(folder / "slanted_edge.tif", picture_height_mm=200)
    assert result.pixel_pitch_mm == pytest.approx(PITCH_MM)  # from the TIFF's resolution tag
    assert abs(result.sfr.angle_deg) == pytest.approx(angle, abs=0.05)
    mtf50 = analytic_mtf_crossing(0.5, sigma_px=sigma, angle_deg=angle)
    mtf10 = analytic_mtf_crossing(0.1, sigma_px=sigma, angle_deg=angle)
    assert mtf10 < 0.5  # the limiting resolution is below Nyquist, so not capped
    assert result.mtf50_cy_px == pytest.approx(mtf50, rel=0.03)
    assert result.limiting_lw_ph == pytest.approx(2 * mtf10 * 200 / PITCH_MM, rel=0.05)


def test_corner_shifts_are_zero_without_distortion_and_the_known_ones_with_it(charts):
    folder, truth = charts
    result = measure_distortion(folder / "checkerboard.tif")
    assert result.grid.magnitude.shape == (17, 23)
    if truth["k1"] == 0 and truth["k2"] == 0:
        assert result.mean_px <= 0.05 and result.max_px <= 0.05
    else:
        # the known shifts: the true (distorted) corners, from the same least-squares grid
        known = grid_shifts(np.array(truth["corner_xy_px"]), tuple(truth["corners"]))
        assert known.max_px > 1.0
        assert result.mean_px == pytest.approx(known.mean_px, rel=0.05)
        assert result.max_px == pytest.approx(known.max_px, rel=0.05)


def test_the_simulated_edge_is_the_exact_pixel_mean_and_its_e_sfr_the_analytic_mtf():
    shape, sigma = (24, 20), 0.9
    exact = slanted_edge_reflectance(slice(0, 24), slice(0, 20), shape=shape, sigma_px=sigma, angle_deg=5)
    s = 48  # brute force: 48 x 48 samples of Phi(d / sigma) per pixel
    offsets = (np.arange(s) + 0.5) / s - 0.5
    r = (np.arange(24)[:, None] + offsets).ravel() - 11.5
    c = (np.arange(20)[:, None] + offsets).ravel() - 9.5
    cc, rr = np.meshgrid(c, r)
    t = np.deg2rad(5)
    samples = 0.2 + 0.6 * ndtr((cc * np.cos(t) - rr * np.sin(t)) / sigma)
    np.testing.assert_allclose(exact, samples.reshape(24, s, 20, s).mean(axis=(1, 3)), atol=1e-5)

    big = slanted_edge_reflectance(slice(0, 150), slice(0, 110), shape=(150, 110), sigma_px=sigma, angle_deg=5)
    # light on the right or the left, a vertical or a horizontal edge
    for image, vertical in ((big, True), (big[:, ::-1], True), (big.T, False)):
        sfr = edge_sfr(image)
        below_nyquist = sfr.freq <= 0.5
        assert sfr.vertical == vertical
        np.testing.assert_allclose(sfr.mtf[below_nyquist], analytic_mtf(sfr.freq[below_nyquist], sigma_px=sigma),
                                   atol=0.006)


def test_mtf_crossings_and_lw_per_ph():
    freq = np.linspace(0, 1, 11)
    assert mtf_crossing(freq, 1 - freq, 0.5) == pytest.approx(0.5)
    assert mtf_crossing(freq, 1 - freq, 0.15) == pytest.approx(0.85)
    assert np.isnan(mtf_crossing(freq, np.ones(11), 0.1))
    assert lw_per_ph(0.25, picture_height_mm=200, pixel_pitch_mm=0.05) == pytest.approx(2000)


def test_the_grid_fit_is_exact_on_a_projective_grid_and_finds_one_moved_corner():
    i, j = np.meshgrid(np.arange(9.0), np.arange(6.0))
    h = np.array([[20.0, 1.5, 40], [-1.0, 19.0, 30], [2e-4, -3e-4, 1]])
    mapped = np.column_stack([i.ravel(), j.ravel(), np.ones(54)]) @ h.T
    points = mapped[:, :2] / mapped[:, 2:]
    assert grid_shifts(points, (9, 6)).max_px < 1e-8
    assert grid_shifts(points, (9, 6), fit="affine").max_px > 0.05  # perspective is not affine
    moved = points.copy()
    moved[20] += [0.8, -0.6]
    shifts = grid_shifts(moved, (9, 6))
    assert np.unravel_index(np.argmax(shifts.magnitude), (6, 9)) == (2, 2)
    assert 0.8 < shifts.max_px < 1.0


def test_corners_found_on_a_reduced_copy_are_refined_to_the_same_places(camera_charts):
    folder, _ = camera_charts
    green = tifffile.imread(folder / "checkerboard.tif")[..., 1].astype(np.float64)  # 336 x 432 px
    direct = find_corners(green, (23, 17))
    reduced = find_corners(green, (23, 17), detection_side=250)  # searched at half size
    np.testing.assert_allclose(reduced, direct, atol=1e-3)


def test_undistort_inverts_distort():
    points = np.random.default_rng(0).uniform(0, 300, (50, 2))
    back = undistort(distort(points, shape=(250, 300), k1=-0.05, k2=0.02), shape=(250, 300), k1=-0.05, k2=0.02)
    np.testing.assert_allclose(back, points, atol=1e-9)


@pytest.mark.parametrize("layout", ["tiled", "deflate", "planar", "one-row-strips"])
def test_a_chart_scan_in_any_tiff_layout_gives_the_figures_of_the_array_it_came_from(camera_charts, tmp_path,
                                                                                     layout):
    folder, _ = camera_charts
    for name, measure in (("slanted_edge", measure_resolution), ("checkerboard", measure_distortion)):
        pixels = tifffile.imread(folder / f"{name}.tif")
        path = tmp_path / f"{name}.tif"
        write_rgb(path, pixels, **TIFF_LAYOUTS[layout])
        result = measure(path, **({"pixel_pitch_mm": PITCH_MM} if name == "slanted_edge" else {}))
        green = pixels[..., 1].astype(np.float64)
        if name == "slanted_edge":
            sfr = edge_sfr(green)
            assert (result.mtf50_cy_px, result.mtf10_cy_px) == (sfr.mtf50, sfr.mtf10)
        else:
            expected = grid_shifts(find_corners(green, (23, 17)), (23, 17))
            np.testing.assert_array_equal(result.grid.corners, expected.corners)
            assert (result.mean_px, result.max_px) == (expected.mean_px, expected.max_px)


@pytest.fixture
def flat_tiff(tmp_path):
    """A 16-bit RGB TIFF of noise about one grey level: no edge, no checkerboard."""
    path = tmp_path / "grey.tif"
    write_rgb(path, np.random.default_rng(1).integers(20000, 20100, (90, 120, 3), dtype=np.uint16))
    return path


@pytest.mark.parametrize("chart, problem", [("slanted-edge", "no edge found"),
                                            ("checkerboard", "no checkerboard of 23 x 17 inner corners found")])
def test_a_chart_scan_without_its_chart_is_one_line_exit_2(flat_tiff, capsys, chart, problem):
    assert main(["system", str(flat_tiff), "--chart", chart, "--dpi", "600"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"paintscan: error: {flat_tiff}: ") and problem in lines[0]


def test_an_8_bit_chart_scan_is_refused_naming_it(tmp_path, capsys):
    path = tmp_path / "eight.tif"
    write_rgb(path, np.zeros((40, 50, 3), np.uint8))
    assert main(["system", str(path), "--chart", "slanted-edge", "--dpi", "600"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and str(path) in err and "8-bit" in err


def test_an_edge_too_close_to_the_pixel_grid_is_refused():
    straight = slanted_edge_reflectance(slice(0, 60), slice(0, 60), shape=(60, 60), sigma_px=1, angle_deg=0.3)
    with pytest.raises(ChartError, match="0.30 degrees off the columns"):
        edge_sfr(straight)


def _scanset_with_charts(tmp_path, charts_folder, **charts_entry):
    root, _ = make_scanset(tmp_path / "scanset")
    shutil.copytree(charts_folder, root / "charts")
    config = yaml.safe_load((root / "scanset.yaml").read_text())
    config["charts"] = {"slanted_edge": "charts/slanted_edge.tif", "checkerboard": "charts/checkerboard.tif",
                        **charts_entry}
    (root / "scanset.yaml").write_text(yaml.safe_dump(config))
    return root


def test_system_rows_of_a_scan_set_are_the_charts_measurements(camera_charts, tmp_path):
    folder, _ = camera_charts
    root = _scanset_with_charts(tmp_path, folder, picture_height_mm=150, slanted_edge_roi=[10, 170, 5, 125])
    scanset = load_scanset(root)
    assert scanset.charts.picture_height_mm == 150 and scanset.charts.slanted_edge_roi == (10, 170, 5, 125)
    rows = system_rows(scanset, figures=tmp_path / "figures")
    edge = measure_resolution(folder / "slanted_edge.tif", picture_height_mm=150, pixel_pitch_mm=scanset.pixel_pitch_mm,
                              roi=(10, 170, 5, 125))
    board = measure_distortion(folder / "checkerboard.tif")
    assert rows["mtf50_cy_px"] == edge.mtf50_cy_px and rows["limiting_resolution_lw_ph"] == edge.limiting_lw_ph
    assert (rows["distortion_mean_px"], rows["distortion_max_px"]) == (board.mean_px, board.max_px)
    for figure in (rows["mtf_figure"], rows["distortion_figure"]):
        assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    no_charts, _ = make_scanset(tmp_path / "plain")
    assert all(value is None for value in system_rows(no_charts).values())


@pytest.mark.parametrize("entry, culprit, problem", [
    ({"slanted_edge": "charts/missing.tif"}, "charts/missing.tif", "no such file (named by charts: slanted_edge"),
    ({"slanted_edge": "calibration/responses.csv"}, "calibration/responses.csv", "not a readable TIFF"),
    ({"checkerboard": "charts/checkerboard.tif", "checkerboard_corner": [23, 17]}, "scanset.yaml",
     "charts: unknown key(s): checkerboard_corner"),
    ({"slanted_edge": "charts/slanted_edge.tif", "slanted_edge_roi": [0, 500, 0, 50]}, "scanset.yaml",
     "is not a window"),
    ({"checkerboard": "charts/checkerboard.tif", "checkerboard_corners": [23]}, "scanset.yaml",
     "list of 2 whole numbers"),
    ({"slanted_edge": "charts/slanted_edge.tif", "picture_height_mm": -1}, "scanset.yaml", "must be positive"),
    ({"picture_height_mm": 200}, "scanset.yaml", "must name a slanted_edge or a checkerboard"),
])
def test_bad_charts_in_a_scan_set_are_refused_in_one_line_naming_the_file(tmp_path, entry, culprit, problem):
    root, _ = make_scanset(tmp_path / "scanset")
    (root / "charts").mkdir()
    write_rgb(root / "charts/slanted_edge.tif", np.zeros((60, 80, 3), np.uint16))
    write_rgb(root / "charts/checkerboard.tif", np.zeros((60, 80, 3), np.uint16))
    config = yaml.safe_load((root / "scanset.yaml").read_text())
    config["charts"] = entry
    (root / "scanset.yaml").write_text(yaml.safe_dump(config))
    with pytest.raises(ScanSetError) as caught:
        load_scanset(root)
    assert caught.value.path.endswith(culprit) and problem in str(caught.value) and "\n" not in str(caught.value)


def test_simulate_charts_into_a_scan_set_then_measure_it_from_the_command_line(tmp_path, capsys):
    root, _ = make_scanset(tmp_path / "scanset")
    yaml_text = (root / "scanset.yaml").read_text()
    assert main(["-q", "simulate-charts", str(root), "--edge-size", "100x90", "--corners", "7x5", "--square", "12",
                 "--sigma", "0.8"]) == 0
    assert (root / "scanset.yaml").read_text().startswith(yaml_text)  # appended, the rest left as it was
    assert load_scanset(root).charts.checkerboard_corners == (7, 5)
    assert main(["system", str(root), "--json", str(tmp_path / "rows.json")]) == 0
    rows = json.loads((tmp_path / "rows.json").read_text())
    truth = json.loads((root / "charts/truth.json").read_text())
    assert rows["mtf50_cy_px"] == pytest.approx(truth["mtf50_cy_px"], rel=0.03)
    assert rows["distortion_max_px"] <= 0.05
    capsys.readouterr()
    before = (root / "charts/checkerboard.tif").read_bytes()
    assert main(["simulate-charts", str(root), "--corners", "9x7"]) == 2  # the yaml names other charts
    assert "already names other charts" in capsys.readouterr().err
    assert (root / "charts/checkerboard.tif").read_bytes() == before, "a refused command must not overwrite charts"
    name_charts_in_scanset(root, corners=(7, 5))  # the same entry again: left alone
    assert (root / "scanset.yaml").read_text().count("charts:") == 1


@pytest.mark.parametrize("command", ["system", "simulate-charts"])
def test_the_commands_have_help(command, capsys):
    with pytest.raises(SystemExit) as done:
        main([command, "--help"])
    assert done.value.code == 0 and f"usage: paintscan {command}" in capsys.readouterr().out
