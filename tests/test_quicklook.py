"""The quicklook workflow: scans binned by area-averaging as they are ingested, every later stage in mm and um."""

from __future__ import annotations

import subprocess
import warnings
from dataclasses import dataclass

import numpy as np
import pytest
import tifffile
import xarray as xr
from scipy import ndimage

from paintscan_dask import open_archive
from paintscan_dask.errors import PaintscanError
from paintscan_dask.model.conventions import FULL_SCALE
from paintscan_dask.stages.ingest import binned_length
from paintscan_dask.pipeline import Workflow, load_workflow, run
from paintscan_dask.evaluation.spectro import sample_discs

from conftest import DIRECTIONS, LAMPS, make_scanset, paintscan_command

PITCH = 25.4 / 600


def area_mean_reference(pixels: np.ndarray, factor: int) -> np.ndarray:
    """(rows, cols, 3) uint16 -> binned, written from the definition rather than from the kernel's taps.

    Binned pixel (R, C) is the mean over the square of side N centred on scan pixel (N R, N C), each
    scan pixel weighted by the area it shares with that square (pixel k spans k - 1/2 .. k + 1/2),
    over the part of the square on the scan; the full-scale value where more than a quarter of that
    area is at full scale.
    """
    rows, cols, _ = pixels.shape

    def overlaps(length):
        out = np.zeros((binned_length(length, factor), length))
        k = np.arange(length)
        for i in range(out.shape[0]):
            lo, hi = factor * i - factor / 2, factor * i + factor / 2
            out[i] = np.clip(np.minimum(k + 0.5, hi) - np.maximum(k - 0.5, lo), 0, None)
        return out

    wr, wc = overlaps(rows), overlaps(cols)
    area = wr.sum(axis=1)[:, None] * wc.sum(axis=1)[None, :]
    mean = np.stack([wr @ pixels[..., s].astype(np.float64) @ wc.T / area for s in range(3)], axis=-1)
    clipped = np.stack([wr @ (pixels[..., s] == FULL_SCALE) @ wc.T / area for s in range(3)], axis=-1)
    return np.where(clipped > 0.25, FULL_SCALE, np.minimum(np.rint(mean), FULL_SCALE - 1)).astype(np.uint16)


@pytest.mark.parametrize("factor, chunk, shape", [
    (2, 1024, (150, 170)),   # even: the end pixels of each square count half
    (3, 1024, (150, 170)),   # odd: exactly 3 x 3 px
    (4, 8, (130, 97)),       # chunks of 8 binned px: tasks read pieces of 2 x 8 px, the last ones ragged
    (5, 7, (75, 90)),        # a chunk that the factor does not divide
])
def test_ingest_bin_is_the_area_mean_of_the_square_around_every_nth_pixel(tmp_path, factor, chunk, shape):
    root, pixels = make_scanset(tmp_path / "scanset", shape=shape, seed=factor, layout="tiled")
    saturated = pixels[(0, "white")]
    saturated[20:24, 30:34, 1] = FULL_SCALE  # a highlight: some binned pixel is more than 1/4 clipped
    saturated[5, 7, 0] = saturated[-1, -1, 2] = FULL_SCALE  # lone clipped pixels: at most 1/4 of a square
    tifffile.imwrite(root / "scans" / "d000_white.tif", saturated, photometric="rgb", tile=(64, 64))
    workflow = load_workflow("ingest", overrides=[f"ingest.chunk={chunk}", f"ingest.bin={factor}"])
    ds = open_archive(run(root, tmp_path / "a.zarr", workflow=workflow))
    rows, cols = binned_length(shape[0], factor), binned_length(shape[1], factor)
    assert ds.raw.shape == (len(DIRECTIONS), len(LAMPS), 3, rows, cols)
    assert ds.raw.dtype == np.uint16
    for (d, lamp), expected in pixels.items():
        got = ds.raw.sel(direction=d, lamp=lamp).transpose("row", "col", "channel").values
        np.testing.assert_array_equal(got, area_mean_reference(expected, factor), err_msg=f"{d} {lamp}")
    assert ds.raw.sel(direction=0, lamp="white", channel="G").values.max() == FULL_SCALE
    white = tifffile.imread(root / "white" / "blue.tif")
    np.testing.assert_array_equal(ds.white_raw.sel(lamp="blue").transpose("row", "col", "channel").values,
                                  area_mean_reference(white, factor))
    # the grid: pitch N p, pixel centres at x = c N p (REFERENCE section 3), provenance in the attrs
    assert ds.attrs["pixel_pitch_mm"] == pytest.approx(factor * PITCH, rel=1e-12)
    assert ds.attrs["scan_pixel_pitch_mm"] == pytest.approx(PITCH, rel=1e-12)
    assert ds.attrs["bin"] == factor and ds.raw.attrs["bin"] == factor
    np.testing.assert_allclose(ds.x.values, np.arange(cols) * factor * PITCH, rtol=1e-12)
    np.testing.assert_allclose(ds.y.values, np.arange(rows) * factor * PITCH, rtol=1e-12)
    assert ds.x.attrs["units"] == "mm"
    # points in mm are kept as measured (they are in mm, not pixels)
    np.testing.assert_array_equal(ds.laser_x.values, [1.0, 2.0, 3.5])


