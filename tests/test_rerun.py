"""Parameters are part of a stage's identity: refused early, rerun when changed, errors a person can act on."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap

import pytest

from paintscan_dask.io import archive as archive_io
from paintscan_dask.errors import PaintscanError
from paintscan_dask.pipeline import STAGES, load_workflow, plan

from conftest import RUN_OPTIONS, assert_same_archive


def _copy(full_run, tmp_path):
    target = tmp_path / "a.zarr"
    shutil.copytree(full_run.archive, target)
    return target


def _records(archive) -> dict:
    return archive_io.read_attrs(archive)["paintscan_stages"]


def _files(folder) -> dict:
    """Every file under ``folder`` with its size and modification time."""
    out = {}
    for root, _, names in os.walk(folder):
        for name in names:
            stat = os.stat(os.path.join(root, name))
            out[os.path.relpath(os.path.join(root, name), folder)] = (stat.st_size, stat.st_mtime_ns)
    return out


def _run(full_run, archive, *extra, quiet=True):
    command = full_run.command(archive, *extra)
    if not quiet:
        command.remove("-q")
    return subprocess.run(command, capture_output=True, text=True)


def _one_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    return lines[0]


@pytest.mark.parametrize("setting, message", [
    ("estimate.kernel=cubicc", "stage estimate: parameter kernel='cubicc' is not allowed; give one of 'linear', "
                               "'cubic', 'quintic'"),
    ("estimate.store_aligned=yes please", "stage estimate: parameter store_aligned='yes please' is not allowed; "
                                          "give true or false"),
    ("warp.kernel=cubicc", "stage warp: parameter kernel='cubicc' is not allowed; give one of 'linear', 'cubic', "
                           "'quintic'"),
    ("height.overlap=63", "stage height: parameter overlap=63 is not allowed; give an even whole number from 0 to 4096"),
    ("select.dark=1.5", "stage select: parameter dark=1.5 is not allowed; give a number >= 0 and <= 1"),
    ("reflectance.noise_dof=-1", "stage reflectance: parameter noise_dof=-1 is not allowed; give a number > 0 (inf"),
    ("normals.refine=two", "stage normals: parameter refine='two' is not allowed; give a whole number from 0 to 20"),
    ("register.model=rigidd", "stage register: parameter model='rigidd' is not allowed; give one of 'rigid', "),
    ("ingest.bin=0", "stage ingest: parameter bin=0 is not allowed; give a whole number >= 1"),
])
def test_a_bad_parameter_is_refused_when_the_workflow_loads(setting, message):
    workflow = "archive" if setting.split(".")[0] in load_workflow("archive").stages else "stepwise"
    with pytest.raises(PaintscanError) as refused:
        load_workflow(workflow, overrides=[setting])
    assert str(refused.value).startswith(message) and "\n" not in str(refused.value)


def test_a_bad_parameter_is_refused_in_one_line_before_anything_is_written(full_run, tmp_path):
    archive = _copy(full_run, tmp_path)
    before = _files(archive)
    for target in (archive, tmp_path / "new.zarr"):
        result = _run(full_run, target, "--set", "estimate.kernel=cubicc")
        assert result.returncode == 2
        assert _one_line(result.stderr).startswith("paintscan: error: stage estimate: parameter kernel='cubicc' is "
                                                   "not allowed; give one of 'linear', 'cubic', 'quintic'")
    assert _files(archive) == before
    assert not (tmp_path / "new.zarr").exists()


def test_every_stage_parameter_has_a_check_that_its_default_passes():
    for name, stage in STAGES.items():
        defaults = {**load_workflow("stepwise").stages, **load_workflow("archive").stages}[name]
        assert set(defaults) == set(stage.parameters), name
        for param, spec in stage.parameters.items():
            assert spec.check(defaults[param]) == defaults[param], (name, param)


def test_a_changed_parameter_reruns_that_stage_and_what_reads_it_and_changing_it_back_restores_the_archive(
        full_run, tmp_path):
    archive = _copy(full_run, tmp_path)
    first = _records(archive)
    result = _run(full_run, archive, "--set", "estimate.refine=1", quiet=False)
    assert result.returncode == 0, result.stderr
    assert "estimate: parameters changed: refine 3 -> 1; rerunning it" in result.stderr
    second = _records(archive)
    rerun = {s for s in second
             if second[s]["started"] != first[s]["started"] or second[s]["identity"] != first[s]["identity"]}
    assert rerun == {"estimate", "height", "pyramids"}
    assert all(second[s]["status"] == "complete" for s in second)
    result = _run(full_run, archive, quiet=False)  # the defaults again: the archive of the uninterrupted run
    assert result.returncode == 0, result.stderr
    assert "estimate: parameters changed: refine 1 -> 3; rerunning it" in result.stderr
    assert_same_archive(full_run.archive, archive)


def test_from_reruns_a_stage_and_every_later_one(full_run, tmp_path):
    """From height, the cheapest stage that has a later one: that a rerun estimate writes the archive of the
    uninterrupted run again is checked by the test above."""
    archive = _copy(full_run, tmp_path)
    first = _records(archive)
    result = _run(full_run, archive, "--from", "height", quiet=False)
    assert result.returncode == 0, result.stderr
    assert "height: --from height; rerunning it" in result.stderr
    second = _records(archive)
    assert {s for s in second if second[s]["started"] != first[s]["started"]} == {"height", "pyramids"}
    assert_same_archive(full_run.archive, archive)
    result = _run(full_run, archive, "--from", "teleport")
    assert result.returncode == 2 and "--from teleport: not a stage of workflow archive" in _one_line(result.stderr)


def test_a_stage_failed_on_its_parameters_reruns_on_the_same_archive_with_others(full_run, tmp_path):
    """Tiles of 256 px leave none inside a 263 px scan: registration stops, in one line, exit 2; the
    same archive then completes with the default tiles."""
    archive = _copy(full_run, tmp_path)
    result = _run(full_run, archive, "--from", "register", "--set", "register.tile_px=256")
    assert result.returncode == 2
    assert _one_line(result.stderr).startswith("paintscan: error: stage register: ")
    assert "no textured tile" in result.stderr
    records = _records(archive)
    assert records["register"]["status"] == "failed" and records["ingest"]["status"] == "complete"
    assert archive_io.read_attrs(archive)["paintscan_status"] != archive_io.STATUS_COMPLETE
    log = (archive / "paintscan.log").read_text()
    assert "RegistrationError" in log and "tile_px" in log
    result = _run(full_run, archive)
    assert result.returncode == 0, result.stderr
    assert_same_archive(full_run.archive, archive)


FAULTY_STAGE = textwrap.dedent("""
    # run `paintscan` with a height stage that divides by zero: a bug, as the pipeline sees it
    import dataclasses, functools, sys
    from paintscan_dask import pipeline
    from paintscan_dask.cli import main

    stage = pipeline.STAGES["height"]

    @functools.wraps(stage.function)  # the same parameters
    def broken(*args, **kwargs):
        return 1 / 0

    pipeline.STAGES["height"] = dataclasses.replace(stage, function=broken)
    sys.exit(main(sys.argv[1:]))
