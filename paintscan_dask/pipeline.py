"""Running a workflow on an archive: order, parameters, resumption, locking, timings, scheduling.

A stage is a plain function ``stage(scanset, archive, *, progress, **params)``
registered in ``STAGES``; a workflow file (``workflows/*.yaml``) lists the
stages to run and their parameters. This module alone decides which stages
run, records each one's completion and timing in the archive's root
attributes, and marks the archive complete at the end, so that an
interrupted run never leaves an archive that looks finished.
"""

from __future__ import annotations

import hashlib
import inspect
import logging
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path

import dask
import yaml

from . import archive as archive_io
from .errors import ArchiveError, PaintscanError
from .height import height_stage
from .ingest import check_parameters as check_ingest_parameters
from .ingest import ingest
from .normals import normals_stage
from .reflectance import reflectance_stage
from .register import register
from .scanset import SCANSET_FILE, ScanSet, load_scanset
from .select import select
from .warp import warp

log = logging.getLogger("paintscan")


STAGES = {
    "ingest": ingest,
    "register": register,
    "warp": warp,
    "select": select,
    "normals": normals_stage,
    "reflectance": reflectance_stage,
    "height": height_stage,
}
"""Every stage by name; a workflow picks and orders them."""

PARAMETER_CHECKS = {"ingest": check_ingest_parameters}
"""Stages whose parameter values are checked when a workflow is loaded, before any archive is touched:
a value refused only once the stage ran would already be recorded in the archive."""

DEFAULT_WORKFLOW = "archive"


@dataclass(frozen=True)
class Workflow:
    name: str
    stages: dict  # stage name -> parameters, in run order
    description: str = ""


def stage_parameters(stage: str) -> dict:
    """The parameters a stage accepts, with their defaults."""
    signature = inspect.signature(STAGES[stage])
    return {name: p.default for name, p in signature.parameters.items()
            if p.kind is p.KEYWORD_ONLY and name != "progress"}


def _check_workflow(workflow: Workflow, where) -> Workflow:
    for stage, params in workflow.stages.items():
        if stage not in STAGES:
            raise PaintscanError(f"{where}: unknown stage {stage!r}; stages: {', '.join(STAGES)}")
        accepted = stage_parameters(stage)
        unknown = sorted(set(params) - set(accepted))
        if unknown:
            raise PaintscanError(f"{where}: stage {stage!r} has no parameter(s) {', '.join(unknown)}; "
                                 f"it takes: {', '.join(accepted) or 'none'}")
        if stage in PARAMETER_CHECKS:
            PARAMETER_CHECKS[stage](**params)
    return workflow


def load_workflow(name_or_path=None, overrides=()) -> Workflow:
    """A workflow by file path or by the name of a shipped one (``workflows/NAME.yaml``).

    ``overrides`` are ``"stage.param=value"`` strings; values are read as YAML.
    """
    name_or_path = name_or_path or DEFAULT_WORKFLOW
    path = Path(name_or_path)
    if not path.is_file():
        shipped = files("paintscan_dask.workflows") / f"{name_or_path}.yaml"
        if not shipped.is_file():
            names = sorted(p.name[:-5] for p in files("paintscan_dask.workflows").iterdir() if p.name.endswith(".yaml"))
            raise PaintscanError(f"{name_or_path}: no such workflow file; shipped workflows: {', '.join(names)}")
        path = Path(str(shipped))
    try:
        spec = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise PaintscanError(f"{path}: malformed YAML ({exc})") from None
    if not isinstance(spec, dict) or not isinstance(spec.get("stages"), dict):
        raise PaintscanError(f"{path}: a workflow maps 'stages' to {{stage: {{param: value}}}}")
    stages = {stage: dict(params or {}) for stage, params in spec["stages"].items()}
    for override in overrides:
        key, sep, value = override.partition("=")
        stage, dot, param = key.partition(".")
        if not sep or not dot:
            raise PaintscanError(f"--set {override!r}: write STAGE.PARAM=VALUE")
        if stage not in stages:
            raise PaintscanError(f"--set {override!r}: stage {stage!r} is not in workflow {path.stem}")
        stages[stage][param] = yaml.safe_load(value)
    workflow = Workflow(name=path.stem, stages=stages, description=str(spec.get("description", "")))
    return _check_workflow(workflow, path)


