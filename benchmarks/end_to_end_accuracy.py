"""The Table 1 rows of whole default runs on simulated paintings, against their truth (run by hand).

    python benchmarks/end_to_end_accuracy.py --size 1024 --seeds 31 32 --geometry same opposite \
        --workdir /tmp/e2e
    python benchmarks/end_to_end_accuracy.py --size 263x300 --directions 0,90,180,270 \
        --reference-direction 90 --seeds 33 --workdir /tmp/e2e

``--size`` is N or ROWSxCOLS; ``--directions`` and ``--reference-direction`` as for ``paintscan simulate``.

For each case: simulate a scan set (placement errors +-3 degrees, +-2 mm; ColorChecker paints
and their mixtures, which are not in the default prior), run the default workflow
(`workflows/archive.yaml`) and score the archive with ``paintscan_dask.evaluation.metrics.table1``
over the painting 2 % away from its edge. One row per case, then the issues' targets.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import xarray as xr

from paintscan_dask.evaluation.metrics import table1
from paintscan_dask.pipeline import run
from paintscan_dask.cli import _angles, _scan_size
from paintscan_dask.simulate import simulate_scanset
from paintscan_dask.simulate.writer import DIRECTIONS_DEG

COLUMNS = ["registration_mean_px", "registration_max_px", "reflectance_rmse", "reflectance_de2000",
           "normal_mean_deg", "normal_max_deg", "normal_present", "height_mean_um", "height_max_um"]
TARGETS = {"registration_mean_px": ("<=", 0.15), "registration_max_px": ("<=", 0.5),
           "reflectance_rmse": ("<=", 0.0275), "reflectance_de2000": ("<=", 2.0),
           "normal_mean_deg": ("<=", 3.0), "normal_present": (">=", 0.99),
           "height_mean_um": ("<=", 12.0), "height_max_um": ("<=", 150.0)}


def evaluate(root: Path, *, size, seed: int, geometry: str, directions=DIRECTIONS_DEG,
             reference_direction=None) -> tuple[dict, float]:
    name = "x".join(map(str, size)) if isinstance(size, tuple) else str(size)
    if tuple(directions) != tuple(DIRECTIONS_DEG) or reference_direction is not None:
        name += f"-d{len(directions)}-r{reference_direction if reference_direction is not None else directions[0]:g}"
    scans = root / f"s{name}-{seed}-{geometry}"
    if not (scans / "truth.zarr" / "zarr.json").is_file():
        simulate_scanset(scans, size=size, seed=seed, geometry=geometry, directions_deg=directions,
                         reference_direction=reference_direction)
    archive = root / f"a{name}-{seed}-{geometry}.zarr"
    start = time.perf_counter()
    run(scans, archive)
    seconds = time.perf_counter() - start
    return table1(xr.open_zarr(archive), xr.open_zarr(scans / "truth.zarr")), seconds


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=_scan_size, default=1024, help="N or ROWSxCOLS")
    parser.add_argument("--directions", type=_angles, default=DIRECTIONS_DEG)
    parser.add_argument("--reference-direction", type=float)
    parser.add_argument("--seeds", type=int, nargs="+", default=[31])
    parser.add_argument("--geometry", nargs="+", default=["same", "opposite"])
    parser.add_argument("--workdir", required=True, help="scan sets and archives are kept (and reused) here")
    args = parser.parse_args(argv)
    root = Path(args.workdir)
    root.mkdir(parents=True, exist_ok=True)
    print("seed geometry " + " ".join(f"{c:>20s}" for c in COLUMNS) + "  run-s", flush=True)
    for seed in args.seeds:
        for geometry in args.geometry:
            rows, seconds = evaluate(root, size=args.size, seed=seed, geometry=geometry, directions=args.directions,
                                     reference_direction=args.reference_direction)
            print(f"{seed:4d} {geometry:8s} " + " ".join(f"{rows.get(c, float('nan')):20.4f}" for c in COLUMNS)
                  + f"  {seconds:5.0f}", flush=True)
    print("targets: " + ", ".join(f"{k} {op} {v}" for k, (op, v) in TARGETS.items()))


if __name__ == "__main__":
    main()
