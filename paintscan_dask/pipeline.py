"""Running a workflow on an archive: order, parameters, identities, resumption, errors, scheduling.

A stage is a plain function ``stage(scanset, archive, *, progress, **params)`` registered in
``STAGES`` with what it may be given (``PARAMETERS`` of its module), the stages whose outputs
it reads and the variables it writes. A workflow file (``workflows/*.yaml``) lists the stages
to run and their parameters; they are all checked when it is loaded, before any archive is
touched.

This module alone decides what runs. Every stage has an *identity*: a digest of its checked
parameters and the identities of the stages it reads. A finished stage whose identity is
unchanged is skipped; one whose parameters or inputs changed is run again, with every stage
that reads it (as make does with changed inputs), and the log says which and why; an
unfinished one resumes from its finished blocks, or starts afresh if its identity changed.
The archive is marked complete only at the end, so an interrupted run never leaves an archive
that looks finished. Failures are sorted into the user's (``StageError``, exit 2) and bugs
(``InternalError``, exit 3), with the traceback in the run log (``runlog``).
"""

from __future__ import annotations

import ctypes
import dataclasses
import errno
import gc
import hashlib
import json
import logging
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path

import dask
import yaml

from paintscan_dask.io import archive as archive_io
from paintscan_dask import parameters
from paintscan_dask.stages import estimate, height, ingest, normals, pyramids, reflectance, register, select, warp
from paintscan_dask.errors import ArchiveError, InternalError, PaintscanError, StageError
from paintscan_dask.runlog import TRACE_LOGGER, run_log
from paintscan_dask.io.scanset import SCANSET_FILE, ScanSet, load_scanset

log = logging.getLogger("paintscan")
trace = logging.getLogger(TRACE_LOGGER)


@dataclass(frozen=True)
class Stage:
    """A stage of the method, as the pipeline sees it."""

    function: object
    parameters: dict  # name -> spec (``parameters``)
    requires: tuple = ()  # stages whose outputs it reads
    uses: tuple = ()  # stages whose outputs it reads when the archive has them (else it recomputes them)
    outputs: tuple = ()  # variables written block by block (``blockstore``): reset when it runs afresh
    optional: tuple = ()  # variables it writes with some parameters only: reset too, not expected
    rules: tuple = ()  # (holds, text): how its parameters must agree with each other (``parameters.check``)
    provides: tuple = ()  # stages whose outputs it writes too: a stage that reads those can read this one


STAGES = {
    "ingest": Stage(ingest.run, ingest.PARAMETERS, outputs=("raw", "white_raw")),
    "register": Stage(register.run, register.PARAMETERS, requires=("ingest",)),
    "warp": Stage(warp.run, warp.PARAMETERS, requires=("register",), outputs=("aligned", "saturated")),
    "select": Stage(select.run, select.PARAMETERS, requires=("register",), uses=("warp",), outputs=("valid",)),
    "normals": Stage(normals.run, normals.PARAMETERS, requires=("select",), uses=("warp",),
                     outputs=("normal", "albedo")),
    "reflectance": Stage(reflectance.run, reflectance.PARAMETERS, requires=("select", "normals"),
                         uses=("warp",), outputs=("reflectance", "rgb", "reflectance_sd")),
    "estimate": Stage(estimate.run, estimate.PARAMETERS, requires=("register",),
                      outputs=("valid", "normal", "albedo", "reflectance", "rgb", "reflectance_sd"), optional=("aligned", "saturated"),
                      provides=("select", "normals", "reflectance")),
    "height": Stage(height.run, height.PARAMETERS, requires=("normals",), outputs=("height",),
                    rules=height.PARAMETER_RULES),
    "pyramids": Stage(pyramids.run, pyramids.PARAMETERS, requires=("normals", "reflectance", "height"),
                      outputs=pyramids.OUTPUTS),
}
"""Every stage by name, in the order of the method; a workflow picks and orders them."""

DEFAULT_WORKFLOW = "archive"
STALE = "stale"
"""Record status of a finished stage that a stage it reads has rerun since: it reruns from scratch."""
RESETTING = "resetting"
"""Record status while a stage's old outputs are deleted, before it runs afresh."""


@dataclass(frozen=True)
class Workflow:
    name: str
    stages: dict  # stage name -> parameters, in run order
    description: str = ""


def stage_parameters(stage: str) -> dict:
    """The parameters a stage accepts, with their defaults."""
    return parameters.defaults(STAGES[stage].function)


