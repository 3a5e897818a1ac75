"""Point covariances (colmap_rig.stats.points) against the dense inverse of the full normal matrix,
with control points (held axes) and in the inner-constraint datum (gauge invariance, pseudo-inverse)."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.linalg

from colmap_rig.config import Gauge, Loss, Refine, RefineOptions, SensorOptions, SolverOptions
from colmap_rig.pipeline import refine_scene
from colmap_rig.problem import build_problem, dense_system
from colmap_rig.problem.problem import PointControl
from colmap_rig.solve.lm import solve
from colmap_rig.solve.loss import RobustLoss
from colmap_rig.stats import points as pc
from colmap_rig.stats.schur_inverse import SchurInverse
from tests.test_problem import make_scene

from tests.test_covariance import TIGHT, block, outcome  # noqa: F401  (the same block and its fixtures)

AT_STATE = SolverOptions(max_iterations=0)          # linearise and factorise at the given state only


def normal_matrix(lin, loss: Loss = Loss.TRIVIAL, loss_scale_px: float = 1.0, obs_sigma_px=None) -> np.ndarray:
    """JᵀWJ of the full dense J (camera columns, then 3 per free point; W: IRLS weights, 1 for priors)."""
    _, J = dense_system(lin)
    M = lin.residual.shape[0]
    sigma = np.ones(M) if obs_sigma_px is None else obs_sigma_px
    _, w = RobustLoss.from_pixels(loss, loss_scale_px, sigma).cost_and_weights(lin.residual)
    row_weight = np.concatenate([np.repeat(w, 2), np.ones(J.shape[0] - 2 * M)])
    return J.T @ (row_weight[:, None] * J), J


def point_blocks(full: np.ndarray, lin) -> tuple[np.ndarray, np.ndarray]:
    """(free point indices (F,), their 3×3 diagonal blocks (F,3,3)) of a matrix over dense_system's columns."""
    n = lin.num_columns
    free = np.flatnonzero(lin.point_free)
    F = free.size
    k = np.arange(F)
    return free, full[n:, n:].reshape(F, 3, F, 3)[k, :, k, :]


def dense_point_covariance(out, sigma0: float, loss: Loss = Loss.TRIVIAL, loss_scale_px: float = 1.0):
    """σ0² × point blocks of (JᵀWJ)⁻¹ over the adjusted columns (held point axes: 0 rows/columns)."""
    lin = out.solution.linearization
    N, J = normal_matrix(lin, loss, loss_scale_px, out.problem.obs_sigma_px)
    used = np.flatnonzero(np.any(J != 0, axis=0))          # held axes are zero columns
    Nu = N[np.ix_(used, used)]
    d = 1.0 / np.sqrt(np.diag(Nu))
    inv = d[:, None] * scipy.linalg.cho_solve(scipy.linalg.cho_factor(Nu * d[:, None] * d[None, :]), np.diag(d))
    full = np.zeros_like(N)
    full[np.ix_(used, used)] = inv
    free, blocks = point_blocks(full, lin)
    return free, sigma0 ** 2 * blocks


def assert_blocks_close(ours: np.ndarray, reference: np.ndarray, rtol: float) -> None:
    """Each element within rtol of sqrt(Σ_ii Σ_jj); exact zeros where the reference has zero variance."""
    std = np.sqrt(np.einsum("kii->ki", reference))
    scale = std[:, :, None] * std[:, None, :]
    assert np.all(np.abs(ours - reference) <= rtol * scale)


@pytest.mark.parametrize("dense_inverse_max, loss, dense_max_unknowns",
                         [(4000, Loss.TRIVIAL, 6000), (0, Loss.TRIVIAL, 6000), (0, Loss.TRIVIAL, 0),
                          (4000, Loss.CAUCHY, 6000)],
                         ids=["dense-inverse", "selected-inverse", "sparse-solver", "cauchy"])
