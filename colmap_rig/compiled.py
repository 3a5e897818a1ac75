"""The compiled loops (``_kernels.c``: C and OpenMP, called through ctypes) and their threads.

``pip install`` builds ``_kernels.c`` into the package (``setup.py``), so nothing compiles when a
command runs. numba, which these loops were written in before, compiled them at the first run
after every install: 18 s of a 34 s first ``colmap-rig demo``, 18 s of a 27 s first ``refine``.
In a source checkout without a built library (tests and scripts run with ``PYTHONPATH``) the
loops are compiled once with the C compiler into the per-user cache folder
(:func:`cache_folder`), never beside the sources, keyed by the source's checksum.

A loop of fewer than ``PARALLEL_MIN_WORK`` inner iterations runs on one thread
(:func:`threads_for`): waking the sleeping workers costs more than it saves (the S benchmark's
Gram blocks, 20 targets: 0.3 ms per call on 2 threads, 0.06 ms on one). The OpenMP runtime is
loaded with the passive wait policy (workers sleep when a loop ends) unless the environment sets
a policy: active spinning kept the second core busy while the main thread ran the numpy code
between loops (S benchmark: 123 ms on 2 threads against 98 ms on 1; passive, 98 ms). The setting
is removed from the environment once the runtime has read it, so other OpenMP runtimes
(pycolmap's) are not affected.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import subprocess
import sys
import sysconfig
import tempfile
import zlib
from pathlib import Path

import numpy as np

_POLICY = "OMP_WAIT_POLICY"
PARALLEL_MIN_WORK = 20_000
CACHE_ENV = "COLMAP_RIG_CACHE_DIR"
THREADS_ENV = "COLMAP_RIG_NUM_THREADS"
SOURCE = Path(__file__).with_name("_kernels.c")
# flags of setup.py's build and of the source-checkout build; -O3 without -ffast-math (the loops
# keep IEEE evaluation order, so the results do not depend on the build)
CFLAGS = ("-O3", "-fopenmp", "-fPIC", "-std=c99")
LIBS = ("-lm",)                  # erfc, exp, log: linked, not left to the process that loads the library

# argument kinds of each loop: p pointer (an ndarray or a pointer array), q int64, i int
_SIGNATURES = {
    "points_in_cam": "ppppppppqpi",
    "chain_jacobians": "pppppppqppppi",
    "pinhole_family": "ppppqppppii",
    "count_targets": "pppppqpp",
    "fill_targets": "pppppqppp",
    "coupling_blocks": "pppppqppppqpppppi",
    "point_blocks": "pppqpppqppqppppi",
    "column_gradient": "ppqqpppppp",
    "w_product": "ppppqppipp",
    "place_blocks": "ppppppqppipqpppi",
    "gram_blocks": "pqpqppqppi",
    "min_cosine": "pppqpi",
    "coupling_inverse": "ppqpppppqppppi",
    "observation_redundancy": "ppppq" + "ppppp" + "qq" + "ppppppp" + "i",
    "trace_scene": "pppqqpqqpippppqppppi",
    "shade_pixels": "pppq" + "p" * 19 + "i",
    "minimum_degree": "pppqpp",
    "supernodal_cholesky": "qppppppppqppppppppp",
    "supernodal_solve": "qppppppqiippp",
    "supernodal_selected_inverse": "q" + "p" * 14,
    "log_normal_sf": "pqpi",
}
_RESTYPES = {"count_targets": ctypes.c_int64, "minimum_degree": ctypes.c_int, "supernodal_cholesky": ctypes.c_int64,
             "supernodal_selected_inverse": ctypes.c_int64}
_CTYPES = {"p": ctypes.c_void_p, "q": ctypes.c_int64, "i": ctypes.c_int}


def cache_folder() -> Path | None:
    """The per-user folder of compiled code, created; None when it cannot be written.

    ``$COLMAP_RIG_CACHE_DIR``, else ``$XDG_CACHE_HOME/colmap-rig`` (``~/.cache/colmap-rig``
    without XDG_CACHE_HOME).
    """
    folder = os.environ.get(CACHE_ENV)
    if not folder:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        folder = os.path.join(base, "colmap-rig")
    path = Path(folder)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError:
        return None
    return path


def _installed_library() -> Path | None:
    """The library ``pip install`` built into the package folder (an editable install builds it in
    place), if it is not older than its source. Only this folder: another checkout's library, which
    an editable install's import hook would also find, is not this source's."""
    built = SOURCE.with_name(f"_kernels{sysconfig.get_config_var('EXT_SUFFIX')}")
    if not built.exists():
        return None
    if SOURCE.exists() and built.stat().st_mtime < SOURCE.stat().st_mtime:
        return None
    return built


def _compile_library() -> Path:
    """Compile ``_kernels.c`` into the cache folder (once per source and flags); the library's path."""
    data = SOURCE.read_bytes() + " ".join(CFLAGS + LIBS).encode()
    # a checksum, not a cryptographic hash: zlib is in memory anyway, hashlib loads OpenSSL (3.7 MiB)
    key = f"{zlib.crc32(data):08x}{zlib.adler32(data):08x}"
    folder = cache_folder() or Path(tempfile.gettempdir())
    library = folder / f"kernels-{key}{sysconfig.get_config_var('SHLIB_SUFFIX') or '.so'}"
    if library.exists():
        return library
    compiler = os.environ.get("CC") or (sysconfig.get_config_var("CC") or "cc").split()[0]
    partial = Path(tempfile.mkstemp(dir=folder, suffix=".so")[1])
    try:
        subprocess.run([compiler, *CFLAGS, "-shared", str(SOURCE), "-o", str(partial), *LIBS], check=True,
                       capture_output=True, text=True)
        os.replace(partial, library)
    except (OSError, subprocess.CalledProcessError) as exc:
        partial.unlink(missing_ok=True)
        detail = getattr(exc, "stderr", "") or str(exc)
        raise ImportError(f"colmap-rig's compiled loops are not built and {compiler} could not build them "
                          f"({detail.strip()[:300]}): reinstall with 'pip install .', which builds them") from exc
    return library


