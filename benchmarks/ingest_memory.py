"""Peak memory and throughput of ``paintscan ingest`` at growing scan sizes (run by hand).

For each size N it simulates a scan set of N x N px scans (unless one exists
in WORKDIR already), then runs ``paintscan ingest`` under ``/usr/bin/time -v``
and prints wall time, throughput and peak RSS. The figure that matters is the
peak RSS staying flat as N grows.

    python benchmarks/ingest_memory.py WORKDIR --sizes 2048 4096 8192
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path


def time_v(command: list[str]) -> tuple[float, float]:
    """Wall seconds and peak RSS (MiB) of a command, from /usr/bin/time -v."""
    start = time.perf_counter()
    result = subprocess.run(["/usr/bin/time", "-v", *command], capture_output=True, text=True)
    wall = time.perf_counter() - start
    if result.returncode:
        sys.exit(f"{' '.join(command)} failed:\n{result.stderr}")
    peak_kib = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", result.stderr).group(1))
    return wall, peak_kib / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("workdir", type=Path)
    parser.add_argument("--sizes", type=int, nargs="+", default=[2048, 4096, 8192])
    parser.add_argument("--seed", type=int, default=101)
    args = parser.parse_args()
    paintscan = [sys.executable, "-m", "paintscan_dask.cli", "-q"]
    rows = []
    for size in args.sizes:
        scanset = args.workdir / f"scanset-{size}"
        if not (scanset / "scanset.yaml").is_file():
            wall, peak = time_v(paintscan + ["simulate", str(scanset), "--size", str(size), "--seed", str(args.seed)])
            print(f"simulate {size}: {wall:.0f} s, peak RSS {peak:.0f} MiB", flush=True)
        archive = args.workdir / f"archive-{size}.zarr"
        shutil.rmtree(archive, ignore_errors=True)
        wall, peak = time_v(paintscan + ["ingest", str(scanset), "-o", str(archive)])
        gb = sum(p.stat().st_size for p in (scanset / "scans").glob("*.tif")) / 1e9
        rows.append((size, gb, wall, peak))
        print(f"ingest {size}: {wall:.1f} s, {gb * 1e3 / wall:.0f} MB/s, peak RSS {peak:.0f} MiB", flush=True)
    print("| scan size (px) | scans (GB) | ingest wall (s) | MB/s of TIFF | peak RSS (MiB) |")
    print("|---|---|---|---|---|")
    for size, gb, wall, peak in rows:
        print(f"| {size} x {size} | {gb:.2f} | {wall:.1f} | {gb * 1e3 / wall:.0f} | {peak:.0f} |")


if __name__ == "__main__":
    main()
