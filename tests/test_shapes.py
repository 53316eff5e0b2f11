"""Whole default runs on scan sets whose direction sets and shapes are the hard ones: few directions at
odd angles, a reference direction other than the first, sides that are no multiple of any chunk."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest
import xarray as xr

from paintscan_dask import open_archive
from paintscan_dask.evaluation.metrics import table1
from paintscan_dask.simulate import simulate_scanset

from conftest import paintscan_command


@pytest.mark.parametrize("size, directions, reference, geometry, seed", [
    ((300, 263), (0, 90, 180, 270), None, "opposite", 9604),  # its black pixels once stopped the selection
    ((333, 777), (0, 100, 215), 100, "opposite", 9705),
])
def test_a_whole_run_on_few_directions_registers_and_finds_normals(tmp_path, size, directions, reference,
                                                                   geometry, seed):
    """`paintscan run` completes and `paintscan verify` passes; the reference direction's affine is the
    identity; registration meets its target (max <= 0.5 px against the truth) and the normals that are
    found are right to a few degrees (an axis or angle convention broken for such a set gives tens)."""
    scanset = simulate_scanset(tmp_path / "scanset", size=size, seed=seed, geometry=geometry,
                               directions_deg=directions, reference_direction=reference)
    archive = tmp_path / "a.zarr"
    subprocess.run(paintscan_command("-q", "run", scanset, "-o", archive), check=True)
    assert subprocess.run(paintscan_command("-q", "verify", archive)).returncode == 0
    ds = open_archive(archive)
    index = list(ds.direction.values).index(directions[0] if reference is None else reference)
    np.testing.assert_array_equal(ds.affine.values[index], np.eye(2, 3))
    rows = table1(ds, xr.open_zarr(scanset / "truth.zarr"))
    assert rows["registration_max_px"] <= 0.5
    assert rows["normal_mean_deg"] <= 15.0 and rows["normal_present"] >= 0.5
