"""What the estimate stage costs that does not grow with the painting (run by hand).

    python benchmarks/estimate_fixed_cost.py SCANSET ARCHIVE [SCANSET ARCHIVE ...] [--checkouts OLD NEW] [--repeats 2]

For every finished archive (paintings of different sizes, each with the scan set it was made
from), the stage ``estimate`` alone is rerun on a fresh copy of it in a new process, as
``paintscan run --from estimate`` reruns it (``pipeline.run(..., redo_from="estimate")``), with the
threaded scheduler; the clock covers ``stages.estimate.run`` only. Printed per archive:
the wall and CPU seconds (all threads) of the stage and, in wall seconds, of its parts that do
not grow with the painting past a few hundred pixels: ``prior`` (the scan set's geometry and the
reflectance prior, ``estimate._Painting``), ``noise`` (the selection's noise sigma on the central
sample, ``selection.estimate_noise``), ``windows`` (the reflectance noise model on
``reflectance.sample_windows``), ``points`` (the estimates at the spectro points,
``adapt_to_points``), and ``pass`` (the one pass over the painting, ``store_windows``). Then, per
checkout, the least-squares line of the stage's seconds against the painting's Mpx: its intercept
is the fixed part, its slope the cost per Mpx.

``--checkouts OLD NEW`` runs every measurement once per source tree (``PYTHONPATH``), alternating,
``--repeats`` times after a first round that is not counted (numba and page caches), and prints
medians side by side. The archives are only read (their copies go to a temporary folder).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

from height_fixed_cost import _cpu, _line, _timed  # this folder is the script's sys.path[0]

PARTS = {"prior": "_Painting", "noise": "estimate_noise", "points": "adapt_to_points", "pass": "store_windows"}


def measure_stage(scanset: str, archive: str) -> dict:
    """Wall and CPU seconds of ``stages.estimate.run`` on ``archive`` (written in place) and its parts' wall seconds."""
    import dask
    import zarr

    import paintscan_dask.pipeline  # noqa: F401  (what `paintscan run` has imported before a stage)
    from paintscan_dask.stages import estimate, reflectance

    parts = {}
    for name in PARTS.values():
        _timed(estimate, name, parts)
    _timed(reflectance, "noise_model_of", parts)
    compute = estimate.dask.compute
    windows = {}

    def timed_compute(*args, **kwargs):  # the stage's first dask.compute: the noise model's windows
        estimate.dask.compute = compute
        start = time.perf_counter()
        try:
            return compute(*args, **kwargs)
        finally:
            windows["wall"] = time.perf_counter() - start
    estimate.dask.compute = timed_compute
    stage = {}
    _timed(estimate, "run", stage)
    stages = paintscan_dask.pipeline.STAGES
    stages["estimate"] = dataclasses.replace(stages["estimate"], function=estimate.run)
    shape = zarr.open_group(archive, mode="r", use_consolidated=False)["normal"].shape[1:]
    with dask.config.set(scheduler="threads"):
        paintscan_dask.pipeline.run(scanset, archive, stages=["estimate"], redo_from="estimate")
    wall, cpu = stage["run"]
    out = {"mpx": shape[0] * shape[1] / 1e6, "wall": wall, "cpu": cpu,
           "windows": windows.get("wall", 0.0) + parts.get("noise_model_of", (0.0, 0.0))[0]}
    out |= {part: parts.get(name, (0.0, 0.0))[0] for part, name in PARTS.items()}
    return out


def _in_process(tree, args) -> dict:
    env = dict(os.environ, **({"PYTHONPATH": os.path.abspath(tree)} if tree else {}))
    out = subprocess.run([sys.executable, os.path.abspath(__file__), *args], env=env, capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"measurement failed ({tree}):\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("pairs", nargs="*", metavar="SCANSET ARCHIVE")
    ap.add_argument("--checkouts", nargs=2, metavar=("OLD", "NEW"), help="two source trees to compare")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--measure", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.measure:
        print(json.dumps(measure_stage(*args.measure)))
        return
    if not args.pairs or len(args.pairs) % 2:
        ap.error("give SCANSET ARCHIVE pairs")
    cases = list(zip(args.pairs[::2], args.pairs[1::2]))
    trees = args.checkouts or [None]
    names = [os.path.basename(t.rstrip("/")) for t in args.checkouts] if args.checkouts else ["this tree"]
    runs = {(case, tree): [] for case in cases for tree in trees}
    with tempfile.TemporaryDirectory(prefix="estimate-fixed-") as scratch:
        for repeat in range(args.repeats + 1):  # the first round warms each tree's numba cache, not counted
            for case in cases:
                for tree in trees:
                    copy = os.path.join(scratch, "archive.zarr")
                    shutil.rmtree(copy, ignore_errors=True)
                    shutil.copytree(case[1], copy)
                    got = _in_process(tree, ["--measure", os.path.abspath(case[0]), copy])
                    if repeat:
                        runs[(case, tree)].append(got)
    keys = ("wall", "cpu", *PARTS, "windows")
    medians = {key: {k: statistics.median(r[k] for r in rs) for k in ("mpx", *keys)} for key, rs in runs.items()}
    print(f"stage estimate, threaded scheduler, medians of {args.repeats}; seconds (parts: wall)")
    print("archive".ljust(28) + "Mpx".rjust(6) + "".join(f"  {n}: " + " ".join(k.rjust(7) for k in keys)
                                                            for n in names))
    for case in cases:
        row = os.path.basename(case[1].rstrip("/")).ljust(28) + f"{medians[(case, trees[0])]['mpx']:6.2f}"
        for tree, n in zip(trees, names):
            row += " " * (len(n) + 4) + " ".join(f"{medians[(case, tree)][k]:7.2f}" for k in keys)
        print(row)
    if len(cases) >= 2:
        for tree, n in zip(trees, names):
            for clock in ("wall", "cpu"):
                a, b = _line([medians[(c, tree)]["mpx"] for c in cases], [medians[(c, tree)][clock] for c in cases])
                print(f"{n}: {clock} = {a:.2f} s + {b:.2f} s per Mpx")


if __name__ == "__main__":
    main()
