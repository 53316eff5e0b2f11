"""How fast a conservator's queries are on an archive, and which reflectance layout serves them (run by hand).

    python benchmarks/archive_queries.py ARCHIVE --warm SMALL_ARCHIVE [--repeats 3]
    python benchmarks/archive_queries.py ARCHIVE --warm SMALL_ARCHIVE --layouts --workdir DIR [--repeats 3]

Each query runs in a fresh Python process (nothing cached in memory; the operating system's page cache is
dropped first where this process may, as root on Linux), after the same queries on another, small archive
(``--warm``), so that the code is loaded and the archive is cold; it is timed from ``xarray.open_zarr`` of the
archive to the values in memory, and the time of ``open_zarr`` is reported apart:

- ``point``: the spectrum of the pixel nearest the middle of the painting (plain xarray ``sel``);
- ``spot``: ``ds.paintscan.spectrum`` over a 0.5 mm radius there;
- ``band``: the whole 550 nm band image;
- ``crop``: the height of a 10 x 10 mm region in the middle.

``--layouts`` copies the archive's stored reflectance codes into one scratch store per candidate layout
(``LAYOUTS``: chunk shapes, with or without shards) and times ``point`` and ``band`` on each, candidates
interleaved so the machine's noise falls on all alike; it prints the medians, the store size and file
count. The tables of ``docs/performance.md`` ("Queries of an archive") come from this script.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import textwrap
from pathlib import Path

LAYOUTS = {
    "(61, 512, 512) chunks": {"chunks": (61, 512, 512)},
    "(16, 512, 512) chunks": {"chunks": (16, 512, 512)},
    "(8, 512, 512) chunks": {"chunks": (8, 512, 512)},
    "(1, 512, 512) chunks": {"chunks": (1, 512, 512)},
    "(16, 256, 256) chunks": {"chunks": (16, 256, 256)},
    "(61, 128, 128) chunks": {"chunks": (61, 128, 128)},
    "(61, 512, 512) shards of (1, 512, 512)": {"chunks": (1, 512, 512), "shards": (61, 512, 512)},
}

QUERY = textwrap.dedent("""
    import json, sys, time
    import xarray as xr
    import paintscan_dask
    path, query, warm = sys.argv[1], sys.argv[2], sys.argv[3]
    # the same query on another archive first: the code it runs is loaded and warm, the archive is not
    w = xr.open_zarr(warm)
    w.reflectance.isel(x=0, y=0).values, w.reflectance.isel(wavelength=30).values, w.height.isel(x=0).values
    start = time.perf_counter()
    ds = xr.open_zarr(path)
    opened = time.perf_counter()
    x, y = float(ds.x[ds.sizes["x"] // 2]), float(ds.y[ds.sizes["y"] // 2])
    if query == "point":
        values = ds.reflectance.sel(x=x, y=y, method="nearest").values
    elif query == "spot":
        values = ds.paintscan.spectrum(x, y, radius_mm=0.5).values
    elif query == "band":
        values = ds.reflectance.sel(wavelength=550).values
    else:
        values = ds.height.sel(x=slice(x - 5, x + 5), y=slice(y - 5, y + 5)).values
    print(json.dumps({"open": opened - start, "seconds": time.perf_counter() - opened, "shape": list(values.shape)}))
""")


def drop_page_cache() -> bool:
    """Ask Linux to drop clean cached pages (root only); whether it did."""
    try:
        os.sync()
        Path("/proc/sys/vm/drop_caches").write_text("3\n")
        return True
    except OSError:
        return False


def timed(path, query: str, warm) -> tuple[float, float]:
    """(open_zarr seconds, query seconds) in a fresh process."""
    drop_page_cache()
    out = subprocess.run([sys.executable, "-c", QUERY, str(path), query, str(warm)], check=True, capture_output=True,
                         text=True).stdout
    result = json.loads(out.strip().splitlines()[-1])
    return result["open"], result["seconds"]


def copy_reflectance(archive, target: Path, layout: dict) -> None:
    """The archive's reflectance codes (and their CF packing) into a new store with another layout."""
    import xarray as xr

    from paintscan_dask.io.blockstore import compressors

    shutil.rmtree(target, ignore_errors=True)
    source = xr.open_zarr(archive, mask_and_scale=False)[["reflectance"]].drop_vars(["rgb_channel"], errors="ignore")
    shards = layout.get("shards")
    source = source.chunk(dict(zip(("wavelength", "y", "x"), shards or layout["chunks"])))
    for name in source.variables:
        source[name].encoding = {}
    encoding = {"reflectance": {"chunks": layout["chunks"], "compressors": compressors(),
                                **({"shards": shards} if shards else {})}}
    source.to_zarr(target, encoding=encoding, zarr_format=3, consolidated=True)
    # the variable keeps its CF attributes (scale_factor, add_offset, _FillValue), so xarray decodes it


def store_size(path: Path) -> tuple[int, int]:
    files = [p for p in path.rglob("*") if p.is_file()]
    return sum(p.stat().st_size for p in files), len(files)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("archive")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--layouts", action="store_true", help="compare reflectance layouts (needs --workdir)")
    parser.add_argument("--workdir", type=Path)
    parser.add_argument("--warm", type=Path, required=True, help="a small finished archive to warm the code on")
    args = parser.parse_args(argv)
    print(f"page cache dropped before each query: {'yes' if drop_page_cache() else 'no (not root)'}")
    if not args.layouts:
        print("| query | median (s) | min | max | open_zarr median (s) |")
        print("|---|---|---|---|---|")
        for query in ("point", "spot", "band", "crop"):
            opens, times = zip(*[timed(args.archive, query, args.warm) for _ in range(args.repeats)])
            print(f"| {query} | {statistics.median(times):.3f} | {min(times):.3f} | {max(times):.3f} | "
                  f"{statistics.median(opens):.2f} |")
        return
    if args.workdir is None:
        parser.error("--layouts needs --workdir")
    stores = {}
    for i, (name, layout) in enumerate(LAYOUTS.items()):
        stores[name] = args.workdir / f"layout{i}.zarr"
        if not (stores[name] / "zarr.json").is_file():
            copy_reflectance(args.archive, stores[name], layout)
    times = {(name, q): [] for name in stores for q in ("point", "band")}
    for _ in range(args.repeats):
        for name, path in stores.items():
            for query in ("point", "band"):
                times[name, query].append(timed(path, query, args.warm)[1])
    print("| layout | point spectrum (s) | 550 nm band (s) | size (GB) | files |")
    print("|---|---|---|---|---|")
    for name, path in stores.items():
        size, files = store_size(path)
        print(f"| {name} | {statistics.median(times[name, 'point']):.3f} | "
              f"{statistics.median(times[name, 'band']):.2f} | {size / 1e9:.2f} | {files} |")


if __name__ == "__main__":
    main()
