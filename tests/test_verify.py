"""`paintscan verify`: every chunk present, decodable and unchanged, and the stage records consistent."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from paintscan_dask.io import archive as archive_io
from paintscan_dask.io.verify import verify_archive

from conftest import paintscan_command


@pytest.fixture
def copy(full_run, tmp_path):
    target = tmp_path / "a.zarr"
    shutil.copytree(full_run.archive, target)
    return target


def _verify(archive):
    return subprocess.run(paintscan_command("-q", "verify", archive), capture_output=True, text=True)


def test_a_clean_archive_passes_with_every_chunk_checksummed(copy):
    result = _verify(copy)
    assert result.returncode == 0, result.stdout + result.stderr
    report = verify_archive(copy)
    assert report.ok and report.checksummed == report.variables > 20
    assert report.chunks > 200  # the 131 px chunks of a 263 x 300 px painting: many, 1 px ones among them
    assert result.stdout.strip().endswith(f"intact and complete; {report.chunks} chunks read, checksums verified "
                                          f"on {report.variables} of the {report.variables} arrays")


def _chunk_file(archive, variable, index):
    return archive / variable / "c" / "/".join(map(str, index))


@pytest.mark.parametrize("variable, index", [("normal", (0, 2, 1)), ("raw", (7, 1, 0, 1, 2)), ("valid", (0, 0, 1, 2))])
def test_deleted_truncated_and_flipped_chunks_are_named(copy, variable, index):
    path = _chunk_file(copy, variable, index)
    assert path.is_file()
    path.unlink()
    truncated = _chunk_file(copy, "height", (1, 1))
    truncated.write_bytes(truncated.read_bytes()[:-7])
    flipped = _chunk_file(copy, "reflectance", (0, 0, 2))
    data = bytearray(flipped.read_bytes())
    data[len(data) // 2] ^= 0x04
    flipped.write_bytes(bytes(data))
    result = _verify(copy)
    assert result.returncode == 1
    lines = result.stdout.strip().splitlines()
    assert f"{copy}: {variable} chunk {index}: missing (would read as fill value)" in lines
    assert f"{copy}: height chunk (1, 1): checksum mismatch (altered or truncated since it was written)" in lines
    assert f"{copy}: reflectance chunk (0, 0, 2): checksum mismatch (altered or truncated since it was written)" \
        in lines
    assert lines[-1].startswith(f"{copy}: DAMAGED: 3 variable(s), 3 chunk(s)")


def test_stage_records_must_agree_with_the_data(copy):
    records = archive_io.read_attrs(copy)["paintscan_stages"]
    records["register"]["identity"] = "0" * 16  # as if register had been rerun after estimate and height
    records["estimate"]["identity"] = "1" * 16
    archive_io.update_attrs(copy, paintscan_stages=records)
    report = verify_archive(copy)
    assert not report.ok and not report.damaged
    assert "stage estimate ran on another register than the archive holds now (stale)" in report.problems
    assert "stage height ran on another estimate than the archive holds now (stale)" in report.problems


def test_an_unfinished_archive_is_not_ok_and_says_which_stage(copy):
    records = archive_io.read_attrs(copy)["paintscan_stages"]
    records["height"]["status"] = "running"
    archive_io.update_attrs(copy, paintscan_stages=records, paintscan_status=archive_io.STATUS_INCOMPLETE)
    result = _verify(copy)
    assert result.returncode == 1
    assert "unfinished stage(s): height (running)" in result.stdout


def test_not_an_archive_is_a_usage_error(tmp_path):
    result = _verify(tmp_path / "nothing.zarr")
    assert result.returncode == 2 and "no such archive" in result.stderr


def test_an_archive_of_an_earlier_version_is_intact_and_says_what_run_adds(copy):
    records = archive_io.read_attrs(copy)["paintscan_stages"]
    del records["estimate"]["params"]["adapt"]  # as the estimate stage of the version before the parameter
    archive_io.update_attrs(copy, paintscan_stages=records)
    archive_io.forget(copy, ["reflectance_sd"])
    result = _verify(copy)
    assert result.returncode == 0, result.stdout
    assert ("stage estimate ran in an earlier version of paintscan (before its parameter(s) adapt) and has no "
            "reflectance_sd; `paintscan run` reruns it to add it") in result.stdout
    records["estimate"]["params"]["adapt"] = True  # the same gap in a stage of this version is damage
    archive_io.update_attrs(copy, paintscan_stages=records)
    report = verify_archive(copy)
    assert not report.ok and "stage estimate is recorded complete but reflectance_sd is missing" in report.problems
