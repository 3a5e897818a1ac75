"""Posterior 3×3 covariances of the adjusted object points, through the factored reduced system.

Whitened, weighted normal matrix at the solution N = [[U, W], [Wᵀ, V]] (camera-side columns c,
points p; IRLS weights, priors and control rows as in the solve). With S = U − W V⁻¹ Wᵀ the reduced
camera system, the point block of N⁻¹ is, per point p,

    Σ_pp = σ0² (V_p⁻¹ + V_p⁻¹ W_pᵀ S⁻¹ W_p V_p⁻¹) = σ0² (V_p⁻¹ + Y_pᵀ S⁻¹[K_p, K_p] Y_p),

Y_p = W_p V_p⁻¹ (K_p × 3) over the K_p columns point p is coupled to. V_p is the solver's undamped
block (control-point rows and held-axis unit pivots included) and S⁻¹[K_p, K_p] is gathered from
the factorisation the solver left at the solution (``colmap_rig.stats.outliers``' selected inverse),
points in chunks padded to the chunk's largest K_p; N is never formed or inverted.

Datum: the datum of the adjustment — the gauge the problem holds (docs/conventions.md "Datum defect,
gauge") in a free network, or the control points / exposure priors when they define it (d = 0).
Coordinates are the scene's local world axes (``world = local + Scene.origin``), model units.
:func:`points_inner_constraint` gives the free network's covariances in the inner-constraint
(minimum-trace over the points) datum instead, which does not depend on the gauge chosen.

Held point axes (control σ = 0) have 0 rows and columns; points held on all axes are 0; NaN for
points not adjusted (one ray), points whose 3×3 block was singular (not eliminated) and everywhere
when S was singular or factorised damped.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import scipy.sparse as sp

from colmap_rig.problem.problem import Problem
from colmap_rig.scene.types import Scene
from colmap_rig.solve.lm import SolveResult
from colmap_rig.solve.schur import symmetric_inverse_3x3
from colmap_rig.stats.covariance import inner_constraint_basis, report_sigma0
from colmap_rig.stats.outliers import CHUNK_FLOATS, DENSE_INVERSE_MAX, InverseEntries, inverse_entries

logger = logging.getLogger(__name__)


class Adjusted(Protocol):
    """What the point covariances need of ``colmap_rig.pipeline.RefineOutcome``."""

    scene: Scene           # point_id for the figure data
    problem: Problem
    solution: SolveResult
    report: dict           # "sigma0": a-posteriori σ0 (unit weight)


@dataclass(frozen=True)
class _Coupling:
    """Per (eliminated point, free column) entry e, sorted point-major: Y rows y_e = w_e V_p⁻¹."""

    point: np.ndarray       # (Ne,) eliminated-point index
    column: np.ndarray      # (Ne,) reduced-system column
    y: np.ndarray           # (Ne,3) rows of Y_p = W_p V_p⁻¹
    start: np.ndarray       # (Pe,) first entry of each point
    count: np.ndarray       # (Pe,) K_p
    v_inv: np.ndarray       # (Pe,3,3) V_p⁻¹, held axes' rows and columns 0
    ok: np.ndarray          # (Pe,) the point block was invertible

    @staticmethod
    def of(solution) -> "_Coupling":
        system = solution.system
        st = system.structure
        Pe = st.num_eliminated
        v_inv, ok = symmetric_inverse_3x3(system.V)
        held = solution.linearization.point_axis_held
        if held is not None:
            free = ~np.asarray(held, dtype=bool)[st.eliminated]                     # (Pe,3)
            v_inv = v_inv * (free[:, :, None] & free[:, None, :])
        point, column, w = system.w_rows()
        order = np.lexsort((column, point))
        point, column, w = point[order], column[order], w[order]
        count = np.bincount(point, minlength=Pe)
        y = np.einsum("ea,eab->eb", w, v_inv[point])
        return _Coupling(point=point, column=column, y=y, start=np.cumsum(count) - count, count=count,
                         v_inv=v_inv, ok=ok)

    def y_matrix(self, n: int) -> sp.csr_matrix:
        """Y (n × 3Pe): column 3p + a holds point p's Y_p[:, a] on its columns K_p."""
        Pe = self.count.size
        rows = np.repeat(self.column, 3)
        cols = (3 * self.point[:, None] + np.arange(3)).ravel()
        return sp.csr_matrix((self.y.ravel(), (rows, cols)), shape=(n, 3 * Pe))