DEFAULT_DASHBOARD_PORT = 8787


@contextmanager
def scheduler(cluster: str | None = None, address: str | None = None, *,
              dashboard_port: int = DEFAULT_DASHBOARD_PORT):
    """Where dask computes: threads (default), a new LocalCluster, or an existing cluster.

    ``dashboard_port`` is the port of a new LocalCluster's dashboard on 127.0.0.1: 0 for any
    free one (dask also moves to a free one, with a warning, when the port is taken). The
    dashboard's real address is logged. Yields the ``distributed.Client`` or None for the
    threaded scheduler.
    """
    if cluster not in (None, "local"):
        raise PaintscanError(f"--cluster {cluster!r}: the only cluster paintscan starts is 'local'")
    if isinstance(dashboard_port, bool) or not isinstance(dashboard_port, int) or not 0 <= dashboard_port <= 65535:
        raise PaintscanError(f"--dashboard-port {dashboard_port!r}: give a TCP port, 0..65535 (0: any free one)")
    if cluster is None and address is None:
        with dask.config.set(scheduler="threads"):
            yield None
        return
    from distributed import Client, LocalCluster

    if address is not None:
        try:
            client = Client(address, timeout="10s")
        except OSError as exc:
            raise PaintscanError(f"--scheduler {address}: cannot reach the scheduler ({exc})") from None
        with client:
            log.info("joined the cluster at %s; dashboard: %s", address, client.dashboard_link)
            yield client
        return
    with LocalCluster(processes=True, threads_per_worker=1, host="127.0.0.1",
                      dashboard_address=f"127.0.0.1:{dashboard_port}") as local, Client(local) as client:
        log.info("started a LocalCluster of %d process workers; dashboard: %s",
                 len(local.workers), client.dashboard_link)
        yield client


def software_versions() -> dict:
    import cv2
    import numpy
    import scipy
    import tifffile
    import xarray
    import zarr

    from . import __version__

    return {"paintscan_dask": __version__, "numpy": numpy.__version__, "scipy": scipy.__version__,
            "dask": dask.__version__, "zarr": zarr.__version__, "xarray": xarray.__version__,
            "tifffile": tifffile.__version__, "opencv": cv2.__version__,
            "python": sys.version.split()[0]}


def scanset_digest(scanset: ScanSet) -> str:
    """A fingerprint of the scan set: its YAML and the size and name of every scan."""
    h = hashlib.sha256((scanset.root / SCANSET_FILE).read_bytes())
    for info in [*scanset.scans.values(), *scanset.whites.values()]:
        h.update(f"{info.path.name}:{info.path.stat().st_size}".encode())
    return h.hexdigest()[:16]


