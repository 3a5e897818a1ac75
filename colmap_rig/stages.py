"""Progress of the long stages of a command (reading, grouping, statistics, figures, writing) as
log lines: one when a stage starts, one with its duration (shown by -v when it took longer than a
second, by -vv always). The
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
    """Log ``what`` … at its start and ``what``: N s at its end (INFO when it took over a second, else DEBUG)."""
    log.info("%s …", what)
    start = time.perf_counter()
    yield
    elapsed = time.perf_counter() - start
    log.log(logging.INFO if elapsed >= REPORT_AFTER_S else logging.DEBUG, "%s: %.2f s", what, elapsed)
