"""Compiled loops of the Schur complement (numba): the per-point products W_p V_p⁻¹ W_pᵀ.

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
from numba import prange

from colmap_rig.compiled import jit, threads_for


@jit()
def _count_pairs(point_major_instance, point_ptr, num_instances):
    """(G+1,) offsets of the pair lists of each instance: Σ over its entries of the entries at or after it."""
    counts = np.zeros(num_instances + 1, dtype=np.int64)
    for p in range(point_ptr.size - 1):
        start, end = point_ptr[p], point_ptr[p + 1]
        for q in range(start, end):
            counts[point_major_instance[q] + 1] += end - q
    return np.cumsum(counts)


@jit()
def _fill_pairs(point_major_instance, point_ptr, offsets):
    """The instance g' of every pair (row instance g, later entry of the same point), grouped by g."""
    fill = offsets[:-1].copy()
    out = np.empty(offsets[-1], dtype=np.int64)
    for p in range(point_ptr.size - 1):
        start, end = point_ptr[p], point_ptr[p + 1]
        for q in range(start, end):
            g = point_major_instance[q]
            for r in range(q, end):
                out[fill[g]] = point_major_instance[r]
                fill[g] += 1
    return out


def target_blocks(point_major_instance: np.ndarray, point_ptr: np.ndarray,
                  num_instances: int) -> tuple[np.ndarray, np.ndarray, int]:
    """The block pattern of W V⁻¹ Wᵀ's upper triangle: (G+1,) row offsets, (T,) sorted columns g'
    and the number of entry pairs summed into it.

    point_major_instance (E,): the global instance of the entries sorted by point, then instance;
    point_ptr (Pe+1,) their point segments.
    """
    offsets = _count_pairs(point_major_instance, point_ptr, num_instances)
    partner = _fill_pairs(point_major_instance, point_ptr, offsets)
    row = np.repeat(np.arange(num_instances, dtype=np.int64), np.diff(offsets))
    keys = np.unique(row * num_instances + partner)
    target_row, target_col = keys // num_instances, keys % num_instances
    target_ptr = np.searchsorted(target_row, np.arange(num_instances + 1)).astype(np.int64)
    return target_ptr, target_col, int(offsets[-1])


@jit(parallel=True, fastmath=True)
def _coupling_blocks(v_inv, w_point_major, point_major_offset, point_major_instance, entry_point, entry_position,
                     instance_entry_ptr, point_ptr, instance_k, target_ptr, target_col, target_offset, max_k,
                     out, num_chunks):
    num_instances = instance_k.size
    for c in prange(num_chunks):
        y = np.empty((max_k, 3))
        for g in range(c, num_instances, num_chunks):
            ka = instance_k[g]
            for e in range(instance_entry_ptr[g], instance_entry_ptr[g + 1]):
                p = entry_point[e]
                qa = entry_position[e]
                wa = point_major_offset[qa]
                for i in range(ka):                 # y = W_e V_p⁻¹ (ka × 3)
                    w0, w1, w2 = w_point_major[wa + 3 * i], w_point_major[wa + 3 * i + 1], w_point_major[wa + 3 * i + 2]
                    for b in range(3):
                        y[i, b] = w0 * v_inv[p, 0, b] + w1 * v_inv[p, 1, b] + w2 * v_inv[p, 2, b]
                if ka == 6:                         # poses: y in registers (6 × 6 blocks, the hot case)
                    y00, y01, y02, y10, y11, y12 = y[0, 0], y[0, 1], y[0, 2], y[1, 0], y[1, 1], y[1, 2]
                    y20, y21, y22, y30, y31, y32 = y[2, 0], y[2, 1], y[2, 2], y[3, 0], y[3, 1], y[3, 2]
                    y40, y41, y42, y50, y51, y52 = y[4, 0], y[4, 1], y[4, 2], y[5, 0], y[5, 1], y[5, 2]
                t = target_ptr[g]
                for q in range(qa, point_ptr[p + 1]):
                    gb = point_major_instance[q]
                    while target_col[t] != gb:      # both ascending in g': a merge, not a search
                        t += 1
                    kb = instance_k[gb]
                    wb = point_major_offset[q]
                    o = target_offset[t]
                    if ka == 6 and kb == 6:
                        for j in range(6):
                            a0 = w_point_major[wb + 3 * j]
                            a1, a2 = w_point_major[wb + 3 * j + 1], w_point_major[wb + 3 * j + 2]
                            out[o + j] += y00 * a0 + y01 * a1 + y02 * a2
                            out[o + 6 + j] += y10 * a0 + y11 * a1 + y12 * a2
                            out[o + 12 + j] += y20 * a0 + y21 * a1 + y22 * a2
                            out[o + 18 + j] += y30 * a0 + y31 * a1 + y32 * a2
                            out[o + 24 + j] += y40 * a0 + y41 * a1 + y42 * a2
                            out[o + 30 + j] += y50 * a0 + y51 * a1 + y52 * a2
                        continue
                    for i in range(ka):
                        ya, yb, yc = y[i, 0], y[i, 1], y[i, 2]
                        for j in range(kb):
                            out[o + i * kb + j] += (ya * w_point_major[wb + 3 * j] + yb * w_point_major[wb + 3 * j + 1]
                                                    + yc * w_point_major[wb + 3 * j + 2])


