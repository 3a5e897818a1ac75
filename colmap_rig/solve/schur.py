"""The reduced camera system: points eliminated by the Schur complement (Brown's camera reduction).

Normal equations of the (IRLS-weighted, damped) linearisation, camera-side columns c and points p:

    [U + λD_c   W      ] [δc]     [g_c]
    [Wᵀ         V + λD_p] [δp] = − [g_p],     S = U + λD_c − W (V + λD_p)⁻¹ Wᵀ

Assembled directly from per-observation blocks, with every index array built once per problem
structure (:class:`SchurStructure`). Camera-side blocks come in types (frames, sensors,
intrinsics, …) of B instances × k dofs; all instances of all types are numbered globally.

- U: the observations of each target block (instance pair) summed by a compiled loop over targets.
- W: one k×3 block per *entry*, an (instance, point) pair summing the observations of a point
  that share the instance (several sensors seeing a point in one frame share its frame block).
- W V⁻¹ Wᵀ: the compiled loop of :mod:`colmap_rig.solve.kernels` over the entries of each
  instance and the later entries of the same point, into the upper-triangle target blocks
  (g, g') found once per structure; a second compiled loop subtracts them (and their mirror
  images) from a dense S, or lists them as the triplets of a sparse one.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from colmap_rig.indexsets import distinct, stable_order, unique_inverse
from colmap_rig.problem.linearization import Linearization
from colmap_rig.solve.linear import mirror_upper
from colmap_rig.solve.kernels import (column_gradient, coupling_blocks, gram_blocks, negated_triplets, point_blocks,
                                      subtract_from_dense, target_blocks, w_transpose_times)

if TYPE_CHECKING:
    import scipy.sparse as sp

_DEGENERATE_POINT_RCOND = 1e-12   # det of the diagonally normalised 3×3 point block below this: not eliminated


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


@dataclass(frozen=True)
class _BlockType:
    """One kind of camera-side block: B instances of k dofs, columns (B, k) with -1 held."""

    name: str
    k: int
    num_instances: int
    columns: np.ndarray       # (B, k) int64, -1 held
    obs_block: np.ndarray     # (M,) instance per observation, -1 where it touches no free dof
    ent_inst: np.ndarray      # (E,) entry instance (entries sorted instance-major, then point)
    ent_point: np.ndarray     # (E,) entry eliminated-point index


@dataclass(frozen=True)
class _Entries:
    """The entries of all block types, numbered type after type (each instance-major), with their
    global instance g (types' instances numbered consecutively); their W blocks are kept in
    point-major order (by point, then g), a flat array of ``size`` elements."""

    point: np.ndarray         # (E,) eliminated-point index
    position: np.ndarray      # (E,) place of each entry in the point-major order
    instance_ptr: np.ndarray  # (G+1,) entry segments of the instances
    point_ptr: np.ndarray     # (Pe+1,) point segments of the point-major order
    point_major_instance: np.ndarray  # (E,) g of the point-major entries
    point_major_offset: np.ndarray    # (E,) start of their k×3 blocks in the point-major W array
    instance_k: np.ndarray    # (G,) dofs of each instance
    instance_columns: np.ndarray      # (Σk,) S columns of every instance's dofs, -1 held
    instance_column_ptr: np.ndarray   # (G+1,) their segments
    obs_instance: np.ndarray  # (T, M) global instance of each observation per block type, -1 none
    obs_entry: np.ndarray     # (T, M) point-major entry of each observation per type, -1 none (held point)
    size: int
    max_k: int


@dataclass(frozen=True)
class _Targets:
    """Upper-triangle blocks (g, g') of W V⁻¹ Wᵀ: row segments ``ptr`` (G+1,), columns ``col`` (T,),
    flat value offsets ``offset`` (T+1,) of k_g × k_g' blocks stored column by column, ``triplet_offset``
    (T+1,) of their entries on free dofs, mirror images included, in a sparse S's triplets;
    ``num_pairs``: the entry pairs summed into them."""

    ptr: np.ndarray
    col: np.ndarray
    offset: np.ndarray
    triplet_offset: np.ndarray
    num_pairs: int

    @staticmethod
    def of(entries: _Entries) -> "_Targets":
        G = entries.instance_k.size
        ptr, col, num_pairs = target_blocks(entries)
        row = np.repeat(np.arange(G), np.diff(ptr))
        k_row, k_col = entries.instance_k[row], entries.instance_k[col]
        free_sum = np.concatenate([[0], np.cumsum(entries.instance_columns >= 0)])
        free = free_sum[entries.instance_column_ptr[1:]] - free_sum[entries.instance_column_ptr[:-1]]   # (G,)
        triplets = free[row] * free[col] * np.where(row == col, 1, 2)
        return _Targets(ptr=ptr, col=col, offset=np.concatenate([[0], np.cumsum(k_row * k_col)]).astype(np.int64),
                        triplet_offset=np.concatenate([[0], np.cumsum(triplets)]).astype(np.int64),
                        num_pairs=num_pairs)


@dataclass(frozen=True)
class _SparseLayout:
    """A sparse S's CSR pattern (sorted, explicit zeros kept) and the place of each triplet in it."""

    indptr: np.ndarray
    indices: np.ndarray
    position: np.ndarray
    prior_rows: np.ndarray
    prior_cols: np.ndarray


@dataclass(frozen=True)
class _UTerm:
    b1: int
    b2: int
    ptr: np.ndarray           # (T+1,) observation segments of the target blocks
    obs: np.ndarray           # (N,) observations touching both blocks, by target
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
        self.point_obs = with_point[stable_order(obs_pe[with_point], Pe)]    # observations by point
        self.point_obs_ptr = np.searchsorted(obs_pe[self.point_obs], np.arange(Pe + 1)).astype(np.int64)

        types, entry_obs = [], []
        for block in lin.camera_blocks:
            columns = np.asarray(block.column, dtype=np.int64)
            if columns.ndim != 2 or (columns.size and columns.max() >= n):
                raise ValueError(f"camera block {block.name}: {columns.shape=} but expected (B,k) below {n}")
            B, k = columns.shape
            ob = np.asarray(block.obs_block, dtype=np.int64)
            if M and ob.max() >= B:
                raise ValueError(f"camera block {block.name}: obs_block must index {B} blocks")
            has_free = np.any(columns >= 0, axis=1)
            ob = np.where((ob >= 0) & has_free[np.maximum(ob, 0)], ob, -1)
            ent_obs = np.flatnonzero((ob >= 0) & (obs_pe >= 0))
            keys = ob[ent_obs] * max(Pe, 1) + obs_pe[ent_obs]
            ent_keys, ent_of_obs = unique_inverse(keys, B * max(Pe, 1))
            entry_obs.append((ent_obs, ent_of_obs))
            types.append(_BlockType(name=block.name, k=k, num_instances=B, columns=columns, obs_block=ob,
                                    ent_inst=ent_keys // max(Pe, 1), ent_point=ent_keys % max(Pe, 1)))
        used = np.concatenate([t.columns[t.columns >= 0] for t in types]) if types else np.zeros(0, np.int64)
        if distinct(used).size != used.size:
            raise ValueError("camera blocks share reduced-system columns")
        self.num_types = len(types)    # the types' per-observation arrays are not kept: entries has them
        self.entries = self._entries(types, entry_obs, Pe, M)
        self.targets = _Targets.of(self.entries)

        u_terms = []
        for b1, t1 in enumerate(types):
            for b2 in range(b1, len(types)):
                t2 = types[b2]
                both = np.flatnonzero((t1.obs_block >= 0) & (t2.obs_block >= 0))
                keys, target = unique_inverse(t1.obs_block[both] * t2.num_instances + t2.obs_block[both],
                                              t1.num_instances * t2.num_instances)
                placement = _Placement.of_blocks(t1.columns, t2.columns, keys // t2.num_instances,
                                                 keys % t2.num_instances, mirror=b1 != b2)
                ptr = np.concatenate([[0], np.cumsum(np.bincount(target, minlength=keys.size))])
                u_terms.append(_UTerm(b1, b2, ptr, both[stable_order(target, keys.size)], placement,
                                      placement.rows * n + placement.cols))
        self.u_terms = tuple(u_terms)
        self.u_pos = np.concatenate([u.pos for u in u_terms]) if u_terms else np.zeros(0, np.int64)
        self.u_rows = np.concatenate([u.placement.rows for u in u_terms]) if u_terms else np.zeros(0, np.int64)
        self.u_cols = np.concatenate([u.placement.cols for u in u_terms]) if u_terms else np.zeros(0, np.int64)

    @staticmethod
    def _entries(types: list[_BlockType], entry_obs: list[tuple[np.ndarray, np.ndarray]], num_eliminated: int,
                 num_observations: int) -> _Entries:
        """Global entries from each type's entries and (observations, their entry) ``entry_obs``."""
        B = np.array([t.num_instances for t in types], dtype=np.int64)
        first_instance = np.cumsum(B) - B
        E = np.array([t.ent_inst.size for t in types], dtype=np.int64)
        first_entry = np.cumsum(E) - E
        instance = np.concatenate([t.ent_inst + g0 for t, g0 in zip(types, first_instance)] or [np.zeros(0, np.int64)])
        point = np.concatenate([t.ent_point for t in types] or [np.zeros(0, np.int64)])
        instance_k = np.repeat([t.k for t in types], B).astype(np.int64)
        G = int(B.sum())
        point_order = stable_order(point * G + instance, num_eliminated * G)        # by point, then instance
        position = np.empty_like(point_order)
        position[point_order] = np.arange(point_order.size)
        pm_size = 3 * instance_k[instance[point_order]]
        obs_instance = np.full((len(types), num_observations), -1, dtype=np.int64)
        obs_entry = np.full((len(types), num_observations), -1, dtype=np.int64)
        for b, (t, (obs, ent)) in enumerate(zip(types, entry_obs)):      # a loop over block types (a handful)
            obs_instance[b] = np.where(t.obs_block >= 0, t.obs_block + first_instance[b], -1)
            obs_entry[b, obs] = position[first_entry[b] + ent]
        return _Entries(
            point=point, position=position,
            instance_ptr=np.searchsorted(instance, np.arange(G + 1)).astype(np.int64),
            point_ptr=np.searchsorted(point[point_order], np.arange(num_eliminated + 1)).astype(np.int64),
            point_major_instance=instance[point_order], point_major_offset=(np.cumsum(pm_size) - pm_size),
            instance_k=instance_k,
            instance_columns=np.concatenate([t.columns.ravel() for t in types] or [np.zeros(0, np.int64)]),
            instance_column_ptr=np.concatenate([[0], np.cumsum(instance_k)]).astype(np.int64),
            obs_instance=obs_instance, obs_entry=obs_entry, size=int(pm_size.sum()),
            max_k=int(instance_k.max()) if G else 1)

    def sparse_layout(self, c_rows: np.ndarray, c_cols: np.ndarray, prior_rows: np.ndarray,
                      prior_cols: np.ndarray) -> "_SparseLayout":
        """The CSR pattern of a sparse S from its triplets (U, the diagonal, the coupling blocks ``c_*``, the
        priors ``prior_*``) and each triplet's place in it; computed once while the prior pattern stays
        (the others are fixed by the structure): S's values are then one bincount per reduction."""
        cached = getattr(self, "_layout", None)
        if cached is not None and np.array_equal(cached.prior_rows, prior_rows) and \
                np.array_equal(cached.prior_cols, prior_cols):
            return cached
        n = self.num_columns
        keys = np.concatenate([self.u_rows * n + self.u_cols, np.arange(n) * (n + 1), c_rows * n + c_cols,
                               np.asarray(prior_rows, np.int64) * n + prior_cols])
        unique, position = np.unique(keys, return_inverse=True)
        self._layout = _SparseLayout(indptr=np.searchsorted(unique, np.arange(n + 1) * n).astype(np.int32),
                                     indices=(unique % n).astype(np.int32), position=position.ravel(),
                                     prior_rows=np.array(prior_rows), prior_cols=np.array(prior_cols))
        return self._layout

    def check(self, lin: Linearization) -> None:
        """Raise ValueError when ``lin`` does not have the structure this was built from."""
        if (lin.num_columns != self.num_columns or lin.point_free.shape[0] != self.num_points
                or lin.obs_point.shape[0] != self.num_observations or len(lin.camera_blocks) != self.num_types):
            raise ValueError("linearization structure changed between iterations")


@dataclass(frozen=True)
class Reduced:
    """S (n×n, dense ndarray or scipy CSR) and right-hand side (n,) at one λ, with the damped V⁻¹ (Pe,3,3).

    ``stored``: S, or a function that rebuilds it (the undamped dense S the solver keeps at the solution
    shares its memory with its factor: ``Factorization.matrix``); ``matrix`` is S either way."""

    stored: np.ndarray | sp.csr_matrix | Callable[[], np.ndarray]
    rhs: np.ndarray
    lam: float
    v_inverse: np.ndarray
    num_degenerate_points: int

    @property
    def matrix(self) -> np.ndarray | sp.csr_matrix:
        return self.stored() if callable(self.stored) else self.stored


class ReducedSystem:
    """The weighted normal-equation blocks at one linearisation, reducible at any λ.

    ``weights (M,)`` are the IRLS weights of the image observations; ``min_diagonal`` floors
    the Marquardt scaling diag(JᵀJ).
    """

    def __init__(self, structure: SchurStructure, lin: Linearization, weights: np.ndarray,
                 min_diagonal: float, max_diagonal: float = 1e32):
        structure.check(lin)
        st = self.structure = structure
        n, M = st.num_columns, st.num_observations
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (M,):
            raise ValueError(f"{w.shape=} but expected ({M},)")
        r = np.ascontiguousarray(lin.residual, dtype=np.float64)
        Jp = np.ascontiguousarray(lin.point_jacobian, dtype=np.float64)
        jac = tuple(np.ascontiguousarray(b.jacobian, dtype=np.float64) for b in lin.camera_blocks)
        self.V, self.g_points, self.w_point_major = point_blocks(w, r, Jp, jac, st.entries, st.point_obs_ptr,
                                                                 st.point_obs)
        U_vals = []
        for u in st.u_terms:
            blocks = gram_blocks(jac[u.b1], jac[u.b2], w, u.ptr, u.obs)
            U_vals.append(blocks.reshape(-1)[u.placement.sel])
        self.U_vals = np.concatenate(U_vals) if U_vals else np.zeros(0)
        self.g_columns = column_gradient(w, r, jac, st.entries, n)

        self.prior_residual = np.asarray(lin.prior_residual, dtype=np.float64)
        self.prior_jacobian = self._prior_block = None       # no prior rows: no scipy.sparse
        self.prior_columns = np.zeros(0, np.int64)
        if lin.prior_jacobian is not None:
            import scipy.sparse as sp

            self.prior_jacobian = sp.csr_matrix(lin.prior_jacobian, dtype=np.float64)
            self.prior_columns = distinct(self.prior_jacobian.indices)
            self._prior_block = self.prior_jacobian[:, self.prior_columns]                    # (Q, |prior cols|)
        on_diag = st.u_rows == st.u_cols
        jtj_diag = np.bincount(st.u_rows[on_diag], weights=self.U_vals[on_diag], minlength=n).astype(np.float64)
        if self.prior_columns.size:            # (scipy's sparse calls cost ~0.7 ms even for no rows)
            self.g_columns[self.prior_columns] += self._prior_block.T @ self.prior_residual
            jtj_diag[self.prior_columns] += np.asarray(self._prior_block.multiply(self._prior_block).sum(axis=0)).ravel()
        point_prior_norm = self._add_point_priors(lin)
        v_diag = np.einsum("paa->pa", self.V)
        self.column_norm = np.sqrt(jtj_diag)                           # (n,) ‖J_j‖ (weighted)
        self.point_norm = np.sqrt(v_diag)                              # (Pe,3)
        self.D_columns = np.clip(jtj_diag, min_diagonal, max_diagonal)
        self.D_points = np.clip(v_diag, min_diagonal, max_diagonal)
        self.residual_norm = float(np.sqrt(np.einsum("m,mi,mi->", w, r, r) + self.prior_residual @ self.prior_residual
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

    def w_rows(self, points: slice = slice(None)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The rows of W on free columns of the eliminated points ``points`` (a range; all by default):
        eliminated point (R,), column (R,) and values (R,3), point-major."""
        e = self.structure.entries
        p0, p1, _ = points.indices(e.point_ptr.size - 1)
        lo, hi = e.point_ptr[p0], e.point_ptr[p1]
        instance = e.point_major_instance[lo:hi]
        k = e.instance_k[instance]                                               # (E,) dofs per entry
        entry = np.repeat(np.arange(k.size), k)
        dof = np.arange(entry.size) - np.repeat(np.cumsum(k) - k, k)
        column = e.instance_columns[e.instance_column_ptr[instance[entry]] + dof]
        point = np.repeat(np.repeat(np.arange(p0, p1), np.diff(e.point_ptr[p0:p1 + 1])), k)
        start = e.point_major_offset[lo:hi][entry] + 3 * dof
        free = column >= 0
        return point[free], column[free], self.w_point_major[start[free, None] + np.arange(3)]

    def w_rows_before(self) -> np.ndarray:
        """(Pe+1,) rows of W before each eliminated point, point-major (held columns' rows counted): an
        upper bound on what :meth:`w_rows` returns for a range of points."""
        e = self.structure.entries
        rows = np.concatenate([[0], np.cumsum(e.instance_k[e.point_major_instance])])
        return rows[e.point_ptr]

    def reduce(self, lam: float, sparse: bool) -> Reduced:
        """Assemble S = U + λD_c − W (V + λD_p)⁻¹ Wᵀ (+ priors) and its right-hand side."""
        st = self.structure
        n = st.num_columns
        Vd = self.V.copy()
        idx = np.arange(3)
        Vd[:, idx, idx] += lam * self.D_points
        v_inv, ok = symmetric_inverse_3x3(Vd)
        coupling, w_v_inv_g = coupling_blocks(v_inv, self.w_point_major, st.entries, st.targets, self.g_points, n)
        rhs = w_v_inv_g - self.g_columns
        if sparse:
            import scipy.sparse as sp

            c_rows, c_cols, c_vals = negated_triplets(coupling, st.entries, st.targets)
            # the priors as triplets too (a sparse sum would drop exact zeros): the pattern, and so the
            # sparse Cholesky's analysis, stays the same at every λ and iteration
            prior = (self.prior_jacobian.T @ self.prior_jacobian).tocoo() if self.prior_columns.size else \
                sp.coo_matrix((n, n))
            layout = st.sparse_layout(c_rows, c_cols, prior.row, prior.col)
            values = np.bincount(layout.position, minlength=layout.indices.size,
                                 weights=np.concatenate([self.U_vals, lam * self.D_columns, c_vals, prior.data]))
            S = sp.csr_matrix((values, layout.indices, layout.indptr), shape=(n, n), copy=False)
            S.has_sorted_indices = True
        else:
            S = np.zeros((n, n))
            S_flat = S.reshape(-1)
            S_flat[st.u_pos] = self.U_vals                   # positions are unique within U
            subtract_from_dense(S, coupling, st.entries, st.targets)
            S_flat[:: n + 1] += lam * self.D_columns
            if self.prior_columns.size:
                S[np.ix_(self.prior_columns, self.prior_columns)] += (self._prior_block.T @ self._prior_block).toarray()
            mirror_upper(S)      # exactly symmetric (the factor reads the upper triangle; so does Factorization.matrix)
        return Reduced(stored=S, rhs=rhs, lam=lam, v_inverse=v_inv, num_degenerate_points=int(np.count_nonzero(~ok)))

    def back_substitute(self, delta_columns: np.ndarray, reduced: Reduced) -> np.ndarray:
        """Point steps δp = (V + λD_p)⁻¹ (−g_p − Wᵀ δc) for all points -> (P, 3) (0 for held points)."""
        st = self.structure
        if delta_columns.shape != (st.num_columns,):
            raise ValueError(f"{delta_columns.shape=} but expected ({st.num_columns},)")
        rhs = -self.g_points - w_transpose_times(self.w_point_major, st.entries, delta_columns)
        out = np.zeros((st.num_points, 3))
        out[st.eliminated] = np.einsum("pab,pb->pa", reduced.v_inverse, rhs)
        return out

    def predicted_decrease(self, lam: float, delta_columns: np.ndarray, delta_points: np.ndarray) -> float:
        """Decrease of the damped quadratic model, ½(−gᵀδ + λ δᵀDδ), for δ solving the damped system."""
        dp = delta_points[self.structure.eliminated]
        g_delta = self.g_columns @ delta_columns + np.einsum("pa,pa->", self.g_points, dp)
        d_delta = self.D_columns @ (delta_columns * delta_columns) + np.einsum("pa,pa->", self.D_points, dp * dp)
        return 0.5 * (lam * d_delta - g_delta)
