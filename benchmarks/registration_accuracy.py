"""Registration and data-selection accuracy against the simulator's truth (run by hand).

    python benchmarks/registration_accuracy.py --size 1024 --seeds 11 12 --geometry same opposite

For each simulated scan set (placement errors +-3 degrees, +-2 mm): the reprojection error
of every direction (mean and max over the painting, px), and, after warp and select, the
share of truly shadowed / highlighted observations that ``valid`` drops (recall) and the
share of clean observations it drops. Prints one table row per case and direction summary, with
the register stage's wall time and its CPU time per painting pixel (core-us/px, all threads).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import xarray as xr
from scipy import ndimage

from paintscan_dask.evaluation.metrics import reprojection_error
from paintscan_dask.io.scanset import load_scanset
from paintscan_dask.kernels.resampling import to_painting_frame
from paintscan_dask.pipeline import Workflow, run
from paintscan_dask.simulate import simulate_scanset
from paintscan_dask.stages import register, select, warp


def make_case(root, *, size, seed, geometry):
    """Simulate a scan set and ingest it; returns (scan-set folder, archive)."""
    scans = Path(root) / f"s{size}-{seed}-{geometry}"
    if not (scans / "truth.zarr" / "zarr.json").is_file():
        simulate_scanset(scans, size=size, seed=seed, geometry=geometry)
    archive = Path(root) / f"a{size}-{seed}-{geometry}.zarr"
    if archive.exists():  # a finished warp or select would be skipped, not measured
        shutil.rmtree(archive)
    run(scans, archive, workflow=Workflow(name="ingest", stages={"ingest": {}}))
    return scans, archive


def registration_scores(archive, truth):
    """Per direction (mean, max) reprojection error (px) over the painting."""
    est = xr.open_zarr(archive)["affine"].values
    t = xr.open_zarr(truth)
    rows, cols = np.nonzero(t["paint"].values > 0)
    points = np.column_stack([cols, rows]).astype(float)
    errors = [reprojection_error(e, a, points) for e, a in zip(est, t["affine"].values)]
    return np.array([[e.mean(), e.max()] for e in errors])


def truth_masks(truth):
    """Shadow, highlight, saturated truth (D, L, y, x) in the painting frame (true affine)."""
    t = xr.open_zarr(truth)
    affine, shape = t["affine"].values, t["paint"].shape
    out = {}
    for name in ("shadow", "highlight", "saturated"):
        m = t[name].values
        out[name] = np.stack([[to_painting_frame(m[j, k], affine[j], shape) for k in range(m.shape[1])]
                              for j in range(m.shape[0])])
    return out, t["paint"].values > 0


def selection_scores(valid, masks, painting):
    """Shadow recall, highlight recall (dropped share) and clean dropped share, on the painting."""
    inside = np.broadcast_to(painting, valid.shape)
    dropped = ~valid
    clean = inside & ~masks["shadow"] & ~masks["highlight"] & ~masks["saturated"]
    def share(m):
        m = m & inside
        return float(dropped[m].mean()) if m.any() else float("nan")
    return share(masks["shadow"]), share(masks["highlight"]), float(dropped[clean].mean())


def evaluate(root, *, size, seed, geometry, select_params=None, warp_params=None):
    scans, archive = make_case(root, size=size, seed=seed, geometry=geometry)
    scanset = load_scanset(scans)
    start, cpu = time.perf_counter(), time.process_time()
    register.run(scanset, archive)
    t_reg, cpu_reg = time.perf_counter() - start, time.process_time() - cpu
    warp.run(scanset, archive, **(warp_params or {}))
    select.run(scanset, archive, **(select_params or {}))
    reg = registration_scores(archive, scans / "truth.zarr")
    masks, painting = truth_masks(scans / "truth.zarr")
    valid = xr.open_zarr(archive)["valid"].values
    return reg, selection_scores(valid, masks, painting), t_reg, cpu_reg * 1e6 / painting.size


def kernel_accuracy(*, size=512, seed=3, shifts=((0.37, 0.61), (0.5, 0.5), (0.13, -0.29))):
    """Interpolation error of each warp kernel on the simulator's own (aliased) painting.

    Renders the reference scan noise-free on the pixel grid and on a grid shifted by a
    sub-pixel ``shift``; resamples the first at the shift with each kernel and compares
    with the second over the painting, excluding pixels within 3 px of a shadow or a
    highlight (specular spikes of 100 x the diffuse level would dominate).

    Returns {kernel: (RMS error, 99th percentile |error|)}, relative to the median level of each band.
    """
    from paintscan_dask.simulate.writer import _Simulation
    from paintscan_dask.kernels.resampling import KERNELS, resample

    sim = _Simulation(size=size, seed=seed, geometry="same", placement_deg=3.0, placement_mm=2.0, dpi=600.0,
                      paints="colorchecker", tile=size)
    h = sim.halo

    def render(dx, dy):
        height, paint = sim.scene.sample(sim._grid_to_canvas(0, -h + dx, -h + dy), (size + 2 * h,) * 2)
        normal, lit = sim.scanner.geometry(height, h, sim.scene.max_relief_um)
        shade, spec, shadow = lit[sim.scanner.lamps[0].azimuth_deg]
        counts, high = sim.scanner.signal(0, sim.scanner.hs[paint[h:-h, h:-h]], shade, spec, np.ones((size, size)))
        counts = np.minimum(counts, 65535.0)  # the scanner clips
        return np.moveaxis(counts, -1, 0), paint[h:-h, h:-h] > 0, shadow | high.any(axis=-1)

    base, _, base_spoilt = render(0.0, 0.0)
    errors = {k: [] for k in KERNELS}
    for dx, dy in shifts:
        target, painting, spoilt = render(dx, dy)
        near = ndimage.binary_dilation(spoilt | base_spoilt, iterations=3)  # kernels reach 2-3 px
        keep = painting & ~near
        keep[:16], keep[-16:], keep[:, :16], keep[:, -16:] = False, False, False, False
        for kernel in KERNELS:
            got = resample(base, np.array([[1.0, 0, dx], [0, 1.0, dy]]), base.shape[1:], kernel=kernel)
            rel = (got - target)[:, keep] / np.median(target[:, keep], axis=1, keepdims=True)
            errors[kernel].append(rel.ravel())
    return {k: (float(np.sqrt(np.mean(np.concatenate(v) ** 2))), float(np.percentile(np.abs(np.concatenate(v)), 99)))
            for k, v in errors.items()}


class _kept:
    def __init__(self, path):
        self.path = path

    def __enter__(self):
        Path(self.path).mkdir(parents=True, exist_ok=True)
        return self.path

    def __exit__(self, *exc):
        return False


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, nargs="+", default=[1024])
    parser.add_argument("--seeds", type=int, nargs="+", default=[11])
    parser.add_argument("--geometry", nargs="+", default=["same", "opposite"])
    parser.add_argument("--method", default="lambertian")
    parser.add_argument("--workdir", default=None, help="keep (and reuse) the scan sets here")
    parser.add_argument("--kernels", action="store_true", help="only measure the warp kernels")
    args = parser.parse_args(argv)
    if args.kernels:
        print("kernel   RMS-relative-error  p99-relative-error   (noise-free render, sub-pixel shifts, clean pixels)")
        for kernel, (rms, p99) in kernel_accuracy(size=args.size[0]).items():
            print(f"{kernel:8s} {rms:18.4f} {p99:19.4f}")
        return
    with (tempfile.TemporaryDirectory() if args.workdir is None else _kept(args.workdir)) as root:
        print("seed geometry    N   worst-mean-px worst-max-px  per-direction mean/max px"
              "                                   shadow-recall highlight-recall clean-dropped  register-s "
              "core-us/px")
        for size in args.size:
            for seed in args.seeds:
                for geometry in args.geometry:
                    reg, (sh, hi, clean), t_reg, core_us = evaluate(
                        root, size=size, seed=seed, geometry=geometry, select_params={"method": args.method})
                    per = " ".join(f"{m:.2f}/{x:.2f}" for m, x in reg[1:])
                    print(f"{seed:4d} {geometry:8s} {size:5d} {reg[:, 0].max():13.3f} {reg[:, 1].max():12.3f}  "
                          f"{per}  {sh:13.3f} {hi:16.3f} {clean:13.3f}  {t_reg:10.1f} {core_us:13.2f}", flush=True)


if __name__ == "__main__":
    main()
