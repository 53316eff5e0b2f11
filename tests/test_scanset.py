"""The scan-set loader refuses bad input with one line naming the file."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import tifffile
import yaml

from paintscan_dask.model.conventions import WAVELENGTHS
from paintscan_dask.errors import ScanSetError
from paintscan_dask.io.scanset import load_scanset

from conftest import make_scanset, write_csv

SCAN = "scans/d090_blue.tif"


def _edit_yaml(root, **changes):
    config = yaml.safe_load((root / "scanset.yaml").read_text())
    config.update(changes)
    for key in [k for k, v in changes.items() if v is None]:
        del config[key]
    (root / "scanset.yaml").write_text(yaml.safe_dump(config))


def _truncate(root):
    path = root / SCAN
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _rewrite_scan(root, pixels, **kw):
    tifffile.imwrite(root / SCAN, pixels, **kw)


BREAKAGES = {
    "missing yaml": (lambda r: (r / "scanset.yaml").unlink(), "scanset.yaml", "no such file"),
    "malformed yaml": (lambda r: (r / "scanset.yaml").write_text("painting: [unclosed\nlamps: {"),
                       "scanset.yaml", "malformed YAML"),
    "yaml not a mapping": (lambda r: (r / "scanset.yaml").write_text("- a\n- b\n"), "scanset.yaml", "mapping"),
    "missing key": (lambda r: _edit_yaml(r, responses=None), "scanset.yaml", "missing key(s): responses"),
    "misnamed key": (lambda r: _edit_yaml(r, laser_height="measurements/laser.csv"), "scanset.yaml",
                     "unknown key(s): laser_height"),
    "reference not a direction": (lambda r: _edit_yaml(r, reference_direction=45), "scanset.yaml",
                                  "reference_direction"),
    "missing scan": (lambda r: (r / SCAN).unlink(), SCAN, "no such file"),
    "not a tiff": (lambda r: (r / SCAN).write_bytes(b"this is no image" * 100), SCAN, "not a readable TIFF"),
    "truncated tiff": (_truncate, SCAN, "truncated"),
    "8-bit scan": (lambda r: _rewrite_scan(r, np.zeros((150, 170, 3), np.uint8), photometric="rgb"),
                   SCAN, "8-bit"),
    "float scan": (lambda r: _rewrite_scan(r, np.zeros((150, 170, 3), np.float32), photometric="rgb"),
                   SCAN, "float"),
    "1-channel scan": (lambda r: _rewrite_scan(r, np.zeros((150, 170), np.uint16)), SCAN, "1 channel"),
    "2-channel scan": (lambda r: _rewrite_scan(r, np.zeros((150, 170, 2), np.uint16), photometric="minisblack",
                                               planarconfig="contig"), SCAN, "2 channel"),
    "4-channel scan": (lambda r: _rewrite_scan(r, np.zeros((150, 170, 4), np.uint16), photometric="rgb"),
                       SCAN, "4 channel"),
    "scan of another shape": (lambda r: _rewrite_scan(r, np.zeros((150, 160, 3), np.uint16), photometric="rgb"),
                              SCAN, "all scans must share one shape"),
    "responses missing a band": (lambda r: write_csv(r / "calibration/responses.csv",
                                                     ["wavelength_nm", "white_R", "white_G", "white_B", "blue_R",
                                                      "blue_G"], np.ones((61, 6)) * WAVELENGTHS[:, None] ** 0),
                                 "calibration/responses.csv", "missing band column(s) blue_B"),
    "responses bad header": (lambda r: write_csv(r / "calibration/responses.csv",
                                                 ["nm", "white_R", "white_G", "white_B", "blue_R", "blue_G",
                                                  "blue_B"], np.column_stack([WAVELENGTHS, np.ones((61, 6))])),
                             "calibration/responses.csv", "first column must be wavelength_nm"),
    "responses not numbers": (lambda r: (r / "calibration/responses.csv").write_text(
        "wavelength_nm,white_R,white_G,white_B,blue_R,blue_G,blue_B\n400,a,b,c,d,e,f\n"),
        "calibration/responses.csv", "not a number"),
    "path outside folder": (lambda r: _edit_yaml(r, responses="../outside.csv"), "scanset.yaml",
                            "resolves outside the scan-set folder"),
    "laser point off the scan": (lambda r: write_csv(r / "measurements/laser.csv", ["x_mm", "y_mm", "height_um"],
                                                     [[1.0, 1.0, 2.0], [500.0, 1.0, 3.0]]),
                                 "measurements/laser.csv", "outside the scan"),
    "prior in percent": (lambda r: (_edit_yaml(r, reflectance_prior="calibration/prior.csv"),
                                    write_csv(r / "calibration/prior.csv", ["wavelength_nm", "s1"],
                                              np.column_stack([WAVELENGTHS, np.full(61, 45.0)]))),
                         "calibration/prior.csv", "not percent"),
}


@pytest.mark.parametrize("breakage", list(BREAKAGES))
def test_refusal_names_the_file(tmp_path, breakage):
    root, _ = make_scanset(tmp_path / "scanset")
    (tmp_path / "outside.csv").write_text("wavelength_nm,x\n400,1\n")
    damage, culprit, problem = BREAKAGES[breakage]
    damage(root)
    with pytest.raises(ScanSetError) as caught:
        load_scanset(root)
    error = caught.value
    message = str(error)
    assert Path(error.path).resolve() == (root / culprit).resolve(), message
    assert message.startswith(error.path + ": ")
    assert problem in message
    assert "\n" not in message


def test_cli_refusal_is_one_line_without_traceback(tmp_path):
    root, _ = make_scanset(tmp_path / "scanset")
    _truncate(root)
    archive = tmp_path / "out.zarr"
    result = subprocess.run([sys.executable, "-m", "paintscan_dask.cli", "run", str(root), "-o", str(archive)],
                            capture_output=True, text=True)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("paintscan: error: ") and SCAN in lines[0] and "truncated" in lines[0]
    assert "Traceback" not in result.stderr
    assert not archive.exists(), "a refused scan set must not start an archive"


def test_loads_a_good_scanset(tmp_path):
    root, _ = make_scanset(tmp_path / "scanset", white_per_direction=True)
    scanset = load_scanset(root)
    assert scanset.shape == (150, 170)
    assert scanset.bands == ["white_R", "white_G", "white_B", "blue_R", "blue_G", "blue_B"]
    assert scanset.responses.shape == (6, 61)
    assert scanset.white_per_direction
    assert scanset.white_for(90.0, "blue").path.name == "blue_090.tif"
    assert scanset.laser.shape == (3, 3)
    # spectro CSV on a 380..780/10 grid is interpolated onto 400..700/5
    assert scanset.spectro.shape == (2, 61)
    np.testing.assert_allclose(scanset.spectro[1], 0.4)
    np.testing.assert_allclose(scanset.spectro[0, [0, -1]], np.interp([400, 700], np.arange(380, 781, 10),
                                                                      np.linspace(0.1, 0.6, 41)))


def test_dpi_gives_the_pitch(tmp_path):
    root, _ = make_scanset(tmp_path / "scanset")
    _edit_yaml(root, pixel_pitch_mm=None, dpi=300)
    assert load_scanset(root).pixel_pitch_mm == pytest.approx(25.4 / 300)
