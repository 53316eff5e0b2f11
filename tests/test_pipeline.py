"""Workflows, parameters and schedulers."""

from __future__ import annotations

import os
import queue
import re
import subprocess
import threading
import time
import urllib.request

import numpy as np
import pytest
import xarray as xr

from paintscan_dask.errors import PaintscanError
from paintscan_dask.pipeline import load_workflow, run, scheduler, stage_parameters

INGEST = load_workflow("ingest")

from conftest import assert_same_archive, make_scanset


def test_default_workflow_lists_stages_with_valid_parameters():
    workflow = load_workflow()
    assert workflow.name == "archive"
    assert list(workflow.stages)[0] == "ingest"
    for stage, params in workflow.stages.items():
        assert set(params) <= set(stage_parameters(stage))


@pytest.mark.parametrize("overrides, message", [
    (["ingest.chunkz=3"], "has no parameter(s) chunkz"),
    (["nosuch.x=1"], "stage 'nosuch' is not in workflow"),
    (["ingest=3"], "write STAGE.PARAM=VALUE"),
])
def test_bad_overrides_are_refused(overrides, message):
    with pytest.raises(PaintscanError, match=message.replace("(", r"\(").replace(")", r"\)")):
        load_workflow("ingest", overrides=overrides)


def test_workflow_file_with_unknown_stage_is_refused(tmp_path):
    path = tmp_path / "mine.yaml"
    path.write_text("stages:\n  ingest: {}\n  teleport: {speed: 3}\n")
    with pytest.raises(PaintscanError, match="unknown stage 'teleport'"):
        load_workflow(path)
    with pytest.raises(PaintscanError, match="no such workflow file"):
        load_workflow("nonexistent")


def test_changed_parameters_of_a_finished_stage_rerun_it(tmp_path):
    """The archive of chunk=64 rerun with chunk=32 equals the archive written with chunk=32 from the start."""
    root, _ = make_scanset(tmp_path / "scanset")
    archive = run(root, tmp_path / "a.zarr", workflow=load_workflow("ingest", overrides=["ingest.chunk=64"]))
    run(root, archive, workflow=load_workflow("ingest", overrides=["ingest.chunk=32"]))
    fresh = run(root, tmp_path / "b.zarr", workflow=load_workflow("ingest", overrides=["ingest.chunk=32"]))
    assert xr.open_zarr(archive).raw.encoding["chunks"][-1] == 32
    assert_same_archive(fresh, archive)


@pytest.mark.parametrize("port", [-1, 65536, 80.5, True])
def test_bad_dashboard_port_is_refused(port):
    with pytest.raises(PaintscanError, match="--dashboard-port"):
        with scheduler("local", dashboard_port=port):
            pass


def test_process_workers_give_the_threaded_result_and_serve_the_dashboard(tmp_path):
    root, _ = make_scanset(tmp_path / "scanset", shape=(300, 260), seed=9)
    threaded = run(root, tmp_path / "threads.zarr", workflow=load_workflow("ingest", overrides=["ingest.chunk=128"]))
    inherited = "MALLOC_TRIM_THRESHOLD_" in os.environ  # a nanny sets it in its own process, too
    with scheduler("local", dashboard_port=0) as client:  # any free port: no clash with another cluster
        assert client is not None and len(client.scheduler_info()["workers"]) >= 1
        assert all(w["nthreads"] == 1 for w in client.scheduler_info()["workers"].values())
        distributed = run(root, tmp_path / "procs.zarr", workflow=load_workflow("ingest", overrides=["ingest.chunk=128"]))
        assert client.dashboard_link.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(client.dashboard_link.replace("/status", "/health"), timeout=10) as answer:
            assert answer.status == 200
        if not inherited:  # glibc's own, adaptive thresholds in the workers
            assert set(client.run(os.environ.get, "MALLOC_TRIM_THRESHOLD_").values()) == {None}
    a, b = xr.open_zarr(threaded), xr.open_zarr(distributed)
    for name in ("raw", "white_raw"):
        np.testing.assert_array_equal(a[name].values, b[name].values)


def test_paintscan_run_on_a_local_cluster_serves_its_dashboard_during_the_run(tmp_path, full_run):
    """`paintscan run --cluster local` (process workers) of the default workflow: the printed dashboard
    answers over loopback while the run goes on, and the archive equals the threaded run's bit for bit
    (the same graph and kernels; only where the tasks run differs)."""
    archive = tmp_path / "cluster.zarr"
    command = full_run.command(archive, "--cluster", "local", "--dashboard-port", "0")
    command.remove("-q")  # the dashboard's address is logged at INFO
    process = subprocess.Popen(command, stderr=subprocess.PIPE, text=True)
    lines = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in process.stderr], daemon=True).start()
    log, url, answers = [], None, []
    while process.poll() is None:
        while not lines.empty():
            log.append(lines.get())
            found = re.search(r"dashboard: (http://127\.0\.0\.1:[1-9]\d*/status)", log[-1])
            url = url or (found and found.group(1))
        if url:
            # each path until it has answered while the run goes on (the status page takes seconds to render
            # on a loaded machine: four answers of /health alone used to end the polling)
            for path in {"/health", "/status"} - {reply[0] for reply in answers}:
                try:
                    with urllib.request.urlopen(url.replace("/status", path), timeout=5) as answer:
                        reply = (path, answer.status, answer.read()[:10])
                except OSError:
                    continue  # the dashboard closes at the very end of the run
                if process.poll() is None:  # the run was still going when the answer came
                    answers.append(reply)
        time.sleep(0.25)
    time.sleep(0.5)
    while not lines.empty():
        log.append(lines.get())
    assert process.returncode == 0, "".join(log)
    assert url, "no dashboard address printed:\n" + "".join(log)
    assert ("/health", 200, b"ok") in answers, answers
    assert any(path == "/status" and status == 200 for path, status, _ in answers), answers
    assert_same_archive(full_run.archive, archive)
