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
G_m S⁻¹ G_mᵀ = C_m S⁻¹ C_mᵀ − B_m F_mᵀ − F_m B_mᵀ + F_m Q_p F_mᵀ with F_m = E_m V_p⁻¹, B_m = C_m Y_p,
Y_p = S⁻¹[K_p, K_p] W_p and Q_p = W_pᵀ S⁻¹ W_p: Y_p and Q_p once per point (3|K_p|² flops, shared
with the point covariances: ``stats.schur_inverse``), per observation only its own columns — not
2|K_p|² per observation (a point seen 35 times has |K_p| ≈ 230): one compiled loop over the
observations, S⁻¹ on an observation's own columns read in the dense inverse (on S's pattern: gathered
first, in chunks of observations).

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
from typing import Protocol

import numpy as np

from colmap_rig.compiled import LIBRARY, pointer, threads_for
from colmap_rig.distributions import log_normal_sf
from colmap_rig.problem.problem import Problem
from colmap_rig.scene.types import Scene
from colmap_rig.solve.lm import SolveResult
from colmap_rig.config import Loss
from colmap_rig.solve.loss import RobustLoss
from colmap_rig.stats.schur_inverse import DENSE_INVERSE_MAX, InverseEntries, PointCoupling, SchurInverse

logger = logging.getLogger(__name__)

MIN_REDUNDANCY = 1e-6           # min eigenvalue of R_m below this: the observation is untestable
_TIED_RTOL = 1e-6               # statistics of one point this close (relative) test the same residual
_OBSERVATIONS_AT_ONCE = 8192    # observations whose camera-side Jacobians are stacked at once (~4 MB)


class Adjusted(Protocol):
    """What the outlier tests need of ``colmap_rig.pipeline.RefineOutcome``."""

    scene: Scene
    problem: Problem
    solution: SolveResult
    report: dict           # "sigma0": a-posteriori σ0 (unit weight); "counts": {"redundancy": r}


def residuals(outcome: Adjusted, rows: np.ndarray | None = None) -> np.ndarray:
    """Whitened image residuals (M,2) at the solution, of the observations ``rows`` (R,) only when given."""
    problem, state = outcome.problem, outcome.solution.state
    return problem.residuals(state)[0] if rows is None else problem.linearize(state, rows).residual


def observation_weights(outcome: Adjusted, residual: np.ndarray | None = None) -> np.ndarray:
    """IRLS weights (M,) of the image observations at the solution, as in the solve (1 for the trivial loss);
    ``residual``: :func:`residuals` when at hand."""
    summary = outcome.solution.summary
    loss = RobustLoss.from_pixels(summary.loss, summary.loss_scale_px, outcome.problem.obs_sigma_px)
    return loss.cost_and_weights(residuals(outcome) if residual is None else residual)[1]


def _camera_stack(lin, scale: np.ndarray, rows: slice) -> tuple[np.ndarray, np.ndarray]:
    """Camera-side columns (R, Kc) (−1 none) and Jacobians (R, 2, Kc) times ``scale`` (R,) of the rows
    ``rows`` of ``lin``, all block types (the Jacobians of held columns are left as they are: unused)."""
    widths = [np.asarray(block.column).shape[1] for block in lin.camera_blocks]
    R = len(scale)
    cols, jacs = np.empty((R, sum(widths)), np.int64), np.empty((R, 2, sum(widths)))
    k0 = 0
    for block, k in zip(lin.camera_blocks, widths):
        ob = np.asarray(block.obs_block, dtype=np.int64)[rows]
        column = np.asarray(block.column, dtype=np.int64)
        cols[:, k0:k0 + k] = np.where((ob >= 0)[:, None], column[np.maximum(ob, 0)], -1)
        np.multiply(scale[:, None, None], block.jacobian[rows], out=jacs[:, :, k0:k0 + k])
        k0 += k
    return cols, jacs


def redundancy_blocks(outcome: Adjusted, *, dense_inverse_max: int = DENSE_INVERSE_MAX,
                      inverse: SchurInverse | None = None) -> np.ndarray:
    """R_m = I − J_m N⁻¹ J_mᵀ (M,2,2) per image observation (whitened, IRLS-weighted as in the solve).

    NaN for every observation when the reduced system at the solution was not factorised (gauge
    freedom), or was factorised damped; NaN for observations of points whose 3×3 block is singular.
    """
    return _redundancy(outcome, _schur_inverse(outcome, inverse, dense_inverse_max))[0]


