"""The solver on the real adjustment problem (colmap_rig.problem) of a small simulated rig block."""

from __future__ import annotations

import numpy as np
import pytest

from colmap_rig.config import Mode, RefineOptions, SolverOptions
from colmap_rig.problem import build_problem, dense_system, points_step
from colmap_rig.simulate.generic import generic_block
from colmap_rig.solve.lm import solve
from colmap_rig.solve.summary import Status


@pytest.fixture(scope="module")
def block():
    return generic_block(num_rigs=1, num_cameras_per_rig=3, num_frames_per_rig=5, num_points3D=60,
                         noise_px=0.5, seed=3)


TIGHT = SolverOptions(function_tolerance=1e-15, gradient_tolerance=1e-13, parameter_tolerance=1e-13)


def cost(problem, state):
    r, q = problem.residuals(state)
    return 0.5 * (np.sum(r * r) + q @ q)


@pytest.mark.parametrize("mode", [Mode.CONSTRAINED, Mode.UNCONSTRAINED, Mode.FIXED_RIG])
def test_reaches_the_dense_gauss_newton_optimum(block, mode):
    problem = build_problem(block.observed, RefineOptions(mode=mode))
    result = solve(problem, problem.initial_state, TIGHT)
    s = result.summary
    assert s.converged and s.status is not Status.MAX_ITERATIONS, s.message
    assert s.final_cost < 0.5 * s.initial_cost
    assert s.final_cost == pytest.approx(cost(problem, result.state), rel=1e-12)
    assert s.rank_deficiency == problem.expected_rank_deficiency == 0
    # independent check: dense Gauss–Newton from the initial state reaches the same cost, and a
    # dense Gauss–Newton step from our solution predicts nothing more
    state = problem.initial_state
    for _ in range(8):
        lin = problem.linearize(state)
        r, J = dense_system(lin)
        state = problem.retract(state, *points_step(lin, np.linalg.lstsq(J, -r, rcond=None)[0]))
    assert s.final_cost == pytest.approx(cost(problem, state), rel=1e-9)
    r, J = dense_system(result.linearization)
    step = np.linalg.lstsq(J, -r, rcond=None)[0]
    predicted = -(r @ J @ step) - 0.5 * np.sum((J @ step) ** 2)
    assert predicted <= 1e-8 * s.final_cost
    np.testing.assert_allclose(problem.cam_from_world(result.state).translation,
                               problem.cam_from_world(state).translation, rtol=0, atol=1e-7)


def test_free_network_rank_deficiency_is_the_datum_defect(block):
    problem = build_problem(block.observed, RefineOptions(), fix_gauge=False)
    result = solve(problem, problem.initial_state, SolverOptions())
    assert result.summary.converged, result.summary.message
    assert result.summary.rank_deficiency == problem.expected_rank_deficiency == 7
    assert result.factorization is None or result.summary.smallest_eigenvalues[6] < 1e-10
    gauged = solve(build_problem(block.observed, RefineOptions()), problem.initial_state, SolverOptions())
    assert result.summary.final_cost == pytest.approx(gauged.summary.final_cost, rel=1e-8)


def test_sparse_path_on_the_real_problem(block):
    problem = build_problem(block.observed, RefineOptions())
    dense = solve(problem, problem.initial_state, SolverOptions())
    sparse = solve(problem, problem.initial_state, SolverOptions(dense_max_unknowns=0))
    assert sparse.summary.linear_solver.value == "sparse" and sparse.summary.converged
    assert sparse.summary.final_cost == pytest.approx(dense.summary.final_cost, rel=1e-10)
    np.testing.assert_allclose(sparse.state.points, dense.state.points, rtol=0, atol=1e-7)
