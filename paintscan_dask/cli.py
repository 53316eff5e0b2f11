"""The ``paintscan`` command line."""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path

from paintscan_dask.errors import InternalError, PaintscanError

DEMO_SIZE = 2048
DEMO_SEED = 2026
DIRECTIONS_DEG = (0, 45, 90, 135, 180, 225, 270, 315)  # simulate.writer.DIRECTIONS_DEG (not imported: --help stays fast)
DEFAULT_DASHBOARD_PORT = 8787  # pipeline.DEFAULT_DASHBOARD_PORT (not imported: --help stays fast)

log = logging.getLogger("paintscan")


def _progress_factory():
    """``stage -> context manager`` around each of a stage's computations: dask's progress bar on a
    terminal, a log line every ten seconds or so (percent done, time left) when output goes to a file."""
    if not sys.stderr.isatty():
        from paintscan_dask.progress import LogProgress

        return lambda stage: LogProgress(stage, log)
    from dask.diagnostics import ProgressBar

    return lambda stage: ProgressBar(out=sys.stderr, minimum=1.0)


def _scan_size(text: str):
    """``N`` or ``ROWSxCOLS`` as an int or a (rows, cols) pair."""
    try:
        parts = [int(part) for part in text.lower().split("x")]
    except ValueError:
        parts = []
    if len(parts) not in (1, 2):
        raise argparse.ArgumentTypeError(f"{text!r}: give N or ROWSxCOLS, e.g. 512 or 263x300")
    return parts[0] if len(parts) == 1 else tuple(parts)