def _schur_inverse(outcome: Adjusted, inverse: SchurInverse | None, dense_inverse_max: int) -> SchurInverse:
    return SchurInverse(outcome.solution, dense_inverse_max) if inverse is None else inverse


def _redundancy(outcome: Adjusted, inverse: SchurInverse, residual: np.ndarray | None = None
                ) -> tuple[np.ndarray, float]:
    """(R (M,2,2), the prior rows' redundancy share) — see :func:`redundancy_blocks`. The observations
    go range of eliminated points by range (:meth:`SchurInverse.coupling_products`), those of held
    points after them, each range with its own Jacobians (``Problem.linearize`` of its rows);
    ``residual``: :func:`residuals` when at hand (for the IRLS weights)."""
    sol, problem = outcome.solution, outcome.problem
    M = problem.num_observations
    out = np.full((M, 2, 2), np.nan)
    if not inverse.usable:
        logger.warning("the reduced system at the solution is not an undamped factorised system (gauge freedom?): "
                       "redundancy numbers are NaN")
        return out, float("nan")
    st = sol.system.structure
    sw = np.sqrt(observation_weights(outcome, residual))
    pe = np.full(st.num_points, -1, dtype=np.int64)
    pe[st.eliminated] = np.arange(st.num_eliminated)
    obs_pe = pe[problem.obs_point]                                  # −1: a held point (no point columns)
    for c, y, q in inverse.coupling_products():
        rows = st.point_obs[st.point_obs_ptr[c.points.start]:st.point_obs_ptr[c.points.stop]]
        _observation_blocks(out, rows, obs_pe[rows] - c.points.start, problem.linearize(sol.state, rows), sw,
                            inverse, c, y, q)
    held = np.flatnonzero(obs_pe < 0)
    none = PointCoupling.empty()
    lin = problem.linearize(sol.state, held)                        # (and every prior row)
    _observation_blocks(out, held, np.full(held.size, -1, np.int64), lin, sw, inverse, none, none.w,
                        np.zeros((0, 3, 3)))
    prior = _prior_share(lin, inverse.entries)
    logger.info("redundancy numbers: sum over image observations %.3f, prior rows %.3f",
                float(np.nansum(np.trace(out, axis1=1, axis2=2))), prior)
    return out, prior


def _observation_blocks(out, rows, point, lin, sw, inverse: SchurInverse, c: PointCoupling, y, q) -> None:
    """R_m into ``out[rows]`` for the observations ``rows`` (R,) of the range of points ``c`` (``lin``
    their linearisation, their index ``point`` in it, −1 held; Y ``y`` and Q ``q`` of the range; ``sw``
    (M,) the square roots of the IRLS weights): the module docstring's I − E V⁻¹ Eᵀ − G S⁻¹ Gᵀ, for a
    held point I − C S⁻¹ Cᵀ, by one compiled loop over a chunk of observations at a time (S⁻¹ on their
    own columns read in the dense inverse, or found on S's pattern)."""
    entries = inverse.entries
    v_inv = np.ascontiguousarray(inverse.v_inv[c.points])
    bad = ~inverse.ok[c.points]
    Kc = sum(np.asarray(block.column).shape[1] for block in lin.camera_blocks)
    cost = Kc * Kc * (1 if entries.dense is not None else 8) + 20     # S⁻¹ read in place, or found on its pattern
    for m0 in range(0, rows.size, _OBSERVATIONS_AT_ONCE):    # a loop over chunks of observations
        local = slice(m0, m0 + _OBSERVATIONS_AT_ONCE)                          # of ``lin``
        m = rows[local]
        pt = np.ascontiguousarray(point[local], dtype=np.int64)
        cols, C = _camera_stack(lin, sw[m], local)                             # (Mc,Kc), (Mc,2,Kc)
        E = sw[m, None, None] * np.asarray(lin.point_jacobian[local], dtype=np.float64)   # (Mc,2,3)
        block = np.empty((m.size, 2, 2))
        LIBRARY.observation_redundancy(
            pointer(cols, np.int64), pointer(C), *entries.compiled_arguments(), pointer(E), pointer(pt, np.int64),
            m.size, Kc, pointer(c.start, np.int64), pointer(c.count, np.int64), pointer(c.column, np.int64),
            pointer(y), pointer(q), pointer(v_inv), pointer(block), threads_for(m.size * cost))
        entries.check_found(block)
        if bad.size:
            block[(pt >= 0) & bad[np.maximum(pt, 0)]] = np.nan
        out[m] = block


