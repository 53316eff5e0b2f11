"""``paintscan verify``: is every chunk of an archive there, readable and unchanged?

A Zarr chunk that is missing reads back as the fill value, so an archive cannot be trusted by
opening it. ``verify_archive`` reads every chunk of every array from the store and checks:

- that it exists where it must, in the root group and in groups at any depth (the OME-Zarr
  images of stage ``pyramids``): every chunk of a variable written whole, and every chunk of
  each block that ``blockstore`` marked finished (paintscan writes fill-valued chunks too, so
  a missing one is damage, not an empty region);
- that it decodes (a truncated chunk does not), and its CRC-32C checksum where the archive
  stores one (a flipped byte);
- that the stage records agree with the data: a finished stage has all its blocks marked,
  and the inputs it ran on are those the archive now holds. A variable that a stage of this version
  writes but that stage's record does not have, because it ran in an earlier version (its record
  lacks parameters the stage has now), is no damage: it is named as outdated, and ``paintscan run``
  reruns the stage.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from itertools import product
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import Crc32cCodec

from paintscan_dask.io import archive as archive_io
from paintscan_dask.io.blockstore import PROGRESS_GROUP
from paintscan_dask.errors import ArchiveError

READERS = 4
"""Threads that read and decode chunks (decompression and checksums release the GIL)."""
REPORT_EVERY_S = 10.0
MAX_LINES_PER_VARIABLE = 10


@dataclass
class VerifyReport:
    """What ``verify_archive`` found; ``ok`` when the archive is complete and intact."""

    archive: Path
    chunks: int = 0
    variables: int = 0
    checksummed: int = 0  # arrays whose chunks carry a CRC-32C
    damaged: list = field(default_factory=list)  # (variable, chunk index, problem)
    problems: list = field(default_factory=list)  # stage records that disagree with the data
    unfinished: list = field(default_factory=list)  # stages not (or no longer) complete
    outdated: list = field(default_factory=list)  # (stage, variable, parameters): made before the stage wrote it

    @property
    def ok(self) -> bool:
        return not (self.damaged or self.problems or self.unfinished)

    def lines(self) -> list[str]:
        out, per_variable = [], {}
        for variable, chunk, problem in self.damaged:
            per_variable.setdefault(variable, []).append(f"{self.archive}: {variable} chunk {chunk}: {problem}")
        for variable, found in per_variable.items():
            out += found[:MAX_LINES_PER_VARIABLE]
            if len(found) > MAX_LINES_PER_VARIABLE:
                out.append(f"{self.archive}: {variable}: {len(found) - MAX_LINES_PER_VARIABLE} more damaged chunk(s)")
        out += [f"{self.archive}: {problem}" for problem in self.problems]
        if self.unfinished:
            out.append(f"{self.archive}: unfinished stage(s): {', '.join(self.unfinished)}; "
                       "run `paintscan run` again to complete it")
        for stage, variable, new in self.outdated:
            out.append(f"{self.archive}: stage {stage} ran in an earlier version of paintscan (before its "
                       f"parameter(s) {', '.join(new)}) and has no {variable}; `paintscan run` reruns it to add it")
        checks = (f"checksums verified on {self.checksummed}" if self.checksummed else "no checksums stored on any")
        checks += f" of the {self.variables} arrays"
        verdict = "intact and complete" if self.ok else (
            f"DAMAGED: {len(per_variable)} variable(s), {len(self.damaged)} chunk(s)" if self.damaged else "NOT OK")
        out.append(f"{self.archive}: {verdict}; {self.chunks} chunks read, {checks}")
        return out


def verify_archive(archive, *, progress=None) -> VerifyReport:
    """Read and check every chunk of ``archive`` (a path or catalog name); see the module notes.

    ``progress``, if given, is called with a line of text about every ``REPORT_EVERY_S`` seconds.

    Raises
    ------
    ArchiveError
        If ``archive`` is not a paintscan archive.
    """
    path = archive_io.resolve(archive)
    if not (path / "zarr.json").is_file():
        raise ArchiveError(f"{path}: no such archive")
    attrs = archive_io.read_attrs(path)
    if attrs.get("paintscan_format") != archive_io.ARCHIVE_FORMAT:
        raise ArchiveError(f"{path}: not a paintscan archive")
    report = VerifyReport(path)
    root = zarr.open_group(str(path), mode="r", use_consolidated=False)
    arrays = _arrays(root)
    markers = {name[len(PROGRESS_GROUP) + 1:]: array for name, array in arrays.items()
               if name.startswith(PROGRESS_GROUP + "/")}
    report.variables = len(arrays)
    tasks = []
    for name, array in arrays.items():
        report.checksummed += any(isinstance(c, Crc32cCodec) for c in array.metadata.codecs)
        if name.startswith(PROGRESS_GROUP + "/"):
            required = set()  # a marker's chunk is written when its block finishes
        else:
            required = _required_chunks(array, markers.get(name))
        for chunk in _chunk_indices(array):
            tasks.append((name, array, chunk, required is None or chunk in required))
    _read_all(path, tasks, report, progress)
    _check_records(attrs, arrays, markers, report)
    return report


def _arrays(root: zarr.Group) -> dict:
    """Every array of the archive by path, in groups at any depth (the progress markers, the OME-Zarr
    images) included."""
    with archive_io._quiet():
        return {name: node for name, node in root.members(max_depth=None) if isinstance(node, zarr.Array)}


def _chunk_indices(array: zarr.Array):
    return product(*(range(-(-n // c)) for n, c in zip(array.shape, array.chunks)))


def _required_chunks(array: zarr.Array, marker):
    """Chunk indices that must be in the store; None for all of them (a variable written whole).

    A block-written variable needs the chunks of its finished blocks: each block covers whole
    chunks, between the edges its markers record (``blockstore.block_edges``).
    """
    if marker is None:
        return None
    done = np.asarray(marker[...], dtype=bool)
    edges = marker.attrs.get("edges")
    if edges is None or len(edges) != array.ndim:  # markers without edges: all or nothing
        return None if done.all() else set()
    required = set()
    for block in zip(*np.nonzero(done)):
        ranges = [range(edges[axis][b] // c, -(-edges[axis][b + 1] // c))
                  for axis, (b, c) in enumerate(zip(block, array.chunks))]
        required.update(product(*ranges))
    return required


def _read_all(path: Path, tasks, report: VerifyReport, progress) -> None:
    def check(task):
        name, array, chunk, required = task
        key = path / array.path / array.metadata.chunk_key_encoding.encode_chunk_key(chunk)
        if not key.is_file():
            return (name, chunk, "missing (would read as fill value)") if required else None
        if key.stat().st_size == 0:
            return name, chunk, "empty file"
        try:
            array.blocks[chunk]
        except Exception as exc:  # any decoding failure is damage to report, whatever raised it
            if "checksum" in str(exc):
                return name, chunk, "checksum mismatch (altered or truncated since it was written)"
            return name, chunk, f"unreadable ({_short(exc)})"
        return None

    last = time.monotonic()
    with ThreadPoolExecutor(max_workers=min(READERS, os.cpu_count() or 1)) as pool:
        for done, found in enumerate(pool.map(check, tasks), start=1):
            if found is not None:
                report.damaged.append(found)
            if progress is not None and time.monotonic() - last >= REPORT_EVERY_S:
                progress(f"verify: {done} of {len(tasks)} chunks read ({100 * done / len(tasks):.0f} %)")
                last = time.monotonic()
    report.chunks = len(tasks)


def _short(exc: BaseException) -> str:
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return text if len(text) < 120 else text[:117] + "..."


def _written(output: str, arrays: dict, markers: dict) -> list[str]:
    """The block-written arrays of a stage's output: the variable itself, or for an output that is a group
    (an OME-Zarr image) every array in it or with a marker under it; the output alone if there are none."""
    inside = sorted({name for name in [*arrays, *markers] if name.startswith(output + "/")})
    return inside if output not in arrays and inside else [output]


def _check_records(attrs: dict, arrays: dict, markers: dict, report: VerifyReport) -> None:
    """Finished stages have every block of their variables marked, and ran on the inputs stored now."""
    from paintscan_dask.pipeline import STAGES

    records = attrs.get("paintscan_stages", {})
    for stage, record in records.items():
        if record.get("status") != "complete":
            report.unfinished.append(f"{stage} ({record.get('status')})")
            continue
        new = sorted(set(STAGES[stage].parameters) - set(record.get("params", {}))) if stage in STAGES else []
        for output in STAGES[stage].outputs if stage in STAGES else ():
            for variable in _written(output, arrays, markers):
                if variable not in arrays and new:
                    report.outdated.append((stage, variable, new))
                elif variable not in arrays:
                    report.problems.append(f"stage {stage} is recorded complete but {variable} is missing")
                elif variable not in markers or not np.all(markers[variable][...]):
                    report.problems.append(f"stage {stage} is recorded complete but blocks of {variable} are "
                                           "not marked written")
        for dep, ident in record.get("inputs", {}).items():
            if records.get(dep, {}).get("identity") != ident:
                report.problems.append(f"stage {stage} ran on another {dep} than the archive holds now (stale)")
    if attrs.get("paintscan_status") == archive_io.STATUS_COMPLETE and report.unfinished:
        report.problems.append("the archive is marked complete but some of its stages are not")
    if attrs.get("paintscan_status") != archive_io.STATUS_COMPLETE and not report.unfinished:
        report.unfinished.append("the run (archive not marked complete)")
