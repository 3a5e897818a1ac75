"""Redundancy numbers and outlier tests per image point (Baarda/Pope-style, 2-D per observation).

Whitened, weighted linearisation at the solution: observation m has the rows J_m = √w_m [C_m  E_m]
(C_m: camera-side columns, E_m: its point's 3 columns; w_m the IRLS weight of the solve, 1 for the
trivial loss) and the residual √w_m r_m. With N = JᵀJ over all unknowns (camera columns and points,
prior rows included) the redundancy block of observation m is

    R_m = I₂ − J_m N⁻¹ J_mᵀ                                    (2×2, Q_vv,m in whitened units)

computed through the Schur structure, never with N⁻¹: with S the reduced camera system,
V_p = Σ E_mᵀE_m (point p's 3×3 block) and W_p = Σ C_mᵀE_m (its n×3 coupling), the blocks
Σ_cc = S⁻¹, Σ_pc = −V_p⁻¹W_pᵀS⁻¹, Σ_pp = V_p⁻¹ + V_p⁻¹W_pᵀS⁻¹W_pV_p⁻¹ give

    J_m N⁻¹ J_mᵀ = E_m V_p⁻¹ E_mᵀ + G_m S⁻¹ G_mᵀ,    G_m = C_m − E_m V_p⁻¹ W_pᵀ,

where G_m is non-zero on the columns K_p touched by point p's observations. Expanded,
G_m S⁻¹ G_mᵀ = C_m S⁻¹ C_mᵀ − B_m F_mᵀ − F_m B_mᵀ + F_m (W_pᵀ S⁻¹ W_p) F_mᵀ with F_m = E_m V_p⁻¹
and B_m = C_m S⁻¹ W_p: per point one S⁻¹[K_p, K_p] W_p (3|K_p|² flops), per observation only its own
columns — not 2|K_p|² per observation (a point seen 35 times has |K_p| ≈ 230). Points are
processed in chunks (sorted by |K_p|, padded), each with its gathered S⁻¹[K_p, K_p]. S⁻¹ is a dense
inverse up to ``dense_inverse_max`` columns; above, only its entries on S's sparsity pattern (which
holds every K_p × K_p) are solved for, in batches of columns, with the solver's factorisation.

Σ tr R_m + (prior rows' share Q − tr(S⁻¹ J_qᵀJ_q)) = ℓ − rank N = the redundancy r = ℓ − p + d
with the gauge held (DESIGN.md "Counting").

Test per observation: T_m = v_mᵀ (σ0² R_m)⁻¹ v_m, v_m = √w_m r_m, χ²₂ under H0 (σ0 = 1: the a-priori
variant, σ0 the report's a-posteriori figure: the studentised one, approximately χ²₂). An observation
whose R_m has rank 1 (a point seen twice: only the component across the epipolar line is redundant)
is tested on that component, χ²₁, its statistic given as the χ²₂ value of the same p-value; one whose
R_m vanishes cannot be tested and is reported untestable.

Under a robust loss the tests are those of the re-weighted solution: R_m from the IRLS-weighted J (an
outlier, down-weighted, barely moves the solution: R_m ≈ I), the *unweighted* residual v_m = r_m (√w_m
would shrink a 40 px blunder under Huber to √(40 px · scale)), and σ0 robust: √(median T_m(σ0 = 1) /
median χ²₂), which the outliers do not inflate (measured: with 20 % of the image points 10–60 px off,
the IRLS-weighted statistics with the a-posteriori σ0 flagged 2 of 704).
"""

from __future__ import annotations

import logging
import weakref
from typing import Protocol

import numpy as np
import scipy.sparse as sp
from scipy import special   # the normal cdf for χ²₁ p-values; scipy.stats took 1.4 s to import

from colmap_rig.compiled import LIBRARY, pointer, threads_for
from colmap_rig.problem.problem import Problem
from colmap_rig.scene.types import Scene
from colmap_rig.solve.lm import SolveResult
from colmap_rig.config import Loss
from colmap_rig.solve.loss import RobustLoss
from colmap_rig.solve.schur import symmetric_inverse_3x3

logger = logging.getLogger(__name__)