def _gauge_blocks(c: _Coupling, inverse: InverseEntries, n: int, which: np.ndarray) -> np.ndarray:
    """V_p⁻¹ + Y_pᵀ S⁻¹[K_p, K_p] Y_p (Q,3,3) for eliminated points ``which (Q,)`` (unscaled)."""
    out = np.empty((which.size, 3, 3))
    K = c.count[which]
    order = np.argsort(K, kind="stable")
    start = 0
    while start < order.size:              # a loop over chunks of points, not over points
        window = order[start:start + CHUNK_FLOATS]
        cost = np.arange(1, window.size + 1) * (np.maximum(K[window], 1) ** 2 + 6 * K[window] + 9)
        size = max(1, int(np.searchsorted(cost, CHUNK_FLOATS, side="right")))
        chunk = window[:size]
        pts = which[chunk]
        kmax = int(K[chunk].max(initial=0))
        slot = np.arange(kmax)
        valid = slot[None, :] < c.count[pts][:, None]                             # (Pc,kmax)
        e = np.where(valid, c.start[pts][:, None] + slot[None, :], 0)
        cols = np.where(valid, c.column[e], n)
        Y = np.where(valid[:, :, None], c.y[e], 0.0)                               # (Pc,kmax,3)
        Sig = inverse.square(cols)                                                # (Pc,kmax,kmax)
        out[chunk] = c.v_inv[pts] + np.swapaxes(Y, 1, 2) @ Sig @ Y
        start += size
    return 0.5 * (out + np.swapaxes(out, 1, 2))


def _point_index(outcome: Adjusted, points) -> np.ndarray:
    P = outcome.solution.system.structure.num_points
    if points is None:
        return outcome.solution.system.structure.eliminated.copy()
    index = np.atleast_1d(np.asarray(points, dtype=np.int64))
    if index.ndim != 1 or (index.size and (index.min() < 0 or index.max() >= P)):
        raise ValueError(f"{index.shape=} but expected (K,) point indices in [0, {P})")
    return index


def _usable(outcome: Adjusted, s0: float) -> bool:
    sol = outcome.solution
    if not np.isfinite(s0):
        logger.warning("sigma0 is not finite (redundancy ≤ 0?): point covariances are NaN")
        return False
    if sol.factorization is None or sol.reduced.lam != 0.0:
        logger.warning("the reduced system at the solution is not an undamped factorised system (gauge freedom?): "
                       "point covariances are NaN")
        return False
    if sol.reduced.num_degenerate_points:
        logger.warning("%d points were not eliminated (singular point block): NaN, and S⁻¹ misses their coupling",
                       sol.reduced.num_degenerate_points)
    return True


def point_covariances(outcome: Adjusted, *, sigma0: float | None = None, points=None,
                      dense_inverse_max: int = DENSE_INVERSE_MAX) -> tuple[np.ndarray, np.ndarray]:
    """Covariances of the adjusted points in the adjustment's datum: (index (K,), cov (K,3,3)).

    ``index``: problem (= scene) point indices, every eliminated point or ``points``. σ0 is the
    report's a-posteriori figure (``sigma0`` overrides it; 1.0 gives the a-priori covariance). S⁻¹ is
    a dense inverse of S up to ``dense_inverse_max`` columns, else its entries on S's pattern.
    """
    index = _point_index(outcome, points)
    return index, _covariances(outcome, index, report_sigma0(outcome, sigma0), dense_inverse_max, inner=False)[0]


