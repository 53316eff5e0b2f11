"""Peak memory of the report's area-averaged previews at growing painting sizes (run by hand).

For each size it area-averages a lazily generated (y, x, 3) float32 dask array in 512 px chunks to
about 820 x 600 px, with ``evaluation.preview.block_means`` and with ``products.area_mean``, and prints
the peak of the memory traced by ``tracemalloc`` (numpy's allocations, all threads) and the CPU time.
The figure that matters is the peak staying flat as the painting grows.

    python benchmarks/preview_memory.py --sizes 4100x3000 8200x6000 16400x12000
"""

from __future__ import annotations

import argparse
import time
import tracemalloc

import dask.array as da
import numpy as np
import xarray as xr

from paintscan_dask import products
from paintscan_dask.evaluation.preview import block_means


def peak_mb(rows: int, cols: int, method: str) -> tuple[float, float]:
    """Peak traced MB and CPU seconds of one area mean to ~820 px rows."""
    factor = max(1, rows // 820)
    data = da.ones((rows, cols, 3), chunks=(512, 512, 3), dtype=np.float32)
    tracemalloc.start()
    start = time.process_time()
    if method == "block_means":
        block_means(data, factor)
    else:
        products.area_mean(xr.DataArray(data, dims=("y", "x", "c")).astype(np.float64), factor).values
    peak = tracemalloc.get_traced_memory()[1] / 1e6
    tracemalloc.stop()
    return peak, time.process_time() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["4100x3000", "8200x6000", "16400x12000"])
    args = parser.parse_args()
    for method in ("block_means", "area_mean"):
        for size in args.sizes:
            rows, cols = (int(side) for side in size.split("x"))
            peak, cpu = peak_mb(rows, cols, method)
            print(f"{method:12s} {rows:6d} x {cols:6d} px: peak {peak:6.0f} MB, {cpu:5.1f} s CPU")


if __name__ == "__main__":
    main()
