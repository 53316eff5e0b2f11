"""Exactness of the tiled height against one in-memory global solve (run by hand).

Integrates a synthetic relief (``tests/reliefs.py``: sag + tilt +
impasto strokes, several hundred um) from its exact central-difference
slopes, and again with smooth non-integrable slope errors added (what real
photometric normals have), once tiled (``height_dask``) and once in one
piece (``height_global``), on the same coarse grid, and prints the RMS
difference and the largest difference inside the blend bands. The bound the
tests hold the tiles to: RMS <= 0.5 um.

    python benchmarks/height_tiling.py [--size 4096] [--chunk 1024] [--overlap 128] [--coarse-factor 8]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import dask
import dask.array as da
import numpy as np
from scipy import ndimage

from paintscan_dask.model.conventions import UM_PER_MM
from paintscan_dask.stages.height import height_dask, height_global

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from reliefs import synthetic_relief  # noqa: E402  (a test fixture)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=4096)
    ap.add_argument("--chunk", type=int, default=1024)
    ap.add_argument("--overlap", type=int, default=128)
    ap.add_argument("--coarse-factor", type=int, default=8)
    ap.add_argument("--pitch-mm", type=float, default=25.4 / 600)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    n, pitch = args.size, args.pitch_mm
    t = time.perf_counter()
    z = synthetic_relief((n, n), pitch_mm=pitch, seed=0, n_strokes=300)
    q, p = np.gradient(z, pitch * UM_PER_MM)
    print(f"relief {n} x {n} px, {np.ptp(z):.0f} um peak to peak ({time.perf_counter() - t:.1f} s)")
    rng = np.random.default_rng(1)
    smooth_error = 0.2 * ndimage.gaussian_filter(rng.normal(0, 1, z.shape), 6)  # ~1.6 deg, curl != 0
    band = np.zeros(z.shape, bool)
    b = args.overlap // 2
    for edge in range(args.chunk, n, args.chunk):
        band[edge - b:edge + b] = True
        band[:, edge - b:edge + b] = True
    for name, (pp, qq) in {"exact slopes": (p, q), "non-integrable slopes": (p + smooth_error, q)}.items():
        t = time.perf_counter()
        with dask.config.set(scheduler="threads", num_workers=args.workers):
            tiled = height_dask(gradients=(da.from_array(pp, chunks=args.chunk), da.from_array(qq, chunks=args.chunk)),
                                pitch_mm=pitch, overlap=args.overlap, coarse_factor=args.coarse_factor).compute()
        t_tiled = time.perf_counter() - t
        t = time.perf_counter()
        ref, _ = height_global(pp, qq, pitch_mm=pitch, coarse_factor=args.coarse_factor)
        t_global = time.perf_counter() - t
        d = tiled - ref
        d -= d.mean()
        rms = float(np.sqrt(np.mean(d * d)))
        vs_truth = ref - z
        vs_truth -= vs_truth.mean()
        print(f"{name}: tiled vs global RMS {rms:.4f} um, max {np.abs(d).max():.4f} um, "
              f"max in blend bands {np.abs(d[band]).max():.4f} um, outside {np.abs(d[~band]).max():.4f} um "
              f"(chunks {args.chunk}, overlap {args.overlap}, blend {2 * b} px, coarse factor {args.coarse_factor}); "
              f"global vs truth RMS {np.sqrt(np.mean(vs_truth ** 2)):.2f} um; "
              f"{t_tiled:.1f} s tiled, {t_global:.1f} s global  [{'PASS' if rms <= 0.5 else 'FAIL'}]")


if __name__ == "__main__":
    main()
