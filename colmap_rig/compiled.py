"""numba for the compiled loops (``problem.chain``, ``problem.projection``, ``solve.kernels``,
``stats.network``): where their machine code is cached, and the worker threads.

:func:`jit` is ``numba.njit`` with the on-disk cache in a per-user folder (:func:`cache_folder`),
never beside the installed sources: a cache written into ``site-packages/colmap_rig`` outlived the
package when it was reinstalled (``pip install .`` then ``pip install -e .`` left a
``colmap_rig/`` of ``__pycache__`` folders that shadowed the editable install), and a read-only
install has nowhere to write. Without a writable folder the loops compile in every process.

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
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numba

_POLICY = "OMP_WAIT_POLICY"
PARALLEL_MIN_WORK = 20_000
CACHE_ENV = "COLMAP_RIG_CACHE_DIR"


def cache_folder() -> Path | None:
    """The folder of the compiled loops' cache, created; None when it cannot be written.

    ``$COLMAP_RIG_CACHE_DIR``, else numba's own ``$NUMBA_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/colmap-rig/numba`` (``~/.cache/colmap-rig/numba`` without XDG_CACHE_HOME).
    numba keeps one subfolder per source folder in it and recompiles when a source file changes.
    """
    folder = os.environ.get(CACHE_ENV) or os.environ.get("NUMBA_CACHE_DIR")
    if not folder:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        folder = os.path.join(base, "colmap-rig", "numba")
    path = Path(folder)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError:
        return None
    return path


_CACHE_FOLDER = cache_folder()


def jit(**options) -> Callable:
    """``numba.njit(**options)`` cached in :func:`cache_folder` (not cached when there is none)."""
    def decorate(function: Callable) -> Callable:
        if _CACHE_FOLDER is None:
            return numba.njit(**options)(function)
        previous = numba.config.CACHE_DIR
        numba.config.CACHE_DIR = str(_CACHE_FOLDER)     # numba fixes a function's cache path here, once
        try:
            return numba.njit(cache=True, **options)(function)
        finally:
            numba.config.CACHE_DIR = previous

    return decorate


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