DENSE_INVERSE_MAX = 4000        # reduced systems up to this many columns: a dense S⁻¹
MIN_REDUNDANCY = 1e-6           # min eigenvalue of R_m below this: the observation is untestable
CHUNK_FLOATS = 1_000_000       # floats per point chunk (padded S⁻¹ gathers and G stacks; 4M: +65 MB peak)
_COLUMN_BATCH = 256             # right-hand sides per solve on the selected-inverse path


class Adjusted(Protocol):
    """What the outlier tests need of ``colmap_rig.pipeline.RefineOutcome``."""

    scene: Scene
    problem: Problem
    solution: SolveResult
    report: dict           # "sigma0": a-posteriori σ0 (unit weight); "counts": {"redundancy": r}


def observation_weights(outcome: Adjusted) -> np.ndarray:
    """IRLS weights (M,) of the image observations at the solution, as in the solve (1 for the trivial loss)."""
    summary = outcome.solution.summary
    loss = RobustLoss.from_pixels(summary.loss, summary.loss_scale_px, outcome.problem.obs_sigma_px)
    return loss.cost_and_weights(outcome.solution.linearization.residual)[1]


def _camera_stack(lin) -> tuple[np.ndarray, np.ndarray]:
    """Camera-side columns (M, Kc) (−1 none) and Jacobians (M, 2, Kc) of every observation, all block types."""
    cols, jacs = [], []
    for block in lin.camera_blocks:
        ob = np.asarray(block.obs_block, dtype=np.int64)
        c = np.where((ob >= 0)[:, None], np.asarray(block.column, dtype=np.int64)[np.maximum(ob, 0)], -1)
        cols.append(c)
        jacs.append(np.where((c >= 0)[:, None, :], block.jacobian, 0.0))
    M = lin.residual.shape[0]
    if not cols:
        return np.zeros((M, 0), np.int64), np.zeros((M, 2, 0))
    return np.concatenate(cols, axis=1), np.concatenate(jacs, axis=2)