def _load() -> ctypes.CDLL:
    path = _installed_library() or _compile_library()
    set_policy = _POLICY not in os.environ
    if set_policy:
        os.environ[_POLICY] = "PASSIVE"        # read by the OpenMP runtime when it loads, now
    try:
        library = ctypes.CDLL(str(path))
    finally:
        if set_policy:
            del os.environ[_POLICY]
    for name, kinds in _SIGNATURES.items():
        function = getattr(library, name)
        function.argtypes = [_CTYPES[k] for k in kinds]
        function.restype = _RESTYPES.get(name)
    return library


def _num_threads() -> int:
    configured = os.environ.get(THREADS_ENV)
    if configured:
        return max(1, int(configured))
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


LIBRARY = _load()
NUM_THREADS = _num_threads()
_BLAS_CONTROLLER = None
_BLAS_CONTEXTS: list[tuple[int | None, list]] = []    # the active blas_threads contexts: (limit, their limiters)


@contextlib.contextmanager
def blas_threads(limit: int | None):
    """A context in which BLAS runs on ``limit`` threads (threadpoolctl; None: as it is). The loaded
    BLAS libraries are found once (2.5 ms each time through ``threadpool_limits``) and again after
    :func:`blas_function` has loaded scipy's, which it limits in the active contexts too: the dense path
    uses numpy's library only (:mod:`colmap_rig.solve.lapack`), the sparse one loads scipy's mid-solve."""
    limiters = [blas_libraries().limit(limits=limit, user_api="blas")]
    _BLAS_CONTEXTS.append((limit, limiters))
    try:
        yield
    finally:
        _BLAS_CONTEXTS.pop()
        for limiter in reversed(limiters):
            limiter.restore_original_limits()


def blas_libraries():
    """The threadpoolctl controller of the BLAS libraries loaded (found once, again after scipy's loads)."""
    global _BLAS_CONTROLLER
    if _BLAS_CONTROLLER is None:
        from threadpoolctl import ThreadpoolController
        _BLAS_CONTROLLER = ThreadpoolController()
    return _BLAS_CONTROLLER


def _limit_new_blas() -> None:
    """After a BLAS library was loaded: find the libraries again and limit the new ones as each active
    :func:`blas_threads` context limits the others, outermost first (each restores them at its end)."""
    global _BLAS_CONTROLLER
    known = {lib.filepath for lib in _BLAS_CONTROLLER.lib_controllers} if _BLAS_CONTROLLER else set()
    _BLAS_CONTROLLER = None
    new = [lib.filepath for lib in blas_libraries().lib_controllers if lib.filepath not in known]
    if new and _BLAS_CONTEXTS:
        selected = blas_libraries().select(filepath=new)
        for limit, limiters in _BLAS_CONTEXTS:
            limiters.append(selected.limit(limits=limit, user_api="blas"))


def threads_for(work: int) -> int:
    """The number of threads for a loop of ``work`` inner iterations (all cores, or one for small loops)."""
    return NUM_THREADS if work >= PARALLEL_MIN_WORK else 1


def pointer(array: np.ndarray, dtype=np.float64) -> int:
    """The address of ``array``'s data, which must be C-contiguous of ``dtype`` (the loops do not copy)."""
    if array.dtype != dtype or not array.flags.c_contiguous:
        raise ValueError(f"{array.dtype=}, contiguous={array.flags.c_contiguous} but expected C-contiguous {dtype}")
    return array.ctypes.data


def pointers(arrays: tuple[np.ndarray, ...]) -> ctypes.Array:
    """A C array of the data addresses of C-contiguous float64 ``arrays`` (keep ``arrays`` alive)."""
    return (ctypes.c_void_p * max(len(arrays), 1))(*(pointer(a) for a in arrays))


def blas_function(name: str) -> int:
    """The address of scipy's BLAS or LAPACK routine ``name`` (``scipy.linalg.cython_blas`` /
    ``cython_lapack``: Fortran calling convention, 32-bit integers), for the loops that call it."""
    loaded = "scipy.linalg.cython_lapack" in sys.modules
    import scipy.linalg.cython_blas as blas
    import scipy.linalg.cython_lapack as lapack

    if not loaded:
        _limit_new_blas()
    module = blas if name in blas.__pyx_capi__ else lapack
    capsule = module.__pyx_capi__[name]
    get_name = ctypes.pythonapi.PyCapsule_GetName
    get_name.restype, get_name.argtypes = ctypes.c_char_p, [ctypes.py_object]
    get_pointer = ctypes.pythonapi.PyCapsule_GetPointer
    get_pointer.restype, get_pointer.argtypes = ctypes.c_void_p, [ctypes.py_object, ctypes.c_char_p]
    return get_pointer(capsule, get_name(capsule))
