"""LAPACK's dense Cholesky routines (potrf, potrs, trtrs, potri, pocon), called through ctypes.

The routines come from the BLAS library numpy itself has loaded when it exports LAPACK with 64-bit
integers (numpy's wheels: OpenBLAS, ``scipy_dpotrf_64_``), else from scipy's ``cython_lapack``
(32-bit integers). scipy.linalg's wrappers are not used on the dense path: importing any of scipy's
Python modules costs 25–30 MiB and 0.3–0.45 s (scipy 1.17's array-API layer imports numpy.random,
numpy.testing and f2py), which was the whole gap between our peak memory and pycolmap's on small
blocks. numpy's library is in memory anyway, and its routines are the same OpenBLAS code.

Arrays are Fortran-ordered float64 and are factorised or solved in place; ``uplo`` is "U" or "L".
"""

from __future__ import annotations

import ctypes
from functools import cache

import numpy as np

_ROUTINES = ("dpotrf", "dpotrs", "dtrtrs", "dpotri", "dpocon")
# how a 64-bit-integer LAPACK names dpotrf: numpy's OpenBLAS, OpenBLAS built with a 64_ suffix (Debian's
# libopenblas64), FlexiBLAS' 64-bit interface
_ILP64_NAMES = ("scipy_{}_64_", "{}_64_", "{}64_")
_CHAR_LENGTH = ctypes.c_size_t(1)      # gfortran's hidden length of each CHARACTER*1 argument, passed last


@cache
def routines() -> tuple[dict[str, object], type]:
    """The five routines (callables taking pointers) and the integer type they take (c_int64 or c_int32)."""
    return from_numpy_blas() or from_scipy()


def from_numpy_blas() -> tuple[dict[str, object], type] | None:
    """The routines of a loaded BLAS library (numpy's) that exports them with 64-bit integers, if any."""
    from colmap_rig.compiled import blas_libraries

    for controller in blas_libraries().lib_controllers:
        if controller.user_api != "blas":
            continue
        try:
            library = ctypes.CDLL(controller.filepath)
        except OSError:
            continue
        for pattern in _ILP64_NAMES:
            names = [pattern.format(routine) for routine in _ROUTINES]
            if all(hasattr(library, name) for name in names):
                return {routine: getattr(library, name) for routine, name in zip(_ROUTINES, names)}, ctypes.c_int64
    return None


def from_scipy() -> tuple[dict[str, object], type]:
    """The routines of scipy's ``cython_lapack`` (32-bit integers)."""
    from colmap_rig.compiled import blas_function

    prototype = ctypes.CFUNCTYPE(None)
    return {routine: ctypes.cast(blas_function(routine), prototype) for routine in _ROUTINES}, ctypes.c_int32


def _fortran_square(a: np.ndarray) -> int:
    if a.dtype != np.float64 or a.ndim != 2 or a.shape[0] != a.shape[1] or not a.flags.f_contiguous:
        raise ValueError(f"{a.shape=} {a.dtype=} but expected a Fortran-ordered square float64 array")
    return a.shape[0]


def _fortran_columns(b: np.ndarray, n: int) -> int:
    """The number of right-hand sides of the Fortran-ordered b ((n,) or (n, k))."""
    if b.dtype != np.float64 or b.shape[0] != n or b.ndim not in (1, 2) or not b.flags.f_contiguous:
        raise ValueError(f"{b.shape=} {b.dtype=} but expected Fortran-ordered float64 ({n},) or ({n}, k)")
    return 1 if b.ndim == 1 else b.shape[1]


def _call(name: str, *arguments) -> int:
    """Call ``name`` with ``arguments`` (ints become LAPACK integers, strs CHARACTER*1, arrays their
    data); LAPACK's INFO."""
    functions, integer = routines()
    info, chars, c_arguments = integer(0), 0, []
    for a in arguments:
        if isinstance(a, str):
            c_arguments.append(ctypes.c_char_p(a.encode()))
            chars += 1
        elif isinstance(a, int):
            c_arguments.append(ctypes.byref(integer(a)))
        elif isinstance(a, np.ndarray):
            c_arguments.append(ctypes.c_void_p(a.ctypes.data))
        else:                                   # a ctypes value passed by reference (a scalar in or out)
            c_arguments.append(ctypes.byref(a))
    functions[name](*c_arguments, ctypes.byref(info), *([_CHAR_LENGTH] * chars))
    return int(info.value)


def potrf(a: np.ndarray, uplo: str = "U") -> int:
    """Cholesky factor of the symmetric a (n × n) in place: a = UᵀU ("U", a's upper triangle read and
    overwritten) or LLᵀ. INFO: 0, or k > 0 when the leading k × k minor is not positive definite."""
    n = _fortran_square(a)
    return _call("dpotrf", uplo, n, a, max(n, 1))


def potrs(factor: np.ndarray, b: np.ndarray, uplo: str = "U") -> None:
    """b ← S⁻¹b in place, S's Cholesky ``factor`` from :func:`potrf`; b (n,) or (n, k)."""
    n = _fortran_square(factor)
    info = _call("dpotrs", uplo, n, _fortran_columns(b, n), factor, max(n, 1), b, max(n, 1))
    if info:
        raise ValueError(f"dpotrs: argument {-info} is invalid")


def trtrs(factor: np.ndarray, b: np.ndarray, uplo: str = "U", trans: str = "N") -> int:
    """b ← T⁻¹b ("N") or T⁻ᵀb ("T") in place for the triangle T of ``factor`` ("U": upper); INFO (k > 0: T's
    k-th diagonal element is zero)."""
    n = _fortran_square(factor)
    info = _call("dtrtrs", uplo, trans, "N", n, _fortran_columns(b, n), factor, max(n, 1), b, max(n, 1))
    if info < 0:
        raise ValueError(f"dtrtrs: argument {-info} is invalid")
    return info


def potri(factor: np.ndarray, uplo: str = "U") -> int:
    """S⁻¹'s ``uplo`` triangle in place of S's Cholesky ``factor`` (the other triangle is left as it
    was); INFO (k > 0: the factor's k-th diagonal element is zero)."""
    n = _fortran_square(factor)
    return _call("dpotri", uplo, n, factor, max(n, 1))


def pocon(factor: np.ndarray, norm1: float, uplo: str = "U") -> float:
    """LAPACK's estimate of the reciprocal 1-norm condition number of S from its Cholesky ``factor`` and
    ‖S‖₁ (``norm1``)."""
    n = _fortran_square(factor)
    _, integer = routines()
    rcond = ctypes.c_double(0.0)
    work, iwork = np.empty(3 * max(n, 1)), np.empty(max(n, 1), dtype=np.dtype(integer))
    info = _call("dpocon", uplo, n, factor, max(n, 1), ctypes.c_double(norm1), rcond, work, iwork)
    if info:
        raise ValueError(f"dpocon: argument {-info} is invalid")
    return float(rcond.value)