class InverseEntries:
    """Entries of S⁻¹ (n×n) at (rows, cols): a dense inverse, or solved on S's sparsity pattern."""

    def __init__(self, S, factorization, dense_inverse_max: int):
        n = self.n = S.shape[0]
        if n <= dense_inverse_max:
            inv = np.zeros((n + 1, n + 1))           # row/column n: the padding slot (0)
            inv[:n, :n] = factorization.solve(np.eye(n))
            self.dense = 0.5 * (inv + inv.T)
            return
        self.dense = None
        pattern = sp.csc_matrix(S, copy=True)
        pattern.data[:] = 1.0
        pattern = (pattern + pattern.T + sp.identity(n, format="csc")).tocsc()
        pattern.sort_indices()
        values = np.empty(pattern.nnz)
        for c0 in range(0, n, _COLUMN_BATCH):        # a loop over column batches, not observations
            c1 = min(n, c0 + _COLUMN_BATCH)
            unit = np.zeros((n, c1 - c0))
            unit[np.arange(c0, c1), np.arange(c1 - c0)] = 1.0
            X = np.asarray(factorization.solve(unit))
            lo, hi = pattern.indptr[c0], pattern.indptr[c1]
            col_of = np.repeat(np.arange(c0, c1), np.diff(pattern.indptr[c0:c1 + 1]))
            values[lo:hi] = X[pattern.indices[lo:hi], col_of - c0]
        col_of = np.repeat(np.arange(n), np.diff(pattern.indptr))
        self.keys = col_of * n + pattern.indices     # sorted (column-major, sorted indices)
        self.values = values
        logger.debug("S^-1 solved on S's pattern: %d entries of %d columns", values.size, n)

    def square(self, cols: np.ndarray) -> np.ndarray:
        """S⁻¹[cols[i], cols[i]] (N,K,K) for index rows cols (N,K); index n (padding) gives 0."""
        cols = np.ascontiguousarray(cols, dtype=np.int64)
        if self.dense is None:
            return self.gather(cols[:, :, None], cols[:, None, :])
        N, K = cols.shape
        out = np.empty((N, K, K))
        if out.size:
            LIBRARY.gather_square(pointer(self.dense), self.n + 1, pointer(cols, np.int64), N, K, pointer(out),
                                  threads_for(out.size))
        return out

    def gather(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """S⁻¹[rows, cols] for broadcastable index arrays; index n (padding) gives 0."""
        if self.dense is not None:
            return self.dense[rows, cols]
        rows, cols = np.broadcast_arrays(rows, cols)
        pad = (rows >= self.n) | (cols >= self.n)
        a, b = np.minimum(rows, self.n - 1), np.minimum(cols, self.n - 1)
        key = np.minimum(a, b) * self.n + np.maximum(a, b)       # symmetric: the lower triangle's entry
        pos = np.minimum(np.searchsorted(self.keys, key), self.keys.size - 1)
        found = self.keys[pos] == key
        if np.any(~found & ~pad):
            raise ValueError("S^-1 entry outside S's sparsity pattern")
        return np.where(pad, 0.0, self.values[pos])


_INVERSES: dict[tuple[int, int], InverseEntries] = {}   # by (id of the factorisation, dense_inverse_max)


def inverse_entries(S, factorization, dense_inverse_max: int) -> InverseEntries:
    """:class:`InverseEntries` of the factorised reduced system S, computed once per factorisation and
    kept while it lives: the outlier tests and the point covariances both need it, and a dense S⁻¹
    costs 2n³ flops (one solve with n right-hand sides)."""
    key = (id(factorization), int(dense_inverse_max))
    entries = _INVERSES.get(key)
    if entries is None:
        entries = _INVERSES[key] = InverseEntries(S, factorization, dense_inverse_max)
        weakref.finalize(factorization, _INVERSES.pop, key, None)
    return entries


def redundancy_blocks(outcome: Adjusted, *, dense_inverse_max: int = DENSE_INVERSE_MAX) -> np.ndarray:
    """R_m = I − J_m N⁻¹ J_mᵀ (M,2,2) per image observation (whitened, IRLS-weighted as in the solve).

    NaN for every observation when the reduced system at the solution was not factorised (gauge
    freedom), or was factorised damped; NaN for observations of points whose 3×3 block is singular.
    """
    return _redundancy(outcome, dense_inverse_max)[0]


def _redundancy(outcome: Adjusted, dense_inverse_max: int) -> tuple[np.ndarray, float]:
    """(R (M,2,2), the prior rows' redundancy share) — see :func:`redundancy_blocks`."""
    sol = outcome.solution
    lin = sol.linearization
    M = lin.residual.shape[0]
    out = np.full((M, 2, 2), np.nan)
    if sol.factorization is None or sol.reduced.lam != 0.0:
        logger.warning("the reduced system at the solution is not an undamped factorised system (gauge freedom?): "
                       "redundancy numbers are NaN")
        return out, float("nan")
    st = sol.system.structure
    n = st.num_columns
    sw = np.sqrt(observation_weights(outcome))
    cols, C = _camera_stack(lin)                                    # (M,Kc), (M,2,Kc)
    C = sw[:, None, None] * C
    E = sw[:, None, None] * np.asarray(lin.point_jacobian, dtype=np.float64)    # (M,2,3)
    inverse = inverse_entries(sol.reduced.matrix, sol.factorization, dense_inverse_max)

    pe = np.full(st.num_points, -1, dtype=np.int64)
    pe[st.eliminated] = np.arange(st.num_eliminated)
    obs_pe = pe[lin.obs_point]
    v_inv, ok = symmetric_inverse_3x3(sol.system.V)                 # undamped (Pe,3,3)

    # observations of held points: R = I − C S⁻¹ Cᵀ (no point columns)
    held = np.flatnonzero(obs_pe < 0)
    if held.size:
        c = np.where(cols[held] >= 0, cols[held], n)
        Sig = inverse.square(c)
        out[held] = np.eye(2) - C[held] @ Sig @ np.swapaxes(C[held], 1, 2)

    # eliminated points: entries (point, column), local column index per observation slot
    mine = np.flatnonzero(obs_pe >= 0)
    if mine.size:
        _eliminated_blocks(out, mine, obs_pe[mine], cols[mine], C[mine], E[mine], v_inv, ok, inverse, n)
    prior = _prior_share(lin, inverse)
    logger.info("redundancy numbers: sum over image observations %.3f, prior rows %.3f",
                float(np.nansum(np.trace(out, axis1=1, axis2=2))), prior)
    return out, prior


def _eliminated_blocks(out, obs, point, cols, C, E, v_inv, ok, inverse: InverseEntries, n: int) -> None:
    """Fill out[obs] for observations of eliminated points ``point (Mo,)`` (see the module docstring)."""
    Mo = cols.shape[0]
    order = np.argsort(point, kind="stable")
    obs, point, cols, C, E = obs[order], point[order], cols[order], C[order], E[order]
    m_idx, slot = np.nonzero(cols >= 0)
    keys = point[m_idx] * (n + 1) + cols[m_idx, slot]
    ent, ent_of = np.unique(keys, return_inverse=True)
    ent_point, ent_col = ent // (n + 1), ent % (n + 1)
    pts, first_ent, K = np.unique(ent_point, return_index=True, return_counts=True)
    # points with observations but no free camera column (all cameras held) have K = 0
    K_of = np.zeros(point.max() + 1, dtype=np.int64)
    first_of = np.zeros(point.max() + 1, dtype=np.int64)
    K_of[pts], first_of[pts] = K, first_ent
    local = np.full(cols.shape, -1, dtype=np.int64)
    local[m_idx, slot] = ent_of.ravel() - first_of[point[m_idx]]
    upts, obs_first, T = np.unique(point, return_index=True, return_counts=True)
    rank_in_point = np.arange(Mo) - np.repeat(obs_first, T)
    Kp, Tp = K_of[upts], T
    by_size = np.lexsort((Tp, Kp))
    start = 0
    while start < by_size.size:               # a loop over chunks of points, not over points
        window = by_size[start:start + CHUNK_FLOATS]
        kmax = np.maximum.accumulate(Kp[window])
        tmax = np.maximum.accumulate(Tp[window])
        padded = np.arange(1, window.size + 1) * (kmax ** 2 + 2 * tmax * kmax + 8 * tmax + 1)
        size = max(1, int(np.searchsorted(padded, CHUNK_FLOATS, side="right")))
        chunk = window[:size]
        _chunk_blocks(out, chunk, upts, obs_first, Tp, Kp, first_of, ent_col, local, obs, point,
                      rank_in_point, C, E, v_inv, ok, inverse, n)
        start += size


def _chunk_blocks(out, chunk, upts, obs_first, Tp, Kp, first_of, ent_col, local, obs, point, rank_in_point,
                  C, E, v_inv, ok, inverse: InverseEntries, n: int) -> None:
    """R blocks of the observations of the points ``upts[chunk]``, padded to the chunk's largest K and T."""
    Pc, T, K = chunk.size, int(Tp[chunk].max()), int(Kp[chunk].max())
    members = _ranges(obs_first[chunk], Tp[chunk])
    slot_p = np.repeat(np.arange(Pc), Tp[chunk])                       # chunk point of each member
    slot_t = rank_in_point[members]
    pts = upts[chunk]
    # columns of each point (K padded with n) and the A stacks (Pc,T,2,K) of the camera Jacobians
    col_local = np.full((Pc, K), n, dtype=np.int64)
    kk = np.arange(K)
    valid = kk[None, :] < Kp[chunk][:, None]
    col_local[valid] = ent_col[(first_of[pts][:, None] + kk[None, :])[valid]]
    A = np.zeros((Pc, T, 2, K + 1))                                    # slot K: discarded (held columns)
    loc = np.where(local[members] >= 0, local[members], K)              # (Mc,Kc)
    pi = np.broadcast_to(slot_p[:, None], loc.shape)
    ti = np.broadcast_to(slot_t[:, None], loc.shape)
    for axis in range(2):                    # u, v rows; columns are unique per observation but slot K
        A[pi, ti, axis, loc] = C[members, axis, :]
    A = A[..., :K].reshape(Pc, 2 * T, K)                               # the T observations' rows stacked
    Ep = np.zeros((Pc, T, 2, 3))
    Ep[slot_p, slot_t] = E[members]
    Wt = np.swapaxes(Ep.reshape(Pc, 2 * T, 3), 1, 2) @ A                # W_pᵀ (Pc,3,K)
    Sig = inverse.square(col_local)                                    # S⁻¹ on K_p (Pc,K,K)
    Y = Sig @ np.swapaxes(Wt, 1, 2)                                    # S⁻¹ W_p (Pc,K,3)
    Q = Wt @ Y                                                         # W_pᵀ S⁻¹ W_p (Pc,3,3)
    # per observation, on its own columns only: G_m S⁻¹ G_mᵀ = C S⁻¹ Cᵀ − B EVᵀ − EV Bᵀ + EV Q EVᵀ
    Cm, Em = C[members], E[members]                                    # (Mc,2,Kc), (Mc,2,3)
    own = np.concatenate([col_local, np.full((Pc, 1), n)], axis=1)[slot_p[:, None], loc]    # (Mc,Kc), n: none
    Smm = inverse.square(own)                                          # (Mc,Kc,Kc)
    Ym = np.concatenate([Y, np.zeros((Pc, 1, 3))], axis=1)[slot_p[:, None], loc]           # (Mc,Kc,3)
    B = np.einsum("mak,mki->mai", Cm, Ym)                              # C_m S⁻¹ W_p (Mc,2,3)
    EV = np.einsum("mai,mij->maj", Em, v_inv[pts][slot_p])             # E_m V_p⁻¹ (Mc,2,3)
    EB = np.einsum("mai,mbi->mab", EV, B)
    H = np.einsum("mak,mkl,mbl->mab", Cm, Smm, Cm, optimize=True) - EB - np.swapaxes(EB, 1, 2)
    H += np.einsum("mai,mij,mbj->mab", EV, Q[slot_p], EV, optimize=True) + np.einsum("mai,mbi->mab", EV, Em)
    R = np.eye(2) - H
    R[~ok[point[members]]] = np.nan
    out[obs[members]] = 0.5 * (R + np.swapaxes(R, 1, 2))


def _ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Concatenated ranges [s, s + l) (vectorised)."""
    total = int(lengths.sum())
    offsets = np.repeat(np.cumsum(lengths) - lengths, lengths)
    return np.repeat(starts, lengths) + np.arange(total) - offsets


def _prior_share(lin, inverse: InverseEntries) -> float:
    """Redundancy share of the prior rows: Q − tr(S⁻¹ J_qᵀ J_q) (priors touch camera columns only)."""
    Jq = lin.prior_jacobian
    if Jq.shape[0] == 0:
        return 0.0
    JtJ = (Jq.T @ Jq).tocoo()                         # within S's pattern (S holds J_qᵀJ_q)
    rows_used = np.count_nonzero(np.diff(Jq.tocsr().indptr))
    return float(rows_used - np.sum(inverse.gather(JtJ.row, JtJ.col) * JtJ.data))


def redundancy_numbers(outcome: Adjusted, *, blocks: np.ndarray | None = None) -> np.ndarray:
    """Scalar redundancy numbers r_i = diag(R_m) (M,2) of the u and v coordinates."""
    R = redundancy_blocks(outcome) if blocks is None else _check_blocks(blocks)
    return np.diagonal(R, axis1=1, axis2=2).copy()


def redundancy_check(outcome: Adjusted, *, dense_inverse_max: int = DENSE_INVERSE_MAX) -> dict:
    """Σ r_i over the image observations (``image``), the prior rows' share (``prior``), their
    ``total`` (= ℓ − rank N) and the counted redundancy r = ℓ − p + d (``counted``)."""
    R, prior = _redundancy(outcome, dense_inverse_max)
    image = float(np.nansum(np.trace(R, axis1=1, axis2=2)))
    return {"image": image, "prior": prior, "total": image + prior,
            "counted": int(outcome.problem.counts["redundancy"])}


def point_tests(outcome: Adjusted, *, alpha: float = 0.001, min_redundancy: float = MIN_REDUNDANCY,
                blocks: np.ndarray | None = None) -> dict:
    """χ²₂ tests of every image observation's 2-D residual.

    Returns arrays over the M observations: ``redundancy`` (M,2,2) R_m, ``redundancy_numbers``
    (M,2), ``min_eigenvalue`` (M,), ``testable`` (M,) bool, ``statistic`` (M,) T_m with the
    a-posteriori σ0 and ``p_value`` (M,), ``statistic_apriori``/``p_value_apriori`` (σ0 = 1),
    ``flagged`` (M,) bool (testable and T_m > ``threshold``), ``flagged_apriori``; scalars
    ``alpha``, ``threshold`` = chi2.ppf(1 − alpha, 2), ``sigma0``. Untestable observations have NaN
    statistics and p-values and are never flagged.
    """
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"{alpha=} but expected 0 < alpha < 1")
    R = redundancy_blocks(outcome) if blocks is None else _check_blocks(blocks)
    lin = outcome.solution.linearization
    if R.shape[0] != lin.residual.shape[0]:
        raise ValueError(f"{R.shape=} but expected ({lin.residual.shape[0]},2,2)")
    robust = outcome.solution.summary.loss is not Loss.TRIVIAL
    v = lin.residual if robust else np.sqrt(observation_weights(outcome))[:, None] * lin.residual   # (M,2)
    finite = np.all(np.isfinite(R), axis=(1, 2))
    Rf = np.where(finite[:, None, None], R, np.eye(2))
    eigenvalues, eigenvectors = np.linalg.eigh(Rf)
    eig = eigenvalues[:, 0]
    min_eig = np.where(finite, eig, np.nan)
    testable = finite & (eig >= min_redundancy)
    a, b, d = Rf[:, 0, 0], Rf[:, 0, 1], Rf[:, 1, 1]
    det = np.where(testable, a * d - b * b, 1.0)
    quad = (d * v[:, 0] ** 2 - 2.0 * b * v[:, 0] * v[:, 1] + a * v[:, 1] ** 2) / det   # vᵀR⁻¹v
    quad = np.where(testable, quad, np.nan)
    # rank 1 (a point seen twice: only the component across the epipolar line is redundant): that
    # component's χ²₁ statistic, given as the χ²₂ value of the same p-value so that one threshold holds
    one_d = finite & ~testable & (eigenvalues[:, 1] >= min_redundancy)
    across = np.einsum("mi,mi->m", eigenvectors[one_d, :, 1], v[one_d]) ** 2 / eigenvalues[one_d, 1]

    def as_chi2_2(t1: np.ndarray) -> np.ndarray:      # χ²₁ sf = 2Φ(−√t), χ²₂ isf(p) = −2 ln p
        return -2.0 * (np.log(2.0) + special.log_ndtr(-np.sqrt(t1)))

    quad[one_d] = as_chi2_2(across)
    s0 = outcome.report.get("sigma0")
    sigma0 = float("nan") if s0 is None else float(s0)
    if robust and np.any(testable):       # outliers must not inflate the σ0 that studentises them
        sigma0 = float(np.sqrt(np.median(quad[testable]) / (2.0 * np.log(2.0))))   # χ²₂ median 2 ln 2
    threshold = float(-2.0 * np.log(alpha))          # the χ²₂ quantile (χ²₂: sf(x) = exp(−x/2))
    stat = quad / sigma0 ** 2
    stat[one_d] = as_chi2_2(across / sigma0 ** 2)
    testable = testable | one_d
    with np.errstate(invalid="ignore"):
        flagged = testable & (stat > threshold)
        flagged_apriori = testable & (quad > threshold)
    num_untestable = int(np.count_nonzero(~testable))
    logger.info("outlier tests (alpha %g, threshold %.2f): %d flagged, %d a-priori flagged, %d of %d untestable",
                alpha, threshold, int(flagged.sum()), int(flagged_apriori.sum()), num_untestable, R.shape[0])
    return {
        "redundancy": R, "redundancy_numbers": np.diagonal(R, axis1=1, axis2=2).copy(),
        "min_eigenvalue": min_eig, "testable": testable,
        "statistic": stat, "p_value": np.exp(-0.5 * stat),
        "statistic_apriori": quad, "p_value_apriori": np.exp(-0.5 * quad),
        "flagged": flagged, "flagged_apriori": flagged_apriori,
        "alpha": float(alpha), "threshold": threshold, "sigma0": sigma0, "min_redundancy": float(min_redundancy),
    }


def outlier_table(outcome: Adjusted, tests: dict, threshold: float | None = None) -> list[dict]:
    """Rows for the observations whose statistic exceeds ``threshold`` (default ``tests["threshold"]``),
    largest statistic first: image name, point id, residual (px, [2]) and its norm, statistic,
    p-value, redundancy numbers [2] and the observation's index (problem order)."""
    thr = tests["threshold"] if threshold is None else float(threshold)
    stat = np.asarray(tests["statistic"])
    above = np.flatnonzero(np.nan_to_num(stat, nan=-np.inf) > thr)
    above = above[np.argsort(-stat[above], kind="stable")]
    problem = outcome.problem
    residual_px = outcome.solution.linearization.residual[above] * problem.obs_sigma_px[above, None]
    image = problem.obs_image[above]
    point = problem.obs_point[above]
    names = outcome.scene.image_name
    pid = outcome.scene.point_id
    rn = tests["redundancy_numbers"][above]
    pv = tests["p_value"][above]
    return [{
        "observation": int(m), "image_name": names[int(i)], "point_id": int(pid[int(p)]),
        "residual_px": [float(r[0]), float(r[1])], "residual_norm_px": float(np.hypot(r[0], r[1])),
        "statistic": float(stat[m]), "p_value": float(q), "redundancy_numbers": [float(x[0]), float(x[1])],
    } for m, i, p, r, q, x in zip(above, image, point, residual_px, pv, rn)]   # rows of the table only


def rejected_observations(outcome: Adjusted, tests: dict, threshold: float | None = None) -> np.ndarray:
    """Rows (K,) of the *scene's* observation arrays (``problem.obs_index``) to remove in one rejection
    round: of each point's observations above ``threshold`` (default ``tests["threshold"]``) only the
    one with the largest statistic — a blunder inflates the statistics of the other rays of its point
    too, and removing them all at once discards good observations. Untestable observations are never
    among them."""
    thr = tests["threshold"] if threshold is None else float(threshold)
    stat = np.nan_to_num(np.asarray(tests["statistic"]), nan=-np.inf)
    above = np.flatnonzero(stat > thr)
    point = outcome.problem.obs_point[above]
    order = above[np.lexsort((-stat[above], point))]
    _, first = np.unique(outcome.problem.obs_point[order], return_index=True)
    return np.sort(outcome.problem.obs_index[order[first]])


def outlier_report(outcome: Adjusted, *, alpha: float = 0.001, threshold: float | None = None,
                   max_rows: int = 100, dense_inverse_max: int = DENSE_INVERSE_MAX) -> dict:
    """The ``outliers`` section of report.json: test definition, counts, the redundancy sum check and
    the ``max_rows`` largest rows of :func:`outlier_table` above ``threshold`` (default chi2.ppf(1 − alpha, 2))."""
    return outlier_report_and_tests(outcome, alpha=alpha, threshold=threshold, max_rows=max_rows,
                                    dense_inverse_max=dense_inverse_max)[0]


def outlier_report_and_tests(outcome: Adjusted, *, alpha: float = 0.001, threshold: float | None = None,
                             max_rows: int = 100, dense_inverse_max: int = DENSE_INVERSE_MAX) -> tuple[dict, dict]:
    """:func:`outlier_report` and the :func:`point_tests` arrays it was made from."""
    R, prior = _redundancy(outcome, dense_inverse_max)
    tests = point_tests(outcome, alpha=alpha, blocks=R)
    thr = tests["threshold"] if threshold is None else float(threshold)
    rows = outlier_table(outcome, tests, thr)
    image = float(np.nansum(np.trace(R, axis1=1, axis2=2)))
    return {
        "definition": "T = v^T (sigma0^2 R)^-1 v per image point (v whitened residual, IRLS-weighted under the "
                      "trivial loss, unweighted under a robust loss with sigma0 = sqrt(median T(sigma0=1) / median "
                      "chi2_2); R = I - J_m N^-1 J_m^T of the weighted solution), chi-square with 2 dof under H0; "
                      f"untestable: min eigenvalue of R < {tests['min_redundancy']:g}",
        "alpha": tests["alpha"], "threshold": thr, "sigma0": tests["sigma0"],
        "num_observations": int(R.shape[0]), "num_testable": int(np.count_nonzero(tests["testable"])),
        "num_flagged": len(rows), "num_flagged_apriori": int(np.count_nonzero(tests["flagged_apriori"])),
        "redundancy_sum": {"image": image, "prior": prior, "total": image + prior,
                           "counted": int(outcome.problem.counts["redundancy"])},
        "rows": rows[:max_rows],
    }, tests


def _check_blocks(blocks: np.ndarray) -> np.ndarray:
    blocks = np.asarray(blocks, dtype=np.float64)
    if blocks.ndim != 3 or blocks.shape[1:] != (2, 2):
        raise ValueError(f"{blocks.shape=} but expected (M,2,2)")
    return blocks