def checked(workflow: Workflow, where) -> Workflow:
    """``workflow`` with every stage's parameters checked and completed with the defaults."""
    stages = {}
    for name, params in workflow.stages.items():
        if name not in STAGES:
            raise PaintscanError(f"{where}: unknown stage {name!r}; stages: {', '.join(STAGES)}")
        if not isinstance(params, dict):
            raise PaintscanError(f"{where}: stage {name} maps to {params!r}; give {{parameter: value}}")
        stage = STAGES[name]
        stages[name] = parameters.check(name, stage.function, stage.parameters, params, stage.rules)
    return Workflow(workflow.name, stages, workflow.description)


def load_workflow(name_or_path=None, overrides=()) -> Workflow:
    """A workflow by file path or by the name of a shipped one (``workflows/NAME.yaml``), checked.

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
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise PaintscanError(f"{path}: malformed YAML ({exc})") from None
    if not isinstance(spec, dict) or not isinstance(spec.get("stages"), dict):
        raise PaintscanError(f"{path}: a workflow maps 'stages' to {{stage: {{param: value}}}}")
    stages = {stage: dict(params or {}) if isinstance(params, dict) or params is None else params
              for stage, params in spec["stages"].items()}
    for override in overrides:
        key, sep, value = override.partition("=")
        stage, dot, param = key.partition(".")
        if not sep or not dot:
            raise PaintscanError(f"--set {override!r}: write STAGE.PARAM=VALUE")
        if stage not in stages:
            raise PaintscanError(f"--set {override!r}: stage {stage!r} is not in workflow {path.stem}")
        try:
            stages[stage][param] = yaml.safe_load(value)
        except yaml.YAMLError:
            raise PaintscanError(f"--set {override!r}: {value!r} is not a value (YAML)") from None
    workflow = Workflow(name=path.stem, stages=stages, description=str(spec.get("description", "")))
    return checked(workflow, path)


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
    from distributed import Client

    if address is not None:
        try:
            client = Client(address, timeout="10s")
        except OSError as exc:
            raise PaintscanError(f"--scheduler {address}: cannot reach the scheduler ({exc})") from None
        with client:
            log.info("joined the cluster at %s; dashboard: %s", address, client.dashboard_link)
            yield client
        return
    with local_cluster(dashboard_address=f"127.0.0.1:{dashboard_port}") as local, Client(local) as client:
        log.info("started a LocalCluster of %d process workers; dashboard: %s",
                 len(local.workers), client.dashboard_link)
        yield client


@contextmanager
def local_cluster(n_workers: int | None = None, *, dashboard_address: str | None = None):
    """A ``distributed.LocalCluster`` of single-threaded process workers on loopback (one per core by
    default), spawned without distributed's ``MALLOC_TRIM_THRESHOLD_=65536``: with it, glibc maps and
    unmaps every temporary array of more than 128 KiB afresh, and registration took 45.6 s instead of
    12.0 in a worker (1024 px painting, synchronous in both)."""
    from distributed import LocalCluster

    with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
        cluster = LocalCluster(n_workers=n_workers, processes=True, threads_per_worker=1, host="127.0.0.1",
                               dashboard_address=dashboard_address)
    with cluster:
        yield cluster


def software_versions() -> dict:
    import cv2
    import numpy
    import scipy
    import tifffile
    import xarray
    import zarr

    from paintscan_dask import __version__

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


def identity(stage: str, params: dict, inputs: dict) -> str:
    """A stage's identity: a digest of its parameters and its inputs' identities."""
    text = json.dumps({"stage": stage, "params": params, "inputs": inputs}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Step:
    """What the run does with one stage, and why."""

    stage: str
    params: dict
    identity: str
    inputs: dict  # input stage -> its identity
    action: str  # "skip", "run", "resume" or "rerun"
    reason: str = ""


def plan(workflow: Workflow, records: dict, *, selected=None, redo_from: str | None = None) -> list[Step]:
    """The steps of a run of ``workflow`` on an archive whose stage records are ``records``.

    ``selected`` limits the run to some of the workflow's stages; ``redo_from`` reruns that stage
    and every later one of the workflow whatever their records say.
    """
    order = list(workflow.stages)
    if redo_from is not None and redo_from not in order:
        raise PaintscanError(f"--from {redo_from}: not a stage of workflow {workflow.name} ({', '.join(order)})")
    redo = set(order[order.index(redo_from):]) if redo_from else set()
    identities, steps = {}, []
    for name in order:
        stage = STAGES[name]
        inputs = {}
        for dep in stage.requires + stage.uses:
            providers = [dep] + [other for other, spec in STAGES.items() if dep in spec.provides]
            finished = [p for p in providers if records.get(p, {}).get("status") == "complete" and "identity" in records[p]]
            ran = [p for p in providers if p in identities]
            if ran:
                inputs[ran[-1]] = identities[ran[-1]]
            elif finished:
                inputs[finished[0]] = records[finished[0]]["identity"]
            elif dep in stage.requires:
                raise PaintscanError(f"stage {name} reads what stage {dep} writes: add {dep} to the workflow "
                                     "or run it on this archive first")
        params = workflow.stages[name]
        identities[name] = ident = identity(name, params, inputs)
        if selected is not None and name not in selected:
            continue
        record = records.get(name, {})
        if name in redo:
            step = Step(name, params, ident, inputs, "rerun", f"--from {redo_from}")
        elif not record:
            step = Step(name, params, ident, inputs, "run")
        elif record.get("status") in (STALE, RESETTING):
            step = Step(name, params, ident, inputs, "rerun", "a stage it reads was rerun since it ran")
        elif record.get("identity") == ident:
            step = Step(name, params, ident, inputs, "skip" if record.get("status") == "complete" else "resume")
        else:
            step = Step(name, params, ident, inputs, "rerun", _why_changed(record, params, inputs))
        steps.append(step)
    return steps


def _why_changed(record: dict, params: dict, inputs: dict) -> str:
    before = record.get("params", {})
    changed = [f"{k} {before.get(k)!r} -> {params.get(k)!r}" for k in sorted(set(before) | set(params))
               if before.get(k) != params.get(k)]
    if changed and "identity" in record:
        return "parameters changed: " + ", ".join(changed)
    moved = sorted(dep for dep, ident in inputs.items() if record.get("inputs", {}).get(dep) != ident)
    if moved and "identity" in record:
        return "input(s) changed: " + ", ".join(moved)
    return "recorded by another version of paintscan"


def dependants(stage: str, records: dict) -> list[str]:
    """The recorded stages that read ``stage``'s outputs, directly or through others, in the method's order."""
    found = {stage}
    for name in STAGES:
        if name not in found and found & set(records.get(name, {}).get("inputs", {})):
            found.add(name)
    return [name for name in STAGES if name in found and name != stage]


def _describe(steps: list[Step]) -> None:
    redone = [s for s in steps if s.action == "rerun"]
    for step in redone:
        log.info("%s: %s; rerunning it", step.stage, step.reason)
    for step in steps:
        trace.info("stage %s: %s, identity %s, parameters %s, inputs %s", step.stage, step.action, step.identity,
                   json.dumps(step.params, default=str), step.inputs)


def _failure(stage: str, exc: BaseException, archive: Path) -> Exception:
    """The exception to report for ``exc`` raised by a stage."""
    if isinstance(exc, PaintscanError):
        return StageError(stage, str(exc))
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return StageError(stage, f"no space left on the disk of {archive}; free some space and run the same "
                                 "command again: it goes on from the blocks already written")
    if isinstance(exc, OSError):
        where = f" ({exc.filename})" if exc.filename else ""
        return StageError(stage, f"{exc.strerror or exc}{where}; fix that and run the same command again")
    if isinstance(exc, MemoryError):
        return StageError(stage, "out of memory; close other programs or lower the chunk parameters "
                                 "(e.g. --set warp.chunk=256), then run the same command again")
    return InternalError(stage, archive / "paintscan.log", exc)


def _run_stage(step: Step, scanset: ScanSet, archive: Path, progress) -> None:
    stage = STAGES[step.stage]
    if step.action in ("run", "rerun"):
        # in this order, so that a kill between any two writes leaves a state the next run reads right:
        # the stages that read this one's outputs are stale, then this one is being reset, then its
        # old outputs are deleted
        records = archive_io.read_attrs(archive).get("paintscan_stages", {})
        for name in dependants(step.stage, records):
            if records[name].get("status") != STALE:
                log.info("%s: reads what %s writes; marked stale until it reruns", name, step.stage)
                _record(archive, name, status=STALE)
        _record(archive, step.stage, status=RESETTING, params=step.params, identity=step.identity,
                inputs=step.inputs)
        archive_io.forget(archive, stage.outputs + stage.optional)
    log.info("%s: %s", step.stage, "resuming" if step.action == "resume" else "running")
    _record(archive, step.stage, status="running", started=archive_io.now_iso(), params=step.params,
            identity=step.identity, inputs=step.inputs, error=None)
    start = time.perf_counter()
    try:
        stage.function(scanset, archive, progress=progress and (lambda: progress(step.stage)), **step.params)
    except KeyboardInterrupt:
        _record(archive, step.stage, status="interrupted")
        raise
    except Exception as exc:
        failure = _failure(step.stage, exc, archive)
        trace.error("stage %s failed after %.1f s", step.stage, time.perf_counter() - start, exc_info=exc)
        try:
            _record(archive, step.stage, status="failed", error=str(failure))
        except OSError:
            pass  # a full disk may refuse even this; the rerun sees the stage unfinished all the same
        raise failure from exc
    seconds = round(time.perf_counter() - start, 3)
    _record(archive, step.stage, status="complete", seconds=seconds, finished=archive_io.now_iso())
    log.info("%s: done in %.1f s", step.stage, seconds)
    _return_free_memory()


def _return_free_memory() -> None:
    """Give the free memory of this process's heap back to the system (glibc's ``malloc_trim``).

    glibc keeps freed blocks under its adaptive mmap threshold (up to 32 MiB) for reuse, so a stage
    would otherwise start from the high-water mark of the stages before it: at 8192 px the estimate
    stage reached 1.75 GiB after register, 1.36 GiB in a process of its own. Elsewhere, nothing.
    """
    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc
        pass


def run(scanset_path, archive, *, workflow: Workflow | None = None, stages=None, redo_from: str | None = None,
        progress=None) -> Path:
    """Run a workflow (default: ``workflows/archive.yaml``) of a scan set into ``archive``.

    Finished stages whose identity is unchanged are skipped, changed ones rerun with all that
    reads them, unfinished ones resume from their finished blocks (``plan``). The archive is
    marked complete only when every stage of the workflow has finished. ``stages`` limits the
    run to some of the workflow's stages; ``redo_from`` reruns that stage and all later ones.
    Computes on the current dask scheduler (see ``scheduler``). ``progress``, if given, maps a stage's
    name to a context manager put around each of its dask computations (a progress bar, ``LogProgress``).

    Raises
    ------
    PaintscanError
        For a bad scan set or parameter, an archive of another scan set, a locked archive or an
        unknown stage name: before anything is written. ``StageError`` (a subclass) when a
        stage stops on its data, parameters, disk or memory.
    InternalError
        When a stage fails on a bug; the traceback is in the run log.
    """
    workflow = checked(workflow or load_workflow(), f"workflow {workflow.name if workflow else DEFAULT_WORKFLOW}")
    selected = list(workflow.stages) if stages is None else list(stages)
    unknown = [s for s in selected if s not in workflow.stages]
    if unknown:
        raise PaintscanError(f"stage(s) {', '.join(unknown)} not in workflow {workflow.name} "
                             f"({', '.join(workflow.stages)})")
    scanset = load_scanset(scanset_path)
    for name, values in workflow.stages.items():
        parameters.check_bands(name, STAGES[name].parameters, values, len(scanset.bands))
    archive = Path(archive)
    with archive_io.locked(archive):
        records = {}
        if (archive / "zarr.json").is_file() and archive_io.read_attrs(archive).get("paintscan_format"):
            records = archive_io.read_attrs(archive).get("paintscan_stages", {})
        steps = plan(workflow, records, selected=selected, redo_from=redo_from)  # refuses before any write
        _prepare(scanset, archive)
        with run_log(archive):
            trace.info("software %s", json.dumps(software_versions()))
            trace.info("scan set %s, workflow %s", scanset.root.resolve(), workflow.name)
            _describe(steps)
            archive_io.update_attrs(archive, workflow=workflow.name, paintscan_status=archive_io.STATUS_INCOMPLETE)
            for step in steps:
                if step.action == "skip":
                    now = archive_io.read_attrs(archive)["paintscan_stages"].get(step.stage, {})
                    if now.get("status") == "complete":
                        log.info("%s: finished earlier, skipped", step.stage)
                        continue
                    step = dataclasses.replace(step, action="rerun", reason="a stage it reads was rerun")
                    log.info("%s: %s; rerunning it", step.stage, step.reason)
                _run_stage(step, scanset, archive, progress)
            done = archive_io.read_attrs(archive)["paintscan_stages"]
            if all(done.get(s, {}).get("status") == "complete" for s in workflow.stages):
                archive_io.update_attrs(archive, paintscan_status=archive_io.STATUS_COMPLETE,
                                        completed=archive_io.now_iso())
    return archive
