"""A run killed by SIGKILL at any moment, then rerun, gives the archive of an uninterrupted run."""

from __future__ import annotations

import random
import signal
import subprocess
import sys
import textwrap

import pytest

from paintscan_dask import archive as archive_io
from paintscan_dask import open_archive
from paintscan_dask.errors import ArchiveError
from paintscan_dask.pipeline import load_workflow, run

from conftest import assert_same_archive, make_scanset

KILL_SEED = 2026
KILLS = 3
KILL_WINDOW = (0.05, 0.85)
"""Kill moments are drawn over this share of the measured duration of an uninterrupted run (not up to its
very end: a run that happens to go faster than the measured one must still be caught)."""


def _assert_refused(archive):
    """An interrupted archive says incomplete and open_archive refuses it (or there is no archive yet)."""
    if (archive / "zarr.json").is_file():
        assert archive_io.read_attrs(archive).get("paintscan_status") != archive_io.STATUS_COMPLETE
    with pytest.raises(ArchiveError, match="has not finished|no such archive|not a paintscan archive"):
        open_archive(archive)


def _progress(archive) -> str:
    """Where a killed run was: the stages finished and the one running."""
    if not (archive / "zarr.json").is_file():
        return "no archive yet"
    stages = archive_io.read_attrs(archive).get("paintscan_stages", {})
    return ", ".join(f"{s} {r.get('status')}" for s, r in stages.items()) or "archive created"


def test_sigkill_at_random_moments_then_rerun_gives_the_uninterrupted_archive(tmp_path, full_run, record_property):
    """`paintscan run` (default workflow) killed at three seeded random moments, each in the run that
    resumes the one killed before, then rerun to the end. The archives
    must agree bit for bit: the pipeline is deterministic (tokenized graphs, pure kernels, the same
    chunks; two uninterrupted runs agree bit for bit), and a resumed stage recomputes whole blocks with
    the same inputs, so any difference is a resumption bug, not rounding.
    """
    draw = random.Random(KILL_SEED)
    archive = tmp_path / "a.zarr"
    command = full_run.command(archive)
    landed = []
    for _ in range(KILLS):
        moment = draw.uniform(*KILL_WINDOW) * full_run.seconds
        victim = subprocess.Popen(command)
        try:
            victim.wait(timeout=moment)
            break  # the resumed run finished before its moment: nothing left to interrupt
        except subprocess.TimeoutExpired:
            victim.send_signal(signal.SIGKILL)
            assert victim.wait() == -signal.SIGKILL
        _assert_refused(archive)
        landed.append((round(moment, 2), _progress(archive)))
    record_property("kill_moments_s", landed)
    record_property("uninterrupted_run_s", round(full_run.seconds, 2))
    assert landed, f"no kill landed within {full_run.seconds:.1f} s"
    subprocess.run(command, check=True)
    assert_same_archive(full_run.archive, archive)
    assert open_archive(archive).attrs["paintscan_status"] == archive_io.STATUS_COMPLETE


KILL_BEFORE_WRITE = textwrap.dedent("""
    # kill this process (SIGKILL) just before the archive's key ending in argv[1] is written for the
    # argv[2]-th time, then run `paintscan` with the remaining arguments
    import os, signal, sys
    import zarr.storage._local as local

    key, nth, args = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
    real, seen = local._put, [0]

    def put(path, value, exclusive=False):
        if str(path).endswith(key):
            seen[0] += 1
            if seen[0] == nth:
                os.kill(os.getpid(), signal.SIGKILL)
        return real(path, value, exclusive)

    local._put = put
    from paintscan_dask.cli import main
    sys.exit(main(args))
""")

INGEST_64 = ["ingest.chunk=64"]


@pytest.fixture(scope="module")
def small_scanset(tmp_path_factory):
    root, _ = make_scanset(tmp_path_factory.mktemp("small") / "scanset", seed=12)
    reference = run(root, tmp_path_factory.mktemp("reference") / "a.zarr",
                    workflow=load_workflow("ingest", overrides=INGEST_64))
    return root, reference


@pytest.mark.parametrize("key, nth", [
    ("a.zarr/zarr.json", 1),  # creating the archive
    ("a.zarr/zarr.json", 2),  # once it exists: creating it took two writes, and one alone was refused forever
    ("a.zarr/x/c/0", 1),      # declaring: a coordinate declared but not yet filled was never filled
    ("a.zarr/direction/c/0", 1),
    ("a.zarr/raw/c/0/0/0/0/1", 1),  # a block of raw written, its completion marker not
    ("paintscan_progress/raw/c/0/0/0/1/0", 1),
])
def test_sigkill_at_each_kind_of_write_then_rerun_gives_the_uninterrupted_archive(tmp_path, small_scanset, key, nth):
    """Deterministic kill points of an ingest (the moments a random kill rarely hits: each lasts a few ms)."""
    root, reference = small_scanset
    archive = tmp_path / "a.zarr"
    args = ["-q", "ingest", str(root), "-o", str(archive), "--set", *INGEST_64]
    victim = subprocess.run([sys.executable, "-c", KILL_BEFORE_WRITE, key, str(nth), *args])
    assert victim.returncode == -signal.SIGKILL, "the kill point was never reached"
    _assert_refused(archive)
    run(root, archive, workflow=load_workflow("ingest", overrides=INGEST_64))
    assert_same_archive(reference, archive)