def test_blocks_equal_the_dense_inverse_of_the_normal_matrix(block, outcome, dense_inverse_max, loss,
                                                             dense_max_unknowns):
    out = outcome if (loss, dense_max_unknowns) == (Loss.TRIVIAL, 6000) else refine_scene(
        block.observed, RefineOptions(solver=SolverOptions(function_tolerance=1e-15, gradient_tolerance=1e-13,
                                                           parameter_tolerance=1e-13, loss=loss, loss_scale_px=0.5,
                                                           dense_max_unknowns=dense_max_unknowns)))
    assert out.solution.summary.linear_solver.value == ("dense" if dense_max_unknowns else "sparse")
    s0 = out.report["sigma0"]
    index, cov = pc.point_covariances(out, dense_inverse_max=dense_inverse_max)
    free, reference = dense_point_covariance(out, s0, loss, 0.5)
    np.testing.assert_array_equal(index, free)
    assert cov.shape == (free.size, 3, 3) and np.all(np.isfinite(cov))
    assert_blocks_close(cov, reference, 1e-8)
    # a-priori covariance (σ0 = 1) and a subset of points, in the order asked for
    sub = index[[7, 2, 40]]
    i2, prior = pc.point_covariances(out, sigma0=1.0, points=sub, dense_inverse_max=dense_inverse_max)
    np.testing.assert_array_equal(i2, sub)
    np.testing.assert_allclose(prior * s0 ** 2, cov[[7, 2, 40]], rtol=1e-12)
    # the correction term V⁻¹WᵀS⁻¹WV⁻¹ matters: V⁻¹ alone (cameras known) is clearly smaller
    v_inv = SchurInverse(out.solution).v_inv
    assert np.median(np.trace(cov, axis1=1, axis2=2) / np.trace(s0 ** 2 * v_inv, axis1=1, axis2=2)) > 1.2


def test_invalid_points_raise(outcome):
    P = outcome.solution.system.structure.num_points
    with pytest.raises(ValueError, match="expected"):
        pc.point_covariances(outcome, points=[P])
    with pytest.raises(ValueError, match="expected"):
        pc.point_covariances(outcome, points=[[0, 1]])


@pytest.fixture(scope="module")
def controlled():
    """A rig block whose datum the control defines (d = 0): weighted points, a point held on all axes,
    points with held axes."""
    scene = make_scene(4, n_rigs=1, n_frames=5, n_points=40, noise_px=0.5)
    pts = scene.points_in_world
    idx = np.array([0, 1, 2, 3, 4, 5])
    sigma = np.array([[0.01, 0.01, 0.02], [0.0, 0.0, 0.0], [np.nan, np.nan, 0.0], [0.02, 0.02, np.nan],
                      [0.0, 0.01, 0.03], [0.01, 0.01, 0.01]])
    control = PointControl(point=idx, value=pts[idx] + 0.005, sigma=sigma)
    problem = build_problem(scene, RefineOptions(), control=control)
    solution = solve(problem, problem.initial_state, TIGHT)
    return SimpleNamespace(problem=problem, solution=solution, report={"sigma0": 0.8}, scene=scene), sigma


def test_control_points_and_held_axes(controlled):
    out, sigma = controlled
    assert out.problem.counts["datum_defect"] == 0 and out.problem.counts["gauge"] == []
    index, cov = pc.point_covariances(out, points=np.arange(out.problem.point_free.size))
    free, reference = dense_point_covariance(out, 0.8)
    assert not out.problem.point_free[1]                          # held on all axes: not an unknown
    np.testing.assert_array_equal(cov[1], 0.0)
    mine = cov[free]
    assert_blocks_close(mine, reference, 1e-8)
    held = np.zeros((free.size, 3), dtype=bool)
    rows = np.searchsorted(free, [2, 4])
    held[rows[0], 2] = held[rows[1], 0] = True
    assert np.all(mine[held] == 0) and np.all(np.swapaxes(mine, 1, 2)[held] == 0)
    var = np.einsum("kii->ki", mine)
    assert np.all(var[~held] > 0)
    # weighted control: its σ bounds the posterior σ (σ0 = 1 scale: a-priori)
    _, apriori = pc.point_covariances(out, sigma0=1.0, points=[0, 5])
    assert np.all(np.sqrt(np.einsum("kii->ki", apriori)) < sigma[[0, 5]])
    # points not adjusted (seen once) are NaN
    lonely = np.flatnonzero(~out.problem.point_free & ~out.problem.point_priors.held.all(axis=1))
    if lonely.size:
        assert np.all(np.isnan(pc.point_covariances(out, points=lonely)[1]))
    # the control fixes the datum: no inner-constraint covariance, and the report says so
    assert pc.points_inner_constraint(out) is None
    report, arrays = pc.point_precision_report(out)
    assert report["inner_constraint"] is None and "control" in report["adjustment"]["datum"]
    assert "inner_std" not in arrays


