"""Progress lines for batch logs (``paintscan_dask.progress``)."""

import logging
import time

import dask
import pytest

from paintscan_dask.progress import LogProgress, duration


def test_duration_reads_as_a_person_would_say_it():
    assert [duration(s) for s in (4.4, 130, 3725)] == ["4 s", "2 min 10 s", "1 h 02 min"]


def test_a_slow_computation_logs_its_share_done_and_the_time_left(caplog):
    tasks = [dask.delayed(time.sleep)(0.1, dask_key_name=f"sleep-{i}") for i in range(20)]
    with caplog.at_level(logging.INFO, logger="paintscan.test"):
        with LogProgress("estimate", logging.getLogger("paintscan.test"), interval=0.4):
            dask.compute(*tasks, scheduler="threads", num_workers=1)
    lines = [r.getMessage() for r in caplog.records]
    assert 3 <= len(lines) <= 5  # 2 s of work, a line every 0.4 s, none at the end
    shares = [int(line.split(": ")[1].split(" %")[0]) for line in lines]
    assert shares == sorted(shares) and 0 < shares[0] < shares[-1] < 100
    assert all(line.startswith("estimate: ") and "of 20 tasks" in line and "left" in line for line in lines)
    first_left = float(lines[0].split("about ")[1].split(" s left")[0])
    # whole seconds: 0.5 s of rounding, and the sleeps' own jitter on a loaded machine
    assert first_left == pytest.approx(0.1 * 20 * (1 - shares[0] / 100), abs=0.8)


def test_a_quick_computation_logs_nothing(caplog):
    with caplog.at_level(logging.INFO, logger="paintscan.test"):
        with LogProgress("height", logging.getLogger("paintscan.test"), interval=10):
            dask.compute(dask.delayed(sum)([1, 2]))
    assert caplog.records == []
