"""Wall time and peak memory of whole default runs against an I/O floor, at growing sizes (run by hand).

    python benchmarks/whole_run.py WORKDIR --sizes 2048 4096 [--seed 2026] [--wait-for end_to_end_accuracy]

For each size N: simulate an N x N px scan set into WORKDIR (unless it is there already), then time
``paintscan run SCANSET -o ARCHIVE`` (the default workflow, threaded scheduler, on a fresh archive)
under ``/usr/bin/time -v``: wall time, peak RSS and the per-stage seconds that the archive records
(``paintscan_stages``).

Right after, the **I/O floor** of the same size, also under ``/usr/bin/time -v``, as a subprocess of
this script (``python whole_run.py --io-floor ARCHIVE --floor-store STORE``), with no computation:

1. copy ``raw`` and ``white_raw`` from the finished archive into a new Zarr v3 store, chunk by chunk,
   with the archive's shapes, dtypes, chunks and codecs (the same bytes that ingest writes);
2. read that copy once, tile by tile of the painting grid, and write every gridded output variable
   that the archive holds (those with ``y`` and ``x`` among their dimensions: aligned, saturated,
   valid, normal, albedo, reflectance, rgb, height, ...), each with the archive's shape, dtype, chunks
   and codecs, filled with data derived cheaply from the planes read (a scaled cast of the planes for
   floats, the high byte for uint8, a threshold for bools), so that the compressors see data about as
   compressible as the real outputs (the stored sizes of both are printed to check that).

Both steps run chunk by chunk on dask's threaded scheduler with 2 workers. The small tables (affine,
light, registration residuals, coordinates, ...; well under a MB) are not written. The floor store is
deleted afterwards unless ``--keep-floor``.

The table printed at the end has one row per size: Mpx per plane (N*N/1e6), run wall, Mpx/s of
painting (Mpx / run wall), peak RSS, I/O floor wall, run / floor, and the per-stage seconds.

``--wait-for PATTERN`` waits before each measurement until ``pgrep -f PATTERN`` finds no process
(other than this script and its parents), polling every 30 s for at most 15 min, and ``uptime`` is
printed before and after every measurement: the wall times depend on the load of a shared machine.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

SOURCES = ("raw", "white_raw")
SPATIAL = ("y", "x")
POLL_S = 30
WAIT_MAX_S = 15 * 60


# ------------------------------------------------------------------------------------------ helpers

def time_v(command: list[str], log: Path) -> tuple[float, float, str]:
    """Wall seconds, peak RSS (GiB) and stdout of a command run under /usr/bin/time -v (stderr to ``log``)."""
    start = time.perf_counter()
    result = subprocess.run(["/usr/bin/time", "-v", *command], capture_output=True, text=True)
    wall = time.perf_counter() - start
    log.write_text(result.stderr)
    if result.returncode:
        sys.exit(f"{' '.join(command)} failed (exit {result.returncode}), see {log}:\n{result.stderr[-3000:]}")
    peak_kib = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", result.stderr).group(1))
    return wall, peak_kib / 2**20, result.stdout


def uptime(label: str) -> None:
    print(f"  uptime {label}: {subprocess.run(['uptime'], capture_output=True, text=True).stdout.strip()}",
          flush=True)


def _ancestors() -> set[int]:
    pids, pid = set(), os.getpid()
    while pid > 1:
        pids.add(pid)
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            break
        pid = int(stat.rsplit(")", 1)[1].split()[1])
    return pids


def wait_for_quiet(pattern: str | None) -> None:
    """Wait until no process matching ``pattern`` (pgrep -f) runs, at most WAIT_MAX_S."""
    if not pattern:
        return
    mine = _ancestors()
    start = time.monotonic()
    while True:
        found = subprocess.run(["pgrep", "-f", pattern], capture_output=True, text=True).stdout.split()
        others = [p for p in found if int(p) not in mine]
        if not others:
            return
        waited = time.monotonic() - start
        if waited >= WAIT_MAX_S:
            print(f"  still running after {waited / 60:.0f} min: {pattern} (pids {' '.join(others)}); "
                  "measuring anyway", flush=True)
            return
        if waited == 0 or int(waited) % 300 < POLL_S:
            print(f"  waiting for {pattern} (pids {' '.join(others)}) to finish", flush=True)
        time.sleep(POLL_S)


def stored_bytes(store: Path, name: str) -> int:
    return sum(p.stat().st_size for p in (store / name).rglob("*") if p.is_file())


# ---------------------------------------------------------------------------------------- I/O floor

def _like(source, group, name: str):
    """An empty array in ``group`` with the shape, dtype, chunks, codecs and dims of ``source``."""
    return group.create_array(name, shape=source.shape, dtype=source.dtype, chunks=source.chunks,
                              serializer=source.serializer, compressors=source.compressors,
                              filters=source.filters, fill_value=source.fill_value,
                              dimension_names=source.metadata.dimension_names, overwrite=True)


def _derive(planes, dtype, shape_other, thresholds):
    """Data of dtype ``dtype`` and shape ``shape_other + planes.shape[1:]`` from uint16 ``planes``.

    The planes are cycled to fill the leading axes; floats are scaled casts (full mantissas, like
    resampled or estimated values), uint8 the high byte, bools a per-plane threshold.
    """
    import numpy as np

    count = math.prod(shape_other)
    pick = np.arange(count) % planes.shape[0]
    if dtype == np.bool_:
        out = planes[pick] > thresholds[pick][:, None, None]
    elif dtype.kind == "f":
        out = planes[pick].astype(dtype)
        out *= dtype.type(1 / 3000.7)
    elif dtype == np.uint8:
        out = (planes[pick] >> 8).astype(np.uint8)
    else:
        out = planes[pick].astype(dtype)
    return out.reshape(*shape_other, *planes.shape[1:])


def _tile_planes(raw, white, rows: slice, cols: slice, height: int, width: int):
    """The planes of ``raw`` and ``white_raw`` over a painting-grid tile, read once (uint16, (P, h, w)).

    A tile beyond the scans' extent (a painting grid larger than the scans) wraps around.
    """
    import numpy as np

    def window(where: slice, length: int) -> slice:
        start = where.start if where.start < length else where.start % length
        return slice(start, min(start + where.stop - where.start, length))

    r, c = window(rows, raw.shape[-2]), window(cols, raw.shape[-1])
    planes = [np.asarray(raw[..., r, c]).reshape(-1, r.stop - r.start, c.stop - c.start)]
    if white is not None:
        planes.append(np.asarray(white[..., r, c]).reshape(-1, r.stop - r.start, c.stop - c.start))
    planes = np.concatenate(planes)
    if planes.shape[1:] != (height, width):
        planes = np.pad(planes, ((0, 0), (0, height - planes.shape[1]), (0, width - planes.shape[2])), mode="wrap")
    return planes


def _write_tile(store: str, names: tuple, rows: slice, cols: slice) -> int:
    """Read one tile of the floor's raw + white_raw and write every output over it, chunk by chunk."""
    import numpy as np
    import zarr

    group = zarr.open_group(store, mode="r+")
    raw = group["raw"]
    white = group["white_raw"] if "white_raw" in group else None
    planes = _tile_planes(raw, white, rows, cols, rows.stop - rows.start, cols.stop - cols.start)
    # per-plane thresholds: mostly True (like `valid`), structured like the image
    thresholds = np.percentile(planes[:, ::16, ::16].reshape(planes.shape[0], -1), 2, axis=1)
    written = 0
    for name in names:
        target = group[name]
        dims = list(target.metadata.dimension_names)
        iy, ix = dims.index("y"), dims.index("x")
        cy, cx = target.chunks[iy], target.chunks[ix]
        other = [n for i, n in enumerate(target.shape) if i not in (iy, ix)]
        for r0 in range(rows.start, min(rows.stop, target.shape[iy]), cy):
            for c0 in range(cols.start, min(cols.stop, target.shape[ix]), cx):
                r1, c1 = min(r0 + cy, target.shape[iy]), min(c0 + cx, target.shape[ix])
                sub = planes[:, r0 - rows.start:r1 - rows.start, c0 - cols.start:c1 - cols.start]
                data = _derive(sub, target.dtype, other, thresholds)  # (*other, y, x)
                data = np.moveaxis(data, (-2, -1), (iy, ix))
                region = [slice(None)] * target.ndim
                region[iy], region[ix] = slice(r0, r1), slice(c0, c1)
                target[tuple(region)] = data
                written += data.nbytes
                del data
    return written


