"""Supernodal sparse Cholesky of the reduced camera system: ordering and symbolic analysis once per
sparsity pattern, a multifrontal numeric factorisation per LM iteration.

The reduced system's columns come in groups of identical pattern (the 6 dofs of an exposure, of a
rig sensor, an intrinsics block); the analysis finds them by hashing the rows' column sets, orders
the graph of groups by minimum degree (``minimum_degree`` in ``_kernels.c``; the dense rig and
intrinsics groups, adjacent to nearly all others, come last by themselves), takes each group's
elimination-graph neighbours as its column structure, postorders the elimination tree and joins
chains of groups into supernodes where that adds few explicit zeros. The numeric factorisation
(``supernodal_cholesky``) runs through the supernodes with dense LAPACK/BLAS blocks (potrf, trsm,
syrk from scipy's own BLAS), passing each update matrix to its parent on a stack.
"""

from __future__ import annotations

import ctypes
import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from colmap_rig.compiled import LIBRARY, blas_function, pointer

if TYPE_CHECKING:
    import scipy.sparse as sp

# a chain of groups becomes one supernode while the explicit zeros it adds stay below this share of
# the supernode's panel (and always when the panel is small): wider dense blocks, fewer extend-adds
_RELAXED_ZERO_SHARE = 0.1
_SMALL_PANEL = 4096
_HASH_SEED = 12


