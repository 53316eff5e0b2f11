"""The ``paintscan`` command line."""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path

from .errors import PaintscanError

DEMO_SIZE = 2048
DEMO_SEED = 2026
DEFAULT_DASHBOARD_PORT = 8787  # pipeline.DEFAULT_DASHBOARD_PORT (not imported: --help stays fast)

log = logging.getLogger("paintscan")


def _progress_factory():
    """A dask progress bar per compute on a terminal; nothing when output is a file."""
    if not sys.stderr.isatty():
        return None
    from dask.diagnostics import ProgressBar

    return lambda: ProgressBar(out=sys.stderr, minimum=1.0)


def _simulate(args) -> None:
    from .simulate import simulate_scanset

    start = time.perf_counter()
    out = simulate_scanset(args.out, size=args.size, seed=args.seed, geometry=args.geometry,
                           placement_deg=args.placement_deg, placement_mm=args.placement_mm, dpi=args.dpi,
                           paints=args.paints)
    log.info("simulated scan set written to %s in %.1f s", out, time.perf_counter() - start)


def _run(args, workflow_name=None) -> None:
    from .pipeline import load_workflow, run, scheduler

    workflow = load_workflow(workflow_name or args.workflow, args.set)
    with scheduler(args.cluster, args.scheduler, dashboard_port=args.dashboard_port) as client:
        archive = run(args.scanset, args.output, workflow=workflow, progress=None if client else _progress_factory())
    log.info("archive written to %s", archive)


def _demo(args) -> None:
    from .pipeline import run, scheduler
    from .report import write_report
    from .simulate import simulate_scanset

    folder = Path(args.dir)
    scanset = folder / "scanset"
    if not (scanset / "scanset.yaml").is_file():
        log.info("simulating a %d x %d px demo painting in %s", args.size, args.size, scanset)
        simulate_scanset(scanset, size=args.size, seed=DEMO_SEED)
    with scheduler():
        archive = run(scanset, folder / "archive.zarr", progress=_progress_factory())
    report = write_report(archive, folder / "report.html")
    log.info("demo archive written to %s; open it with xarray.open_zarr(%r)", archive, str(archive))
    log.info("report written to %s", report)


def _report(args) -> None:
    from .report import write_report

    log.info("report written to %s", write_report(args.archive, args.output, truth=args.truth))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="paintscan", description=(
        "Spectral reflectance, surface normals and height of paintings scanned on a six-band flatbed scanner."))
    parser.add_argument("-q", "--quiet", action="store_true", help="print errors only")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    sim = commands.add_parser("simulate", help="write a synthetic scan set with ground truth",
                              description="Write a physically simulated six-band scan set (with its ground truth).")
    sim.add_argument("out", help="folder to write the scan set into")
    sim.add_argument("--size", type=int, required=True, help="scan size N (each scan is N x N px)")
    sim.add_argument("--seed", type=int, required=True, help="random seed of the painting and placement")
    sim.add_argument("--geometry", choices=["same", "opposite"], default="same",
                     help="both lamps on one side of the bed, or on opposite sides (default: same)")
    sim.add_argument("--placement-deg", type=float, default=3.0, help="largest rotation error (degrees)")
    sim.add_argument("--placement-mm", type=float, default=2.0, help="largest translation error (mm)")
    sim.add_argument("--dpi", type=float, default=600.0, help="scan resolution (default 600)")
    sim.add_argument("--paints", default="colorchecker", help="measured reflectance set the paints come from")
    sim.set_defaults(func=_simulate)

    for name, workflow, text in (("ingest", "ingest", "ingest the scans of a scan set into an archive"),
                                 ("run", None, "run every stage of the method on a scan set")):
        sub = commands.add_parser(name, help=text, description=text[0].upper() + text[1:] + ".")
        sub.add_argument("scanset", help="scan-set folder (holding scanset.yaml)")
        sub.add_argument("-o", "--output", required=True, help="archive to write (a Zarr store; resumed if it exists)")
        if workflow is None:
            sub.add_argument("--workflow", help="workflow file, or the name of a shipped one (default: archive)")
        sub.add_argument("--set", action="append", default=[], metavar="STAGE.PARAM=VALUE",
                         help="override a workflow parameter (repeatable)")
        where = sub.add_mutually_exclusive_group()
        where.add_argument("--cluster", choices=["local"],
                           help="start a dask.distributed LocalCluster of process workers (prints the dashboard URL)")
        where.add_argument("--scheduler", metavar="ADDRESS", help="join an existing dask.distributed scheduler")
        sub.add_argument("--dashboard-port", type=int, default=DEFAULT_DASHBOARD_PORT, metavar="PORT",
                         help=f"port of the --cluster local dashboard on 127.0.0.1 (default {DEFAULT_DASHBOARD_PORT}; "
                              "0: any free port; the real address is printed)")
        sub.set_defaults(func=lambda args, workflow=workflow: _run(args, workflow))

    report = commands.add_parser("report", help="an HTML report of an archive (Table 1, Fig. 8-10)",
                                 description="Write an HTML report of an archive: accuracy and figures.")
    report.add_argument("archive", help="archive (path or catalog name)")
    report.add_argument("-o", "--output", default="report.html", help="HTML file to write (default: report.html)")
    report.add_argument("--truth", help="ground truth (default: the scan set's truth.zarr, if any)")
    report.set_defaults(func=_report)

    demo = commands.add_parser("demo", help="simulate a small painting and run everything on it",
                               description="Simulate a small painting and run every stage on it.")
    demo.add_argument("dir", nargs="?", default="demo", help="folder for the demo (default: ./demo)")
    demo.add_argument("--size", type=int, default=DEMO_SIZE, help=f"scan size in px (default {DEMO_SIZE})")
    demo.set_defaults(func=_demo)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    # dask.distributed logs every worker start and stop at INFO through our handler; keep its warnings
    # only (read when dask is first imported, and inherited by the worker processes; the variable wins)
    os.environ.setdefault("DASK_DISTRIBUTED__LOGGING__DISTRIBUTED", "warning")
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="paintscan: %(message)s", stream=sys.stderr)
    try:
        args.func(args)
    except PaintscanError as exc:
        print(f"paintscan: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("paintscan: interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