def io_floor(archive: Path, store: Path, workers: int = 2) -> dict:
    """Write the raw cube and every gridded output of ``archive`` into ``store`` (see the docstring)."""
    import dask
    import dask.array as da
    import zarr

    src = zarr.open_group(str(archive), mode="r")
    names_all = sorted(src.array_keys())
    outputs = [n for n in names_all if n not in SOURCES
               and set(SPATIAL) <= set(src[n].metadata.dimension_names or ())]
    skipped = [n for n in names_all if n not in SOURCES and n not in outputs]
    shutil.rmtree(store, ignore_errors=True)
    dst = zarr.open_group(str(store), mode="w", zarr_format=3)
    times = {}

    # 1. the raw cube, chunk by chunk, as ingest would write it
    start = time.perf_counter()
    sources = [n for n in SOURCES if n in src]
    arrays = [da.from_zarr(src[n], chunks=src[n].chunks) for n in sources]
    targets = [_like(src[n], dst, n) for n in sources]
    with dask.config.set(scheduler="threads", num_workers=workers):
        da.store(arrays, targets, lock=False)
    times["write_raw_s"] = time.perf_counter() - start

    # 2. read it once, write every output: one task per tile of the painting grid
    start = time.perf_counter()
    for name in outputs:
        _like(src[name], dst, name)
    grid = [src[n] for n in outputs]
    shapes = {(a.shape[list(a.metadata.dimension_names).index("y")],
                a.shape[list(a.metadata.dimension_names).index("x")]) for a in grid}
    height, width = max(s[0] for s in shapes), max(s[1] for s in shapes)
    # tiles cover whole chunks of every output and of raw (a raw chunk is decoded once)
    ty = math.lcm(src["raw"].chunks[-2], *[a.chunks[list(a.metadata.dimension_names).index("y")] for a in grid])
    tx = math.lcm(src["raw"].chunks[-1], *[a.chunks[list(a.metadata.dimension_names).index("x")] for a in grid])
    tasks = [dask.delayed(_write_tile)(str(store), tuple(outputs), slice(r, min(r + ty, height)),
                                       slice(c, min(c + tx, width)))
             for r in range(0, height, ty) for c in range(0, width, tx)]
    with dask.config.set(scheduler="threads", num_workers=workers):
        written = sum(dask.compute(*tasks))
    times["read_write_outputs_s"] = time.perf_counter() - start
    sizes = {n: [stored_bytes(archive, n), stored_bytes(store, n), src[n].nbytes] for n in [*sources, *outputs]}
    return dict(times, outputs=outputs, skipped=skipped, tile=[ty, tx], tiles=len(tasks),
                bytes_written_uncompressed=written + sum(src[n].nbytes for n in sources), sizes=sizes)