def test_bin_1_is_bit_for_bit(tmp_path):
    root, pixels = make_scanset(tmp_path / "scanset", seed=2)
    ds = open_archive(run(root, tmp_path / "a.zarr", workflow=load_workflow("ingest", overrides=["ingest.bin=1"])))
    for (d, lamp), expected in pixels.items():
        np.testing.assert_array_equal(ds.raw.sel(direction=d, lamp=lamp).transpose("row", "col", "channel"), expected)
    assert ds.attrs["pixel_pitch_mm"] == ds.attrs["scan_pixel_pitch_mm"] == pytest.approx(PITCH)


@pytest.mark.parametrize("value", ["0", "-2", "1.5", "two", "true", "[2]"])
def test_bad_bin_is_refused_when_the_workflow_loads(value):
    with pytest.raises(PaintscanError, match="stage ingest: parameter bin=.* is not allowed; give a whole number >= 1"):
        load_workflow("quicklook", overrides=[f"ingest.bin={value}"])


def test_bad_bin_is_one_line_and_touches_no_archive(tmp_path):
    root, _ = make_scanset(tmp_path / "scanset")
    result = subprocess.run(paintscan_command("run", root, "-o", tmp_path / "a.zarr", "--workflow", "quicklook",
                                              "--set", "ingest.bin=0"), capture_output=True, text=True)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [result.stderr.strip()]
    assert "stage ingest: parameter bin=0 is not allowed" in result.stderr
    assert not (tmp_path / "a.zarr").exists()  # refused before the archive (and its parameters) exist
    with pytest.raises(PaintscanError, match="parameter bin=0"):
        run(root, tmp_path / "b.zarr", workflow=Workflow("mine", {"ingest": {"bin": 0}}))
    assert not (tmp_path / "b.zarr").exists()


def test_quicklook_is_the_default_workflow_on_binned_scans():
    quicklook, default = load_workflow("quicklook"), load_workflow()
    assert list(quicklook.stages) == list(default.stages)
    assert quicklook.stages["ingest"]["bin"] == 4
    assert {s: p for s, p in quicklook.stages.items() if s != "ingest"} == \
        {s: p for s, p in default.stages.items() if s != "ingest"}


FACTOR = 2
"""The quicklook factor of the whole-run test: the shared painting is 256 px, so 4 would leave 64 px
(a painting of 40 px), too few to register; 2 leaves 128 px."""


@dataclass
class Quicklook:
    ql: xr.Dataset
    full: xr.Dataset
    truth: xr.Dataset
    laser_warnings: list
    path: object


@pytest.fixture(scope="module")
def quicklook(full_run, tmp_path_factory):
    archive = tmp_path_factory.mktemp("quicklook") / "archive.zarr"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run(full_run.scanset, archive, workflow=load_workflow("quicklook", overrides=[f"ingest.bin={FACTOR}"]))
    return Quicklook(open_archive(archive), open_archive(full_run.archive),
                     xr.open_zarr(full_run.scanset / "truth.zarr"),
                     [str(w.message) for w in caught if "laser point" in str(w.message)], archive)


def test_quicklook_archive_has_the_binned_grid_in_mm(quicklook):
    ql, full = quicklook.ql, quicklook.full
    rows, cols = binned_length(full.sizes["y"], FACTOR), binned_length(full.sizes["x"], FACTOR)
    assert (ql.sizes["y"], ql.sizes["x"]) == (rows, cols) == (132, 150)  # 263 x 300 px binned by 2
    assert ql.raw.shape == full.raw.shape[:3] + (rows, cols)
    assert "aligned" not in ql
    for name in ("valid", "reflectance", "normal", "albedo", "height", "rgb"):
        assert (ql[name].sizes["y"], ql[name].sizes["x"]) == (rows, cols), name
    assert ql.attrs["pixel_pitch_mm"] == pytest.approx(FACTOR * full.attrs["pixel_pitch_mm"], rel=1e-12)
    # binned pixel (r, c) is centred on full-resolution pixel (N r, N c): the same mm
    np.testing.assert_allclose(ql.x.values, full.x.values[::FACTOR], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ql.y.values, full.y.values[::FACTOR], rtol=1e-12, atol=1e-12)
    assert ql.attrs["workflow"] == "quicklook" and ql.attrs["paintscan_stages"]["ingest"]["params"]["bin"] == FACTOR


