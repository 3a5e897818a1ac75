"""Posterior 3×3 covariances of the adjusted object points, through the factored reduced system.

Whitened, weighted normal matrix at the solution N = [[U, W], [Wᵀ, V]] (camera-side columns c,
points p; IRLS weights, priors and control rows as in the solve). With S = U − W V⁻¹ Wᵀ the reduced
camera system, the point block of N⁻¹ is, per point p,

    Σ_pp = σ0² (V_p⁻¹ + V_p⁻¹ Q_p V_p⁻¹),    Q_p = W_pᵀ S⁻¹[K_p, K_p] W_p,

over the K_p columns point p is coupled to. V_p is the solver's undamped block (control-point rows
and held-axis unit pivots included); Q_p is formed once per solution from the factorisation the
solver left there (``colmap_rig.stats.schur_inverse``, shared with the outlier tests); N is never
formed or inverted.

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
from typing import Protocol

import numpy as np

from colmap_rig.problem.problem import Problem
from colmap_rig.scene.types import Scene
from colmap_rig.solve.kernels import w_times, w_transpose_times
from colmap_rig.solve.lm import SolveResult
from colmap_rig.stats.covariance import inner_constraint_basis, report_sigma0
from colmap_rig.stats.schur_inverse import DENSE_INVERSE_MAX, SchurInverse

logger = logging.getLogger(__name__)


class Adjusted(Protocol):
    """What the point covariances need of ``colmap_rig.pipeline.RefineOutcome``."""

    scene: Scene           # point_id for the figure data
    problem: Problem
    solution: SolveResult
    report: dict           # "sigma0": a-posteriori σ0 (unit weight)


def _free_v_inverse(outcome: Adjusted, inverse: SchurInverse) -> np.ndarray:
    """V_p⁻¹ (Pe,3,3) with the rows and columns of held point axes 0 (their covariance)."""
    v_inv = inverse.v_inv
    held = outcome.problem.point_priors.held
    if not held.any():
        return v_inv
    free = ~np.asarray(held, dtype=bool)[inverse.solution.system.structure.eliminated]          # (Pe,3)
    return v_inv * (free[:, :, None] & free[:, None, :])


def _point_index(outcome: Adjusted, points) -> np.ndarray:
    P = outcome.solution.system.structure.num_points
    if points is None:
        return outcome.solution.system.structure.eliminated.copy()
    index = np.atleast_1d(np.asarray(points, dtype=np.int64))
    if index.ndim != 1 or (index.size and (index.min() < 0 or index.max() >= P)):
        raise ValueError(f"{index.shape=} but expected (K,) point indices in [0, {P})")
    return index


def _usable(outcome: Adjusted, s0: float, inverse: SchurInverse) -> bool:
    sol = outcome.solution
    if not np.isfinite(s0):
        logger.warning("sigma0 is not finite (redundancy ≤ 0?): point covariances are NaN")
        return False
    if not inverse.usable:
        logger.warning("the reduced system at the solution is not an undamped factorised system (gauge freedom?): "
                       "point covariances are NaN")
        return False
    if sol.reduced.num_degenerate_points:
        logger.warning("%d points were not eliminated (singular point block): NaN, and S⁻¹ misses their coupling",
                       sol.reduced.num_degenerate_points)
    return True


def point_covariances(outcome: Adjusted, *, sigma0: float | None = None, points=None,
                      dense_inverse_max: int = DENSE_INVERSE_MAX,
                      inverse: SchurInverse | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Covariances of the adjusted points in the adjustment's datum: (index (K,), cov (K,3,3)).

    ``index``: problem (= scene) point indices, every eliminated point or ``points``. σ0 is the
    report's a-posteriori figure (``sigma0`` overrides it; 1.0 gives the a-priori covariance). S⁻¹ is
    a dense inverse of S up to ``dense_inverse_max`` columns, else its entries on S's pattern;
    ``inverse``: the S⁻¹ products at the solution, shared with the outlier tests (default: computed here).
    """
    index = _point_index(outcome, points)
    inverse = SchurInverse(outcome.solution, dense_inverse_max) if inverse is None else inverse
    return index, _covariances(outcome, index, report_sigma0(outcome, sigma0), inverse, inner=False)[0]


