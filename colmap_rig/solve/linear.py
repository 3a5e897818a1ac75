"""Factorisation of the reduced camera system: dense Cholesky, or a supernodal sparse Cholesky.

The sparse path (:mod:`colmap_rig.solve.cholesky`) orders and analyses the pattern once
(:class:`SparseAnalysis` keeps it while the pattern stays the same, as it does across the LM
iterations) and factorises numerically per call. It replaced scipy's SuperLU (symmetric mode,
COLAMD), whose factorisations took 7.7 s per LM iteration on the reduced system of a 2 000-exposure
aerial rig block (12 017 unknowns, 6.75 M non-zeros); see docs/performance.md.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from colmap_rig.solve import lapack

if TYPE_CHECKING:
    import scipy.sparse as sp

    from colmap_rig.solve.cholesky import SymbolicCholesky

log = logging.getLogger(__name__)


class LinearSolver(enum.StrEnum):
    DENSE = "dense"
    SPARSE = "sparse"


@dataclass(eq=False)
class Factorization:
    """A positive-definite reduced system S (n × n) factorised; ``solve(b (n,)) -> (n,)``.

    ``factor``: dense, the Fortran-ordered n × n U of S = UᵀU (LAPACK's potrf; its strict lower
    triangle holds what was there before, or S⁻¹'s after :meth:`invert_in_place`); sparse, a
    :class:`colmap_rig.solve.cholesky.SupernodalFactor`."""

    kind: LinearSolver
    size: int
    factor: object
    diagonal: np.ndarray | None = None    # S's diagonal when the factor shares S's memory (factorize(share=True))
    inverse_diagonal: np.ndarray | None = None   # S⁻¹'s diagonal once the strict lower triangle holds S⁻¹

    def matrix(self) -> np.ndarray:
        """S rebuilt from a factorisation that shares its memory (``factorize(S, share=True)``): S's strict
        upper triangle is where LAPACK left it (the Fortran-ordered factor's strict lower), its diagonal
        apart; S as it was when its triangles were equal (as :meth:`ReducedSystem.reduce` makes them).
        Once that triangle holds S⁻¹ (:meth:`invert_in_place`), S is UᵀU (equal to rounding)."""
        if self.inverse_diagonal is not None:
            U = np.triu(self.factor)
            S = U.T @ U
            mirror_upper(S)
            return S
        if self.diagonal is None:
            raise ValueError("the factorisation does not hold S")
        S = np.array(self.factor.T)
        mirror_upper(S)
        np.fill_diagonal(S, self.diagonal)
        return S

    def scaled_norm1(self, scale: np.ndarray, rows: int = 256) -> float:
        """‖D S D‖₁ (D = diag(scale)) of the S this factorisation shares its memory with, from its strict
        upper triangle and diagonal, ``rows`` rows at a time (S is not rebuilt)."""
        B = self.factor.T                         # C-ordered: S's strict upper triangle above the diagonal
        n = B.shape[0]
        column_part, row_part = np.zeros(n), np.zeros(n)
        for r in range(0, n, rows):
            upper = np.abs(np.triu(B[r:r + rows], k=r + 1))
            column_part += scale[r:r + rows] @ upper
            row_part[r:r + rows] = upper @ scale
        return float(np.max(scale * (column_part + row_part) + np.abs(self.diagonal) * scale * scale, initial=0.0))

    def solve(self, b: np.ndarray) -> np.ndarray:
        b = np.asarray(b, dtype=np.float64)
        if b.shape[0] != self.size:
            raise ValueError(f"{b.shape=} but expected ({self.size},...)")
        if self.size == 0:
            return b.copy()
        if self.kind is LinearSolver.DENSE:
            x = np.array(b, order="F")
            lapack.potrs(self.factor, x)
            return x
        return self.factor.solve(b)

    def half_solve(self, A: np.ndarray, *, overwrite: bool = False) -> np.ndarray:
        """Z (n × m) with ZᵀZ = Aᵀ S⁻¹ A for A (n × m): one triangular solve, Z = U⁻ᵀA (S = UᵀU) or
        L⁻¹PA. ``overwrite``: Z may take A's memory (dense: a Fortran-ordered A is then not copied)."""
        A = np.asarray(A, dtype=np.float64)
        if A.ndim != 2 or A.shape[0] != self.size:
            raise ValueError(f"{A.shape=} but expected ({self.size}, m)")
        if self.kind is LinearSolver.DENSE and self.size:
            Z = A if overwrite and A.flags.f_contiguous else np.array(A, order="F")
            if lapack.trtrs(self.factor, Z, trans="T"):
                raise np.linalg.LinAlgError("the Cholesky factor is singular")
            return Z
        if self.size == 0:
            return np.zeros((0, A.shape[1]))
        return self.factor.half_solve(A)

    def inverse_form(self, A: np.ndarray) -> np.ndarray:
        """Aᵀ S⁻¹ A (m × m) for A (n × m): ZᵀZ with Z = :meth:`half_solve` (A)."""
        Z = self.half_solve(A)
        return Z.T @ Z

    def invert_in_place(self) -> tuple[np.ndarray, np.ndarray]:
        """S⁻¹ in a dense factorisation's own n × n array, without a second one: U's strict upper triangle
        is copied onto the strict lower one (where S's was) and LAPACK's potri turns that triangle, Uᵀ,
        into S⁻¹'s (⅔n³ flops), U's diagonal kept aside and put back. (A, d): A the C-ordered (n, n) view
        whose strict upper triangle is S⁻¹'s (its strict lower is U's), d (n,) S⁻¹'s diagonal. The factor
        still solves; S is no longer held (:meth:`matrix` rebuilds it). A second call returns the same."""
        if self.kind is not LinearSolver.DENSE:
            raise ValueError("only a dense factorisation is inverted in place")
        U = self.factor
        if self.inverse_diagonal is None:
            u_diagonal = np.diagonal(U).copy()
            mirror_upper(U)
            self.diagonal = None
            info = lapack.potri(U, uplo="L") if self.size else 0
            inverse_diagonal = np.diagonal(U).copy()
            np.fill_diagonal(U, u_diagonal)
            if info != 0:
                raise np.linalg.LinAlgError(f"potri failed ({info=})")
            self.inverse_diagonal = inverse_diagonal
        return U.T, self.inverse_diagonal


def choose_solver(num_columns: int, dense_max_unknowns: int) -> LinearSolver:
    """Dense Cholesky up to ``dense_max_unknowns`` reduced unknowns, sparse above."""
    return LinearSolver.DENSE if num_columns <= dense_max_unknowns else LinearSolver.SPARSE


class SparseAnalysis:
    """The symbolic analysis of the last sparse pattern factorised, reused while the pattern is the same."""

    def __init__(self) -> None:
        self.symbolic: SymbolicCholesky | None = None
        self.num_analyses = 0

    def of(self, S: sp.csr_matrix) -> SymbolicCholesky:
        if self.symbolic is None or not self.symbolic.matches(S):
            from colmap_rig.solve.cholesky import SymbolicCholesky

            self.symbolic = SymbolicCholesky.analyse(S)
            self.num_analyses += 1
            log.debug("sparse Cholesky: %d unknowns, %d column groups, %d supernodes, %d factor entries",
                      self.symbolic.n, self.symbolic.num_groups, self.symbolic.num_supernodes,
                      self.symbolic.factor_entries)
        return self.symbolic


def factorize(S: np.ndarray | sp.spmatrix, *, overwrite: bool = False, share: bool = False,
              analysis: SparseAnalysis | None = None) -> Factorization | None:
    """Factorise a symmetric S (dense ndarray or scipy sparse); None when it is not positive definite.

    A sparse S is analysed by ``analysis`` (a fresh one when None). ``share`` (a dense C-contiguous S):
    the factor takes S's memory and keeps S's diagonal, so that S stays at hand in the same n × n array
    (:meth:`Factorization.matrix`; S's lower triangle is taken to equal its upper one)."""
    n = S.shape[0]
    if S.shape != (n, n):
        raise ValueError(f"{S.shape=} but expected (n,n)")
    if not isinstance(S, np.ndarray):          # scipy sparse (scipy is imported by whoever built S)
        import scipy.sparse as sp

        if n == 0:
            return Factorization(LinearSolver.SPARSE, 0, None)
        S = sp.csr_matrix(S)
        if not S.has_sorted_indices:
            S = S.sorted_indices()
        factor = (analysis or SparseAnalysis()).of(S).factorize(S)
        return None if factor is None else Factorization(LinearSolver.SPARSE, n, factor)
    if n == 0:
        return Factorization(LinearSolver.DENSE, 0, np.zeros((0, 0), order="F"))
    share = share and S.flags.c_contiguous
    diagonal = np.diagonal(S).copy() if share else None
    if (overwrite or share) and S.flags.c_contiguous:
        mirror_upper(S)                  # factorised in place, Fortran-ordered: no n × n copy
        S, overwrite = S.T, True
    factor = S if overwrite and S.flags.f_contiguous and S.dtype == np.float64 else np.array(S, dtype=np.float64, order="F")
    if lapack.potrf(factor) != 0 or not np.all(np.isfinite(np.diagonal(factor))):
        return None
    return Factorization(LinearSolver.DENSE, n, factor, diagonal)


def mirror_upper(S: np.ndarray, rows: int = 256) -> None:
    """Copy the upper triangle of the square S onto its lower one in place, ``rows`` rows at a time.

    For a C-contiguous S, S.T is then the same matrix Fortran-ordered, which LAPACK factorises in
    place (a C-ordered one it copies first), reading the same upper-triangle values as it would in S:
    the factor is S's own, bit for bit."""
    n = S.shape[0]
    for i0 in range(0, n, rows):
        i1 = min(i0 + rows, n)
        S[i1:, i0:i1] = S[i0:i1, i1:].T
        diagonal = S[i0:i1, i0:i1]
        below = np.tri(i1 - i0, k=-1, dtype=bool)
        diagonal[below] = diagonal.T[below]


def _max_column_abs_sum(S: np.ndarray, scale: np.ndarray | None = None, columns: int = 256) -> float:
    """‖S‖₁ = max_j Σ_i |S_ij| of a dense S (n × n), or of diag(scale) S diag(scale), ``columns``
    columns at a time (no n × n temporary)."""
    def sums(j: int) -> np.ndarray:
        block = np.abs(S[:, j:j + columns])
        if scale is None:
            return block.sum(axis=0)
        block *= scale[:, None]
        return block.sum(axis=0) * scale[j:j + columns]
    return max((float(sums(j).max()) for j in range(0, S.shape[1], columns)), default=0.0)


def _scaled(S: np.ndarray, scale: np.ndarray) -> np.ndarray:
    scaled = S * scale[:, None]
    scaled *= scale[None, :]
    return scaled


def _inverse_norm1_estimate(solve, n: int) -> float:
    """An estimate of ‖A⁻¹‖₁ for a symmetric A (n × n) from ``solve(b) = A⁻¹b``: Hager's method with
    Higham's alternating-sign vector, the estimator of LAPACK's dlacn2 (and so of dpocon), a few
    solves with the factor at hand instead of a factorisation of its own."""
    x = np.full(n, 1.0 / n)
    estimate, last = 0.0, -1
    for _ in range(5):
        y = solve(x)
        estimate = max(estimate, float(np.abs(y).sum()))
        z = solve(np.where(y >= 0.0, 1.0, -1.0))
        j = int(np.argmax(np.abs(z)))
        if abs(z[j]) <= z @ x or j == last:
            break
        x, last = np.zeros(n), j
        x[j] = 1.0
    alternating = np.where(np.arange(n) % 2 == 0, 1.0, -1.0) * (1.0 + np.arange(n) / max(n - 1, 1))
    return max(estimate, 2.0 * float(np.abs(solve(alternating)).sum()) / (3.0 * n))


def rank_deficiency(S, rtol: float, factorization: Factorization | None = None) -> tuple[int, np.ndarray]:
    """Numerical rank deficiency of a dense symmetric PSD S (n × n) and its 10 smallest eigenvalues
    (none when a condition estimate already proves full rank).

    Eigenvalues of the Jacobi-scaled matrix D^-½ S D^-½ (D = diag S, zeros left unscaled) below
    ``rtol`` times the largest count as deficient. ``factorization``: S's dense one when at hand, for
    the condition estimate (no n × n array of its own); when it shares S's memory
    (``factorize(share=True)``), S may be given as a function returning it, called only when the
    eigenvalues are needed.
    """
    shared = factorization is not None and factorization.kind is LinearSolver.DENSE and \
        factorization.diagonal is not None
    if callable(S) and not shared:
        S = S()
    if not callable(S):
        S = np.asarray(S, dtype=np.float64)
        if S.ndim != 2 or S.shape[0] != S.shape[1]:
            raise ValueError(f"{S.shape=} but expected (n,n)")
    n = factorization.size if shared else S.shape[0]
    if n == 0:
        return 0, np.zeros(0)
    d = factorization.diagonal if shared else np.diagonal(S)
    scale = 1.0 / np.sqrt(np.where(d > 0, d, 1.0))
    # fast path: a Cholesky factor and a 1-norm condition estimate prove full rank in O(n³/3) (O(n²)
    # with S's factor at hand) where the eigenvalues cost ~10× more; the estimate is within a small
    # factor of the truth, so only a clearly well-conditioned matrix (rcond ≥ 100·rtol) skips the
    # eigenvalues. The scaled matrix's own factor overwrites the scaled copy (one n × n array, not three).
    if factorization is not None and factorization.kind is LinearSolver.DENSE and factorization.size == n:
        norm1 = factorization.scaled_norm1(scale) if shared else _max_column_abs_sum(S, scale)
        inverse_norm1 = _inverse_norm1_estimate(lambda b: factorization.solve(b / scale) / scale, n)
        if norm1 * inverse_norm1 <= 1.0 / (100.0 * rtol):
            return 0, np.zeros(0)
        if callable(S):
            S = S()
    else:
        scaled = _scaled(S, scale)
        norm1 = _max_column_abs_sum(scaled)
        mirror_upper(scaled)
        factor = scaled.T
        if lapack.potrf(factor) == 0 and lapack.pocon(factor, norm1) >= 100.0 * rtol:
            return 0, np.zeros(0)
        scaled = factor = None
    eig = np.linalg.eigvalsh(_scaled(S, scale))
    return int(np.count_nonzero(eig <= rtol * eig[-1])), eig[:10]
