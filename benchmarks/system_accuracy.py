"""Accuracy of `paintscan system` on simulated chart scans (run by hand; docs/system.md).

    python benchmarks/system_accuracy.py --seeds 0 1 2 3 4

Resolution: for each PSF sigma and edge size, the relative error of the measured MTF50 and MTF10
(the limiting resolution is 2 f10 PH / pitch, so its relative error is f10's) against the analytic
MTF of the simulated optics (``simulate.charts.analytic_mtf``). Distortion: for each radial
distortion (k1, k2), the measured mean and largest corner shift against the known ones (the true
corners through the same least-squares grid). One line per case: mean and worst over the seeds.
``--large`` adds one checkerboard of the paper's camera image size (3606 x 4944 px) with its wall
time and peak memory.
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from paintscan_dask.simulate.charts import simulate_charts
from paintscan_dask.system import measure_distortion, measure_resolution
from paintscan_dask.system.distortion import grid_shifts

SIGMAS = (0.8, 1.5)
EDGE_SIZES = ((180, 130), (400, 300))
DISTORTIONS = ((0.0, 0.0), (-0.04, 0.01), (0.03, 0.0))


def resolution_errors(root, *, sigma, edge_shape, seed):
    truth = simulate_charts(root, edge_shape=edge_shape, sigma_px=sigma, corners=(3, 3), square_px=8, seed=seed)
    result = measure_resolution(Path(root) / "slanted_edge.tif")
    return result.mtf50_cy_px / truth["mtf50_cy_px"] - 1, result.mtf10_cy_px / truth["mtf10_cy_px"] - 1


def distortion_errors(root, *, k1, k2, seed, sigma=1.0, **board):
    truth = simulate_charts(root, edge_shape=(40, 40), sigma_px=sigma, k1=k1, k2=k2, seed=seed, **board)
    measured = measure_distortion(Path(root) / "checkerboard.tif", corners=truth["corners"])
    known = grid_shifts(np.array(truth["corner_xy_px"]), tuple(truth["corners"]))
    return measured.mean_px, measured.max_px, known.mean_px, known.max_px


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--large", action="store_true", help="also a 3606 x 4944 px checkerboard")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        print("| sigma (px) | edge (px) | MTF50 error mean / worst | MTF10 error mean / worst |")
        print("|---|---|---|---|")
        for sigma in SIGMAS:
            for shape in EDGE_SIZES:
                errors = np.array([resolution_errors(tmp, sigma=sigma, edge_shape=shape, seed=s) for s in args.seeds])
                worst = errors[np.argmax(np.abs(errors), axis=0), [0, 1]]
                print(f"| {sigma:g} | {shape[0]} x {shape[1]} | {errors[:, 0].mean():+.2%} / {worst[0]:+.2%} | "
                      f"{errors[:, 1].mean():+.2%} / {worst[1]:+.2%} |")
        print()
        print("| k1, k2 | known mean / max (px) | measured mean / max, seed by seed (px) |")
        print("|---|---|---|")
        for k1, k2 in DISTORTIONS:
            runs = [distortion_errors(tmp, k1=k1, k2=k2, seed=s) for s in args.seeds]
            measured = ", ".join(f"{m:.3f} / {x:.3f}" for m, x, _, _ in runs)
            print(f"| {k1:g}, {k2:g} | {runs[0][2]:.3f} / {runs[0][3]:.3f} | {measured} |")
        if args.large:
            start = time.perf_counter()
            shape = (3606, 4944)
            truth = simulate_charts(tmp, edge_shape=(40, 40), board_shape=shape, square_px=160, k1=-0.03,
                                    sigma_px=1.5, seed=0)
            simulated = time.perf_counter() - start
            start = time.perf_counter()
            measured = measure_distortion(Path(tmp) / "checkerboard.tif")
            known = grid_shifts(np.array(truth["corner_xy_px"]), (23, 17))
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            print(f"\n{shape[0]} x {shape[1]} px, k1 -0.03: known {known.mean_px:.3f} / {known.max_px:.3f} px, "
                  f"measured {measured.mean_px:.3f} / {measured.max_px:.3f} px; simulated in {simulated:.1f} s, "
                  f"measured in {time.perf_counter() - start:.1f} s, peak RSS {peak:.0f} MB")


if __name__ == "__main__":
    main()
