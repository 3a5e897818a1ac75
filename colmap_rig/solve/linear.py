"""Factorisation of the reduced camera system: dense Cholesky, or sparse LU in symmetric mode.

scipy has no sparse Cholesky; SuperLU with no row pivoting (``diag_pivot_thresh=0``) and
SymmetricMode factors S as L·U with U's diagonal the LDLᵀ pivots, so S is positive definite exactly
when all of them are positive and the row and column permutations agree. The column ordering is
COLAMD: on the reduced system of a 1 000-exposure aerial rig block (6 017 unknowns, 3.1 M
non-zeros) it factorised in 0.62 s with 5.5 M non-zeros in L+U, against 1.95 s and 6.1 M with
MMD on AᵀA+A (and 24 s, 36 M with MMD on AᵀA); a 1 500-frame street rig's (9 018 unknowns):
0.56 s against 1.01 s.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg as spla

log = logging.getLogger(__name__)


class LinearSolver(enum.StrEnum):
    DENSE = "dense"
    SPARSE = "sparse"


@dataclass(frozen=True)
class Factorization:
    """A positive-definite reduced system S (n × n) factorised; ``solve(b (n,)) -> (n,)``."""

    kind: LinearSolver
    size: int
    factor: object

    def solve(self, b: np.ndarray) -> np.ndarray:
        b = np.asarray(b, dtype=np.float64)
        if b.shape[0] != self.size:
            raise ValueError(f"{b.shape=} but expected ({self.size},...)")
        if self.size == 0:
            return b.copy()
        if self.kind is LinearSolver.DENSE:
            return scipy.linalg.cho_solve(self.factor, b, check_finite=False)
        return self.factor.solve(b)

    def inverse_form(self, A: np.ndarray) -> np.ndarray:
        """Aᵀ S⁻¹ A (m × m) for A (n × m): dense, one triangular solve, (U⁻ᵀA)ᵀ(U⁻ᵀA) with S = UᵀU."""
        A = np.asarray(A, dtype=np.float64)
        if A.ndim != 2 or A.shape[0] != self.size:
            raise ValueError(f"{A.shape=} but expected ({self.size}, m)")
        if self.kind is LinearSolver.DENSE and self.size:
            U, lower = self.factor
            Z = scipy.linalg.solve_triangular(U, A, trans="N" if lower else "T", lower=lower, check_finite=False)
            return Z.T @ Z
        out = A.T @ self.solve(A)
        return 0.5 * (out + out.T)


def choose_solver(num_columns: int, dense_max_unknowns: int) -> LinearSolver:
    """Dense Cholesky up to ``dense_max_unknowns`` reduced unknowns, sparse above."""
    return LinearSolver.DENSE if num_columns <= dense_max_unknowns else LinearSolver.SPARSE


def factorize(S: np.ndarray | sp.spmatrix, *, overwrite: bool = False) -> Factorization | None:
    """Factorise a symmetric S (dense ndarray or scipy sparse); None when it is not positive definite."""
    n = S.shape[0]
    if S.shape != (n, n):
        raise ValueError(f"{S.shape=} but expected (n,n)")
    if sp.issparse(S):
        try:
            lu = spla.splu(sp.csc_matrix(S), permc_spec="COLAMD", diag_pivot_thresh=0.0,
                           options={"SymmetricMode": True})
        except RuntimeError as exc:            # exactly singular
            log.debug("sparse factorisation failed: %s", exc)
            return None
        pivots = lu.U.diagonal()
        if not (np.all(pivots > 0) and np.array_equal(lu.perm_r, lu.perm_c)):
            return None
        return Factorization(LinearSolver.SPARSE, n, lu)
    if n == 0:
        return Factorization(LinearSolver.DENSE, 0, (np.zeros((0, 0)), False))
    try:
        factor = scipy.linalg.cho_factor(S, lower=False, overwrite_a=overwrite, check_finite=False)
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(np.diagonal(factor[0]))):
        return None
    return Factorization(LinearSolver.DENSE, n, factor)


def rank_deficiency(S: np.ndarray, rtol: float) -> tuple[int, np.ndarray]:
    """Numerical rank deficiency of a dense symmetric PSD S (n × n) and its 10 smallest eigenvalues
    (none when a condition estimate already proves full rank).

    Eigenvalues of the Jacobi-scaled matrix D^-½ S D^-½ (D = diag S, zeros left unscaled) below
    ``rtol`` times the largest count as deficient.
    """
    S = np.asarray(S, dtype=np.float64)
    if S.ndim != 2 or S.shape[0] != S.shape[1]:
        raise ValueError(f"{S.shape=} but expected (n,n)")
    if S.shape[0] == 0:
        return 0, np.zeros(0)
    d = np.diagonal(S)
    scale = 1.0 / np.sqrt(np.where(d > 0, d, 1.0))
    scaled = S * scale[:, None]
    scaled *= scale[None, :]
    # fast path: a Cholesky factor and LAPACK's 1-norm condition estimate prove full rank in O(n³/3)
    # where the eigenvalues cost ~10× more; the estimate is within a small factor of the truth, so
    # only a clearly well-conditioned matrix (rcond ≥ 100·rtol) skips the eigenvalues
    try:
        norm1 = np.abs(scaled).sum(axis=0).max()
        factor = scipy.linalg.cholesky(scaled, lower=False, check_finite=False)
        rcond, info = scipy.linalg.lapack.dpocon(factor, norm1)
        if info == 0 and rcond >= 100.0 * rtol:
            return 0, np.zeros(0)
    except np.linalg.LinAlgError:
        pass
    eig = scipy.linalg.eigvalsh(scaled, check_finite=False)
    return int(np.count_nonzero(eig <= rtol * eig[-1])), eig[:10]
