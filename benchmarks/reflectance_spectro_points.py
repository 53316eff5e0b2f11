"""Table 1's reflectance rows of a finished archive recomputed by ``reflectance_kernel`` (run by hand).

    python benchmarks/reflectance_spectro_points.py ARCHIVE [--checkouts OLD NEW]

Runs the reflectance kernel (default method, the archive's noise attrs, the painting-wide metric
noise of the dask layer) on a window around each spectro point, scores the windows as
``evaluation.metrics.table1`` scores the archive (disc means against the measured spectra) and
prints mean RMSE and DE2000 with the archive's own figures. ``--checkouts OLD NEW`` computes the
windows with each source tree (``PYTHONPATH``) and prints both and the largest difference of
their estimates over the windows.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile

import numpy as np


def windows(archive: str) -> dict:
    """Reflectance (61, h, w) of the window around each spectro point, with the window's origin."""
    import zarr

    from paintscan_dask.kernels.shading import reflectance_kernel
    from paintscan_dask.model.priors import as_prior
    from paintscan_dask.stages.observations import observations

    group = zarr.open_group(archive, mode="r", use_consolidated=False)
    obs = observations(archive)
    attrs = dict(group["reflectance"].attrs)
    noise = np.asarray(attrs["noise_variance"], float)
    noise_dof = np.asarray([float(v) for v in attrs["noise_dof"]])
    pitch = float(group.attrs["pixel_pitch_mm"])
    half = int(np.ceil(float(group["spectro_reflectance"].attrs["spot_radius_mm"]) / pitch)) + 2
    rows, cols = obs.aligned.shape[-2:]
    out = {}
    for i, (x, y) in enumerate(zip(np.asarray(group["spectro_x"]), np.asarray(group["spectro_y"]))):
        r0, c0 = max(int(round(y / pitch)) - half, 0), max(int(round(x / pitch)) - half, 0)
        block = (slice(r0, min(r0 + 2 * half + 1, rows)), slice(c0, min(c0 + 2 * half + 1, cols)))
        aligned = np.asarray(obs.aligned[(Ellipsis,) + block])
        s = reflectance_kernel(aligned, np.asarray(obs.valid[(Ellipsis,) + block]),
                               np.asarray(group["normal"][(slice(None),) + block]), obs.light, obs.H,
                               incidence_deg=obs.incidence_deg, prior=as_prior(None), noise=noise,
                               noise_dof=noise_dof, metric_noise=noise / aligned.shape[0])
        out[f"w{i}"], out[f"o{i}"] = s, np.array([r0, c0])
    return out


def score(archive: str, result: dict):
    """Mean RMSE and DE2000 over the spectro points of the windows in ``result``."""
    import zarr

    from paintscan_dask.evaluation.spectro import spectro_point_errors

    group = zarr.open_group(archive, mode="r", use_consolidated=False)
    pitch = float(group.attrs["pixel_pitch_mm"])
    radius = float(group["spectro_reflectance"].attrs["spot_radius_mm"])
    measured = np.asarray(group["spectro_reflectance"])
    rmse, de = [], []
    for i, xy in enumerate(zip(np.asarray(group["spectro_x"]), np.asarray(group["spectro_y"]))):
        r0, c0 = result[f"o{i}"]
        local = np.array([[xy[0] - c0 * pitch, xy[1] - r0 * pitch]])
        e = spectro_point_errors(result[f"w{i}"], local, measured[i:i + 1], pitch_mm=pitch, radius_mm=radius)
        rmse.append(float(e.rmse[0]))
        de.append(float(e.de2000[0]))
    return float(np.mean(rmse)), float(np.mean(de))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("archive")
    ap.add_argument("--checkouts", nargs=2, metavar=("OLD", "NEW"))
    ap.add_argument("--save", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.save:
        np.savez(args.save, **windows(args.archive))
        return
    import xarray as xr

    from paintscan_dask.evaluation.metrics import spectro_errors

    stored = spectro_errors(xr.open_zarr(args.archive))
    print(f"archive as stored: RMSE {stored.mean_rmse:.5f}  DE2000 {stored.mean_de2000:.4f}")
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, tree in enumerate(args.checkouts or [None]):
            path = os.path.join(tmp, f"{k}.npz")
            env = dict(os.environ, **({"PYTHONPATH": tree} if tree else {}))
            subprocess.run([sys.executable, __file__, args.archive, "--save", path], env=env, check=True)
            result = dict(np.load(path))
            results.append(result)
            rmse, de = score(args.archive, result)
            print(f"{tree or 'this tree'}: RMSE {rmse:.5f}  DE2000 {de:.4f}")
    if len(results) == 2:
        diff = max(np.nanmax(np.abs(results[0][k] - results[1][k])) for k in results[0] if k.startswith("w"))
        print(f"largest |new - old| over the windows: {diff:.2e}")


if __name__ == "__main__":
    main()