def coupling_blocks(v_inv: np.ndarray, w_point_major: np.ndarray, entries, targets) -> np.ndarray:
    """Σ_p W_gp V_p⁻¹ W_g'pᵀ of every target block (g, g'), flat (Σ k_g·k_g',) row-major blocks.

    v_inv (Pe,3,3); w_point_major the entries' k×3 blocks in point-major order; ``entries`` and
    ``targets`` the index arrays of :class:`colmap_rig.solve.schur.SchurStructure`.
    """
    out = np.zeros(int(targets.offset[-1]))
    with threads_for(targets.num_pairs) as threads:
        _coupling_blocks(v_inv, w_point_major, entries.point_major_offset, entries.point_major_instance,
                         entries.point, entries.position, entries.instance_ptr, entries.point_ptr, entries.instance_k,
                         targets.ptr, targets.col, targets.offset, entries.max_k, out, threads)
    return out


@jit(parallel=True, fastmath=True)
def _point_blocks(w, r, Jp, jacobians, obs_entry, point_obs_ptr, point_obs, point_major_offset, V, g_points,
                  w_point_major):
    for p in prange(V.shape[0]):                        # contiguous ranges of points per thread
        for s in range(point_obs_ptr[p], point_obs_ptr[p + 1]):
            m = point_obs[s]
            wm = w[m]
            for a in range(3):
                u0, u1 = wm * Jp[m, 0, a], wm * Jp[m, 1, a]
                g_points[p, a] += u0 * r[m, 0] + u1 * r[m, 1]
                for b in range(3):
                    V[p, a, b] += u0 * Jp[m, 0, b] + u1 * Jp[m, 1, b]
            for t in range(len(jacobians)):
                q = obs_entry[t, m]
                if q < 0:
                    continue
                J = jacobians[t]
                o = point_major_offset[q]
                for i in range(J.shape[2]):
                    u0, u1 = wm * J[m, 0, i], wm * J[m, 1, i]
                    for b in range(3):
                        w_point_major[o + 3 * i + b] += u0 * Jp[m, 0, b] + u1 * Jp[m, 1, b]


