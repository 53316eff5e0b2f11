"""The command line, end to end."""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pytest
import tifffile

from paintscan_dask import open_archive

COMMANDS = ["simulate", "ingest", "run", "report", "holdout", "demo"]


def paintscan(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "paintscan_dask.cli", *args], capture_output=True, text=True,
                          cwd=cwd)


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_has_help(command):
    result = paintscan(command, "--help")
    assert result.returncode == 0 and "usage: paintscan " + command in result.stdout


def test_demo_writes_a_complete_archive_and_says_where(tmp_path):
    result = paintscan("demo", str(tmp_path / "demo"), "--size", "263")
    assert result.returncode == 0, result.stderr
    archive = tmp_path / "demo" / "archive.zarr"
    assert str(archive) in result.stderr
    assert "Warning" not in result.stderr
    report = (tmp_path / "demo" / "report.html").read_text()
    assert "Table 1" in report and "normal error mean (deg)" in report
    share = re.search(r"share of the painting with a normal \(%\)</td><td>([0-9.]+)</td>", report)
    assert share and 90 < float(share.group(1)) <= 100 and len(share.group(1).split(".")[1]) == 3
    assert report.count("<img") >= 7  # colour, Fig. 8, Fig. 9, Fig. 10, the MTF, Fig. 6, Fig. 11
    assert "resolution at MTF 10 % (LW/PH" in report and "distortion: largest corner shift (px)" in report
    ds = open_archive(archive)
    for name in ("affine", "valid", "normal", "albedo", "reflectance", "rgb", "height"):
        assert name in ds, name
    scan = tifffile.imread(tmp_path / "demo" / "scanset" / "scans" / "d135_white.tif")
    np.testing.assert_array_equal(ds.raw.sel(direction=135, lamp="white").transpose("row", "col", "channel"), scan)


def test_unknown_workflow_parameter_is_one_line(tmp_path):
    result = paintscan("run", str(tmp_path), "-o", str(tmp_path / "a.zarr"), "--set", "ingest.chunks=5")
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [result.stderr.strip()]
    assert "has no parameter(s) chunks" in result.stderr
