"""S⁻¹ of the reduced camera system at the solution and its products with the points' couplings:
what the outlier tests (``stats.outliers``) and the point covariances (``stats.points``) both take
from the factorisation, computed once per solution.

Whitened, weighted normal matrix at the solution N = [[U, W], [Wᵀ, V]] (camera-side columns,
eliminated points; IRLS weights, priors and control rows as in the solve), S = U − W V⁻¹ Wᵀ the
reduced system the solver left factorised. Per eliminated point p, with W_p (K_p × 3) its coupling
to the K_p free columns its observations touch (the solver's W) and V_p its undamped 3×3 block,

    Y_p = S⁻¹[K_p, K_p] W_p  (K_p × 3),    Q_p = W_pᵀ S⁻¹ W_p = W_pᵀ Y_p  (3 × 3):

the point covariance is V_p⁻¹ + V_p⁻¹ Q_p V_p⁻¹, the redundancy of an observation of p takes Q_p
and the rows of Y_p on the observation's own columns. S⁻¹ is a dense inverse, in the dense factor's
own memory, up to ``dense_inverse_max`` columns; above, or from a sparse factor, only its entries on
S's sparsity pattern (which holds every K_p × K_p): the selected inverse of the solver's supernodal
factor (Takahashi's equations, about the factorisation's cost; a dense factor that large is solved
with, in batches of columns). Y and Q come
from one compiled loop over the points, S⁻¹[K_p, K_p] read in the dense inverse or found on the
pattern by bisection in its columns.

A :class:`SchurInverse` is made by whoever holds the solution (the pipeline makes one for both
statistics) and computes each part when first asked for it; Y and W's rows go range of points by
range of points (:meth:`SchurInverse.coupling_products`), only Q_p is kept.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from colmap_rig.compiled import LIBRARY, pointer, threads_for
from colmap_rig.solve.linear import LinearSolver
from colmap_rig.solve.lm import SolveResult
from colmap_rig.solve.schur import symmetric_inverse_3x3

logger = logging.getLogger(__name__)

DENSE_INVERSE_MAX = 4000        # reduced systems up to this many columns: a dense S⁻¹
CHUNK_ROWS = 16_384             # rows of W per range of points whose Y is formed at once (≈ 3 MB in all)
_COLUMN_BATCH = 256             # right-hand sides per solve of a dense factor above dense_inverse_max
_ENTRIES_AT_ONCE = 1 << 20      # entries of S's pattern read from the selected inverse at once


class InverseEntries:
    """Entries of S⁻¹ (n×n) at (rows, cols): a dense inverse, or solved on S's sparsity pattern.

    ``reduced``: the :class:`~colmap_rig.solve.schur.Reduced` system S (read for its pattern only).
    The dense inverse takes the dense factor's own memory (:meth:`Factorization.invert_in_place`:
    ``dense`` (n, n) holds it in its strict upper triangle, ``diagonal`` (n,) its diagonal); a copy
    was 25 MiB of the L benchmark's peak."""

    def __init__(self, reduced, factorization, dense_inverse_max: int):
        n = self.n = factorization.size
        if n <= dense_inverse_max and factorization.kind is LinearSolver.DENSE:
            self.dense, self.diagonal = factorization.invert_in_place()
            return
        import scipy.sparse as sp

        self.dense = self.diagonal = None
        S = reduced.matrix           # symmetric, both triangles and the diagonal stored: its CSR is its CSC
        pattern = S if sp.issparse(S) else sp.csr_matrix(S)
        if not pattern.has_sorted_indices:
            pattern = pattern.sorted_indices()
        self.indptr = pattern.indptr.astype(np.int64)
        self.indices = pattern.indices.astype(np.int64)
        self.values = np.empty(self.indices.size)
        if factorization.kind is LinearSolver.SPARSE:      # the selected inverse of the supernodal factor
            factor = factorization.factor
            Z = factor.selected_inverse()
            cuts = np.unique(np.concatenate([np.searchsorted(self.indptr, np.arange(0, self.indices.size,
                                                                                     _ENTRIES_AT_ONCE)), [n]]))
            for c0, c1 in zip(cuts[:-1], cuts[1:]):      # a loop over ranges of columns, not over entries
                lo, hi = self.indptr[c0], self.indptr[c1]
                self.values[lo:hi] = factor.pattern_entries(
                    Z, self.indices[lo:hi], np.repeat(np.arange(c0, c1), np.diff(self.indptr[c0:c1 + 1])))
        else:                     # a dense factor above dense_inverse_max: solved for, a batch of columns at a time
            for c0 in range(0, n, _COLUMN_BATCH):        # a loop over column batches, not observations
                c1 = min(n, c0 + _COLUMN_BATCH)
                unit = np.zeros((n, c1 - c0))
                unit[np.arange(c0, c1), np.arange(c1 - c0)] = 1.0
                X = np.asarray(factorization.solve(unit))
                lo, hi = self.indptr[c0], self.indptr[c1]
                self.values[lo:hi] = X[self.indices[lo:hi], np.repeat(np.arange(c0, c1) - c0,
                                                                      np.diff(self.indptr[c0:c1 + 1]))]
        logger.debug("S^-1 on S's pattern: %d entries of %d columns", self.values.size, n)

    @functools.cached_property
    def keys(self) -> np.ndarray:
        """(nnz,) column · n + row of the pattern's entries, ascending (for :meth:`gather`)."""
        return np.repeat(np.arange(self.n), np.diff(self.indptr)) * self.n + self.indices

    def compiled_arguments(self) -> tuple:
        """S⁻¹ as the compiled loops read it (``inverse_entry`` in _kernels.c): the dense inverse's upper
        triangle and diagonal, or the pattern's columns (CSC) and values."""
        if self.dense is not None:
            return pointer(self.dense), pointer(self.diagonal), self.n, None, None, None
        return None, None, self.n, pointer(self.indptr, np.int64), pointer(self.indices, np.int64), pointer(self.values)

    def check_found(self, values: np.ndarray) -> None:
        """ValueError when a compiled loop met an entry off S's pattern (``inverse_entry`` gave NaN)."""
        if self.dense is None and np.isnan(values).any():
            raise ValueError("S^-1 entry outside S's sparsity pattern")

    def gather(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """S⁻¹[rows, cols] for broadcastable index arrays (ValueError for an entry off S's pattern)."""
        rows, cols = np.broadcast_arrays(rows, cols)
        lo, hi = np.minimum(rows, cols), np.maximum(rows, cols)   # symmetric: the upper triangle's entry
        if self.dense is not None:
            return np.where(lo == hi, self.diagonal[lo], self.dense[lo, hi])
        key = lo * self.n + hi
        pos = np.minimum(np.searchsorted(self.keys, key), self.keys.size - 1)
        if not np.all(self.keys[pos] == key):
            raise ValueError("S^-1 entry outside S's sparsity pattern")
        return self.values[pos]


@dataclass(frozen=True)
class PointCoupling:
    """The rows of W on free columns of a range of eliminated points, entries sorted point-major
    (columns ascending within a point)."""

    points: slice           # the eliminated points p0:p1 (step 1)
    column: np.ndarray      # (Ne,) reduced-system column
    w: np.ndarray           # (Ne,3) rows of W_p
    start: np.ndarray       # (Pc,) first entry of each point of the range
    count: np.ndarray       # (Pc,) K_p

    @staticmethod
    def empty() -> "PointCoupling":
        """No points (for the observations of held points)."""
        return PointCoupling(points=slice(0, 0), column=np.zeros(0, np.int64), w=np.zeros((0, 3)),
                             start=np.zeros(0, np.int64), count=np.zeros(0, np.int64))

    @staticmethod
    def of(system, points: slice) -> "PointCoupling":
        """``system``: the solution's :class:`~colmap_rig.solve.schur.ReducedSystem`."""
        point, column, w = system.w_rows(points)                    # point-major
        key = point * (system.structure.num_columns + 1) + column
        if np.any(key[1:] <= key[:-1]):                             # columns not ascending within a point
            order = np.argsort(key, kind="stable")
            point, column, w = point[order], column[order], w[order]
        count = np.bincount(point - points.start, minlength=points.stop - points.start)
        return PointCoupling(points=points, column=np.ascontiguousarray(column, dtype=np.int64),
                             w=np.ascontiguousarray(w), start=np.cumsum(count) - count, count=count)


class SchurInverse:
    """S⁻¹ at ``solution`` (:attr:`entries`), the undamped point blocks' inverses (:attr:`v_inv`,
    :attr:`ok`), and the products Y_p, Q_p (:meth:`coupling_products`, :attr:`q`); each computed
    when first used, once, except Y: it and W's rows are formed for ``CHUNK_ROWS`` rows of W at a
    time and not kept (on a 740 k-observation block they were 0.6 GB at once).

    :attr:`usable` is False when the reduced system at the solution was not factorised undamped (gauge
    freedom): then S⁻¹ does not exist.
    """

    def __init__(self, solution: SolveResult, dense_inverse_max: int = DENSE_INVERSE_MAX):
        self.solution = solution
        self.dense_inverse_max = int(dense_inverse_max)
        self.usable = solution.factorization is not None and solution.reduced.lam == 0.0
        self._q: np.ndarray | None = None

    @functools.cached_property
    def entries(self) -> InverseEntries:
        """S⁻¹'s entries (a dense inverse costs ⅔n³ flops from a dense factor, 2n³ solved for)."""
        return InverseEntries(self.solution.reduced, self.solution.factorization, self.dense_inverse_max)

    @functools.cached_property
    def _v_inverse(self) -> tuple[np.ndarray, np.ndarray]:
        return symmetric_inverse_3x3(self.solution.system.V)

    @property
    def v_inv(self) -> np.ndarray:
        """(Pe,3,3) V_p⁻¹ (held axes: their unit pivot's 1); 0 where singular."""
        return self._v_inverse[0]

    @property
    def ok(self) -> np.ndarray:
        """(Pe,) the point block was invertible."""
        return self._v_inverse[1]

    @property
    def q(self) -> np.ndarray:
        """(Pe,3,3): Q_p = W_pᵀ S⁻¹ W_p (symmetric), kept from the first complete pass of
        :meth:`coupling_products` (one is made here if none was)."""
        if self._q is None:
            for _ in self.coupling_products():
                pass
        return self._q

    def coupling_products(self) -> Iterator[tuple[PointCoupling, np.ndarray, np.ndarray]]:
        """(W's rows, Y (Ne,3): entry e's row of Y_p = S⁻¹[K_p, K_p] W_p, Q (Pc,3,3)) of consecutive
        ranges of eliminated points of about ``CHUNK_ROWS`` rows of W each, covering all of them."""
        system = self.solution.system
        bounds = system.w_rows_before()
        Pe = bounds.size - 1
        cuts = np.unique(np.concatenate([[0], np.searchsorted(bounds, np.arange(CHUNK_ROWS, bounds[-1], CHUNK_ROWS)),
                                         [Pe]]))
        q = np.empty((Pe, 3, 3)) if self._q is None else None
        for p0, p1 in zip(cuts[:-1], cuts[1:]):    # a loop over ranges of points, not over points
            c = PointCoupling.of(system, slice(int(p0), int(p1)))
            y, qc = self._products(c)
            qc = 0.5 * (qc + np.swapaxes(qc, 1, 2))
            if q is not None:
                q[p0:p1] = qc
            yield c, y, qc
        if q is not None and self._q is None:
            self._q = q

    def _products(self, c: PointCoupling) -> tuple[np.ndarray, np.ndarray]:
        """Y and Q of the range of points ``c`` by the compiled loop over its points (S⁻¹[K_p, K_p] read in
        the dense inverse, or found on S's pattern)."""
        Pc = c.count.size
        y, q = np.empty_like(c.w), np.empty((Pc, 3, 3))
        LIBRARY.coupling_inverse(*self.entries.compiled_arguments(), pointer(c.start, np.int64),
                                 pointer(c.count, np.int64), Pc, pointer(c.column, np.int64), pointer(c.w),
                                 pointer(y), pointer(q), threads_for(int(np.sum(c.count ** 2))))
        self.entries.check_found(q)
        return y, q