def _prepare(scanset: ScanSet, archive: Path) -> None:
    """Start a new archive, or check that an existing one belongs to this scan set.

    A new archive's root group is created with all its attributes in one write
    (one atomic key), so that a run killed at any moment leaves either no group
    or one that a rerun recognises as its own.
    """
    import zarr

    digest = scanset_digest(scanset)
    if (archive / "zarr.json").is_file():
        attrs = archive_io.read_attrs(archive)
        if attrs.get("paintscan_format") != archive_io.ARCHIVE_FORMAT:
            if attrs or archive_io.members(archive):
                raise ArchiveError(f"{archive}: exists and is not a paintscan archive; choose another -o")
            # an empty group without attributes: what a run killed while creating it left, when that took
            # two writes; started afresh
        elif attrs.get("scanset_digest") != digest:
            raise ArchiveError(f"{archive}: was made from another scan set ({attrs.get('scanset_path')}); "
                               "choose another -o or delete it")
        else:
            return
    attrs = dict(
        paintscan_format=archive_io.ARCHIVE_FORMAT,
        paintscan_status=archive_io.STATUS_INCOMPLETE,
        paintscan_stages={},
        painting=scanset.painting,
        scanset_path=str(scanset.root.resolve()),
        scanset_digest=digest,
        scanset_yaml=(scanset.root / SCANSET_FILE).read_text(),
        pixel_pitch_mm=scanset.pixel_pitch_mm,
        reference_direction=scanset.reference_direction,
        software=software_versions(),
        created=archive_io.now_iso(),
        title=f"paintscan archive of {scanset.painting}",
        Conventions="CF-1.10",
    )
    # not mode "w": it would delete the lock file
    zarr.open_group(str(archive), mode="a", zarr_format=3, attributes=archive_io.jsonable(attrs))
    archive_io.update_attrs(archive, **attrs)  # (again: overwrites an empty group's, consolidates)


def _record(archive: Path, stage: str, **record) -> None:
    stages = dict(archive_io.read_attrs(archive).get("paintscan_stages", {}))
    stages[stage] = {**stages.get(stage, {}), **record}
    archive_io.update_attrs(archive, paintscan_stages=stages)


def _check_params_unchanged(stage: str, record: dict, params: dict) -> None:
    recorded = record.get("params", {})
    if recorded != params:
        raise ArchiveError(f"stage {stage} ran earlier with parameters {recorded}, now asked for "
                           f"{params}; write to a new archive to change them")


def run(scanset_path, archive, *, workflow: Workflow | None = None, stages=None, progress=None) -> Path:
    """Run a workflow (default: ``workflows/archive.yaml``) of a scan set into ``archive``.

    Finished stages are skipped, unfinished ones resume from their finished
    blocks. The archive is marked complete only when every stage of the
    workflow has finished. ``stages`` limits the run to some of the
    workflow's stages. Computes on the current dask scheduler (see
    ``scheduler``).

    Raises
    ------
    PaintscanError
        For a bad scan set, an archive of another scan set or of other
        parameters, a locked archive, or an unknown stage name.
    """
    workflow = workflow or load_workflow()
    _check_workflow(workflow, f"workflow {workflow.name}")
    selected = list(workflow.stages) if stages is None else list(stages)
    unknown = [s for s in selected if s not in workflow.stages]
    if unknown:
        raise PaintscanError(f"stage(s) {', '.join(unknown)} not in workflow {workflow.name} "
                             f"({', '.join(workflow.stages)})")
    scanset = load_scanset(scanset_path)
    archive = Path(archive)
    with archive_io.locked(archive):
        _prepare(scanset, archive)
        archive_io.update_attrs(archive, workflow=workflow.name, paintscan_status=archive_io.STATUS_INCOMPLETE)
        for stage in selected:
            params = workflow.stages[stage]
            record = archive_io.read_attrs(archive)["paintscan_stages"].get(stage, {})
            if record:
                _check_params_unchanged(stage, record, params)
            if record.get("status") == "complete":
                log.info("%s: finished earlier, skipped", stage)
                continue
            log.info("%s: running", stage)
            _record(archive, stage, status="running", started=archive_io.now_iso(), params=params)
            start = time.perf_counter()
            STAGES[stage](scanset, archive, progress=progress, **params)
            seconds = round(time.perf_counter() - start, 3)
            _record(archive, stage, status="complete", seconds=seconds, finished=archive_io.now_iso())
            log.info("%s: done in %.1f s", stage, seconds)
        done = archive_io.read_attrs(archive)["paintscan_stages"]
        if all(done.get(s, {}).get("status") == "complete" for s in workflow.stages):
            archive_io.update_attrs(archive, paintscan_status=archive_io.STATUS_COMPLETE,
                                    completed=archive_io.now_iso())
    return archive
