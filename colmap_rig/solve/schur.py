"""The reduced camera system: points eliminated by the Schur complement (Brown's camera reduction).

Normal equations of the (IRLS-weighted, damped) linearisation, camera-side columns c and points p:

    [U + λD_c   W      ] [δc]     [g_c]
    [Wᵀ         V + λD_p] [δp] = − [g_p],     S = U + λD_c − W (V + λD_p)⁻¹ Wᵀ

Assembled directly from per-observation blocks, per pair of camera block types (frames, sensors,
intrinsics, …), with every index array built once per problem structure (:class:`SchurStructure`):

- U: the observations of each target block (instance pair) are summed by padded batched GEMMs.
- W: one k×3 block per *entry*, a (block instance, point) pair summing the observations of a point
  that share the instance (several sensors seeing a point in one frame share its frame block).
- W V⁻¹ Wᵀ: for two many-instance types, a block-sparse product (``scipy.sparse.bsr_matrix``,
  C loops over the entry pairs of each point); a few-instance type (sensors, intrinsics: at most
  ``_DENSE_STACK_MAX`` columns) is stacked densely per point, so that its blocks — which land in
  a handful of places — come from one dense GEMM over all points.
- a many-instance type whose points see windows of instances densely (a forward-moving rig:
  each point in a run of consecutive frames) gets W_b V⁻¹ W_bᵀ, and its products with the
  few-instance types, from *point chunks* instead: points sorted by their first instance, cut
  into chunks, each chunk one dense GEMM over the instances it sees (BLAS runs ~20× faster than
  the block-sparse product), when the estimated dense work is below ``_GEMM_ADVANTAGE`` times
  the block-sparse one. Same sums, in another order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from colmap_rig.problem.linearization import Linearization

_DEGENERATE_POINT_RCOND = 1e-12   # det of the diagonally normalised 3×3 point block below this: not eliminated
_DENSE_STACK_MAX = 64             # block types with at most this many columns (B·k) are stacked densely
_GEMM_ADVANTAGE = 3.0             # point chunks when their dense multiply-adds < this × the block-sparse ones
_CHUNK_SIZES = (32, 64, 128)      # candidate points per chunk (the cheapest estimate is taken)
_CHUNK_OVERHEAD = 6e5             # fixed cost of one chunk (a few numpy calls), in multiply-adds
_ROWS_PER_PASS = 256              # rows of a W_b V⁻¹ W_bᵀ formed (block-sparse, then dense) at a time


def symmetric_inverse_3x3(V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched inverse of symmetric 3×3 blocks ``V (N,3,3)`` by the adjugate.

    Returns (inverse (N,3,3), ok (N,) bool); blocks that are not positive definite to within
    ``_DEGENERATE_POINT_RCOND`` (determinant of the diagonally normalised block) get a zero inverse.
    """
    if V.ndim != 3 or V.shape[1:] != (3, 3):
        raise ValueError(f"{V.shape=} but expected (N,3,3)")
    a, b, c = V[:, 0, 0], V[:, 0, 1], V[:, 0, 2]
    d, e, f = V[:, 1, 1], V[:, 1, 2], V[:, 2, 2]
    A = d * f - e * e
    B = c * e - b * f
    C = b * e - c * d
    D = a * f - c * c
    E = b * c - a * e
    F = a * d - b * b
    det = a * A + b * B + c * C
    ok = (a > 0) & (d > 0) & (f > 0) & (det > _DEGENERATE_POINT_RCOND * (a * d * f))
    inv_det = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    out = np.empty_like(V)
    out[:, 0, 0] = A
    out[:, 0, 1] = out[:, 1, 0] = B
    out[:, 0, 2] = out[:, 2, 0] = C
    out[:, 1, 1] = D
    out[:, 1, 2] = out[:, 2, 1] = E
    out[:, 2, 2] = F
    out *= inv_det[:, None, None]
    return out, ok


def _bsr_rows(W: sp.bsr_matrix, i0: int, i1: int) -> sp.bsr_matrix:
    """Block rows i0 … i1−1 of a BSR matrix W (views of its arrays)."""
    p0, p1 = W.indptr[i0], W.indptr[i1]
    return sp.bsr_matrix((W.data[p0:p1], W.indices[p0:p1], W.indptr[i0:i1 + 1] - p0),
                         shape=((i1 - i0) * W.blocksize[0], W.shape[1]))


def _segment_matrix(group: np.ndarray, num_groups: int, members: np.ndarray, num_items: int) -> sp.csr_matrix:
    """(num_groups × num_items) 0/1 matrix summing items ``members (K,)`` into their ``group (K,)``."""
    order = np.argsort(group, kind="stable")
    indptr = np.searchsorted(group[order], np.arange(num_groups + 1)).astype(np.int64)
    return sp.csr_matrix((np.ones(order.size), members[order], indptr), shape=(num_groups, num_items))


