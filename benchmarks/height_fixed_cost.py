"""What the height stage costs that does not grow with the painting (run by hand).

    python benchmarks/height_fixed_cost.py ARCHIVE [ARCHIVE ...] [--checkouts OLD NEW] [--repeats 2]
    python benchmarks/height_fixed_cost.py --coarse-grid 4096 8192 [--checkouts OLD NEW] [--repeats 2]
    python benchmarks/height_fixed_cost.py --mirrored ARCHIVE [--checkouts OLD NEW] [--repeats 2]

For every finished archive (paintings of different sizes), the stage ``height`` alone is run on a
fresh copy of it in a new process, the way ``paintscan run --from height`` runs it: the process has
imported ``paintscan_dask.pipeline`` (as the command has before any stage), the threaded scheduler,
and the clock covers ``stages.height.run`` only. Printed per archive: the wall and CPU seconds (all
threads) of the stage and of its laser fusion on the coarse grid (``coarse_target``, which holds the
solves of the tiles with laser points); then, per checkout, the least-squares line of the stage's
seconds against the painting's Mpx: its intercept is the fixed part, its slope the cost per Mpx.

``--coarse-grid N ...`` times ``coarse_target`` alone for N x N px paintings at 600 dpi on their
default coarse grid (``default_coarse_factor``: at most 2048 cells a side, so the same grid from
4096 px up), with 21 laser points spread over the painting like the simulator's and random slopes:
the part of the stage that is bounded by the coarse grid rather than fixed or growing.

``--mirrored ARCHIVE`` runs the stage's dask layer (``height_dask``, then the blocks stored into a
temporary Zarr array, as the stage stores them) on a painting twice the archive's side: its normals
mirrored across its right and bottom edges and its laser points spread over the whole
(``mirrored_inputs``), so that a 4096 px painting is measured from a finished 2048 px archive.

``--checkouts OLD NEW`` runs every measurement once per source tree (``PYTHONPATH``), alternating,
``--repeats`` times after a first round that is not counted (it fills the trees' numba caches, and
the page cache), and prints medians side by side: on a shared machine only figures measured
together compare. The archives are only read (their copies go to a temporary folder).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np


def _cpu() -> float:
    import resource

    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _timed(module, name, sink):
    """Replace ``module.name`` by a wrapper that adds its wall and CPU seconds to ``sink[name]``."""
    function = getattr(module, name)

    def wrapper(*args, **kwargs):
        wall, cpu = time.perf_counter(), _cpu()
        try:
            return function(*args, **kwargs)
        finally:
            sink[name] = (time.perf_counter() - wall, _cpu() - cpu)
    setattr(module, name, wrapper)


def measure_stage(archive: str) -> dict:
    """Wall and CPU seconds of ``stages.height.run`` on ``archive`` (written in place) and of its laser fusion."""
    import dask
    import zarr

    import paintscan_dask.pipeline  # noqa: F401  (what `paintscan run` has imported before a stage)
    from paintscan_dask.stages import height

    parts = {}
    _timed(height, "coarse_target", parts)
    shape = zarr.open_group(archive, mode="r", use_consolidated=False)["normal"].shape[1:]
    with dask.config.set(scheduler="threads"):
        wall, cpu = time.perf_counter(), _cpu()
        height.run(None, archive)
        wall, cpu = time.perf_counter() - wall, _cpu() - cpu
    fusion = parts.get("coarse_target", (0.0, 0.0))
    return {"mpx": shape[0] * shape[1] / 1e6, "wall": wall, "cpu": cpu, "fusion_wall": fusion[0], "fusion_cpu": fusion[1]}


def mirrored_inputs(archive: str):
    """Normals (3, 2 rows, 2 cols) as a dask array, mirrored across the archive's right and bottom edges
    (a mirrored surface's normal flips its x or y part), its laser points spread over the whole (positions
    doubled, heights kept: as many points as the simulator's at any size, for the timing only), and the pitch."""
    import dask.array as da
    import zarr

    group = zarr.open_group(archive, mode="r", use_consolidated=False)
    normal = da.from_zarr(group["normal"])
    pitch = float(group.attrs["pixel_pitch_mm"])
    flip = np.array([-1.0, 1.0, 1.0])[:, None, None]
    top = da.concatenate([normal, normal[:, :, ::-1] * flip], axis=2)
    whole = da.concatenate([top, top[:, ::-1, :] * flip[[1, 0, 2]]], axis=1).rechunk(normal.chunksize)
    laser = np.column_stack([group[k][...] for k in ("laser_x", "laser_y", "laser_height")])
    spread = laser * [2, 2, 1] + [pitch / 2, pitch / 2, 0]  # pixel c -> 2 c + 1/2: over the whole painting
    return whole, spread, pitch


def measure_mirrored(archive: str) -> dict:
    """Wall and CPU seconds of ``height_dask`` and storing its blocks on the archive mirrored to twice its side."""
    import dask
    import zarr

    import paintscan_dask.pipeline  # noqa: F401
    from paintscan_dask.stages import height

    parts = {}
    _timed(height, "coarse_target", parts)
    normal, laser, pitch = mirrored_inputs(archive)
    with tempfile.TemporaryDirectory(prefix="height-mirrored-") as scratch, dask.config.set(scheduler="threads"):
        wall, cpu = time.perf_counter(), _cpu()
        result = height.height_dask(normal, pitch_mm=pitch, laser=laser)
        sink = zarr.create_array(os.path.join(scratch, "height.zarr"), shape=result.shape,
                                 chunks=tuple(c[0] for c in result.chunks), dtype=result.dtype)
        result.store(sink, lock=False)
        wall, cpu = time.perf_counter() - wall, _cpu() - cpu
    fusion = parts.get("coarse_target", (0.0, 0.0))
    return {"mpx": normal.shape[1] * normal.shape[2] / 1e6, "wall": wall, "cpu": cpu,
            "fusion_wall": fusion[0], "fusion_cpu": fusion[1]}


def measure_coarse_grid(size: int, seed: int = 0) -> dict:
    """Wall and CPU seconds of ``coarse_target`` for a ``size`` px painting at 600 dpi on its default coarse grid."""
    from paintscan_dask.kernels.integration import bilinear_at, dct_poisson
    from paintscan_dask.kernels.laser_fusion import coarse_target
    from paintscan_dask.stages.height import default_coarse_factor

    rng = np.random.default_rng(seed)
    pitch = 25.4 / 600
    f = default_coarse_factor((size, size))
    cells = -(-size // f)
    z_c = dct_poisson(*rng.normal(0, 0.01, (2, cells, cells)), pitch_mm=pitch * f)
    side = size * pitch
    laser = np.column_stack([rng.uniform(0.1 * side, 0.9 * side, (21, 2)), rng.normal(0, 20, 21)])
    coarse_target(z_c[:8, :8], laser[:3] * [[8 * f / size, 8 * f / size, 1]], pitch_mm=pitch, coarse_factor=f,
                  fine_shape=(8 * f, 8 * f), fusion="residual", cutoff_mm=None, cutoff_factor=2.0, smoothing=0.0,
                  fine_heights_at=lambda rc: np.zeros(len(rc)))  # imports, outside the clock
    wall, cpu = time.perf_counter(), _cpu()
    coarse_target(z_c, laser, pitch_mm=pitch, coarse_factor=f, fine_shape=(size, size), fusion="residual",
                  cutoff_mm=None, cutoff_factor=2.0, smoothing=0.0,
                  fine_heights_at=lambda rc: bilinear_at(z_c, (rc - (f - 1) / 2.0) / f))
    return {"cells": cells, "wall": time.perf_counter() - wall, "cpu": _cpu() - cpu}


def _in_process(tree, args) -> dict:
    env = dict(os.environ)
    if tree:
        env["PYTHONPATH"] = os.path.abspath(tree)
    out = subprocess.run([sys.executable, os.path.abspath(__file__), *args], env=env, capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"measurement failed ({tree}):\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _line(mpx, seconds):
    """Intercept and slope of the least-squares line seconds = a + b Mpx."""
    slope, intercept = np.polyfit(mpx, seconds, 1)
    return float(intercept), float(slope)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("archives", nargs="*")
    ap.add_argument("--coarse-grid", nargs="+", type=int, metavar="N", help="time coarse_target alone for N px paintings")
    ap.add_argument("--mirrored", nargs="+", default=(), metavar="ARCHIVE",
                    help="run the stage on the archive mirrored to twice its side")
    ap.add_argument("--checkouts", nargs=2, metavar=("OLD", "NEW"), help="two source trees to compare")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--measure", help=argparse.SUPPRESS)
    ap.add_argument("--measure-coarse", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--measure-mirrored", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.measure:
        print(json.dumps(measure_stage(args.measure)))
        return
    if args.measure_coarse:
        print(json.dumps(measure_coarse_grid(args.measure_coarse)))
        return
    if args.measure_mirrored:
        print(json.dumps(measure_mirrored(args.measure_mirrored)))
        return
    trees = args.checkouts or [None]
    names = [os.path.basename(t.rstrip("/")) for t in args.checkouts] if args.checkouts else ["this tree"]
    cases = ([("coarse", n) for n in args.coarse_grid or ()] + [("mirrored", a) for a in args.mirrored]
             + [("stage", a) for a in args.archives])
    if not cases:
        ap.error("give archives, --mirrored or --coarse-grid")
    runs = {(case, tree): [] for case in cases for tree in trees}
    with tempfile.TemporaryDirectory(prefix="height-fixed-") as scratch:
        for repeat in range(args.repeats + 1):  # the first round warms each tree's numba cache, not counted
            for case in cases:
                for tree in trees:
                    kind, what = case
                    if kind == "coarse":
                        got = _in_process(tree, ["--measure-coarse", str(what)])
                    elif kind == "mirrored":
                        got = _in_process(tree, ["--measure-mirrored", what])
                    else:
                        copy = os.path.join(scratch, "archive.zarr")
                        shutil.rmtree(copy, ignore_errors=True)
                        shutil.copytree(what, copy)
                        got = _in_process(tree, ["--measure", copy])
                    if repeat:
                        runs[case, tree].append(got)
    print(f"medians of {args.repeats}; uptime: {os.getloadavg()[0]:.1f} (1 min load at the end)")
    print("checkouts: " + " | ".join(names))
    keys = ("wall", "cpu", "fusion_wall", "fusion_cpu")
    fits = {tree: {"mpx": [], "wall": [], "cpu": []} for tree in trees}
    for case in cases:
        kind, what = case
        cells = []
        for tree in trees:
            got = runs[case, tree]
            med = {k: statistics.median([r[k] for r in got]) for k in got[0] if k in keys}
            if kind == "coarse":
                cells.append(f"wall {med['wall']:.2f} cpu {med['cpu']:.2f}")
                continue
            cells.append(" ".join(f"{k} {med[k]:.2f}" for k in keys))
            if kind == "stage":
                for k in ("wall", "cpu"):
                    fits[tree][k].append(med[k])
                fits[tree]["mpx"].append(got[0]["mpx"])
        first = runs[case, trees[0]][0]
        label = (f"coarse_target, {what} px painting ({first['cells']} cells a side)" if kind == "coarse" else
                 f"{os.path.basename(what.rstrip('/'))}{', mirrored' if kind == 'mirrored' else ''} ({first['mpx']:.2f} Mpx)")
        print(f"{label}: " + " | ".join(cells))
    for tree, name in zip(trees, names):
        if len(set(fits[tree]["mpx"])) >= 2:
            wall, cpu = (_line(fits[tree]["mpx"], fits[tree][k]) for k in ("wall", "cpu"))
            print(f"{name}: fixed part (intercept) wall {wall[0]:.2f} s, cpu {cpu[0]:.2f} s; "
                  f"per Mpx wall {wall[1]:.2f} s, cpu {cpu[1]:.2f} s")


if __name__ == "__main__":
    main()
