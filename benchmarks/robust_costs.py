"""Cost of the robust steps on one tile of a finished archive, side by side (run by hand).

    python benchmarks/robust_costs.py ARCHIVE [--repeats 3]

Times, alternating and taking medians (this machine is shared and noisy): data selection of one
512 px block (plus its 7 px halo) with ``fit="consensus"`` against ``fit="backward"``, and the
integration of one 768 px height window (a 512 px chunk plus the 128 px overlap each side) by
one round of ``robust_poisson`` against plain least squares (``dct_poisson``).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import zarr

from paintscan_dask.kernels.integration import dct_poisson, gradients_from_normals, residual_scale_um, robust_poisson
from paintscan_dask.kernels.selection import estimate_noise, lambertian_select


def central(array, size, leading=0):
    rows, cols = array.shape[-2:]
    r0, c0 = (rows - size) // 2, (cols - size) // 2
    return np.asarray(array[(slice(None),) * leading + (slice(r0, r0 + size), slice(c0, c0 + size))])


def timed(fn, repeats):
    runs = {name: [] for name in fn}
    for _ in range(repeats):
        for name, f in fn.items():
            start = time.perf_counter()
            f()
            runs[name].append(time.perf_counter() - start)
    return {name: statistics.median(t) for name, t in runs.items()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("archive")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    group = zarr.open_group(args.archive, mode="r", use_consolidated=False)
    light = np.asarray(group["light"][...], dtype=np.float64)
    aligned = central(group["aligned"], 526, leading=3).astype(np.float32)
    saturated = central(group["saturated"], 526, leading=2)
    noise = estimate_noise(central(aligned, 256, leading=3), light, central(saturated, 256, leading=2))
    select = {fit: (lambda fit=fit: lambertian_select(aligned, light, saturated, noise=noise, fit=fit))
              for fit in ("consensus", "backward")}
    t = timed(select, args.repeats)
    print(f"select, one 512 px block: consensus {t['consensus']:.2f} s, backward {t['backward']:.2f} s, "
          f"ratio {t['consensus'] / t['backward']:.2f}")
    pitch = float(group.attrs["pixel_pitch_mm"])
    p, q = gradients_from_normals(central(group["normal"], 768, leading=1))
    scale = residual_scale_um(p, q, pitch_mm=pitch)
    integrate = {"robust": lambda: robust_poisson(p, q, pitch_mm=pitch, scale_um=scale, iterations=1),
                 "least squares": lambda: dct_poisson(p, q, pitch_mm=pitch)}
    t = timed(integrate, args.repeats)
    print(f"height, one 768 px window: robust (1 round) {t['robust']:.2f} s, least squares "
          f"{t['least squares']:.3f} s, ratio {t['robust'] / t['least squares']:.0f}")


if __name__ == "__main__":
    main()