def _binned_affine(affine, factor):
    """A full-resolution affine (reference px -> scan px) on the grid binned by ``factor``: S^-1 A S."""
    scale = np.diag([factor, factor, 1.0])
    return (np.linalg.inv(scale) @ np.vstack([affine, [0, 0, 1]]) @ scale)[:2]


def test_quicklook_registration_is_the_full_resolution_one_scaled(quicklook):
    """Same rotation, translation / N. Bounds: at 128 px the quicklook registers to 0.1-0.25 binned px (mean)
    of the full-resolution affine (measured); binning blocks [N r, N r + N) instead of squares centred on
    pixel N r (a grid off by half a scan pixel) gave 0.49."""
    ql, full, truth = quicklook.ql, quicklook.full, quicklook.truth
    rows, cols = np.nonzero(truth.paint.values[::FACTOR, ::FACTOR] > 0)
    points = np.column_stack([cols, rows, np.ones(rows.size)])
    for estimate, reference in zip(ql.affine.values, full.affine.values):
        np.testing.assert_allclose(estimate[:, :2], reference[:, :2], atol=0.01)
        error = np.linalg.norm(points @ (estimate - _binned_affine(reference, FACTOR)).T, axis=1)
        assert error.mean() < 0.35 and error.max() < 0.6
    np.testing.assert_allclose(ql.rotation_deg.values, full.rotation_deg.values, atol=0.5)


def test_quicklook_spectro_points_and_heights_agree_with_full_resolution(quicklook):
    """The checks that locate points in mm through the archive's pitch (a pitch left at the scan's puts 16
    of the 20 spectro points off the binned grid, and the laser points at the wrong place: height
    correlation ~0 with the full-resolution map; measured with the right pitch: every point on the grid,
    |mean reflectance difference| 0.02 on average, 0.07 at worst, height correlation 0.7)."""
    ql, full, truth = quicklook.ql, quicklook.full, quicklook.truth
    xy = np.column_stack([full.spectro_x.values, full.spectro_y.values])
    radius = float(full.spectro_reflectance.attrs["spot_radius_mm"])
    at_full = sample_discs(full.reflectance, xy, pitch_mm=full.attrs["pixel_pitch_mm"], radius_mm=radius)
    at_quick = sample_discs(ql.reflectance, xy, pitch_mm=ql.attrs["pixel_pitch_mm"], radius_mm=radius)
    assert np.isfinite(at_quick).all() and np.isfinite(at_full).all()
    difference = np.abs(at_quick.mean(axis=1) - at_full.mean(axis=1))
    assert difference.mean() < 0.04 and difference.max() < 0.12
    # the spectra themselves, against the spectrophotometer: within twice the full-resolution RMSE
    measured = full.spectro_reflectance.values
    rmse = [np.sqrt(np.mean((est - measured) ** 2)) for est in (at_full, at_quick)]
    assert rmse[1] < 2 * rmse[0] + 0.01

    painting = ndimage.binary_erosion(truth.paint.values[::FACTOR, ::FACTOR] > 0, iterations=4)
    height_full = full.height.values[::FACTOR, ::FACTOR][painting]
    height_quick = ql.height.values[painting]
    assert np.corrcoef(height_full, height_quick)[0, 1] > 0.5
    assert not quicklook.laser_warnings  # every laser point lies on the binned grid


def test_report_of_a_quicklook_scores_against_the_truth_on_its_grid(quicklook, tmp_path):
    from paintscan_dask.evaluation.metrics import table1, truth_on_grid
    from paintscan_dask.evaluation.report import write_report

    truth = truth_on_grid(quicklook.truth, FACTOR)
    assert truth.paint.shape == (quicklook.ql.sizes["y"], quicklook.ql.sizes["x"])
    np.testing.assert_array_equal(truth.paint.values, quicklook.truth.paint.values[::FACTOR, ::FACTOR])
    rows = table1(quicklook.ql, truth)
    assert rows["registration_mean_px"] < 0.35  # binned px: the truth's affines scaled like the archive's
    assert rows["normal_present"] > 0.9
    page = write_report(quicklook.path, tmp_path / "report.html").read_text()
    assert "normal error mean (deg)" in page and "height error mean (um)" in page
