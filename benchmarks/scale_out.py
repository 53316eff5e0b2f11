"""Threads against dask.distributed process workers, 1 and 2 of each, on one scan set (run by hand).

    python benchmarks/scale_out.py SCANSET WORKDIR [--repeats 1]

Runs the default workflow (`workflows/archive.yaml`) on SCANSET into a fresh archive in WORKDIR four
ways, one after the other and interleaved over ``--repeats``: dask's threaded scheduler with 1 and 2
threads, and ``pipeline.local_cluster`` with 1 and 2 single-threaded process workers (what
``paintscan run --cluster local`` starts, there with one worker per core). Prints, per way, the
wall time of the run and each stage's seconds (``paintscan_stages``), medians over the repeats, and
the speed-up of 2 workers over 1. Each archive is compared with the first one, variable by variable:
the scheduler must not change a bit.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import time
from pathlib import Path

import dask
import numpy as np
import xarray as xr

from paintscan_dask.pipeline import local_cluster, run

WAYS = ("threads-1", "threads-2", "processes-1", "processes-2")


def run_once(scanset: Path, archive: Path, way: str) -> dict:
    """Seconds of the whole run ("run") and of each stage, on the scheduler ``way``."""
    shutil.rmtree(archive, ignore_errors=True)
    kind, workers = way.split("-")
    start = time.perf_counter()
    if kind == "threads":
        with dask.config.set(scheduler="threads", num_workers=int(workers)):
            run(scanset, archive)
    else:
        from distributed import Client

        with local_cluster(int(workers)) as cluster, Client(cluster):
            run(scanset, archive)
    seconds = {"run": time.perf_counter() - start}
    stages = json.loads((archive / "zarr.json").read_text())["attributes"]["paintscan_stages"]
    return seconds | {name: record["seconds"] for name, record in stages.items()}


def same_archive(a: Path, b: Path) -> bool:
    x, y = xr.open_zarr(a), xr.open_zarr(b)
    return sorted(x.variables) == sorted(y.variables) and all(
        np.array_equal(x[n].values, y[n].values, equal_nan=x[n].dtype.kind == "f") for n in x.variables)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scanset", type=Path)
    parser.add_argument("workdir", type=Path)
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args(argv)
    args.workdir.mkdir(parents=True, exist_ok=True)
    times = {way: [] for way in WAYS}
    first = None
    for _ in range(args.repeats):
        for way in WAYS:
            archive = args.workdir / f"{way}.zarr"
            times[way].append(run_once(args.scanset, archive, way))
            print(way, {k: round(v, 1) for k, v in times[way][-1].items()}, flush=True)
            if first is None:
                first = args.workdir / "first.zarr"
                shutil.rmtree(first, ignore_errors=True)
                archive.rename(first)
            elif not same_archive(first, archive):
                raise SystemExit(f"{way}: the archive differs from the first run's")
    columns = list(times[WAYS[0]][0])
    median = {way: {c: statistics.median(t[c] for t in times[way]) for c in columns} for way in WAYS}
    print("\n| scheduler | " + " | ".join(f"{c} (s)" for c in columns) + " |")
    print("|---|" + "---|" * len(columns))
    for way in WAYS:
        print(f"| {way} | " + " | ".join(f"{median[way][c]:.1f}" for c in columns) + " |")
    for kind in ("threads", "processes"):
        one, two = median[f"{kind}-1"], median[f"{kind}-2"]
        print(f"| {kind}: 1 / 2 workers | " + " | ".join(f"{one[c] / two[c]:.2f}" for c in columns) + " |")


if __name__ == "__main__":
    main()
