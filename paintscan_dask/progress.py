"""Progress of a stage's dask computations as log lines, for runs whose output goes to a file.

A terminal gets dask's progress bar; a batch job's log gets, at most every ``interval`` seconds, one line
per running computation: ``estimate: 41 % (105 of 256 tasks), about 2 min 10 s left``. The time left is the
elapsed time scaled by what remains, ``t (1 - p) / p``, so it assumes an even pace. Local schedulers only
(threads, processes, synchronous): a dask.distributed cluster shows its progress on its dashboard.
"""

from __future__ import annotations

import logging
import time

from dask.callbacks import Callback

LOG_INTERVAL_S = 10.0


def duration(seconds: float) -> str:
    """``"about 2 min 10 s"``-style text of a duration, rounded to what a reader needs."""
    seconds = max(0, int(round(seconds)))
    if seconds < 60:
        return f"{seconds} s"
    minutes, seconds = divmod(seconds, 60)
    if minutes < 60:
        return f"{minutes} min {seconds:02d} s"
    hours, minutes = divmod(minutes, 60)
    return f"{hours} h {minutes:02d} min"


class LogProgress(Callback):
    """A dask callback that logs the share of finished tasks of one computation, with the time left."""

    def __init__(self, label: str, logger: logging.Logger, interval: float = LOG_INTERVAL_S):
        super().__init__()
        self.label, self.logger, self.interval = label, logger, interval

    def _start_state(self, dsk, state):
        self._total = len(state["ready"]) + len(state["waiting"])  # the tasks this computation will run
        self._done = 0
        self._start = self._last = time.monotonic()

    def _posttask(self, key, result, dsk, state, worker_id):
        self._done += 1
        now = time.monotonic()
        if now - self._last < self.interval or self._done >= self._total:
            return
        self._last = now
        share = self._done / self._total
        left = (now - self._start) * (1 - share) / share
        self.logger.info("%s: %d %% (%d of %d tasks), about %s left", self.label, int(100 * share), self._done,
                         self._total, duration(left))
