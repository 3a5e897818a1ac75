"""Progress of the long stages of a command (reading, grouping, statistics, figures, writing) as
log lines: one when a stage starts, one with its duration when it took longer than a second. The
LM iterations have their own bar (``cli``)."""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from contextlib import contextmanager

log = logging.getLogger(__name__)

REPORT_AFTER_S = 1.0


@contextmanager
def stage(what: str) -> Iterator[None]:
    """Log ``what`` … at its start and ``what``: N s at its end (INFO) when it took over a second."""
    log.info("%s …", what)
    start = time.perf_counter()
    yield
    elapsed = time.perf_counter() - start
    if elapsed >= REPORT_AFTER_S:
        log.info("%s: %.1f s", what, elapsed)
