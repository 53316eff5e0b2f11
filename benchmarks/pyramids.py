"""Cost of stage ``pyramids`` and the chunk size of its levels, by measurement (run by hand).

For each candidate chunk side, writes the four pyramids of an archive (``stages.pyramids``) into a
scratch store beside nothing else (the archive is only read), and prints per product the wall
and CPU time (``time.process_time``: every thread of the process), the levels and the bytes
stored; then what a viewer pays: reading a 1024 x 1024 px window of level 0 (the chunks it
touches) and the whole coarsest level, median of ``--repeats`` reads.

    python benchmarks/pyramids.py ARCHIVE [--chunks 256,512,1024] [--repeats 5]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import xarray as xr
import zarr

from paintscan_dask.io.archive import _quiet
from paintscan_dask.stages.pyramids import GROUP, level_zero, write_pyramid

VIEWPORT_PX = 1024


def _bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def _median_read(read, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        read()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def measure(archive: Path, chunk: int, repeats: int) -> None:
    with _quiet():
        ds = xr.open_zarr(archive, consolidated=False)
    pitch = float(ds.attrs["pixel_pitch_mm"])
    origin = (float(ds.y[0]), float(ds.x[0]))
    scratch = Path(tempfile.mkdtemp(prefix="pyramids-")) / "p.zarr"
    zarr.open_group(str(scratch), mode="w", zarr_format=3)
    try:
        for product in level_zero(ds, colour_dtype="uint8", normal_map_dtype="uint8", normal_y_up=False):
            name, path = product.name, f"{GROUP}/{product.name}"
            wall, cpu = time.perf_counter(), time.process_time()
            levels = write_pyramid(scratch, product, pitch_mm=pitch, origin_mm=origin, chunk=chunk)
            wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
            group = zarr.open_group(str(scratch), path=path, mode="r")
            finest, coarsest = group["0"], group[str(levels - 1)]
            rows, cols = finest.shape[-2:]
            r0, c0 = max(0, (rows - VIEWPORT_PX) // 2), max(0, (cols - VIEWPORT_PX) // 2)
            window = (Ellipsis, slice(r0, r0 + VIEWPORT_PX), slice(c0, c0 + VIEWPORT_PX))
            viewport = _median_read(lambda: finest[window], repeats)
            overview = _median_read(lambda: coarsest[...], repeats)
            print(f"chunk {chunk:5d}  {name:10s}  levels {levels}  wall {wall:6.2f} s  cpu {cpu:6.2f} s  "
                  f"stored {_bytes(scratch / path) / 2**20:7.1f} MiB  read 1024 px window {viewport * 1e3:6.1f} ms"
                  f"  coarsest level {overview * 1e3:6.1f} ms")
    finally:
        shutil.rmtree(scratch.parent)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("archive", type=Path)
    parser.add_argument("--chunks", default="256,512,1024")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    for chunk in (int(c) for c in args.chunks.split(",")):
        measure(args.archive, chunk, args.repeats)


if __name__ == "__main__":
    main()