def _column_groups(indptr: np.ndarray, indices: np.ndarray, n: int) -> np.ndarray:
    """(n,) group of each column of a symmetric pattern: columns of equal row sets (by a 64-bit hash
    of the set; a collision only joins columns, which the analysis treats as the union of their rows)."""
    keys = np.random.default_rng(_HASH_SEED).integers(0, 2 ** 63, size=n, dtype=np.uint64)
    with np.errstate(over="ignore"):
        cumulative = np.concatenate([np.zeros(1, np.uint64), np.cumsum(keys[indices], dtype=np.uint64)])
        row_hash = cumulative[indptr[1:]] - cumulative[indptr[:-1]]
    length = np.diff(indptr).astype(np.uint64)
    _, first, group = np.unique(np.stack([row_hash, length], axis=1), axis=0, return_index=True,
                                return_inverse=True)
    rank = np.empty(first.size, dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(first.size)        # groups numbered by first column
    return rank[group.ravel()]


def _postorder(parent: np.ndarray) -> np.ndarray:
    """A postorder of the forest ``parent`` (-1 at roots) whose nodes keep their order among siblings."""
    num = parent.size
    children = [[] for _ in range(num)]
    roots = []
    for v in range(num):                     # a loop over groups (thousands), not over observations
        (roots if parent[v] < 0 else children[parent[v]]).append(v)
    out = []
    stack = [(v, False) for v in reversed(roots)]
    while stack:
        v, expanded = stack.pop()
        if expanded:
            out.append(v)
            continue
        stack.append((v, True))
        stack.extend((c, False) for c in reversed(children[v]))
    return np.asarray(out, dtype=np.int64)


@dataclass(frozen=True)
class SymbolicCholesky:
    """The ordering and supernodal structure of one symmetric sparsity pattern (n × n).

    ``perm (n,)``: the factor's column order (new → old); supernode s owns the new columns
    ``snode_col[s]:snode_col[s+1]`` and the rows ``rows[row_ptr[s]:row_ptr[s+1]]`` below them;
    ``src``/``dst``: which of S's stored entries (CSR order) go where in the factor's panels.
    """

    n: int
    indptr: np.ndarray
    indices: np.ndarray
    perm: np.ndarray
    snode_col: np.ndarray
    row_ptr: np.ndarray
    rows: np.ndarray
    parent: np.ndarray
    panel_offset: np.ndarray
    src: np.ndarray
    dst: np.ndarray
    stack_size: int
    front_size: int
    num_groups: int

    @property
    def num_supernodes(self) -> int:
        return self.snode_col.size - 1

    @property
    def factor_entries(self) -> int:
        """Stored entries of the factor's panels (explicit zeros of joined supernodes included)."""
        return int(self.panel_offset[-1])

    @staticmethod
    def analyse(S: sp.spmatrix) -> "SymbolicCholesky":
        """Analyse the pattern of a symmetric sparse S (both triangles stored)."""
        import scipy.sparse as sp

        S = sp.csr_matrix(S)
        S.sort_indices()
        n = S.shape[0]
        if S.shape != (n, n):
            raise ValueError(f"{S.shape=} but expected (n,n)")
        indptr, indices = S.indptr.astype(np.int64), S.indices.astype(np.int64)
        group = _column_groups(indptr, indices, n)
        G = int(group.max()) + 1 if n else 0
        size = np.bincount(group, minlength=G).astype(np.int64)
        row_of_entry = np.repeat(np.arange(n), np.diff(indptr))
        graph = sp.csr_matrix((np.ones(indices.size, np.int8), (group[row_of_entry], group[indices])), shape=(G, G))
        graph.sum_duplicates()
        words = (G + 63) // 64
        order = np.empty(G, dtype=np.int64)
        structure = np.empty((G, max(words, 1)), dtype=np.uint64)
        adj_ptr, adj = graph.indptr.astype(np.int64), graph.indices.astype(np.int64)
        if LIBRARY.minimum_degree(pointer(adj_ptr, np.int64), pointer(adj, np.int64), pointer(size, np.int64), G,
                                  pointer(order, np.int64), pointer(structure, np.uint64)) != 0:
            raise MemoryError(f"minimum degree ordering of {G} column groups")
        position = np.empty(G, dtype=np.int64)
        position[order] = np.arange(G)
        bits = structure.view(np.uint8)
        neighbours = [np.flatnonzero(np.unpackbits(bits[g], bitorder="little")[:G]) for g in range(G)]
        parent = np.array([nb[np.argmin(position[nb])] if nb.size else -1 for nb in neighbours], dtype=np.int64)
        post = _postorder(parent)

        # scalar rows below each group: the sizes of its neighbour groups
        below = np.array([int(size[nb].sum()) for nb in neighbours], dtype=np.int64)
        snode_of_group = np.empty(G, dtype=np.int64)
        last_group, width, zeros = [], [], []
        for t, g in enumerate(post):          # chains of groups into supernodes (a loop over groups)
            if t and parent[post[t - 1]] == g:
                w_prev, r_prev = width[-1], below[post[t - 1]]
                extra = w_prev * (size[g] + below[g] - r_prev)
                w_new = w_prev + size[g]
                panel = w_new * (w_new + below[g])
                if extra == 0 or panel <= _SMALL_PANEL or zeros[-1] + extra <= _RELAXED_ZERO_SHARE * panel:
                    snode_of_group[g] = len(width) - 1
                    last_group[-1], width[-1], zeros[-1] = g, w_new, zeros[-1] + extra
                    continue
            snode_of_group[g] = len(width)
            last_group.append(g)
            width.append(int(size[g]))
            zeros.append(0)

        group_start = np.zeros(G, dtype=np.int64)                  # first new column of each group
        group_start[post] = np.concatenate([[0], np.cumsum(size[post])[:-1]]) if G else np.zeros(0, np.int64)
        members = np.argsort(group, kind="stable")                 # old columns by group
        member_ptr = np.concatenate([[0], np.cumsum(size)])
        perm = np.concatenate([members[member_ptr[g]:member_ptr[g + 1]] for g in post]) if G else np.zeros(0, np.int64)
        inverse = np.empty(n, dtype=np.int64)
        inverse[perm] = np.arange(n)
        num_snodes = len(width)
        snode_col = np.concatenate([[0], np.cumsum(width)]).astype(np.int64)
        row_lists = []
        for g in last_group:
            nb = neighbours[g]
            nb = nb[np.argsort(group_start[nb])]
            row_lists.append(np.concatenate([np.arange(group_start[u], group_start[u] + size[u]) for u in nb])
                             if nb.size else np.zeros(0, np.int64))
        row_count = np.array([r.size for r in row_lists], dtype=np.int64)
        row_ptr = np.concatenate([[0], np.cumsum(row_count)]).astype(np.int64)
        rows = np.concatenate(row_lists).astype(np.int64) if row_lists else np.zeros(0, np.int64)
        snode_of_col = np.repeat(np.arange(num_snodes), np.diff(snode_col))
        parent_snode = np.array([snode_of_col[r[0]] if r.size else -1 for r in row_lists], dtype=np.int64)
        w = np.diff(snode_col)
        panel_offset = np.concatenate([[0], np.cumsum((w + row_count) * w)]).astype(np.int64)

        # S's lower-triangle entries (in the new order) into the panels
        new_row, new_col = inverse[row_of_entry], inverse[indices]
        src = np.flatnonzero(new_row >= new_col)
        r_new, c_new = new_row[src], new_col[src]
        s = snode_of_col[c_new]
        local_col = c_new - snode_col[s]
        inside = r_new < snode_col[s + 1]
        key = s * n + r_new
        row_key = np.repeat(np.arange(num_snodes), row_count) * n + rows
        at = np.searchsorted(row_key, key)
        found = inside | (row_key[np.minimum(at, max(row_key.size - 1, 0))] == key) if row_key.size else inside
        if not np.all(found):
            raise AssertionError("an entry of S lies outside the symbolic factor")
        local_row = np.where(inside, r_new - snode_col[s], w[s] + at - row_ptr[s])
        dst = panel_offset[s] + local_row + local_col * (w[s] + row_count[s])

        # the update stack as the numeric factorisation will use it
        stack, peak, depth = [], 0, 0
        for snode in range(num_snodes):       # a loop over supernodes
            while stack and parent_snode[stack[-1]] == snode:
                depth -= row_count[stack.pop()] ** 2
            if row_count[snode]:
                stack.append(snode)
                depth += row_count[snode] ** 2
                peak = max(peak, depth)
        return SymbolicCholesky(
            n=n, indptr=S.indptr.copy(), indices=S.indices.copy(), perm=perm, snode_col=snode_col, row_ptr=row_ptr,
            rows=rows, parent=parent_snode, panel_offset=panel_offset, src=src.astype(np.int64),
            dst=dst.astype(np.int64), stack_size=int(peak), front_size=int(row_count.max() ** 2) if num_snodes else 0,
            num_groups=G)

    def matches(self, S: sp.spmatrix) -> bool:
        """Whether the CSR matrix S has exactly the analysed pattern (sorted indices)."""
        import scipy.sparse as sp

        return (sp.isspmatrix_csr(S) and S.shape == (self.n, self.n) and S.nnz == self.indices.size
                and np.array_equal(S.indptr, self.indptr) and np.array_equal(S.indices, self.indices))

    def factorize(self, S: sp.csr_matrix) -> "SupernodalFactor | None":
        """The numeric factor of S (of this pattern); None when S is not positive definite."""
        values = np.ascontiguousarray(S.data, dtype=np.float64)
        L = np.empty(self.factor_entries)
        stack = np.empty(max(self.stack_size, 1))
        front = np.empty(max(self.front_size, 1))
        work = np.empty(max(self.n, 1), dtype=np.int64)
        stack_snode = np.empty(max(self.num_supernodes, 1), dtype=np.int64)
        stack_offset = np.empty_like(stack_snode)
        q = np.int64
        failed = LIBRARY.supernodal_cholesky(
            self.num_supernodes, pointer(self.snode_col, q), pointer(self.row_ptr, q), pointer(self.rows, q),
            pointer(self.parent, q), pointer(self.panel_offset, q), pointer(values), pointer(self.src, q),
            pointer(self.dst, q), self.src.size, pointer(L), pointer(stack), pointer(front), pointer(work, q),
            pointer(stack_snode, q), pointer(stack_offset, q), ctypes.c_void_p(_BLAS["dpotrf"]),
            ctypes.c_void_p(_BLAS["dtrsm"]), ctypes.c_void_p(_BLAS["dsyrk"]))
        if failed or not np.all(np.isfinite(L)):
            return None
        return SupernodalFactor(self, L)


class _Blas(dict):
    def __missing__(self, name: str) -> int:
        self[name] = blas_function(name)
        return self[name]


_BLAS = _Blas()


@dataclass(frozen=True)
class SupernodalFactor:
    """P S Pᵀ = L Lᵀ with L in the panels of ``symbolic``."""

    symbolic: SymbolicCholesky
    L: np.ndarray

    def _triangular(self, b: np.ndarray, forward: bool, backward: bool) -> np.ndarray:
        """``b (n,) | (n, k)`` in the old order → the solve's result in the new order, (n, k) C-contiguous."""
        sy = self.symbolic
        x = np.ascontiguousarray(np.asarray(b, dtype=np.float64).reshape(sy.n, -1)[sy.perm])
        if x.size == 0:
            return x
        q = np.int64
        work = np.empty(max(x.shape[1] * int(np.diff(sy.row_ptr).max(initial=0)), 1))
        LIBRARY.supernodal_solve(sy.num_supernodes, pointer(sy.snode_col, q), pointer(sy.row_ptr, q),
                                 pointer(sy.rows, q), pointer(sy.panel_offset, q), pointer(self.L), pointer(x),
                                 x.shape[1], int(forward), int(backward), pointer(work),
                                 ctypes.c_void_p(_BLAS["dtrsm"]), ctypes.c_void_p(_BLAS["dgemm"]))
        return x

    def solve(self, b: np.ndarray) -> np.ndarray:
        """S⁻¹ b for b (n,) or (n, k)."""
        x = self._triangular(b, True, True)
        out = np.empty_like(x)
        out[self.symbolic.perm] = x
        return out.reshape(np.shape(b))

    def half_solve(self, A: np.ndarray) -> np.ndarray:
        """Z = L⁻¹ P A (n × m) for A (n × m): Aᵀ S⁻¹ A = Zᵀ Z."""
        return self._triangular(A, True, False)

    def selected_inverse(self) -> np.ndarray:
        """The entries of (P S Pᵀ)⁻¹ on the factor's pattern, laid out as :attr:`L` (read them with
        :meth:`pattern_entries`): Takahashi's equations by supernodes, from the last, in about the
        factorisation's flops (against 2n·nnz(L) for solving with the identity)."""
        sy = self.symbolic
        Z = np.zeros_like(self.L)
        if sy.n == 0:
            return Z
        widths, heights = np.diff(sy.snode_col), np.diff(sy.row_ptr)
        snode_of = np.repeat(np.arange(sy.num_supernodes, dtype=np.int64), widths)
        position = np.empty(sy.n, dtype=np.int64)            # of a column's rows in its owner's panel
        stamp = np.zeros(sy.n, dtype=np.int64)
        gathered = np.empty(max(int((heights ** 2).max()), 1))
        scaled = np.empty(max(int((heights * widths).max()), 1))
        q = np.int64
        failed = LIBRARY.supernodal_selected_inverse(
            sy.num_supernodes, pointer(sy.snode_col, q), pointer(sy.row_ptr, q), pointer(sy.rows, q),
            pointer(sy.panel_offset, q), pointer(snode_of, q), pointer(self.L), pointer(Z), pointer(position, q),
            pointer(stamp, q), pointer(gathered), pointer(scaled), ctypes.c_void_p(_BLAS["dtrsm"]),
            ctypes.c_void_p(_BLAS["dgemm"]), ctypes.c_void_p(_BLAS["dpotri"]))
        if failed:
            raise np.linalg.LinAlgError(f"selected inverse failed at supernode {failed - 1}")
        return Z

    @functools.cached_property
    def _entry_index(self) -> tuple[np.ndarray, np.ndarray]:
        """(n,) the factor's column of each of S's, and (Σr,) supernode · n + row of the rows below the
        supernodes, ascending: what :meth:`pattern_entries` looks entries up by."""
        sy = self.symbolic
        new = np.empty(sy.n, dtype=np.int64)
        new[sy.perm] = np.arange(sy.n)
        return new, np.repeat(np.arange(sy.num_supernodes), np.diff(sy.row_ptr)) * sy.n + sy.rows

    def pattern_entries(self, Z: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """S⁻¹[rows, cols] (S's own column order) from :meth:`selected_inverse`'s ``Z``, for index pairs on
        the factor's pattern (S's pattern is on it); ValueError for a pair that is not."""
        sy = self.symbolic
        new, row_key = self._entry_index
        a, b = new[np.asarray(rows, dtype=np.int64)], new[np.asarray(cols, dtype=np.int64)]
        a, b = np.maximum(a, b), np.minimum(a, b)                 # the lower triangle's entry
        owner = np.searchsorted(sy.snode_col, b, side="right") - 1
        c0 = sy.snode_col[owner]
        width = sy.snode_col[owner + 1] - c0
        height = width + sy.row_ptr[owner + 1] - sy.row_ptr[owner]
        below = a >= c0 + width
        at = np.minimum(np.searchsorted(row_key, owner * sy.n + a), max(row_key.size - 1, 0))
        found = row_key[at] == owner * sy.n + a if row_key.size else np.zeros(a.shape, bool)
        if np.any(below & ~found):
            raise ValueError("an entry off the factor's pattern")
        local = np.where(below, width + at - sy.row_ptr[owner], a - c0)
        return Z[sy.panel_offset[owner] + local + (b - c0) * height]