def points_inner_constraint(outcome: Adjusted, *, sigma0: float | None = None, points=None,
                            dense_inverse_max: int = DENSE_INVERSE_MAX,
                            inverse: SchurInverse | None = None) -> tuple[np.ndarray, np.ndarray] | None:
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
    inverse = SchurInverse(outcome.solution, dense_inverse_max) if inverse is None else inverse
    return index, _covariances(outcome, index, report_sigma0(outcome, sigma0), inverse, inner=True)[1]


def _covariances(outcome: Adjusted, index: np.ndarray, s0: float, inverse: SchurInverse,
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
    if not _usable(outcome, s0, inverse):
        return out, out_ic
    pe_of = np.full(st.num_points, -1, dtype=np.int64)
    pe_of[st.eliminated] = np.arange(Pe)
    mine = np.flatnonzero(pe_of[index] >= 0)
    p = pe_of[index[mine]]
    v_inv = _free_v_inverse(outcome, inverse)
    bad = ~inverse.ok[p]
    if inner:          # the gauge's null space G_p and (ΣG)_p = V_p⁻¹(G_p + (Wᵀ S⁻¹ W V⁻¹ G)_p), column by column
        d = int(outcome.problem.counts["datum_defect"])
        G = np.zeros((Pe, 3, d))
        ok = np.flatnonzero(inverse.ok)
        G[ok] = inner_constraint_basis(sol.state.points[st.eliminated[ok]], d)
        G_flat = G.reshape(3 * Pe, d)
        w_pm = sol.system.w_point_major
        YG = np.stack([w_times(w_pm, st.entries, np.einsum("pab,pb->pa", v_inv, G[:, :, j]), n) for j in range(d)],
                      axis=1)                                                          # W V⁻¹ G (n,d)
        Z = np.asarray(sol.factorization.solve(YG)).reshape(n, d)
        SG = np.empty((Pe, 3, d))                                                      # (ΣG)_p (Pe,3,d)
        for j in range(d):
            SG[:, :, j] = np.einsum("pab,pb->pa", v_inv, G[:, :, j] + w_transpose_times(w_pm, st.entries, Z[:, j]))
        GSG = G_flat.T @ SG.reshape(3 * Pe, d)
        GtG_inv = np.linalg.inv(G_flat.T @ G_flat)
    for k0 in range(0, p.size, _POINT_CHUNK):         # a loop over chunks of points, not over points
        k = slice(k0, k0 + _POINT_CHUNK)
        vi = v_inv[p[k]]
        Sigma = vi + vi @ inverse.q[p[k]] @ vi                                          # unscaled
        Sigma = 0.5 * (Sigma + np.swapaxes(Sigma, 1, 2))
        out[mine[k]] = np.where(bad[k, None, None], np.nan, s0 ** 2 * Sigma)
        if inner:
            Hs = G[p[k]] @ GtG_inv                                                    # H_p (K',3,d)
            HSG = Hs @ np.swapaxes(SG[p[k]], 1, 2)
            blocks = Sigma - HSG - np.swapaxes(HSG, 1, 2) + Hs @ GSG @ np.swapaxes(Hs, 1, 2)
            blocks = s0 ** 2 * 0.5 * (blocks + np.swapaxes(blocks, 1, 2))
            out_ic[mine[k]] = np.where(bad[k, None, None], np.nan, blocks)
    return out, out_ic


_POINT_CHUNK = 20_000      # points whose covariance blocks are formed at once (~10 MB of (K,3,7) arrays)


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


def point_precision_report(outcome: Adjusted, *, inverse: SchurInverse | None = None) -> tuple[dict, dict]:
    """Summary of the point precision for report.json, and the per-point arrays for figure data.

    Report: ``definition``, ``sigma0``, ``units``, ``adjustment`` (datum stated, :func:`_summary`
    statistics of σ_x, σ_y, σ_z, σ_3D) and ``inner_constraint`` (the same in the minimum-trace datum,
    None when the control defines the datum). Arrays: ``point_index`` (K,), ``point_id`` (K,),
    ``std`` (K,3), ``std_3d`` (K,) and, when available, ``inner_std`` (K,3), ``inner_std_3d`` (K,).
    ``inverse``: the S⁻¹ products at the solution, shared with the outlier tests (default: computed here).
    """
    index = _point_index(outcome, None)
    inner = int(outcome.problem.counts["datum_defect"]) > 0
    inverse = SchurInverse(outcome.solution) if inverse is None else inverse
    cov, cov_ic = _covariances(outcome, index, report_sigma0(outcome, None), inverse, inner)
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