def _at_state(scene, options, **kwargs):
    problem = build_problem(scene, options, **kwargs)
    solution = solve(problem, problem.initial_state, AT_STATE)
    return SimpleNamespace(problem=problem, solution=solution, report={"sigma0": 1.0}, scene=scene)


def _dense_inner_constraint(problem, state, d: int) -> np.ndarray:
    """P N⁺ Pᵀ point blocks: N the free (no gauge) normal matrix at ``state``, N⁺ its pseudo-inverse."""
    lin = problem.linearize(state)
    N, _ = normal_matrix(lin, obs_sigma_px=problem.obs_sigma_px)
    eig, vec = np.linalg.eigh(N)
    assert eig[d - 1] < 1e-7 * eig[d]                       # rank deficiency d: the datum defect
    pinv = (vec[:, d:] / eig[d:]) @ vec[:, d:].T
    free, _ = point_blocks(pinv, lin)
    n = lin.num_columns
    Sigma = pinv[n:, n:]
    G = pc.inner_constraint_basis(state.points[free], d).reshape(3 * free.size, d)
    P = np.eye(3 * free.size) - G @ np.linalg.solve(G.T @ G, G.T)
    F = free.size
    return (P @ Sigma @ P.T).reshape(F, 3, F, 3)[np.arange(F), :, np.arange(F), :]


@pytest.mark.parametrize("d", [7, 6])
def test_inner_constraint_is_the_gauge_free_minimum_trace_covariance(block, outcome, d):
    """Two gauges at the same state give one inner-constraint covariance, which equals P N⁺ Pᵀ."""
    names = block.observed.layout.sensor_name
    sensors = {} if d == 7 else {names[1]: SensorOptions(refine=Refine.ROTATION)}
    scene = outcome.rig_scene
    a = _at_state(scene, RefineOptions(gauge=Gauge.FARTHEST, sensors=sensors, solver=AT_STATE))
    b = _at_state(scene, RefineOptions(gauge=Gauge.COLMAP, sensors=sensors, solver=AT_STATE))
    assert a.problem.counts["datum_defect"] == d
    if d == 7:
        assert a.problem.counts["gauge"] != b.problem.counts["gauge"]
    index, ic_a = pc.points_inner_constraint(a)
    _, ic_b = pc.points_inner_constraint(b)
    free = build_problem(scene, RefineOptions(sensors=sensors), fix_gauge=False)
    reference = _dense_inner_constraint(free, a.solution.state, d)
    assert_blocks_close(ic_a, reference, 1e-8)
    assert_blocks_close(ic_b, reference, 1e-8)
    _, gauge_a = pc.point_covariances(a)
    _, gauge_b = pc.point_covariances(b)
    # the minimum-trace property, against the gauge datum
    assert np.trace(ic_a, axis1=1, axis2=2).sum() < np.trace(gauge_a, axis1=1, axis2=2).sum()
    if d == 7:      # the gauge datum depends on which exposure the gauge held (the 7th dof)
        assert not np.allclose(gauge_a, gauge_b, rtol=1e-3)
    # a subset: the datum stays the one over all the points
    sub = index[[3, 0]]
    np.testing.assert_allclose(pc.points_inner_constraint(a, points=sub)[1], ic_a[[3, 0]], rtol=1e-12)