def _segment_sum(G: sp.csr_matrix, values: np.ndarray) -> np.ndarray:
    """Σ of ``values (N, ...)`` per group of G (N columns) -> (num_groups, ...)."""
    width = int(np.prod(values.shape[1:]))
    return (G @ values.reshape(values.shape[0], width)).reshape((G.shape[0],) + values.shape[1:])


class _Gram:
    """Σ_i A_iᵀ B_i over the items of each group, for rows A (N, r, a), B (N, r, b) -> (G, a, b).

    Group sizes are rounded up to one of four classes per octave (≤ 25 % padding) and each
    class is one batched GEMM (a loop over at most 4·log₂N classes, not over items).
    """

    def __init__(self, group: np.ndarray, items: np.ndarray, num_groups: int):
        order = np.argsort(group, kind="stable")
        items = items[order]
        counts = np.bincount(group, minlength=num_groups)
        starts = np.cumsum(counts) - counts
        quantum = 2 ** np.maximum(np.floor(np.log2(np.maximum(counts, 1))).astype(np.int64) - 2, 0)
        size = np.where(counts > 0, -(-counts // quantum) * quantum, 0)
        self.num_groups = num_groups
        self.buckets = []
        for L in np.unique(size[size > 0]):
            groups = np.flatnonzero(size == L)
            offset = np.arange(L)
            valid = offset[None, :] < counts[groups, None]
            src = np.where(valid, items[np.minimum(starts[groups, None] + offset[None, :], items.size - 1)], -1)
            self.buckets.append((groups, src))

    def __call__(self, A: np.ndarray, B_padded: np.ndarray) -> np.ndarray:
        """A (N, r, a) and B_padded (N+1, r, b) whose last row is zero (padding reads row -1)."""
        r, a, b = A.shape[1], A.shape[2], B_padded.shape[2]
        out = np.zeros((self.num_groups, a, b))
        for groups, src in self.buckets:
            L = src.shape[1]
            Ag = np.take(A, src, axis=0).reshape(groups.size, L * r, a)
            Bg = np.take(B_padded, src, axis=0).reshape(groups.size, L * r, b)
            out[groups] = np.matmul(np.swapaxes(Ag, 1, 2), Bg)
        return out


@dataclass(frozen=True)
class _Placement:
    """Where the entries of blocks (T, k1, k2), flattened, land in S: rows, cols (N,) for entries ``sel``.

    Off-diagonal type pairs carry their mirror image (sel repeated with rows and cols swapped).
    """

    rows: np.ndarray
    cols: np.ndarray
    sel: np.ndarray

    @staticmethod
    def of_blocks(cols1: np.ndarray, cols2: np.ndarray, t1: np.ndarray, t2: np.ndarray,
                  mirror: bool) -> "_Placement":
        """Blocks (t1[i], t2[i]) of column tables cols1 (B1, k1), cols2 (B2, k2)."""
        shape = (t1.size, cols1.shape[1], cols2.shape[1])
        R = np.broadcast_to(cols1[t1][:, :, None], shape).ravel()
        C = np.broadcast_to(cols2[t2][:, None, :], shape).ravel()
        sel = np.flatnonzero((R >= 0) & (C >= 0))
        rows, cols = R[sel], C[sel]
        if mirror:
            return _Placement(np.concatenate([rows, cols]), np.concatenate([cols, rows]), np.concatenate([sel, sel]))
        return _Placement(rows, cols, sel)


def _square_index(rows: np.ndarray, cols: np.ndarray):
    """Index of the S entries rows × cols: slices (a view) where they are runs of consecutive columns."""
    def run(v):
        return slice(int(v[0]), int(v[-1]) + 1) if v.size and np.all(np.diff(v) == 1) else None
    r, c = run(rows), run(cols)
    if r is not None and c is not None:
        return r, c
    return np.ix_(rows, cols)


@dataclass(frozen=True)
class _Window:
    """Where a dense block (R1, R2) of a point chunk lands in S: its rows ``row_sel`` (F1,) at S rows
    ``rows`` (F1,), its columns ``col_sel`` (F2,) at S columns ``cols`` (F2,); ``mirror`` adds the
    transpose (a pair of different types). Index vectors only: no per-entry arrays kept."""

    rows: np.ndarray
    cols: np.ndarray
    row_sel: np.ndarray
    col_sel: np.ndarray
    mirror: bool
    full: bool                # every row and column of the block lands in S
    key: tuple                # index of rows × cols in S (slices where runs), and of cols × rows
    mirror_key: tuple

    @staticmethod
    def of(row_columns: np.ndarray, col_columns: np.ndarray, mirror: bool) -> "_Window":
        """From the S columns of the block's rows (R1,) and columns (R2,), -1 held."""
        rs, cs = np.flatnonzero(row_columns >= 0), np.flatnonzero(col_columns >= 0)
        rows, cols = row_columns[rs], col_columns[cs]
        return _Window(rows, cols, rs, cs, mirror, full=rs.size == row_columns.size and cs.size == col_columns.size,
                       key=_square_index(rows, cols), mirror_key=_square_index(cols, rows))

    def subtract_from(self, S: np.ndarray, blocks: np.ndarray) -> None:
        """S −= the block (and its transpose when mirrored), dense S (n × n)."""
        term = blocks if self.full else blocks[np.ix_(self.row_sel, self.col_sel)]
        S[self.key] -= term
        if self.mirror:
            S[self.mirror_key] -= term.T

    def triplets(self, blocks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rows, cols, values) of −block (and its transpose when mirrored), for a sparse S."""
        term = -(blocks if self.full else blocks[np.ix_(self.row_sel, self.col_sel)])
        rows = np.repeat(self.rows, self.cols.size)
        cols = np.tile(self.cols, self.rows.size)
        if not self.mirror:
            return rows, cols, term.ravel()
        return np.concatenate([rows, cols]), np.concatenate([cols, rows]), np.concatenate([term.ravel()] * 2)


@dataclass(frozen=True)
class _Chunk:
    """Points of one chunk and the L instances they see: entries ``pos`` (m,) (positions in the
    point-major entry order) at instance row ``row`` (m,) < L and point column ``col`` (m,) < C;
    ``columns`` (L·k,) their S columns (-1 held)."""

    points: np.ndarray
    pos: np.ndarray
    entries: np.ndarray   # (m,) the same entries in instance-major order (rows of W's data)
    row: np.ndarray
    col: np.ndarray
    num_instances: int
    columns: np.ndarray


def _point_chunks(ent_inst: np.ndarray, ent_point: np.ndarray, ent_by_point: np.ndarray, num_points: int,
                  columns: np.ndarray) -> tuple[_Chunk, ...]:
    """Point chunks of one block type (entries instance-major ``ent_inst``, ``ent_point`` (E,)), or ()
    when the block-sparse product is estimated cheaper (see the module docstring)."""
    B, k = columns.shape
    if num_points == 0 or ent_inst.size == 0:
        return ()
    inst_p, point_p = ent_inst[ent_by_point], ent_point[ent_by_point]       # point-major
    per_point = np.bincount(point_p, minlength=num_points)
    sparse_cost = float(np.sum(per_point.astype(np.float64) ** 2)) * k * k * 3
    first = np.full(num_points, B, dtype=np.int64)
    last = np.zeros(num_points, dtype=np.int64)
    np.minimum.at(first, point_p, inst_p)
    np.maximum.at(last, point_p, inst_p)
    order = np.lexsort((last, first))                                        # points by first, last instance
    rank = np.empty(num_points, dtype=np.int64)
    rank[order] = np.arange(num_points)
    best = None
    for size in _CHUNK_SIZES:
        chunk = rank[point_p] // size
        window = np.unique(chunk * B + inst_p)                               # (chunk, instance) pairs
        L = np.bincount(window // B, minlength=-(-num_points // size)).astype(np.float64)
        points = np.bincount(rank // size).astype(np.float64)
        cost = float(np.sum((L * k) ** 2 * 3 * points)) + _CHUNK_OVERHEAD * L.size
        if best is None or cost < best[0]:
            best = (cost, size)
    cost, size = best
    if cost >= _GEMM_ADVANTAGE * sparse_cost:
        return ()
    pos_all = np.argsort(rank[point_p], kind="stable")                      # entries by chunk order
    bounds = np.searchsorted(rank[point_p][pos_all] // size, np.arange(-(-num_points // size) + 1))
    chunks = []
    for c in range(bounds.size - 1):
        pos = pos_all[bounds[c]:bounds[c + 1]]
        insts, row = np.unique(inst_p[pos], return_inverse=True)
        chunks.append(_Chunk(points=order[c * size:(c + 1) * size], pos=pos, entries=ent_by_point[pos],
                             row=row.ravel(), col=rank[point_p[pos]] - c * size, num_instances=insts.size,
                             columns=columns[insts].ravel()))
    return tuple(chunks)


@dataclass(frozen=True)
class _BlockType:
    """One kind of camera-side block: B instances of k dofs, columns (B, k) with -1 held."""

    name: str
    k: int
    num_instances: int
    columns: np.ndarray       # (B, k) int64, -1 held
    columns_pad: np.ndarray   # (B·k,) int64, held -> n (a discarded slot)
    obs_block: np.ndarray     # (M,) instance per observation, -1 where it touches no free dof
    obs: np.ndarray           # (Mb,) observations touching a free instance (observation order)
    inst_sum: sp.csr_matrix   # (B × Mb) those observations into their instance
    ent_sum: sp.csr_matrix    # (E × Mb) those of eliminated points into their entry
    ent_inst: np.ndarray      # (E,) entry instance (entries sorted instance-major, then point)
    ent_point: np.ndarray     # (E,) entry eliminated-point index
    ent_indptr: np.ndarray    # (B+1,) instance segments of the entries
    ent_by_point: np.ndarray  # (E,) entries sorted by point then instance
    ent_by_point_inst: np.ndarray   # (E,) their instances
    ent_by_point_point: np.ndarray  # (E,) their points
    ent_point_indptr: np.ndarray  # (Pe+1,) point segments of ``ent_by_point``
    dense: bool               # stacked densely per point (few columns)
    stack_columns: np.ndarray  # (K,) columns of the instances with free dofs, K = k·#free (dense types)
    stack_index: np.ndarray   # (E, k) flat index into a (K, Pe) stack of each entry's rows (dense types)
    chunks: tuple[_Chunk, ...]  # point chunks (many-instance types seeing dense windows), else ()

    @property
    def free_dofs(self) -> tuple[np.ndarray, np.ndarray]:
        """(F,) indices of the free dofs among the B·k rows of this type, and (F,) their columns in S."""
        flat = self.columns.ravel()
        free = np.flatnonzero(flat >= 0)
        return free, flat[free]


@dataclass(frozen=True)
class _UTerm:
    b1: int
    b2: int
    gram: _Gram
    placement: _Placement
    pos: np.ndarray           # (N,) flat index row·n + col


class SchurStructure:
    """Index arrays of the reduced system, built once from a Linearization's structure.

    Reads ``obs_point``, ``point_free``, ``num_columns`` and, per camera block, ``obs_block`` and
    ``column``; not the Jacobian values. Points are eliminated when free and observed.
    """

    def __init__(self, lin: Linearization):
        n = int(lin.num_columns)
        obs_point = np.asarray(lin.obs_point, dtype=np.int64)
        M = obs_point.shape[0]
        P = lin.point_free.shape[0]
        if M and (obs_point.min() < 0 or obs_point.max() >= P):
            raise ValueError(f"obs_point must index {P} points")
        self.num_columns = n
        self.num_points = P
        self.num_observations = M
        eliminated = np.asarray(lin.point_free, dtype=bool) & (np.bincount(obs_point, minlength=P) > 0)
        self.eliminated = np.flatnonzero(eliminated)                 # (Pe,) point indices
        Pe = self.num_eliminated = self.eliminated.size
        point_index = np.full(P, -1, dtype=np.int64)
        point_index[self.eliminated] = np.arange(Pe)
        obs_pe = point_index[obs_point]                               # (M,) -1 for held points
        with_point = np.flatnonzero(obs_pe >= 0)
        self.point_sum = _segment_matrix(obs_pe[with_point], Pe, with_point, M)

        types = []
        all_columns = []
        for block in lin.camera_blocks:
            columns = np.asarray(block.column, dtype=np.int64)
            if columns.ndim != 2 or (columns.size and columns.max() >= n):
                raise ValueError(f"camera block {block.name}: {columns.shape=} but expected (B,k) below {n}")
            B, k = columns.shape
            all_columns.append(columns[columns >= 0])
            ob = np.asarray(block.obs_block, dtype=np.int64)
            if M and ob.max() >= B:
                raise ValueError(f"camera block {block.name}: obs_block must index {B} blocks")
            has_free = np.any(columns >= 0, axis=1)
            ob = np.where((ob >= 0) & has_free[np.maximum(ob, 0)], ob, -1)
            touching = np.flatnonzero(ob >= 0)
            ent_obs = touching[obs_pe[touching] >= 0]
            keys = ob[ent_obs] * max(Pe, 1) + obs_pe[ent_obs]
            ent_keys, ent_of_obs = np.unique(keys, return_inverse=True)
            ent_inst, ent_point = ent_keys // max(Pe, 1), ent_keys % max(Pe, 1)
            ent_by_point = np.lexsort((ent_inst, ent_point))
            dense = B * k <= _DENSE_STACK_MAX
            types.append(_BlockType(
                name=block.name, k=k, num_instances=B, columns=columns,
                columns_pad=np.where(columns >= 0, columns, n).ravel(), obs_block=ob, obs=touching,
                inst_sum=_segment_matrix(ob[touching], B, np.arange(touching.size), touching.size),
                ent_sum=_segment_matrix(ent_of_obs.ravel(), ent_keys.size, np.searchsorted(touching, ent_obs),
                                        touching.size),
                ent_inst=ent_inst, ent_point=ent_point,
                ent_indptr=np.searchsorted(ent_inst, np.arange(B + 1)).astype(np.int64),
                ent_by_point=ent_by_point, ent_by_point_inst=ent_inst[ent_by_point],
                ent_by_point_point=ent_point[ent_by_point],
                ent_point_indptr=np.searchsorted(ent_point[ent_by_point], np.arange(Pe + 1)).astype(np.int64),
                dense=dense,
                stack_columns=columns[has_free].ravel(),
                stack_index=((np.cumsum(has_free) - 1)[ent_inst][:, None] * k + np.arange(k)) * Pe +
                ent_point[:, None] if dense else np.zeros((0, k), dtype=np.int64),
                chunks=() if dense else _point_chunks(ent_inst, ent_point, ent_by_point, Pe, columns)))
        used = np.concatenate(all_columns) if all_columns else np.zeros(0, np.int64)
        if np.unique(used).size != used.size:
            raise ValueError("camera blocks share reduced-system columns")
        self.types = tuple(types)

        u_terms = []
        for b1, t1 in enumerate(types):
            for b2 in range(b1, len(types)):
                t2 = types[b2]
                both = np.flatnonzero((t1.obs_block >= 0) & (t2.obs_block >= 0))
                keys, target = np.unique(t1.obs_block[both] * t2.num_instances + t2.obs_block[both],
                                         return_inverse=True)
                placement = _Placement.of_blocks(t1.columns, t2.columns, keys // t2.num_instances,
                                                 keys % t2.num_instances, mirror=b1 != b2)
                u_terms.append(_UTerm(b1, b2, _Gram(target.ravel(), both, keys.size), placement,
                                      placement.rows * n + placement.cols))
        self.u_terms = tuple(u_terms)
        self.u_pos = np.concatenate([u.pos for u in u_terms]) if u_terms else np.zeros(0, np.int64)
        self.u_rows = np.concatenate([u.placement.rows for u in u_terms]) if u_terms else np.zeros(0, np.int64)
        self.u_cols = np.concatenate([u.placement.cols for u in u_terms]) if u_terms else np.zeros(0, np.int64)

        self.pair_placements: dict[tuple[int, int], _Placement] = {}
        for b1, t1 in enumerate(types):
            for b2 in range(b1, len(types)):
                t2 = types[b2]
                if t1.dense or t2.dense:    # a dense result: one block at (0, 0), dense types compacted
                    whole = np.zeros(1, dtype=np.int64)
                    rows, cols = (t.stack_columns[None] if t.dense else t.columns.reshape(1, -1) for t in (t1, t2))
                    self.pair_placements[(b1, b2)] = _Placement.of_blocks(rows, cols, whole, whole, mirror=b1 != b2)
        # per chunk of a chunked type b1: the window of its block with itself and with each dense type
        self.chunk_windows: dict[tuple[int, int], list[_Window]] = {}
        for b1, t1 in enumerate(types):
            for b2, t2 in enumerate(types):
                if t1.chunks and (b2 == b1 or t2.dense):
                    self.chunk_windows[(b1, b2)] = [
                        _Window.of(c.columns, c.columns if b2 == b1 else t2.stack_columns, mirror=b2 != b1)
                        for c in t1.chunks]
        self._bsr_placements: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, _Placement]] = {}

    def check(self, lin: Linearization) -> None:
        """Raise ValueError when ``lin`` does not have the structure this was built from."""
        if (lin.num_columns != self.num_columns or lin.point_free.shape[0] != self.num_points
                or lin.obs_point.shape[0] != self.num_observations or len(lin.camera_blocks) != len(self.types)):
            raise ValueError("linearization structure changed between iterations")

    def bsr_placement(self, b1: int, b2: int, R: sp.bsr_matrix) -> _Placement:
        """Placement of the blocks of a product R (B1·k1 × B2·k2); cached while R's pattern is unchanged."""
        cached = self._bsr_placements.get((b1, b2))
        if cached is not None and np.array_equal(cached[0], R.indptr) and np.array_equal(cached[1], R.indices):
            return cached[2]
        t1, t2 = self.types[b1], self.types[b2]
        brow = np.repeat(np.arange(t1.num_instances), np.diff(R.indptr))
        placement = _Placement.of_blocks(t1.columns, t2.columns, brow, R.indices, mirror=b1 != b2)
        self._bsr_placements[(b1, b2)] = (R.indptr.copy(), R.indices.copy(), placement)
        return placement


@dataclass(frozen=True)
class Reduced:
    """S (n×n, dense ndarray or scipy CSR) and right-hand side (n,) at one λ, with the damped V⁻¹ (Pe,3,3)."""

    matrix: np.ndarray | sp.csr_matrix
    rhs: np.ndarray
    lam: float
    v_inverse: np.ndarray
    num_degenerate_points: int


class ReducedSystem:
    """The weighted normal-equation blocks at one linearisation, reducible at any λ.

    ``weights (M,)`` are the IRLS weights of the image observations; ``min_diagonal`` floors
    the Marquardt scaling diag(JᵀJ).
    """

    def __init__(self, structure: SchurStructure, lin: Linearization, weights: np.ndarray,
                 min_diagonal: float, max_diagonal: float = 1e32):
        structure.check(lin)
        st = self.structure = structure
        n, M, Pe = st.num_columns, st.num_observations, st.num_eliminated
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (M,):
            raise ValueError(f"{w.shape=} but expected ({M},)")
        r = np.asarray(lin.residual, dtype=np.float64)
        Jp = np.asarray(lin.point_jacobian, dtype=np.float64)
        wr = w[:, None] * r
        wJp = w[:, None, None] * Jp
        JpT = np.swapaxes(Jp, 1, 2)
        self.V = _segment_sum(st.point_sum, np.matmul(JpT, wJp))                         # (Pe,3,3)
        self.g_points = _segment_sum(st.point_sum, np.matmul(JpT, wr[:, :, None])[:, :, 0])  # (Pe,3)

        jac = [np.asarray(b.jacobian, dtype=np.float64) for b in lin.camera_blocks]
        wjac = []                          # w J with a zero row appended (the Gram's padding)
        for J in jac:
            wJ = np.empty((M + 1,) + J.shape[1:])
            np.multiply(w[:, None, None], J, out=wJ[:M])
            wJ[M] = 0.0
            wjac.append(wJ)
        U_vals = []
        for u in st.u_terms:
            blocks = u.gram(jac[u.b1], wjac[u.b2])
            U_vals.append(blocks.reshape(-1)[u.placement.sel])
        self.U_vals = np.concatenate(U_vals) if U_vals else np.zeros(0)

        g_pad = np.zeros(n + 1)
        self.W, self.W_data = [], []   # per type: W (B·k × 3Pe) with one k×3 block per entry
        for t, J in zip(st.types, jac):
            JT = np.swapaxes(np.take(J, t.obs, axis=0), 1, 2)                                 # (Mb,k,2)
            data = _segment_sum(t.ent_sum, np.matmul(JT, np.take(wJp, t.obs, axis=0)))        # (E,k,3)
            self.W_data.append(data)
            self.W.append(sp.bsr_matrix((data, t.ent_point, t.ent_indptr), shape=(t.num_instances * t.k, 3 * Pe)))
            JTr = np.matmul(JT, np.take(wr, t.obs, axis=0)[:, :, None])[:, :, 0]
            g_pad[t.columns_pad] += _segment_sum(t.inst_sum, JTr).ravel()

        self.prior_jacobian = sp.csr_matrix(lin.prior_jacobian, dtype=np.float64)
        self.prior_residual = np.asarray(lin.prior_residual, dtype=np.float64)
        self.prior_columns = np.unique(self.prior_jacobian.indices)
        self._prior_block = self.prior_jacobian[:, self.prior_columns]                        # (Q, |prior cols|)
        self.g_columns = g_pad[:n].copy()
        self.g_columns[self.prior_columns] += self._prior_block.T @ self.prior_residual
        on_diag = st.u_rows == st.u_cols
        jtj_diag = np.bincount(st.u_rows[on_diag], weights=self.U_vals[on_diag], minlength=n).astype(np.float64)
        jtj_diag[self.prior_columns] += np.asarray(self._prior_block.multiply(self._prior_block).sum(axis=0)).ravel()
        point_prior_norm = self._add_point_priors(lin)
        v_diag = np.einsum("paa->pa", self.V)
        self.column_norm = np.sqrt(jtj_diag)                           # (n,) ‖J_j‖ (weighted)
        self.point_norm = np.sqrt(v_diag)                              # (Pe,3)
        self.D_columns = np.clip(jtj_diag, min_diagonal, max_diagonal)
        self.D_points = np.clip(v_diag, min_diagonal, max_diagonal)
        self.residual_norm = float(np.sqrt(np.einsum("mi,mi->", wr, r) + self.prior_residual @ self.prior_residual
                                           + point_prior_norm))

    def _add_point_priors(self, lin: Linearization) -> float:
        """Control-point rows and held point axes into V and g_points; returns their Σr²."""
        st = self.structure
        index = np.full(st.num_points, -1, dtype=np.int64)
        index[st.eliminated] = np.arange(st.num_eliminated)
        if lin.point_axis_held is not None:
            held = np.asarray(lin.point_axis_held, dtype=bool)[st.eliminated]               # (Pe,3)
            idx = np.arange(3)
            self.V[:, idx, idx] += held            # a unit pivot: zero gradient and coupling, so δ = 0
        pe = index[lin.point_prior_point]
        use = pe >= 0
        if not use.any():
            return float(np.sum(lin.point_prior_residual ** 2))
        w = lin.point_prior_inv_sigma[use]
        for axis in range(3):                      # a loop over the 3 axes, not over points
            np.add.at(self.V[:, axis, axis], pe[use], w[:, axis] ** 2)
            np.add.at(self.g_points[:, axis], pe[use], w[:, axis] * lin.point_prior_residual[use, axis])
        return float(np.sum(lin.point_prior_residual ** 2))

    def gradient_cosine(self) -> float:
        """MINPACK's scaled gradient: max over unknowns j of |J_jᵀ r| / (‖J_j‖ ‖r‖) (0 when r = 0)."""
        if self.residual_norm == 0.0:
            return 0.0
        g = np.concatenate([self.g_columns, self.g_points.ravel()])
        norm = np.concatenate([self.column_norm, self.point_norm.ravel()])
        cosine = np.abs(g) / np.where(norm > 0, norm, np.inf) / self.residual_norm
        return float(cosine.max()) if cosine.size else 0.0

    def _pair_terms(self, v_inv: np.ndarray):
        """Yield (placement, blocks) of W_b1 V⁻¹ W_b2ᵀ for every type pair b1 ≤ b2."""
        st = self.structure
        Pe = st.num_eliminated
        YT, stacks, Y_entries = [], [], []
        for t, data in zip(st.types, self.W_data):
            if t.dense:                     # (K, Pe, 3) stack of W and (Pe, 3, K) stack of V⁻¹ Wᵀ
                K = t.stack_columns.size
                stack = np.zeros((K * Pe, 3))
                stack[t.stack_index.ravel()] = data.reshape(-1, 3)
                stack = stack.reshape(K, Pe, 3)
                stacks.append(stack)
                YT.append(np.matmul(v_inv, stack.transpose(1, 2, 0)))
                Y_entries.append(None)
            else:                           # V⁻¹ Wᵀ per entry (E,3,k), point-major
                Y = np.matmul(np.take(v_inv, t.ent_by_point_point, axis=0),
                              np.swapaxes(np.take(data, t.ent_by_point, axis=0), 1, 2))
                stacks.append(None)
                Y_entries.append(Y)
                YT.append(sp.bsr_matrix((Y, t.ent_by_point_inst, t.ent_point_indptr),
                                        shape=(3 * Pe, t.num_instances * t.k)))
        for b1, t1 in enumerate(st.types):          # pairs of dense types first: then their stacks go
            for b2 in range(b1, len(st.types)):
                if t1.dense and st.types[b2].dense:
                    yield st.pair_placements[(b1, b2)], stacks[b1].reshape(-1, 3 * Pe) @ YT[b2].reshape(3 * Pe, -1)
        del stacks
        for b1, t1 in enumerate(st.types):
            if t1.chunks:
                yield from self._chunk_terms(b1, Y_entries[b1], YT)
            for b2 in range(b1, len(st.types)):
                t2 = st.types[b2]
                if (t1.chunks and (b2 == b1 or t2.dense)) or (t2.chunks and t1.dense) or (t1.dense and t2.dense):
                    continue                # from the chunks, or done above
                if t2.dense:
                    blocks = self.W[b1] @ YT[b2].reshape(3 * Pe, -1)
                elif t1.dense:
                    blocks = (self.W[b2] @ YT[b1].reshape(3 * Pe, -1)).T
                elif b1 == b2:              # a symmetric block of S: the caller forms block rows i0…i1−1 (reduce)
                    yield None, (b1, lambda i0, i1, b=b1: _bsr_rows(self.W[b], i0, i1) @ YT[b])
                    continue
                else:
                    R = self.W[b1] @ YT[b2]
                    yield st.bsr_placement(b1, b2, R), R.data
                    continue
                yield st.pair_placements[(b1, b2)], blocks

    def _chunk_terms(self, b: int, Y: np.ndarray, YT: list):
        """Yield (placement, blocks) of W_b V⁻¹ W_bᵀ and of W_b V⁻¹ W_dᵀ (every dense type d) of a
        chunked type b, one dense GEMM per chunk; ``Y`` (E,3,k): V⁻¹ Wᵀ per entry, point-major."""
        st = self.structure
        t = st.types[b]
        k, data = t.k, self.W_data[b]
        dense = [d for d, td in enumerate(st.types) if td.dense]
        for c, chunk in enumerate(t.chunks):
            L, C = chunk.num_instances, chunk.points.size
            G = np.zeros((L, k, C, 3))                       # W of the chunk: (L·k) × (3C)
            G[chunk.row, :, chunk.col, :] = data[chunk.entries]
            H = np.zeros((C, 3, L, k))                       # V⁻¹ Wᵀ of the chunk: (3C) × (L·k)
            H[chunk.col, :, chunk.row, :] = Y[chunk.pos]
            G = G.reshape(L * k, 3 * C)
            yield st.chunk_windows[(b, b)][c], G @ H.reshape(3 * C, L * k)
            for d in dense:
                blocks = G @ YT[d][chunk.points].reshape(3 * C, -1)            # (L·k) × K
                yield st.chunk_windows[(b, d)][c], blocks

    def reduce(self, lam: float, sparse: bool) -> Reduced:
        """Assemble S = U + λD_c − W (V + λD_p)⁻¹ Wᵀ (+ priors) and its right-hand side."""
        st = self.structure
        n = st.num_columns
        Vd = self.V.copy()
        idx = np.arange(3)
        Vd[:, idx, idx] += lam * self.D_points
        v_inv, ok = symmetric_inverse_3x3(Vd)
        z = np.einsum("pab,pb->pa", v_inv, self.g_points).ravel()                             # V⁻¹ g_p
        rhs_pad = np.zeros(n + 1)
        for t, W in zip(st.types, self.W):
            rhs_pad[t.columns_pad] += W @ z
        rhs = rhs_pad[:n] - self.g_columns

        if sparse:
            rows, cols, vals = [st.u_rows, np.arange(n)], [st.u_cols, np.arange(n)], [self.U_vals, lam * self.D_columns]
            for placement, blocks in self._pair_terms(v_inv):
                if isinstance(placement, _Window):
                    for out, part in zip((rows, cols, vals), placement.triplets(blocks)):
                        out.append(part)
                    continue
                if placement is None:
                    b, product = blocks
                    R = product(0, st.types[b].num_instances)
                    placement, blocks = st.bsr_placement(b, b, R), R.data
                rows.append(placement.rows)
                cols.append(placement.cols)
                vals.append(-np.ravel(blocks)[placement.sel])
            S = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
            if self.prior_columns.size:
                S = (S + (self.prior_jacobian.T @ self.prior_jacobian)).tocsr()
        else:
            # positions are unique within U and within each W V⁻¹ Wᵀ term, not across them
            S = np.zeros((n, n))
            S_flat = S.reshape(-1)
            S_flat[st.u_pos] = self.U_vals
            for placement, blocks in self._pair_terms(v_inv):
                if isinstance(placement, _Window):
                    placement.subtract_from(S, blocks)
                    continue
                if placement is None:      # W_b V⁻¹ W_bᵀ of one block type, densified: no index arrays
                    b, product = blocks
                    t = st.types[b]
                    free, target = t.free_dofs
                    step = max(1, _ROWS_PER_PASS // t.k)          # instances per band: no full-size temporaries
                    for i0 in range(0, t.num_instances, step):
                        i1 = min(i0 + step, t.num_instances)
                        band = product(i0, i1).toarray()         # ((i1−i0)·k × B·k)
                        rows = (free >= i0 * t.k) & (free < i1 * t.k)
                        S[_square_index(target[rows], target)] -= band[free[rows] - i0 * t.k][:, free]
                    continue
                S_flat[placement.rows * n + placement.cols] -= np.ravel(blocks)[placement.sel]
            S_flat[:: n + 1] += lam * self.D_columns
            if self.prior_columns.size:
                S[np.ix_(self.prior_columns, self.prior_columns)] += (self._prior_block.T @ self._prior_block).toarray()
        return Reduced(matrix=S, rhs=rhs, lam=lam, v_inverse=v_inv, num_degenerate_points=int(np.count_nonzero(~ok)))

    def back_substitute(self, delta_columns: np.ndarray, reduced: Reduced) -> np.ndarray:
        """Point steps δp = (V + λD_p)⁻¹ (−g_p − Wᵀ δc) for all points -> (P, 3) (0 for held points)."""
        st = self.structure
        if delta_columns.shape != (st.num_columns,):
            raise ValueError(f"{delta_columns.shape=} but expected ({st.num_columns},)")
        dc_pad = np.append(delta_columns, 0.0)
        rhs = -self.g_points.ravel()
        for t, W in zip(st.types, self.W):
            rhs = rhs - W.T @ dc_pad[t.columns_pad]
        out = np.zeros((st.num_points, 3))
        out[st.eliminated] = np.einsum("pab,pb->pa", reduced.v_inverse, rhs.reshape(-1, 3))
        return out

    def predicted_decrease(self, lam: float, delta_columns: np.ndarray, delta_points: np.ndarray) -> float:
        """Decrease of the damped quadratic model, ½(−gᵀδ + λ δᵀDδ), for δ solving the damped system."""
        dp = delta_points[self.structure.eliminated]
        g_delta = self.g_columns @ delta_columns + np.einsum("pa,pa->", self.g_points, dp)
        d_delta = self.D_columns @ (delta_columns * delta_columns) + np.einsum("pa,pa->", self.D_points, dp * dp)
        return 0.5 * (lam * d_delta - g_delta)