def _prior_share(lin, inverse: InverseEntries) -> float:
    """Redundancy share of the prior rows: Q − tr(S⁻¹ J_qᵀ J_q) (priors touch camera columns only)."""
    Jq = lin.prior_jacobian
    if Jq is None:                                    # no prior rows
        return 0.0
    JtJ = (Jq.T @ Jq).tocoo()                         # within S's pattern (S holds J_qᵀJ_q)
    rows_used = np.count_nonzero(np.diff(Jq.tocsr().indptr))
    return float(rows_used - np.sum(inverse.gather(JtJ.row, JtJ.col) * JtJ.data))


def redundancy_numbers(outcome: Adjusted, *, blocks: np.ndarray | None = None) -> np.ndarray:
    """Scalar redundancy numbers r_i = diag(R_m) (M,2) of the u and v coordinates."""
    R = redundancy_blocks(outcome) if blocks is None else _check_blocks(blocks)
    return np.diagonal(R, axis1=1, axis2=2).copy()


def redundancy_check(outcome: Adjusted, *, dense_inverse_max: int = DENSE_INVERSE_MAX,
                     inverse: SchurInverse | None = None) -> dict:
    """Σ r_i over the image observations (``image``), the prior rows' share (``prior``), their
    ``total`` (= ℓ − rank N) and the counted redundancy r = ℓ − p + d (``counted``)."""
    R, prior = _redundancy(outcome, _schur_inverse(outcome, inverse, dense_inverse_max))
    image = float(np.nansum(np.trace(R, axis1=1, axis2=2)))
    return {"image": image, "prior": prior, "total": image + prior,
            "counted": int(outcome.problem.counts["redundancy"])}