def points_inner_constraint(outcome: Adjusted, *, sigma0: float | None = None, points=None,
                            dense_inverse_max: int = DENSE_INVERSE_MAX) -> tuple[np.ndarray, np.ndarray] | None:
    """Point covariances of a free network (d = 6, 7) in the inner-constraint (minimum-trace over the
    points) datum: (index (K,), cov (K,3,3)); None when the control defines the datum (d = 0).

    Σ_ic = P Σ Pᵀ, P = I − G (GᵀG)⁻¹ Gᵀ, Σ the gauge datum's joint (3Pe × 3Pe) covariance of the
    Pe eliminated points and G (3Pe × d) :func:`inner_constraint_basis` over them. Only the diagonal
    blocks are formed: with H = G (GᵀG)⁻¹, (P Σ Pᵀ)_pp = Σ_pp − H_p (ΣG)_pᵀ − (ΣG)_p H_pᵀ + H_p GᵀΣG H_pᵀ,
    and ΣG = blockdiag(V⁻¹) G + Yᵀ S⁻¹ (Y G) needs d solves with the factorisation (Y: W V⁻¹), so the
    joint covariance is never formed and no size limit applies. The datum is over all eliminated
    points whatever ``points`` selects; points with a singular block are left out of it (NaN).
    """
    if int(outcome.problem.counts["datum_defect"]) == 0:
        logger.info("the control defines the datum (d = 0): no inner-constraint point covariance")
        return None
    index = _point_index(outcome, points)
    return index, _covariances(outcome, index, report_sigma0(outcome, sigma0), dense_inverse_max, inner=True)[1]


