"""Choose the codec and chunk size of ``raw`` by measurement (run by hand).

Reads a square window of real scans (a simulated or a museum scan set),
writes it into Zarr v3 arrays with each candidate codec and chunk size, reads
it back, and prints write and read throughput (median of repeats, candidates
interleaved so that the machine's noise falls on all alike) and the
compression ratio.

    python benchmarks/codecs.py SCANSET [--window 2048] [--repeats 5]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import BloscCodec, ZstdCodec

from paintscan_dask.io.scanset import load_scanset
from paintscan_dask.io.tiff import read_window

CANDIDATES = {
    "blosc-zstd1-shuffle": [BloscCodec(cname="zstd", clevel=1, shuffle="shuffle")],
    "blosc-zstd1-bitshuffle": [BloscCodec(cname="zstd", clevel=1, shuffle="bitshuffle")],
    "blosc-zstd3-bitshuffle": [BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle")],
    "blosc-lz4-shuffle": [BloscCodec(cname="lz4", clevel=5, shuffle="shuffle")],
    "blosc-lz4-bitshuffle": [BloscCodec(cname="lz4", clevel=5, shuffle="bitshuffle")],
    "zstd1 (no shuffle)": [ZstdCodec(level=1)],
}
CHUNKS = (512, 1024, 2048)


def load_window(scanset_path, window: int) -> np.ndarray:
    """(scans, 3, window, window) uint16 from the middle of the first scans."""
    scanset = load_scanset(scanset_path)
    infos = list(scanset.scans.values())[:4]
    rows, cols = scanset.shape
    r0, c0 = max(0, (rows - window) // 2), max(0, (cols - window) // 2)
    return np.stack([read_window(info, (r0, r0 + window), (c0, c0 + window)) for info in infos])


def measure(data: np.ndarray, compressors, chunk: int, folder: Path) -> tuple[float, float, float]:
    shutil.rmtree(folder, ignore_errors=True)
    target = zarr.create_array(str(folder), shape=data.shape, chunks=(1, 3, chunk, chunk), dtype=data.dtype,
                               compressors=compressors)
    start = time.perf_counter()
    target[...] = data
    write = time.perf_counter() - start
    start = time.perf_counter()
    back = zarr.open_array(str(folder), mode="r")[...]
    read = time.perf_counter() - start
    assert np.array_equal(back, data)
    stored = sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())
    return write, read, data.nbytes / stored


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scanset")
    parser.add_argument("--window", type=int, default=2048)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    data = load_window(args.scanset, args.window)
    mb = data.nbytes / 1e6
    results = {(name, chunk): [] for name in CANDIDATES for chunk in CHUNKS}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeats):
            for name, chunk in results:
                results[(name, chunk)].append(measure(data, CANDIDATES[name], chunk, Path(tmp) / "a.zarr"))
    print(f"window: {data.shape} uint16, {mb:.0f} MB; median of {args.repeats}")
    print("| codec | chunk | write MB/s | read MB/s | ratio |")
    print("|---|---|---|---|---|")
    for (name, chunk), runs in results.items():
        write, read, ratio = (statistics.median(r[i] for r in runs) for i in range(3))
        print(f"| {name} | {chunk} | {mb / write:.0f} | {mb / read:.0f} | {ratio:.2f} |")


if __name__ == "__main__":
    main()