def point_tests(outcome: Adjusted, *, alpha: float = 0.001, min_redundancy: float = MIN_REDUNDANCY,
                blocks: np.ndarray | None = None, inverse: SchurInverse | None = None,
                residual: np.ndarray | None = None) -> dict:
    """χ²₂ tests of every image observation's 2-D residual.

    Returns arrays over the M observations: ``redundancy`` (M,2,2) R_m, ``redundancy_numbers``
    (M,2), ``min_eigenvalue`` (M,), ``testable`` (M,) bool, ``statistic`` (M,) T_m with the
    a-posteriori σ0 and ``p_value`` (M,), ``statistic_apriori``/``p_value_apriori`` (σ0 = 1),
    ``flagged`` (M,) bool (testable and T_m > ``threshold``), ``flagged_apriori``; scalars
    ``alpha``, ``threshold`` = chi2.ppf(1 − alpha, 2), ``sigma0``. Untestable observations have NaN
    statistics and p-values and are never flagged. ``blocks``: R_m computed before; ``inverse``: the
    S⁻¹ products to compute them from (default: computed here); ``residual``: :func:`residuals` when at hand.
    """
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"{alpha=} but expected 0 < alpha < 1")
    r = residuals(outcome) if residual is None else residual
    R = _redundancy(outcome, _schur_inverse(outcome, inverse, DENSE_INVERSE_MAX), r)[0] if blocks is None \
        else _check_blocks(blocks)
    if R.shape[0] != r.shape[0]:
        raise ValueError(f"{R.shape=} but expected ({r.shape[0]},2,2)")
    robust = outcome.solution.summary.loss is not Loss.TRIVIAL
    v = r if robust else np.sqrt(observation_weights(outcome, r))[:, None] * r   # (M,2)
    finite = np.all(np.isfinite(R), axis=(1, 2))
    Rf = np.where(finite[:, None, None], R, np.eye(2))
    a, b, d = Rf[:, 0, 0], Rf[:, 0, 1], Rf[:, 1, 1]
    half_gap = np.hypot(0.5 * (a - d), b)                  # R's eigenvalues: (a + d)/2 ∓ half_gap
    eig, high = 0.5 * (a + d) - half_gap, 0.5 * (a + d) + half_gap
    min_eig = np.where(finite, eig, np.nan)
    testable = finite & (eig >= min_redundancy)
    det = np.where(testable, a * d - b * b, 1.0)
    quad = (d * v[:, 0] ** 2 - 2.0 * b * v[:, 0] * v[:, 1] + a * v[:, 1] ** 2) / det   # vᵀR⁻¹v
    quad = np.where(testable, quad, np.nan)
    # rank 1 (a point seen twice: only the component across the epipolar line is redundant): that
    # component's χ²₁ statistic, given as the χ²₂ value of the same p-value so that one threshold holds
    one_d = finite & ~testable & (high >= min_redundancy)
    a1, b1, d1, h1 = a[one_d], b[one_d], d[one_d], high[one_d]
    first = a1 >= d1                 # the eigenvector of ``high``: (h − d, b) or (b, h − a), the longer of the two
    u0, u1 = np.where(first, h1 - d1, b1), np.where(first, b1, h1 - a1)
    across = (u0 * v[one_d, 0] + u1 * v[one_d, 1]) ** 2 / ((u0 * u0 + u1 * u1) * h1)

    def as_chi2_2(t1: np.ndarray) -> np.ndarray:      # χ²₁ sf = 2Φ(−√t), χ²₂ isf(p) = −2 ln p
        return -2.0 * (np.log(2.0) + log_normal_sf(np.sqrt(t1)))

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
    residual_px = residuals(outcome, above) * problem.obs_sigma_px[above, None]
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
    too, and removing them all at once discards good observations. Statistics within ``_TIED_RTOL`` of
    the largest tie with it (a point seen twice: both rays test the one residual across the epipolar
    line, so the data cannot tell which ray is wrong, and round-off would choose): of those, the one
    with the larger residual (px) goes, then the earlier row. Untestable observations are never among them."""
    thr = tests["threshold"] if threshold is None else float(threshold)
    stat = np.nan_to_num(np.asarray(tests["statistic"]), nan=-np.inf)
    above = np.flatnonzero(stat > thr)
    obs_point = outcome.problem.obs_point
    best = np.full(int(obs_point.max(initial=-1)) + 1, -np.inf)
    np.maximum.at(best, obs_point[above], stat[above])
    tied = above[stat[above] >= best[obs_point[above]] * (1.0 - _TIED_RTOL)]
    residual_px = residuals(outcome, tied) * outcome.problem.obs_sigma_px[tied, None]
    order = tied[np.lexsort((-np.hypot(residual_px[:, 0], residual_px[:, 1]), obs_point[tied]))]
    _, first = np.unique(obs_point[order], return_index=True)
    return np.sort(outcome.problem.obs_index[order[first]])


def outlier_report(outcome: Adjusted, *, alpha: float = 0.001, threshold: float | None = None,
                   max_rows: int = 100, dense_inverse_max: int = DENSE_INVERSE_MAX) -> dict:
    """The ``outliers`` section of report.json: test definition, counts, the redundancy sum check and
    the ``max_rows`` largest rows of :func:`outlier_table` above ``threshold`` (default chi2.ppf(1 − alpha, 2))."""
    return outlier_report_and_tests(outcome, alpha=alpha, threshold=threshold, max_rows=max_rows,
                                    dense_inverse_max=dense_inverse_max)[0]


def outlier_report_and_tests(outcome: Adjusted, *, alpha: float = 0.001, threshold: float | None = None,
                             max_rows: int = 100, dense_inverse_max: int = DENSE_INVERSE_MAX,
                             inverse: SchurInverse | None = None) -> tuple[dict, dict]:
    """:func:`outlier_report` and the :func:`point_tests` arrays it was made from; ``inverse``: the S⁻¹
    products at the solution, shared with the point covariances (default: computed here)."""
    r = residuals(outcome)
    R, prior = _redundancy(outcome, _schur_inverse(outcome, inverse, dense_inverse_max), r)
    tests = point_tests(outcome, alpha=alpha, blocks=R, residual=r)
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
