"""Running stages on an archive: order, resumption, locking, timings, scheduling.

Stages are plain functions ``stage(context)`` registered in ``STAGES``. This
module alone decides which run, records each one's completion and timing in
the archive's root attributes, and marks the archive complete at the end, so
that an interrupted run never leaves an archive that looks finished.
"""

from __future__ import annotations

import hashlib
import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import dask

from . import archive as archive_io
from .errors import ArchiveError, PaintscanError
from .ingest import ingest
from .scanset import SCANSET_FILE, ScanSet, load_scanset

log = logging.getLogger("paintscan")


@dataclass
class StageContext:
    scanset: ScanSet
    archive: Path
    params: dict = field(default_factory=dict)
    progress: object = None  # context-manager factory around each compute, or None


def _ingest(ctx: StageContext) -> None:
    ingest(ctx.scanset, ctx.archive, progress=ctx.progress, **ctx.params)


STAGES = {"ingest": _ingest}
"""Every stage, in the order a full run executes them."""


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
    """Start a new archive, or check that an existing one belongs to this scan set."""
    digest = scanset_digest(scanset)
    if (archive / "zarr.json").is_file():
        attrs = archive_io.read_attrs(archive)
        if attrs.get("paintscan_format") != archive_io.ARCHIVE_FORMAT:
            raise ArchiveError(f"{archive}: exists and is not a paintscan archive; choose another -o")
        if attrs.get("scanset_digest") != digest:
            raise ArchiveError(f"{archive}: was made from another scan set ({attrs.get('scanset_path')}); "
                               "choose another -o or delete it")
        return
    import zarr

    zarr.open_group(str(archive), mode="w", zarr_format=3)
    archive_io.update_attrs(
        archive,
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


def _record(archive: Path, stage: str, **record) -> None:
    stages = dict(archive_io.read_attrs(archive).get("paintscan_stages", {}))
    stages[stage] = {**stages.get(stage, {}), **record}
    archive_io.update_attrs(archive, paintscan_stages=stages)


def run(scanset_path, archive, *, stages=None, params=None, progress=None, scheduler="threads") -> Path:
    """Run ``stages`` (default: all of ``STAGES``) of a scan set into ``archive``.

    Finished stages are skipped, unfinished ones resume from their finished
    blocks. The archive is marked complete only when every stage of this run
    and of all earlier stages has finished.

    Raises
    ------
    PaintscanError
        For a bad scan set, an archive of another scan set, a locked archive,
        or an unknown stage name.
    """
    stages = list(STAGES) if stages is None else list(stages)
    unknown = [s for s in stages if s not in STAGES]
    if unknown:
        raise PaintscanError(f"unknown stage(s) {', '.join(unknown)}; stages: {', '.join(STAGES)}")
    params = params or {}
    scanset = load_scanset(scanset_path)
    archive = Path(archive)
    with archive_io.locked(archive), dask.config.set(scheduler=scheduler):
        _prepare(scanset, archive)
        for stage in stages:
            record = archive_io.read_attrs(archive)["paintscan_stages"].get(stage, {})
            if record.get("status") == "complete":
                log.info("%s: finished earlier, skipped", stage)
                continue
            log.info("%s: running", stage)
            _record(archive, stage, status="running", started=archive_io.now_iso())
            start = time.perf_counter()
            STAGES[stage](StageContext(scanset, archive, params.get(stage, {}), progress))
            seconds = round(time.perf_counter() - start, 3)
            _record(archive, stage, status="complete", seconds=seconds, finished=archive_io.now_iso(),
                    params=params.get(stage, {}))
            log.info("%s: done in %.1f s", stage, seconds)
        done = archive_io.read_attrs(archive)["paintscan_stages"]
        if all(done.get(s, {}).get("status") == "complete" for s in STAGES):
            archive_io.update_attrs(archive, paintscan_status=archive_io.STATUS_COMPLETE,
                                    completed=archive_io.now_iso())
    return archive