# ---------------------------------------------------------------------------------------------- main

def measure(size: int, args, script: Path) -> dict:
    import zarr

    workdir = args.workdir
    paintscan = [sys.executable, "-m", "paintscan_dask.cli"]
    scanset = workdir / f"scanset-{size}"
    if not (scanset / "scanset.yaml").is_file():
        wall, peak, _ = time_v(paintscan + ["simulate", str(scanset), "--size", str(size), "--seed",
                                            str(args.seed)], workdir / f"simulate-{size}.log")
        print(f"simulate {size}: {wall:.0f} s, peak RSS {peak:.2f} GiB", flush=True)
    archive = workdir / f"archive-{size}.zarr"

    wait_for_quiet(args.wait_for)
    shutil.rmtree(archive, ignore_errors=True)
    uptime(f"before run {size}")
    command = paintscan + ["run", str(scanset), "-o", str(archive)]
    print(f"  {' '.join(['/usr/bin/time', '-v', *command])}", flush=True)
    run_wall, run_peak, _ = time_v(command, workdir / f"run-{size}.log")
    uptime(f"after run {size}")
    stages = {k: v.get("seconds") for k, v in
              dict(zarr.open_group(str(archive), mode="r").attrs)["paintscan_stages"].items()}
    print(f"run {size}: {run_wall:.1f} s, peak RSS {run_peak:.2f} GiB, stages {stages}", flush=True)

    wait_for_quiet(args.wait_for)
    floor_store = workdir / f"floor-{size}.zarr"
    uptime(f"before I/O floor {size}")
    command = [sys.executable, str(script), "--io-floor", str(archive), "--floor-store", str(floor_store)]
    print(f"  {' '.join(['/usr/bin/time', '-v', *command])}", flush=True)
    floor_wall, floor_peak, out = time_v(command, workdir / f"floor-{size}.log")
    uptime(f"after I/O floor {size}")
    detail = json.loads(out.strip().splitlines()[-1])
    print(f"I/O floor {size}: {floor_wall:.1f} s (raw copy {detail['write_raw_s']:.1f} s, outputs "
          f"{detail['read_write_outputs_s']:.1f} s; {detail['bytes_written_uncompressed'] / 1e9:.2f} GB "
          f"before compression; tiles {detail['tile']} x {detail['tiles']}), peak RSS {floor_peak:.2f} GiB",
          flush=True)
    print(f"  not written (small tables): {', '.join(detail['skipped'])}")
    print("  stored MB (archive / floor / uncompressed):")
    for name, (a, f, n) in detail["sizes"].items():
        print(f"    {name:12s} {a / 1e6:9.1f} {f / 1e6:9.1f} {n / 1e6:9.1f}")
    if not args.keep_floor:
        shutil.rmtree(floor_store, ignore_errors=True)
    return dict(size=size, run_wall=run_wall, run_peak=run_peak, floor_wall=floor_wall, floor_peak=floor_peak,
                stages=stages)


