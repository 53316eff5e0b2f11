"""The run log: a plain-text file in the archive that says what every run did.

Each ``paintscan run`` appends to ``ARCHIVE/paintscan.log``: when it started, the command,
the software versions, every stage's parameters, what was rerun and why, each stage's time,
and the traceback of any failure. The terminal gets one line per failure; the log keeps the
rest, so a bug report needs only this file.
"""

from __future__ import annotations

import logging
import sys
from contextlib import contextmanager
from pathlib import Path

LOG_FILE = "paintscan.log"
TRACE_LOGGER = "paintscan.trace"
"""Records for the file only (tracebacks, versions): this logger does not pass them to the terminal."""


class _QuietFileHandler(logging.FileHandler):
    """A file handler that never prints its own errors (a full disk must not bury the real message)."""

    def handleError(self, record):
        pass


def log_path(archive) -> Path:
    return Path(archive) / LOG_FILE


@contextmanager
def run_log(archive):
    """Append the records of the ``paintscan`` loggers to the archive's log while the block runs.

    Yields the log's path. INFO and above of ``paintscan`` go there (and wherever else they go);
    ``paintscan.trace`` goes there only.
    """
    path = log_path(archive)
    handler = _QuietFileHandler(path, mode="a", encoding="utf-8", delay=True)
    handler.setLevel(logging.DEBUG)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    main, trace = logging.getLogger("paintscan"), logging.getLogger(TRACE_LOGGER)
    saved = main.level, trace.level, trace.propagate
    if main.getEffectiveLevel() > logging.INFO:
        main.setLevel(logging.INFO)
    trace.setLevel(logging.DEBUG)
    trace.propagate = False
    main.addHandler(handler)
    trace.addHandler(handler)
    try:
        trace.info("---- paintscan %s", " ".join(sys.argv))
        yield path
    finally:
        main.removeHandler(handler)
        trace.removeHandler(handler)
        handler.close()
        main.setLevel(saved[0])
        trace.setLevel(saved[1])
        trace.propagate = saved[2]