""")


@pytest.mark.parametrize("debug", [False, True], ids=["plain", "debug"])
def test_a_bug_in_a_stage_is_one_line_with_the_run_log_exit_3(full_run, tmp_path, debug):
    archive = _copy(full_run, tmp_path)
    args = [*(["--debug"] if debug else []), "run", str(full_run.scanset), "-o", str(archive), *RUN_OPTIONS,
            "--from", "height"]
    result = subprocess.run([sys.executable, "-c", FAULTY_STAGE, *args], capture_output=True, text=True)
    assert result.returncode == 3
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("paintscan: error: stage height failed on a bug in paintscan (ZeroDivisionError")
    assert str(archive / "paintscan.log") in last
    log = (archive / "paintscan.log").read_text()
    assert "Traceback" in log and "ZeroDivisionError" in log and "stage height failed" in log
    assert ('"overlap": 128' in log) and ("software" in log)
    if debug:
        assert "Traceback" in result.stderr
    else:
        assert "Traceback" not in result.stderr
        assert [line for line in result.stderr.splitlines() if "error" in line] == [last]


def test_plan_says_why(full_run, tmp_path):
    records = archive_io.read_attrs(full_run.archive)["paintscan_stages"]
    workflow = load_workflow("archive", overrides=["estimate.chunk=131", "ingest.chunk=131",
                                                   "estimate.albedo_model=shared"])
    steps = {step.stage: step for step in plan(workflow, records)}
    assert [s for s, step in steps.items() if step.action == "skip"] == ["ingest", "register"]
    assert steps["estimate"].reason == "parameters changed: albedo_model 'per_lamp' -> 'shared'"
    assert steps["height"].reason == "input(s) changed: estimate"
    with pytest.raises(Exception, match="reads what stage normals writes"):
        plan(load_workflow(_workflow_file(tmp_path / "h.yaml", "height")), {})


def _workflow_file(path, *stages):
    path.write_text("stages:\n" + "".join(f"  {stage}: {{}}\n" for stage in stages))
    return path