def point_blocks(w: np.ndarray, r: np.ndarray, Jp: np.ndarray, jacobians: tuple, entries, point_obs_ptr: np.ndarray,
                 point_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """V = Σ wJ_pᵀJ_p (Pe,3,3), g_p = Σ wJ_pᵀr (Pe,3) and W in point-major order (Σ3k,) — the blocks
    of every eliminated point from its observations ``point_obs`` (segments ``point_obs_ptr``).

    w (M,) weights, r (M,2), Jp (M,2,3), jacobians: per block type (M,2,k) C-contiguous.
    """
    Pe = point_obs_ptr.size - 1
    V, g = np.zeros((Pe, 3, 3)), np.zeros((Pe, 3))
    W = np.zeros(entries.size)
    with threads_for(w.size):
        _point_blocks(w, r, Jp, jacobians, entries.obs_entry, point_obs_ptr, point_obs, entries.point_major_offset,
                      V, g, W)
    return V, g, W


@jit()
def _column_gradient(wr, jacobians, obs_instance, instance_columns, instance_column_ptr, out):
    for t in range(len(jacobians)):
        J = jacobians[t]
        for m in range(wr.shape[0]):
            g = obs_instance[t, m]
            if g < 0:
                continue
            c0 = instance_column_ptr[g]
            for i in range(J.shape[2]):
                col = instance_columns[c0 + i]
                if col >= 0:
                    out[col] += J[m, 0, i] * wr[m, 0] + J[m, 1, i] * wr[m, 1]


def column_gradient(wr: np.ndarray, jacobians: tuple, entries, num_columns: int) -> np.ndarray:
    """g_c = Σ Jᵀ(w r) over the camera-side columns (n,); wr (M,2) weighted residuals."""
    out = np.zeros(num_columns)
    _column_gradient(wr, jacobians, entries.obs_instance, entries.instance_columns, entries.instance_column_ptr, out)
    return out


@jit()
def _w_product(w_point_major, point_major_offset, point_major_instance, point_ptr, instance_columns,
               instance_column_ptr, transpose, by_point, by_column):
    for p in range(point_ptr.size - 1):
        for q in range(point_ptr[p], point_ptr[p + 1]):
            g = point_major_instance[q]
            o = point_major_offset[q]
            c0 = instance_column_ptr[g]
            for i in range(instance_column_ptr[g + 1] - c0):
                col = instance_columns[c0 + i]
                if col < 0:
                    continue
                for b in range(3):
                    if transpose:                 # (Wᵀ x)_p += W_row · x_col
                        by_point[p, b] += w_point_major[o + 3 * i + b] * by_column[col]
                    else:                         # (W z)_col += W_row · z_p
                        by_column[col] += w_point_major[o + 3 * i + b] * by_point[p, b]


def w_times(w_point_major: np.ndarray, entries, z: np.ndarray, num_columns: int) -> np.ndarray:
    """W z for z (Pe,3) -> (n,)."""
    out = np.zeros(num_columns)
    _w_product(w_point_major, entries.point_major_offset, entries.point_major_instance, entries.point_ptr,
               entries.instance_columns, entries.instance_column_ptr, False, np.ascontiguousarray(z), out)
    return out


def w_transpose_times(w_point_major: np.ndarray, entries, x: np.ndarray) -> np.ndarray:
    """Wᵀ x for x (n,) -> (Pe,3)."""
    out = np.zeros((entries.point_ptr.size - 1, 3))
    _w_product(w_point_major, entries.point_major_offset, entries.point_major_instance, entries.point_ptr,
               entries.instance_columns, entries.instance_column_ptr, True, out, np.ascontiguousarray(x))
    return out


@jit(parallel=True)
def _place_blocks(blocks, target_ptr, target_col, target_offset, target_triplet_offset, instance_k,
                  instance_columns, instance_column_ptr, dense, S, rows, cols, values, num_chunks):
    num_instances = instance_k.size
    for c in prange(num_chunks):
        for g in range(c, num_instances, num_chunks):
            ka, ca = instance_k[g], instance_column_ptr[g]
            for t in range(target_ptr[g], target_ptr[g + 1]):
                gb = target_col[t]
                kb, cb, o = instance_k[gb], instance_column_ptr[gb], target_offset[t]
                n = target_triplet_offset[t]
                for i in range(ka):
                    r = instance_columns[ca + i]
                    if r < 0:
                        continue
                    for j in range(kb):
                        col = instance_columns[cb + j]
                        if col < 0:
                            continue
                        v = blocks[o + i * kb + j]
                        if dense:
                            S[r, col] -= v
                            if gb != g:      # the mirror block, in a row band of g' > g: no other writer
                                S[col, r] -= v
                            continue
                        rows[n], cols[n], values[n] = r, col, -v
                        n += 1
                        if gb != g:
                            rows[n], cols[n], values[n] = col, r, -v
                            n += 1


def subtract_from_dense(S: np.ndarray, blocks: np.ndarray, entries, targets) -> None:
    """S (n×n) −= the target blocks of :func:`coupling_blocks` and their mirror images (held dofs skipped)."""
    none_i, none_f = np.zeros(0, np.int64), np.zeros(0)
    with threads_for(blocks.size) as threads:
        _place_blocks(blocks, targets.ptr, targets.col, targets.offset, targets.triplet_offset, entries.instance_k,
                      entries.instance_columns, entries.instance_column_ptr, True, S, none_i, none_i, none_f, threads)


def negated_triplets(blocks: np.ndarray, entries, targets) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows, cols, −values) of the target blocks and their mirror images on free dofs, for a sparse S."""
    size = int(targets.triplet_offset[-1])
    rows, cols, values = np.empty(size, dtype=np.int64), np.empty(size, dtype=np.int64), np.empty(size)
    with threads_for(blocks.size) as threads:
        _place_blocks(blocks, targets.ptr, targets.col, targets.offset, targets.triplet_offset, entries.instance_k,
                      entries.instance_columns, entries.instance_column_ptr, False, np.zeros((0, 0)), rows, cols,
                      values, threads)
    return rows, cols, values


@jit(parallel=True)
def _gram_blocks(J1, J2, w, ptr, obs, out):
    for t in prange(ptr.size - 1):
        for s in range(ptr[t], ptr[t + 1]):
            m = obs[s]
            wm = w[m]
            for i in range(J1.shape[2]):
                u0, u1 = wm * J1[m, 0, i], wm * J1[m, 1, i]
                for j in range(J2.shape[2]):
                    out[t, i, j] += u0 * J2[m, 0, j] + u1 * J2[m, 1, j]


def gram_blocks(J1: np.ndarray, J2: np.ndarray, w: np.ndarray, ptr: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """Σ w J1ᵀ J2 over the observations ``obs`` of each target (segments ``ptr`` (T+1,)) -> (T, k1, k2).

    J1 (M,2,k1), J2 (M,2,k2), w (M,).
    """
    out = np.zeros((ptr.size - 1, J1.shape[2], J2.shape[2]))
    with threads_for(obs.size):
        _gram_blocks(J1, J2, w, ptr, obs, out)
    return out