def _angles(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give angles in degrees separated by commas") from None


def _simulate(args) -> None:
    from paintscan_dask.simulate import simulate_scanset

    start = time.perf_counter()
    out = simulate_scanset(args.out, size=args.size, seed=args.seed, geometry=args.geometry,
                           placement_deg=args.placement_deg, placement_mm=args.placement_mm, dpi=args.dpi,
                           paints=args.paints, directions_deg=args.directions,
                           reference_direction=args.reference_direction)
    log.info("simulated scan set written to %s in %.1f s", out, time.perf_counter() - start)


def _run(args, workflow_name=None) -> None:
    from paintscan_dask.pipeline import load_workflow, run, scheduler

    workflow = load_workflow(workflow_name or args.workflow, args.set)
    with scheduler(args.cluster, args.scheduler, dashboard_port=args.dashboard_port) as client:
        archive = run(args.scanset, args.output, workflow=workflow, redo_from=getattr(args, "redo_from", None),
                      progress=None if client else _progress_factory())
    log.info("archive written to %s", archive)


def _demo(args) -> None:
    from paintscan_dask.pipeline import run, scheduler
    from paintscan_dask.evaluation.report import write_report
    from paintscan_dask.simulate import simulate_scanset
    from paintscan_dask.simulate.charts import name_charts_in_scanset, simulate_charts

    folder = Path(args.dir)
    scanset = folder / "scanset"
    if not (scanset / "scanset.yaml").is_file():
        log.info("simulating a %d x %d px demo painting in %s", args.size, args.size, scanset)
        simulate_scanset(scanset, size=args.size, seed=DEMO_SEED)
        simulate_charts(scanset / "charts", seed=DEMO_SEED)  # the scanner's resolution and distortion rows
        name_charts_in_scanset(scanset)
    with scheduler():
        archive = run(scanset, folder / "archive.zarr", progress=_progress_factory())
    report = write_report(archive, folder / "report.html")
    log.info("demo archive written to %s; open it with xarray.open_zarr(%r)", archive, str(archive))
    log.info("report written to %s", report)


def _verify(args) -> int:
    from paintscan_dask.io.verify import verify_archive

    report = verify_archive(args.archive, progress=log.info if not args.quiet else None)
    for line in report.lines():
        print(line)
    return 0 if report.ok else 1


def _report(args) -> None:
    from paintscan_dask.evaluation.report import write_report

    log.info("report written to %s", write_report(args.archive, args.output, truth=args.truth,
                                                  holdout=args.holdout))


def _holdout(args) -> None:
    from paintscan_dask.evaluation.holdout import run_holdout
    from paintscan_dask.io.archive import open_archive, resolve

    open_archive(args.archive)  # refuses an unfinished archive before the long run
    for score in run_holdout(args.scanset, resolve(args.archive), args.direction, args.output,
                             progress=_progress_factory()):
        log.info("direction %g, lamp %s: median relative error %.1f %% (90th percentile %.1f %%, median signed "
                 "%+.1f %%) over %d observations", score.direction, score.lamp, 100 * score.median_relative_error,
                 100 * score.p90_relative_error, 100 * score.median_signed_error, score.observations)
    log.info("held-out run and scores written to %s", args.output)


def _export(args) -> None:
    from paintscan_dask.exports import export
    from paintscan_dask.io.archive import open_archive
    from paintscan_dask.products import parse_region

    region = parse_region(args.region) if args.region is not None else None
    options = {name: value for name, value in (("y_up", args.y_up), ("illuminant", args.illuminant),
                                               ("vertex_colour", args.vertex_colour)) if value}
    written = export(open_archive(args.archive), args.what, args.output, region_mm=region, scale=args.scale,
                     **options)
    log.info("%s written to %s", args.what, written)


def _corner_count(text: str) -> tuple[int, int]:
    try:
        columns, rows = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give COLUMNSxROWS of inner corners, e.g. 23x17") from None
    return columns, rows


def _window(text: str) -> tuple[int, int, int, int]:
    try:
        (r0, r1), (c0, c1) = ((int(v) for v in part.split(":")) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give ROW0:ROW1,COL0:COL1, e.g. 100:400,50:300") from None
    return r0, r1, c0, c1


def _simulate_charts(args) -> None:
    from paintscan_dask.simulate.charts import name_charts_in_scanset, simulate_charts

    out = Path(args.out)
    into_scanset = (out / "scanset.yaml").is_file()
    if into_scanset:
        name_charts_in_scanset(out, corners=args.corners, write=False)
    truth = simulate_charts(out / "charts" if into_scanset else out, edge_shape=args.edge_size,
                            board_shape=args.board_size, sigma_px=args.sigma, angle_deg=args.angle,
                            corners=args.corners, square_px=args.square, rotation_deg=args.rotation,
                            k1=args.k1, k2=args.k2, seed=args.seed, dpi=args.dpi)
    if into_scanset:
        name_charts_in_scanset(out, corners=args.corners)
    log.info("charts written to %s%s: analytic MTF50 %.4f, MTF10 %.4f cycles/px", out / "charts" if into_scanset
             else out, " and named in its scanset.yaml" if into_scanset else "", truth["mtf50_cy_px"],
             truth["mtf10_cy_px"])


def _system(args) -> None:
    import json

    from paintscan_dask.errors import PaintscanError
    from paintscan_dask.system import measure_distortion, measure_resolution, system_rows

    path = Path(args.chart_scan)
    if path.is_dir() or path.suffix in (".yaml", ".yml"):
        rows = system_rows(path, figures=args.figures)
        if all(value is None for value in rows.values()):
            raise PaintscanError(f"{path}: the scan set names no charts (docs/scanset.md)")
        lines = [f"{key}: {value}" for key, value in rows.items()]
    else:
        if args.chart is None:
            raise PaintscanError(f"{path}: say which chart it is with --chart slanted-edge or --chart checkerboard")
        if args.chart == "slanted-edge":
            result = measure_resolution(path, picture_height_mm=args.picture_height_mm, dpi=args.dpi,
                                        pixel_pitch_mm=args.pixel_pitch_mm, channel=args.channel, roi=args.roi)
            rows = {"mtf50_cy_px": result.mtf50_cy_px, "mtf10_cy_px": result.mtf10_cy_px,
                    "limiting_resolution_lw_ph": result.limiting_lw_ph, "picture_height_mm": result.picture_height_mm,
                    "pixel_pitch_mm": result.pixel_pitch_mm, "edge_angle_deg": result.sfr.angle_deg}
        else:
            result = measure_distortion(path, corners=args.corners, channel=args.channel, fit=args.fit)
            rows = {"distortion_mean_px": result.mean_px, "distortion_max_px": result.max_px}
        if args.figures is not None:
            from paintscan_dask.system.figures import distortion_figure, mtf_figure

            Path(args.figures).mkdir(parents=True, exist_ok=True)
            figure = mtf_figure if args.chart == "slanted-edge" else distortion_figure
            name = "system_mtf.png" if args.chart == "slanted-edge" else "system_distortion.png"
            rows["figure"] = figure(result, Path(args.figures) / name)
        lines = [result.summary()]
    for line in lines:
        print(line)
    if args.json is not None:
        Path(args.json).write_text(json.dumps({k: str(v) if isinstance(v, Path) else v for k, v in rows.items()},
                                              indent=1) + "\n")


def _light_angles(text: str) -> tuple[float, float]:
    """``AZIMUTH,INCIDENCE`` in degrees."""
    values = _angles(text)
    if len(values) != 2:
        raise argparse.ArgumentTypeError(f"{text!r}: give AZIMUTH,INCIDENCE in degrees, e.g. 0,30")
    return values


def _render(args) -> None:
    from paintscan_dask.products import parse_region
    from paintscan_dask.render import Scene, render

    given = {"illuminant": args.illuminant, "azimuth_deg": args.azimuth, "incidence_deg": args.incidence,
             "roughness": args.roughness, "fresnel_index": args.fresnel_index, "specular_ratio": args.specular_ratio,
             "exposure": args.exposure, "normals": args.normals}
    if args.view is not None:
        given.update(view_azimuth_deg=args.view[0], view_incidence_deg=args.view[1])
    scene = Scene(shadows=not args.no_shadows, **{k: v for k, v in given.items() if v is not None})
    region = parse_region(args.region) if args.region else None
    done = render(args.archive, args.output, scene, region_mm=region, scale=args.scale)
    log.info("rendered %d x %d px (shadow halo %d px) to %s in %.1f s", *done["shape"], done["halo_px"],
             args.output, done["seconds"])


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="paintscan", description=(
        "Spectral reflectance, surface normals and height of paintings scanned on a six-band flatbed scanner."))
    parser.add_argument("-q", "--quiet", action="store_true", help="print errors only")
    parser.add_argument("--debug", action="store_true", help="print the traceback of a failure, too")
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    sim = commands.add_parser("simulate", help="write a synthetic scan set with ground truth",
                              description="Write a physically simulated six-band scan set (with its ground truth).")
    sim.add_argument("out", help="folder to write the scan set into")
    sim.add_argument("--size", type=_scan_size, required=True, metavar="N | ROWSxCOLS",
                     help="scan size: N for N x N px, or rows x columns, e.g. 263x300")
    sim.add_argument("--seed", type=int, required=True, help="random seed of the painting and placement")
    sim.add_argument("--geometry", choices=["same", "opposite"], default="same",
                     help="both lamps on one side of the bed, or on opposite sides (default: same)")
    sim.add_argument("--placement-deg", type=float, default=3.0, help="largest rotation error (degrees)")
    sim.add_argument("--placement-mm", type=float, default=2.0, help="largest translation error (mm)")
    sim.add_argument("--dpi", type=float, default=600.0, help="scan resolution (default 600)")
    sim.add_argument("--paints", default="colorchecker", help="measured reflectance set the paints come from")
    sim.add_argument("--directions", type=_angles, default=DIRECTIONS_DEG, metavar="A,B,C,...",
                     help="nominal rotations in degrees, at least 3 (default: every 45 degrees from 0)")
    sim.add_argument("--reference-direction", type=float, metavar="DEG",
                     help="the direction whose scan frame is the painting frame (default: the first)")
    sim.set_defaults(func=_simulate)

    for name, workflow, text in (("ingest", "ingest", "ingest the scans of a scan set into an archive"),
                                 ("run", None, "run every stage of the method on a scan set")):
        sub = commands.add_parser(name, help=text, description=text[0].upper() + text[1:] + ".")
        sub.add_argument("scanset", help="scan-set folder (holding scanset.yaml)")
        sub.add_argument("-o", "--output", required=True, help="archive to write (a Zarr store; resumed if it exists)")
        if workflow is None:
            sub.add_argument("--workflow", help="workflow file, or the name of a shipped one (default: archive)")
        sub.add_argument("--set", action="append", default=[], metavar="STAGE.PARAM=VALUE",
                         help="override a workflow parameter (repeatable); a finished stage given other "
                              "parameters is rerun, with every stage that reads it")
        if workflow is None:
            sub.add_argument("--from", dest="redo_from", metavar="STAGE",
                             help="rerun this stage and every later one, even if finished")
        where = sub.add_mutually_exclusive_group()
        where.add_argument("--cluster", choices=["local"],
                           help="start a dask.distributed LocalCluster of process workers (prints the dashboard URL)")
        where.add_argument("--scheduler", metavar="ADDRESS", help="join an existing dask.distributed scheduler")
        sub.add_argument("--dashboard-port", type=int, default=DEFAULT_DASHBOARD_PORT, metavar="PORT",
                         help=f"port of the --cluster local dashboard on 127.0.0.1 (default {DEFAULT_DASHBOARD_PORT}; "
                              "0: any free port; the real address is printed)")
        sub.set_defaults(func=lambda args, workflow=workflow: _run(args, workflow))

    verify = commands.add_parser("verify", help="check that every chunk of an archive is present and intact",
                                 description="Read every chunk of every variable of an archive: present, "
                                             "decodable, checksum right, and consistent with the stage records. "
                                             "Exit status 0: intact and complete; 1: damaged or unfinished.")
    verify.add_argument("archive", help="archive (path or catalog name)")
    verify.set_defaults(func=_verify)

    report = commands.add_parser("report", help="an HTML report of an archive (Table 1, Fig. 8-10)",
                                 description="Write an HTML report of an archive: accuracy and figures.")
    report.add_argument("archive", help="archive (path or catalog name)")
    report.add_argument("-o", "--output", default="report.html", help="HTML file to write (default: report.html)")
    report.add_argument("--truth", help="ground truth (default: the scan set's truth.zarr, if any)")
    report.add_argument("--holdout", metavar="DIR", help="the output folder of `paintscan holdout` on this "
                                                         "archive: its scores go into the report")
    report.set_defaults(func=_report)

    holdout = commands.add_parser(
        "holdout", help="predict one direction's scans from a run without it, and compare",
        description="Run the scan set again without one direction, predict that direction's scans from the "
                    "estimates (reflectance, normals) and compare them with the scans: median relative error "
                    "per lamp, written to OUT/holdout.json (docs/method.md).")
    holdout.add_argument("scanset", help="scan-set folder (holding scanset.yaml)")
    holdout.add_argument("archive", help="the finished archive of the whole scan set (path or catalog name)")
    holdout.add_argument("--direction", type=float, required=True, help="the direction to hold out (degrees)")
    holdout.add_argument("-o", "--output", required=True,
                         help="folder for the held-out scan set (hard links), its archive and holdout.json")
    holdout.set_defaults(func=_holdout)

    exp = commands.add_parser("export", help="write normals, height, colour, a mesh or the reflectance to a file",
                              description="Write one product of an archive to a file other software reads "
                                          "(docs/exports.md); the file name's suffix chooses the format.")
    exp.add_argument("archive", help="archive (path or catalog name)")
    exp.add_argument("what", metavar="WHAT",
                     help="normals (.png, .tif), height (.tif), colour (.tif), mesh (.ply) or reflectance (.tif, .hdr)")
    exp.add_argument("-o", "--output", required=True, metavar="FILE", help="file to write")
    exp.add_argument("--region", metavar="X0,Y0,X1,Y1", help="only the pixels in this rectangle (mm)")
    exp.add_argument("--scale", type=int, default=1, metavar="N", help="means over N x N px blocks (default 1)")
    exp.add_argument("--y-up", action="store_true", help="normals: y up the image (RTI / Relight viewers)")
    exp.add_argument("--illuminant", help="colour, mesh: CIE illuminant of the sRGB rendering (default D65)")
    exp.add_argument("--vertex-colour", action="store_true", help="mesh: an 8-bit sRGB colour per vertex")
    exp.set_defaults(func=_export)


    charts = commands.add_parser("simulate-charts", help="write simulated scans of a slanted edge and a checkerboard",
                                 description="Write simulated scans of a slanted-edge chart and a checkerboard "
                                             "(16-bit RGB TIFFs) through a Gaussian PSF, with truth.json; into "
                                             "OUT/charts/ and named in OUT/scanset.yaml when OUT is a scan set.")
    charts.add_argument("out", help="folder to write the charts into (or a scan-set folder)")
    charts.add_argument("--sigma", type=float, default=1.0, help="Gaussian PSF sigma in px (default 1)")
    charts.add_argument("--angle", type=float, default=5.0, help="edge angle off the columns, degrees (default 5)")
    charts.add_argument("--edge-size", type=_scan_size, default=(400, 300), metavar="ROWSxCOLS",
                        help="slanted-edge chart size (default 400x300)")
    charts.add_argument("--corners", type=_corner_count, default=(23, 17), metavar="COLSxROWS",
                        help="inner corners of the checkerboard (default 23x17)")
    charts.add_argument("--square", type=float, default=16.0, help="checkerboard square side, px (default 16)")
    charts.add_argument("--board-size", type=_scan_size, metavar="ROWSxCOLS",
                        help="checkerboard chart size (default: the board plus 1.5 squares a side)")
    charts.add_argument("--rotation", type=float, default=1.0, help="turn of the board, degrees (default 1)")
    charts.add_argument("--k1", type=float, default=0.0, help="radial distortion k1 (Brown; default 0: a scanner)")
    charts.add_argument("--k2", type=float, default=0.0, help="radial distortion k2 (default 0)")
    charts.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    charts.add_argument("--dpi", type=float, default=600.0, help="resolution written in the TIFFs (default 600)")
    charts.set_defaults(func=_simulate_charts)

    system = commands.add_parser("system", help="resolution (slanted edge) and distortion (checkerboard) of chart scans",
                                 description="Measure a chart scan: the e-SFR of a slanted edge (MTF50, and the "
                                             "limiting resolution at MTF 10 % in LW/PH) or the corner shifts of a "
                                             "checkerboard from the fitted ideal grid; or both, from the charts a "
                                             "scan set names (docs/system.md).")
    system.add_argument("chart_scan", metavar="CHART_SCAN", help="a 16-bit RGB TIFF, or a scan-set folder naming charts")
    system.add_argument("--chart", choices=["slanted-edge", "checkerboard"], help="what the TIFF shows")
    system.add_argument("--picture-height-mm", type=float, default=200.0,
                        help="picture height of LW/PH (default 200, the paper's)")
    pitch = system.add_mutually_exclusive_group()
    pitch.add_argument("--dpi", type=float, help="scan resolution (default: the TIFF's resolution tag)")
    pitch.add_argument("--pixel-pitch-mm", type=float, help="pixel pitch in mm (instead of --dpi)")
    system.add_argument("--roi", type=_window, metavar="ROW0:ROW1,COL0:COL1", help="the window holding the edge")
    system.add_argument("--corners", type=_corner_count, default=(23, 17), metavar="COLSxROWS",
                        help="inner corners of the checkerboard (default 23x17)")
    system.add_argument("--fit", choices=["homography", "affine"], default="homography",
                        help="the ideal grid fitted to the corners (default homography)")
    system.add_argument("--channel", choices=["R", "G", "B"], default="G", help="channel measured (default G)")
    system.add_argument("--figures", metavar="DIR", help="write the MTF plot or the Fig. 6 plot (PNG) here")
    system.add_argument("--json", metavar="FILE", help="write the figures as JSON")
    system.set_defaults(func=_system)


    render = commands.add_parser(
        "render", help="relight the painting (Cook-Torrance, cast shadows) as a 16-bit TIFF or 8-bit PNG",
        description="Render the archive's reflectance and relief under a distant light: spectral Cook-Torrance "
                    "with the paper's gloss, cast shadows, CIE 1931 XYZ, sRGB (docs/render.md).")
    render.add_argument("archive", help="archive (path or catalog name)")
    render.add_argument("-o", "--output", required=True, help="image to write: .tif/.tiff (16-bit) or .png (8-bit)")
    render.add_argument("--illuminant", metavar="NAME|FILE.csv",
                        help="CIE illuminant (D65, A, FL11, ...) or a CSV wavelength_nm,power (default: D65)")
    render.add_argument("--azimuth", type=float, metavar="DEG",
                        help="light azimuth from +x toward +y (default 270: from the top of the image)")
    render.add_argument("--incidence", type=float, metavar="DEG",
                        help="light incidence from the vertical, 0..<90 (default 80, the paper's Figs. 11-12)")
    render.add_argument("--view", type=_light_angles, metavar="AZIMUTH,INCIDENCE",
                        help="direction toward the viewer (default 0,0: straight above)")
    render.add_argument("--roughness", type=float, metavar="M", help="Beckmann roughness m (default 0.06)")
    render.add_argument("--fresnel-index", type=float, metavar="N",
                        help="refractive index n of the Fresnel term (default 2.5)")
    render.add_argument("--specular-ratio", type=float, metavar="CS/CD",
                        help="specular-to-diffuse ratio c_s/c_d (default 76.9; 0: matte)")
    render.add_argument("--normals", choices=["height", "photometric"],
                        help="normals of the integrated height (default) or the photometric ones")
    render.add_argument("--no-shadows", action="store_true", help="no cast shadows")
    render.add_argument("--region", metavar="X0,Y0,X1,Y1", help="render only this region (mm)")
    render.add_argument("--scale", type=int, default=1, metavar="N",
                        help="average the render over N x N px blocks (default 1)")
    render.add_argument("--exposure", type=float, metavar="GAIN",
                        help="gain on XYZ, where 1 maps a perfect diffuser lit at normal incidence to white "
                             "(default 1/cos(incidence): a flat white under the light is white)")
    render.set_defaults(func=_render)

    demo = commands.add_parser("demo", help="simulate a small painting and run everything on it",
                               description="Simulate a small painting and run every stage on it.")
    demo.add_argument("dir", nargs="?", default="demo", help="folder for the demo (default: ./demo)")
    demo.add_argument("--size", type=int, default=DEMO_SIZE, help=f"scan size in px (default {DEMO_SIZE})")
    demo.set_defaults(func=_demo)
    return parser


def _version() -> str:
    from paintscan_dask import __version__

    return __version__


def _terminal_logging(quiet: bool) -> None:
    """paintscan's own messages on stderr, prefixed; INFO and up (WARNING and up when quiet)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("paintscan: %(message)s"))
    handler.setLevel(logging.WARNING if quiet else logging.INFO)
    logger = logging.getLogger("paintscan")
    logger.handlers[:] = [handler]
    logger.setLevel(logging.INFO)
    logger.propagate = False
    # tifffile logs each odd tag of a damaged file; the one-line refusal says what matters
    logging.getLogger("tifffile").setLevel(logging.CRITICAL)


def main(argv=None) -> int:
    """Run one command; the exit status is 0 (done), 1 (verify found damage), 2 (the input, the
    parameters or the machine stopped it: the message says what to do), 3 (a bug) or 130 (interrupted)."""
    args = build_parser().parse_args(argv)
    # dask.distributed logs every worker start and stop at INFO; keep its warnings only (read when dask
    # is first imported, and inherited by the worker processes; the variable wins)
    os.environ.setdefault("DASK_DISTRIBUTED__LOGGING__DISTRIBUTED", "warning")
    _terminal_logging(args.quiet)
    try:
        status = args.func(args)
    except PaintscanError as exc:
        _debug_traceback(args)
        print(f"paintscan: error: {exc}", file=sys.stderr)
        return 2
    except InternalError as exc:
        _debug_traceback(args)
        print(f"paintscan: error: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("paintscan: interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    except Exception as exc:
        _debug_traceback(args)
        hint = "" if args.debug else "; rerun with --debug for the traceback"
        print(f"paintscan: error: a bug in paintscan ({type(exc).__name__}: {exc}){hint}; please report it",
              file=sys.stderr)
        return 3
    return status or 0


def _debug_traceback(args) -> None:
    if args.debug:
        import traceback

        traceback.print_exc(file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
