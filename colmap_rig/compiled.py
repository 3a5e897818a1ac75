"""numba's worker threads for the compiled loops (``problem.chain``, ``solve.kernels``).

A loop of fewer than ``PARALLEL_MIN_WORK`` inner iterations runs on one thread (:func:`threads_for`):
waking the sleeping workers costs more than it saves (the S benchmark's Gram blocks, 20 targets:
0.3 ms per call on 2 threads, 0.06 ms on one).

Imported by both before their first loop runs, this module launches numba's thread pool with OpenMP's
passive wait policy (workers sleep when a loop ends) unless the environment sets a policy. The
default, active spinning between loops, kept the second core busy while the main thread ran the
numpy code between them: the S benchmark (10k observations) took 123 ms on 2 threads against
98 ms on 1; passive, 98 ms on 2 threads (M: 374 ms against 412 ms spinning). The setting is
read by numba's own libgomp when it loads and is removed from the environment afterwards, so
other OpenMP runtimes (pycolmap's) are not affected.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

import numba

_POLICY = "OMP_WAIT_POLICY"
PARALLEL_MIN_WORK = 20_000


@contextmanager
def threads_for(work: int) -> Iterator[int]:
    """The number of threads for a loop of ``work`` inner iterations, set for the loops run inside."""
    threads = numba.get_num_threads()
    if work >= PARALLEL_MIN_WORK or threads == 1:
        yield threads
        return
    numba.set_num_threads(1)
    try:
        yield 1
    finally:
        numba.set_num_threads(threads)


def _launch_threads() -> None:
    if _POLICY in os.environ:
        numba.get_num_threads()
        return
    os.environ[_POLICY] = "PASSIVE"
    try:
        numba.get_num_threads()            # loads the threading layer (and its libgomp) now
    finally:
        del os.environ[_POLICY]


_launch_threads()
