"""numba's worker threads for the compiled loops (``problem.chain``, ``solve.kernels``).

Imported by both before their first loop runs: it launches numba's thread pool with OpenMP's
passive wait policy (workers sleep when a loop ends) unless the environment sets a policy. The
default, active spinning between loops, kept the second core busy while the main thread ran the
numpy code between them: the S benchmark (10k observations) took 123 ms on 2 threads against
98 ms on 1; passive, 98 ms on 2 threads (M: 374 ms against 412 ms spinning). The setting is
read by numba's own libgomp when it loads and is removed from the environment afterwards, so
other OpenMP runtimes (pycolmap's) are not affected.
"""

from __future__ import annotations

import os

import numba

_POLICY = "OMP_WAIT_POLICY"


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