def test_covariance_blocks_formed_a_chunk_of_points_at_a_time(outcome, monkeypatch):
    """The covariance blocks in both data formed a few points at a time are those formed all at once."""
    whole = [pc.point_covariances(outcome)[1], pc.points_inner_constraint(outcome)[1]]
    monkeypatch.setattr(pc, "_POINT_CHUNK", 7)
    pieces = [pc.point_covariances(outcome)[1], pc.points_inner_constraint(outcome)[1]]
    assert whole[0].shape[0] > 7 * 10
    for a, b in zip(pieces, whole):
        np.testing.assert_allclose(a, b, rtol=1e-14, atol=1e-14 * np.abs(b).max())


def test_report_summarises_without_per_point_arrays(outcome):
    report, arrays = pc.point_precision_report(outcome)
    index, cov = pc.point_covariances(outcome)
    np.testing.assert_array_equal(arrays["point_index"], index)
    np.testing.assert_array_equal(arrays["point_id"], outcome.scene.point_id[index])
    std = np.sqrt(np.einsum("kii->ki", cov))
    np.testing.assert_allclose(arrays["std"], std, rtol=1e-12)
    np.testing.assert_allclose(arrays["std_3d"], np.sqrt(np.trace(cov, axis1=1, axis2=2)), rtol=1e-12)
    adj = report["adjustment"]
    assert adj["num_points"] == index.size and adj["num_nan"] == 0
    assert adj["std_x"]["median"] == pytest.approx(np.median(std[:, 0]), rel=1e-12)
    assert adj["std_z"]["rms"] == pytest.approx(np.sqrt(np.mean(std[:, 2] ** 2)), rel=1e-12)
    assert adj["std_3d"]["max"] == pytest.approx(arrays["std_3d"].max(), rel=1e-12)
    assert "gauge held" in adj["datum"] and "datum defect 7" in adj["datum"]
    for text in outcome.problem.counts["gauge"]:
        assert text in adj["datum"]
    ic = report["inner_constraint"]
    assert "scale" in ic["datum"]
    assert ic["std_3d"]["max"] == pytest.approx(arrays["inner_std_3d"].max(), rel=1e-12)
    assert ic["std_3d"]["rms"] < adj["std_3d"]["rms"]               # minimum trace
    assert len(json.dumps(report)) < 3000                              # no per-point arrays in the dict


def test_degenerate_point_and_singular_system_are_nan(outcome):
    """A point whose 3×3 block is singular is NaN (the others unchanged); no factorisation: all NaN."""
    sol = outcome.solution
    V = sol.system.V.copy()
    V[5] = np.diag([1.0, 1.0, 0.0])
    system = SimpleNamespace(V=V, structure=sol.system.structure, w_rows=sol.system.w_rows,
                             w_rows_before=sol.system.w_rows_before, w_point_major=sol.system.w_point_major)
    fake = SimpleNamespace(problem=outcome.problem, report=outcome.report, scene=outcome.scene,
                           solution=SimpleNamespace(system=system, linearization=sol.linearization, state=sol.state,
                                                    reduced=sol.reduced, factorization=sol.factorization))
    _, cov = pc.point_covariances(outcome)
    _, bad = pc.point_covariances(fake)
    assert np.all(np.isnan(bad[5])) and np.count_nonzero(np.isnan(bad).any(axis=(1, 2))) == 1
    np.testing.assert_array_equal(np.delete(bad, 5, axis=0), np.delete(cov, 5, axis=0))
    _, ic = pc.points_inner_constraint(fake)
    assert np.all(np.isnan(ic[5])) and np.all(np.isfinite(np.delete(ic, 5, axis=0)))
    singular = SimpleNamespace(**{**vars(fake), "solution": SimpleNamespace(**{**vars(fake.solution),
                                                                               "factorization": None})})
    assert np.all(np.isnan(pc.point_covariances(singular)[1]))
    assert np.all(np.isnan(pc.points_inner_constraint(singular)[1]))