def print_table(rows: list[dict]) -> None:
    stage_names = list(dict.fromkeys(s for row in rows for s in row["stages"]))
    head = ["N", "Mpx/plane", "run wall (s)", "Mpx/s", "run peak RSS (GiB)", "I/O floor wall (s)",
            "floor peak RSS (GiB)", "run / floor", *[f"{s} (s)" for s in stage_names]]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for row in rows:
        mpx = row["size"] ** 2 / 1e6
        cells = [str(row["size"]), f"{mpx:.2f}", f"{row['run_wall']:.1f}", f"{mpx / row['run_wall']:.4f}",
                 f"{row['run_peak']:.2f}", f"{row['floor_wall']:.1f}", f"{row['floor_peak']:.2f}",
                 f"{row['run_wall'] / row['floor_wall']:.1f}",
                 *[f"{row['stages'].get(s, float('nan')):.1f}" for s in stage_names]]
        print("| " + " | ".join(cells) + " |", flush=True)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("workdir", type=Path, nargs="?", help="scan sets, archives and logs are kept here")
    parser.add_argument("--sizes", type=int, nargs="+", default=[2048, 4096])
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--wait-for", metavar="PATTERN", help="before each measurement, wait (<= 15 min) "
                        "until pgrep -f PATTERN finds nothing")
    parser.add_argument("--keep-floor", action="store_true", help="keep the I/O floor's store")
    parser.add_argument("--io-floor", type=Path, metavar="ARCHIVE", help=argparse.SUPPRESS)
    parser.add_argument("--floor-store", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.io_floor is not None:  # the subprocess that measures the floor
        store = args.floor_store or args.io_floor.with_name(args.io_floor.stem + "-floor.zarr")
        print(json.dumps(io_floor(args.io_floor, store)))
        return
    if args.workdir is None:
        parser.error("give WORKDIR")
    args.workdir.mkdir(parents=True, exist_ok=True)
    rows = []
    for size in args.sizes:
        rows.append(measure(size, args, Path(__file__).resolve()))
        print_table(rows)
    print()
    print_table(rows)


if __name__ == "__main__":
    main()