def _covariances(outcome: Adjusted, index: np.ndarray, s0: float, dense_inverse_max: int,
                 inner: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Point covariances (K,3,3) of ``index`` in the adjustment's datum and, with ``inner``, in the
    inner-constraint datum (else None); see :func:`point_covariances`, :func:`points_inner_constraint`."""
    sol = outcome.solution
    st = sol.system.structure
    n, Pe = st.num_columns, st.num_eliminated
    out = np.full((index.size, 3, 3), np.nan)
    held_all = np.asarray(outcome.problem.point_priors.held, dtype=bool)[index].all(axis=1)
    out[held_all] = 0.0
    out_ic = np.full_like(out, np.nan) if inner else None
    if not _usable(outcome, s0):
        return out, out_ic
    pe_of = np.full(st.num_points, -1, dtype=np.int64)
    pe_of[st.eliminated] = np.arange(Pe)
    mine = np.flatnonzero(pe_of[index] >= 0)
    p = pe_of[index[mine]]
    c = _Coupling.of(sol)
    inverse = inverse_entries(sol.reduced.matrix, sol.factorization, dense_inverse_max)
    Sigma = _gauge_blocks(c, inverse, n, p)                                          # unscaled
    bad = ~c.ok[p]
    out[mine] = np.where(bad[:, None, None], np.nan, s0 ** 2 * Sigma)
    if inner:
        d = int(outcome.problem.counts["datum_defect"])
        G = np.zeros((Pe, 3, d))
        ok = np.flatnonzero(c.ok)
        G[ok] = inner_constraint_basis(sol.state.points[st.eliminated[ok]], d)
        G_flat = G.reshape(3 * Pe, d)
        Y = c.y_matrix(n)
        Z = np.asarray(sol.factorization.solve(np.asarray(Y @ G_flat).reshape(n, d))).reshape(n, d)
        SG = (c.v_inv @ G) + np.asarray(Y.T @ Z).reshape(Pe, 3, d)                    # (ΣG)_p
        GSG = G_flat.T @ SG.reshape(3 * Pe, d)
        Hs = G[p] @ np.linalg.inv(G_flat.T @ G_flat)                                  # H_p (K',3,d)
        HSG = Hs @ np.swapaxes(SG[p], 1, 2)
        blocks = Sigma - HSG - np.swapaxes(HSG, 1, 2) + Hs @ GSG @ np.swapaxes(Hs, 1, 2)
        blocks = s0 ** 2 * 0.5 * (blocks + np.swapaxes(blocks, 1, 2))
        out_ic[mine] = np.where(bad[:, None, None], np.nan, blocks)
    return out, out_ic


def _datum(outcome: Adjusted) -> str:
    counts = outcome.problem.counts
    if int(counts["datum_defect"]) == 0:
        return "control points / exposure priors (datum defect 0, no gauge held)"
    gauge = "; ".join(counts.get("gauge") or []) or "none (the reduced system is singular)"
    return f"gauge held by the adjustment (datum defect {int(counts['datum_defect'])}): {gauge}"


def _summary(cov: np.ndarray) -> dict:
    """median / RMS / max of σ_x, σ_y, σ_z and σ_3D = sqrt(trace) over the finite blocks of cov (K,3,3)."""
    var = np.einsum("kii->ki", cov)
    finite = np.all(np.isfinite(var), axis=1)
    std = np.sqrt(np.maximum(var[finite], 0.0))
    std3 = np.sqrt(np.maximum(var[finite].sum(axis=1), 0.0))
    out = {"num_points": int(finite.sum()), "num_nan": int((~finite).sum())}
    for name, s in (("x", std[:, 0]), ("y", std[:, 1]), ("z", std[:, 2]), ("3d", std3)):
        out[f"std_{name}"] = ({"median": float(np.median(s)), "rms": float(np.sqrt(np.mean(s ** 2))),
                               "max": float(s.max())} if s.size else {"median": None, "rms": None, "max": None})
    return out


def point_precision_report(outcome: Adjusted) -> tuple[dict, dict]:
    """Summary of the point precision for report.json, and the per-point arrays for figure data.

    Report: ``definition``, ``sigma0``, ``units``, ``adjustment`` (datum stated, :func:`_summary`
    statistics of σ_x, σ_y, σ_z, σ_3D) and ``inner_constraint`` (the same in the minimum-trace datum,
    None when the control defines the datum). Arrays: ``point_index`` (K,), ``point_id`` (K,),
    ``std`` (K,3), ``std_3d`` (K,) and, when available, ``inner_std`` (K,3), ``inner_std_3d`` (K,).
    """
    index = _point_index(outcome, None)
    inner = int(outcome.problem.counts["datum_defect"]) > 0
    cov, cov_ic = _covariances(outcome, index, report_sigma0(outcome, None), DENSE_INVERSE_MAX, inner)
    report = {
        "definition": "sigma0^2 * (V^-1 + V^-1 W^T S^-1 W V^-1) per point (the point block of (J^T P J)^-1 through "
                      "the reduced camera system S); sigma = sqrt of the diagonal, sigma_3d = sqrt(trace)",
        "sigma0": report_sigma0(outcome, None),
        "units": "model units, local world axes",
        "adjustment": {"datum": _datum(outcome), **_summary(cov)},
        "inner_constraint": None,
    }
    var = np.einsum("kii->ki", cov)
    arrays = {"point_index": index, "point_id": np.asarray(outcome.scene.point_id)[index],
              "std": np.sqrt(np.maximum(var, 0.0)), "std_3d": np.sqrt(np.maximum(var.sum(axis=1), 0.0))}
    if inner:
        var_ic = np.einsum("kii->ki", cov_ic)
        report["inner_constraint"] = {
            "datum": "inner constraint (minimum trace) over the adjusted points: translation, rotation"
                     + (", scale" if int(outcome.problem.counts["datum_defect"]) == 7 else ""),
            **_summary(cov_ic)}
        arrays.update(inner_std=np.sqrt(np.maximum(var_ic, 0.0)),
                      inner_std_3d=np.sqrt(np.maximum(var_ic.sum(axis=1), 0.0)))
    return report, arrays
