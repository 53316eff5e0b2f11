"""A run killed by SIGKILL at any moment, in any stage, then rerun, gives the archive of an uninterrupted run;
so does a run stopped by a full disk once there is space again."""

from __future__ import annotations

import os
import random
import shutil
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from paintscan_dask.io import archive as archive_io
from paintscan_dask import open_archive
from paintscan_dask.errors import ArchiveError
from paintscan_dask.pipeline import load_workflow, run

from conftest import assert_same_archive, make_scanset, paintscan_command

KILL_SEED = 2026
KILL_WINDOW = (0.05, 0.85)
"""Kill moments are drawn over this share of the stage's duration in the uninterrupted run (not up to its
very end: a run that happens to go faster than the measured one must still be caught)."""


def _assert_refused(archive):
    """An interrupted archive says incomplete and open_archive refuses it (or there is no archive yet)."""
    if (archive / "zarr.json").is_file():
        assert archive_io.read_attrs(archive).get("paintscan_status") != archive_io.STATUS_COMPLETE
    with pytest.raises(ArchiveError, match="has not finished|no such archive|not a paintscan archive"):
        open_archive(archive)


def _status(archive, stage):
    try:
        return archive_io.read_attrs(archive)["paintscan_stages"].get(stage, {}).get("status")
    except (OSError, ValueError, KeyError):  # zarr.json replaced at this very moment: look again
        return None


def test_sigkill_during_every_stage_then_rerun_gives_the_uninterrupted_archive(tmp_path, full_run, record_property):
    """`paintscan run` (default workflow) killed by SIGKILL once in every stage, each kill in the run that
    resumes the one killed before, at a seeded random moment of the stage (a share of its duration in the
    uninterrupted run), then rerun to the end: the archive of the uninterrupted run, bit for bit. The
    pipeline is deterministic (tokenized graphs, pure kernels, the same chunks), and a resumed stage
    recomputes whole blocks with the same inputs, so any difference is a resumption bug."""
    durations = {s: r["seconds"] for s, r in archive_io.read_attrs(full_run.archive)["paintscan_stages"].items()}
    draw = random.Random(KILL_SEED)
    archive = tmp_path / "a.zarr"
    landed = {}
    before = tmp_path / "before.zarr"
    for stage in load_workflow().stages:
        fraction = draw.uniform(*KILL_WINDOW)
        for _ in range(4):  # a run slower or faster than the measured one: kill earlier until it lands in STAGE
            if archive.exists():
                shutil.copytree(archive, before)
            victim = subprocess.Popen(full_run.command(archive))
            deadline = time.monotonic() + 120
            while _status(archive, stage) != "running" and victim.poll() is None and time.monotonic() < deadline:
                time.sleep(0.01)
            assert victim.poll() is None, f"the run ended before {stage} started"
            time.sleep(fraction * durations[stage])
            victim.send_signal(signal.SIGKILL)
            victim.wait()
            if _status(archive, stage) != "complete":
                assert victim.returncode == -signal.SIGKILL
                _assert_refused(archive)
                landed[stage] = round(fraction * durations[stage], 2)
                shutil.rmtree(before, ignore_errors=True)
                break
            # too late: the stage (or the whole run) finished first; try again from the same state, earlier
            shutil.rmtree(archive)
            if before.exists():
                before.rename(archive)
            fraction /= 3
        else:
            pytest.fail(f"no kill landed in {stage} ({durations[stage]:.1f} s)")
    record_property("kill_moments_s", landed)
    subprocess.run(full_run.command(archive), check=True)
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
    ("a.zarr/x/zarr.json", 2),  # a coordinate created, its attributes (a second write) not yet written
    ("a.zarr/spectro_x/zarr.json", 2),  # the same for a small table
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


FULL_DISK = textwrap.dedent("""
    set -u
    mount -t tmpfs -o size=1m tmpfs "$DISK" || exit 90
    "$@" -o "$DISK/a.zarr"; echo "first=$?"
    mount -o remount,size=64m "$DISK" || exit 91
    "$@" -o "$DISK/a.zarr"; echo "second=$?"
    cp -r "$DISK/a.zarr" "$OUT"
""")


def test_a_full_disk_stops_a_stage_in_one_line_and_the_rerun_completes_once_there_is_space(tmp_path, small_scanset):
    """In a private mount namespace, the archive lies on a 1 MB tmpfs: the ingest of 1.2 MB of scans fills it.
    Then the tmpfs grows to 64 MB (space freed) and the same command completes the archive."""
    root, reference = small_scanset
    disk = tmp_path / "disk"
    disk.mkdir()
    command = paintscan_command("-q", "ingest", root, "--set", *INGEST_64)
    result = subprocess.run(["unshare", "--mount", "--map-root-user", "sh", "-c", FULL_DISK, "sh", *command],
                            capture_output=True, text=True, env={**os.environ, "DISK": str(disk),
                                                                 "OUT": str(tmp_path / "out.zarr")})
    assert result.returncode == 0, result.stdout + result.stderr
    assert "first=2" in result.stdout and "second=0" in result.stdout, result.stdout + result.stderr
    errors = [line for line in result.stderr.splitlines() if line.startswith("paintscan:")]
    assert len(errors) == 1 and errors[0].startswith("paintscan: error: stage ingest: no space left on the disk of ")
    assert "free some space and run the same command again" in errors[0]
    assert_same_archive(reference, tmp_path / "out.zarr")
