"""The Schur complement's compiled loops (``colmap_rig/_kernels.c``): the per-point products W_p V_p⁻¹ W_pᵀ.

Entries are (camera block instance, point) pairs, each a k×3 block of W, stored flat (row-major)
in point-major order (the entries of a point side by side). Global instances g (all block types,
numbered consecutively) own the rows of S: instance g's row band holds, for every point it sees,
the products with that point's entries at instances g' ≥ g — so the upper block triangle; :func:`target_blocks` lists these
target blocks (g, g') once per structure and :func:`coupling_blocks` sums into them. The
instances are dealt to threads round-robin; a target block is written by its row owner only,
so the threads never write the same memory.
"""

from __future__ import annotations

import numpy as np

from colmap_rig.compiled import LIBRARY, pointer, pointers, threads_for


def _i64(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.int64)


def _f64(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def target_blocks(entries) -> tuple[np.ndarray, np.ndarray, int]:
    """The block pattern of W V⁻¹ Wᵀ's upper triangle: (G+1,) row offsets, (T,) columns g' (ascending in
    each row) and the number of entry pairs summed into it, from the index arrays of ``entries``
    (:class:`colmap_rig.solve.schur.SchurStructure`'s) — O(G + T) memory, not O(pairs).
    """
    index = [_i64(a) for a in (entries.point_major_instance, entries.point_ptr, entries.point, entries.position,
                               entries.instance_ptr)]
    num_instances = index[-1].size - 1
    args = [pointer(a, np.int64) for a in index] + [num_instances]
    ptr, mark = np.zeros(num_instances + 1, dtype=np.int64), np.full(num_instances, -1, dtype=np.int64)
    num_pairs = LIBRARY.count_targets(*args, pointer(mark, np.int64), pointer(ptr, np.int64))
    np.cumsum(ptr, out=ptr)
    col = np.empty(ptr[-1], dtype=np.int64)
    mark.fill(-1)
    LIBRARY.fill_targets(*args, pointer(mark, np.int64), pointer(ptr, np.int64), pointer(col, np.int64))
    return ptr, col, int(num_pairs)


def coupling_blocks(v_inv: np.ndarray, w_point_major: np.ndarray, entries, targets, g_points: np.ndarray,
                    num_columns: int) -> tuple[np.ndarray, np.ndarray]:
    """Σ_p W_gp V_p⁻¹ W_g'pᵀ of every target block (g, g'), flat (Σ k_g·k_g',): k_g × k_g' blocks stored
    column by column; and W V⁻¹ g_p (n,), from the same products W_gp V_p⁻¹.

    v_inv (Pe,3,3); w_point_major the entries' k×3 blocks in point-major order; g_points (Pe,3);
    ``entries`` and ``targets`` the index arrays of :class:`colmap_rig.solve.schur.SchurStructure`.
    """
    out, w_v_inv_g = np.zeros(int(targets.offset[-1])), np.zeros(num_columns)
    index = [_i64(a) for a in (entries.point_major_offset, entries.point_major_instance, entries.point_ptr)]
    instance_k = _i64(entries.instance_k)
    target = [_i64(a) for a in (targets.ptr, targets.col, targets.offset)]
    columns = [_i64(a) for a in (entries.instance_columns, entries.instance_column_ptr)]
    v_inv, w_point_major, g_points = _f64(v_inv), _f64(w_point_major), _f64(g_points)
    LIBRARY.coupling_blocks(pointer(v_inv), pointer(w_point_major), *(pointer(a, np.int64) for a in index),
                            index[-1].size - 1, pointer(instance_k, np.int64), *(pointer(a, np.int64) for a in target),
                            int(entries.max_k), pointer(g_points), *(pointer(a, np.int64) for a in columns),
                            pointer(out), pointer(w_v_inv_g), threads_for(targets.num_pairs))
    return out, w_v_inv_g


def point_blocks(w: np.ndarray, r: np.ndarray, Jp: np.ndarray, jacobians: tuple, entries, point_obs_ptr: np.ndarray,
                 point_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """V = Σ wJ_pᵀJ_p (Pe,3,3), g_p = Σ wJ_pᵀr (Pe,3) and W in point-major order (Σ3k,) — the blocks
    of every eliminated point from its observations ``point_obs`` (segments ``point_obs_ptr``).

    w (M,) weights, r (M,2), Jp (M,2,3), jacobians: per block type (M,2,k) C-contiguous.
    """
    Pe = point_obs_ptr.size - 1
    V, g = np.zeros((Pe, 3, 3)), np.zeros((Pe, 3))
    W = np.zeros(entries.size)
    w, r, Jp = _f64(w), _f64(r), _f64(Jp)
    jacobians = tuple(_f64(J) for J in jacobians)
    k = np.array([J.shape[2] for J in jacobians], dtype=np.int64)
    obs_entry, point_obs_ptr, point_obs = _i64(entries.obs_entry), _i64(point_obs_ptr), _i64(point_obs)
    offset = _i64(entries.point_major_offset)
    LIBRARY.point_blocks(pointer(w), pointer(r), pointer(Jp), len(jacobians), pointers(jacobians),
                         pointer(k, np.int64), pointer(obs_entry, np.int64), w.size, pointer(point_obs_ptr, np.int64),
                         pointer(point_obs, np.int64), Pe, pointer(offset, np.int64), pointer(V), pointer(g),
                         pointer(W), threads_for(w.size * (1 + len(jacobians))))   # V and a W block per type
    return V, g, W


def column_gradient(w: np.ndarray, r: np.ndarray, jacobians: tuple, entries, num_columns: int) -> np.ndarray:
    """g_c = Σ Jᵀ(w r) over the camera-side columns (n,); w (M,) weights, r (M,2) residuals (w r is
    formed per observation, not as an (M,2) array)."""
    out = np.zeros(num_columns)
    w, r = _f64(w), _f64(r)
    jacobians = tuple(_f64(J) for J in jacobians)
    k = np.array([J.shape[2] for J in jacobians], dtype=np.int64)
    index = [_i64(a) for a in (entries.obs_instance, entries.instance_columns, entries.instance_column_ptr)]
    LIBRARY.column_gradient(pointer(w), pointer(r), r.shape[0], len(jacobians), pointers(jacobians),
                            pointer(k, np.int64), *(pointer(a, np.int64) for a in index), pointer(out))
    return out


def _w_product(w_point_major: np.ndarray, entries, transpose: bool, by_point: np.ndarray,
               by_column: np.ndarray) -> None:
    index = [_i64(a) for a in (entries.point_major_offset, entries.point_major_instance, entries.point_ptr)]
    columns = [_i64(a) for a in (entries.instance_columns, entries.instance_column_ptr)]
    w_point_major = _f64(w_point_major)
    LIBRARY.w_product(pointer(w_point_major), *(pointer(a, np.int64) for a in index), index[2].size - 1,
                      *(pointer(a, np.int64) for a in columns), int(transpose), pointer(by_point), pointer(by_column))


def w_times(w_point_major: np.ndarray, entries, z: np.ndarray, num_columns: int) -> np.ndarray:
    """W z for z (Pe,3) -> (n,)."""
    out = np.zeros(num_columns)
    _w_product(w_point_major, entries, False, _f64(z), out)
    return out


def w_transpose_times(w_point_major: np.ndarray, entries, x: np.ndarray) -> np.ndarray:
    """Wᵀ x for x (n,) -> (Pe,3)."""
    out = np.zeros((entries.point_ptr.size - 1, 3))
    _w_product(w_point_major, entries, True, out, _f64(x))
    return out


def _place_blocks(blocks: np.ndarray, entries, targets, S: np.ndarray | None, rows: np.ndarray, cols: np.ndarray,
                  values: np.ndarray) -> None:
    target = [_i64(a) for a in (targets.ptr, targets.col, targets.offset, targets.triplet_offset)]
    instance_k = _i64(entries.instance_k)
    columns = [_i64(a) for a in (entries.instance_columns, entries.instance_column_ptr)]
    blocks = _f64(blocks)
    dense = S if S is not None else np.zeros((0, 0))
    LIBRARY.place_blocks(pointer(blocks), *(pointer(a, np.int64) for a in target), pointer(instance_k, np.int64),
                         instance_k.size, *(pointer(a, np.int64) for a in columns), int(S is not None),
                         pointer(dense), dense.shape[0], pointer(rows, np.int64), pointer(cols, np.int64),
                         pointer(values), threads_for(blocks.size))


def subtract_from_dense(S: np.ndarray, blocks: np.ndarray, entries, targets) -> None:
    """S (n×n) −= the target blocks of :func:`coupling_blocks` and their mirror images (held dofs skipped)."""
    if S.ndim != 2 or S.shape[0] != S.shape[1]:
        raise ValueError(f"{S.shape=} but expected (n,n)")
    none_i = np.zeros(0, np.int64)
    _place_blocks(blocks, entries, targets, S, none_i, none_i, np.zeros(0))


def negated_triplets(blocks: np.ndarray, entries, targets) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows, cols, −values) of the target blocks and their mirror images on free dofs, for a sparse S."""
    size = int(targets.triplet_offset[-1])
    rows, cols, values = np.empty(size, dtype=np.int64), np.empty(size, dtype=np.int64), np.empty(size)
    _place_blocks(blocks, entries, targets, None, rows, cols, values)
    return rows, cols, values


def gram_blocks(J1: np.ndarray, J2: np.ndarray, w: np.ndarray, ptr: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """Σ w J1ᵀ J2 over the observations ``obs`` of each target (segments ``ptr`` (T+1,)) -> (T, k1, k2).

    J1 (M,2,k1), J2 (M,2,k2), w (M,).
    """
    out = np.zeros((ptr.size - 1, J1.shape[2], J2.shape[2]))
    J1, J2, w, ptr, obs = _f64(J1), _f64(J2), _f64(w), _i64(ptr), _i64(obs)
    LIBRARY.gram_blocks(pointer(J1), J1.shape[2], pointer(J2), J2.shape[2], pointer(w), pointer(ptr, np.int64),
                        ptr.size - 1, pointer(obs, np.int64), pointer(out), threads_for(obs.size))
    return out
