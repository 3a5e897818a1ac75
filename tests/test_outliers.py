"""Redundancy numbers and outlier tests (colmap_rig.stats.outliers) against the dense J, the counted
redundancy, the χ²₂ distribution under Gaussian noise and an injected blunder."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.linalg
import scipy.sparse
import scipy.stats

from colmap_rig.config import Loss, Mode, RefineOptions, SensorOptions, SolverOptions
from colmap_rig.jsonio import dumps
from colmap_rig.pipeline import refine_scene
from colmap_rig.problem import dense_system
from colmap_rig.simulate.generic import generic_block
from colmap_rig.simulate.maltese import maltese_block
from colmap_rig.solve.loss import RobustLoss
from colmap_rig.stats import outliers as ol
from colmap_rig.stats.schur_inverse import SchurInverse

TIGHT = SolverOptions(function_tolerance=1e-15, gradient_tolerance=1e-13, parameter_tolerance=1e-13)
NOISE_PX = 0.5
OPTIONS = RefineOptions(solver=TIGHT, image_sigma_px=NOISE_PX)     # the a-priori σ is the simulated noise


@pytest.fixture(scope="module")
def maltese():
    return maltese_block(num_strips=2, exposures_per_strip=5, noise_px=NOISE_PX, seed=4)


@pytest.fixture(scope="module")
def outcome(maltese):
    return refine_scene(maltese.observed, OPTIONS)


def dense_redundancy(outcome, loss: Loss = Loss.TRIVIAL, loss_scale_px: float = 1.0) -> tuple[np.ndarray, float]:
    """R_m (M,2,2) = I − J_m N⁻¹ J_mᵀ and the prior rows' share from the full dense J (IRLS weights w)."""
    lin = outcome.solution.linearization
    _, J = dense_system(lin)
    _, w = RobustLoss.from_pixels(loss, loss_scale_px, outcome.problem.obs_sigma_px).cost_and_weights(lin.residual)
    row_weight = np.concatenate([np.repeat(w, 2), np.ones(lin.prior_residual.shape[0])])
    A = np.sqrt(row_weight)[:, None] * J
    N = A.T @ A
    d = 1.0 / np.sqrt(np.diag(N))
    factor = scipy.linalg.cho_factor(N * d[:, None] * d[None, :])
    X = d[:, None] * scipy.linalg.cho_solve(factor, (A * d[None, :]).T)       # N⁻¹ Aᵀ
    M = lin.residual.shape[0]
    Am = A[:2 * M].reshape(M, 2, -1)
    Xm = X[:, :2 * M].T.reshape(M, 2, -1)
    R = np.eye(2) - np.einsum("mak,mbk->mab", Am, Xm)
    Q = lin.prior_residual.shape[0]
    prior = float(Q - np.einsum("qk,kq->", A[2 * M:], X[:, 2 * M:])) if Q else 0.0
    return R, prior


def test_schur_redundancy_equals_dense(outcome):
    R = ol.redundancy_blocks(outcome)
    R_dense, _ = dense_redundancy(outcome)
    assert R.shape == (outcome.solution.linearization.residual.shape[0], 2, 2)
    np.testing.assert_allclose(R, R_dense, atol=1e-8)


def test_selected_inverse_path_equals_dense_inverse(outcome):
    """The sparse-path S⁻¹ (entries on S's pattern, batched solves) gives the same R."""
    np.testing.assert_allclose(ol.redundancy_blocks(outcome, dense_inverse_max=0), ol.redundancy_blocks(outcome),
                               atol=1e-10)


def test_sum_of_redundancy_numbers_is_the_redundancy(outcome):
    check = ol.redundancy_check(outcome)
    assert check["prior"] == 0.0
    assert check["total"] == pytest.approx(check["counted"], abs=1e-6)
    numbers = ol.redundancy_numbers(outcome)
    assert numbers.sum() == pytest.approx(check["counted"], abs=1e-6)
    assert np.all(numbers > -1e-10) and np.all(numbers < 1 + 1e-10)


@pytest.fixture(scope="module")
def generic():
    return generic_block(num_rigs=1, num_cameras_per_rig=3, num_frames_per_rig=6, num_points3D=120,
                         noise_px=0.5, seed=5)


@pytest.mark.parametrize("dense_max_unknowns", [2000, 0], ids=["dense-factor", "supernodal-factor"])
def test_with_priors_and_robust_loss_equals_dense(generic, dense_max_unknowns):
    """Prior rows (a relative-orientation prior) and Cauchy IRLS weights: the Schur path equals the dense J,
    on both S⁻¹ paths (on S's pattern: solved with a dense factor, the selected inverse of a supernodal
    one), and the prior rows' share closes the sum."""
    solver = SolverOptions(function_tolerance=1e-15, gradient_tolerance=1e-13, parameter_tolerance=1e-13,
                           loss=Loss.CAUCHY, loss_scale_px=1.0, dense_max_unknowns=dense_max_unknowns)
    names = generic.observed.layout.sensor_name
    sensors = {names[1]: SensorOptions(prior_rotation_sigma_deg=(0.01, 0.01, 0.02),
                                       prior_translation_sigma=(0.002, 0.002, 0.002))}
    out = refine_scene(generic.observed, RefineOptions(solver=solver, sensors=sensors))
    assert out.solution.summary.linear_solver.value == ("dense" if dense_max_unknowns else "sparse")
    assert out.solution.linearization.prior_residual.shape[0] == 6
    R_dense, prior = dense_redundancy(out, Loss.CAUCHY, 1.0)
    entries = SchurInverse(out.solution, dense_inverse_max=0).entries      # S's own pattern: symmetric, diagonal
    pattern = scipy.sparse.csc_matrix((np.ones(entries.indices.size), entries.indices, entries.indptr),
                                      shape=(entries.n, entries.n))
    assert (pattern != pattern.T).nnz == 0 and np.all(pattern.diagonal() == 1.0)
    np.testing.assert_allclose(ol.redundancy_blocks(out), R_dense, atol=1e-8)
    np.testing.assert_allclose(ol.redundancy_blocks(out, dense_inverse_max=0), R_dense, atol=1e-8)
    for dim in (ol.DENSE_INVERSE_MAX, 0):
        check = ol.redundancy_check(out, dense_inverse_max=dim)
        assert 0.0 < check["prior"] < 6.0
        assert check["prior"] == pytest.approx(prior, abs=1e-8)
        assert check["total"] == pytest.approx(check["counted"], abs=1e-6)


def test_unconstrained_mode_equals_dense(generic):
    out = refine_scene(generic.observed, RefineOptions(solver=TIGHT, mode=Mode.UNCONSTRAINED))
    R_dense, _ = dense_redundancy(out)
    np.testing.assert_allclose(ol.redundancy_blocks(out), R_dense, atol=1e-8)
    assert ol.redundancy_check(out)["total"] == pytest.approx(out.problem.counts["redundancy"], abs=1e-6)


def test_gaussian_noise_false_alarm_rate(outcome):
    tests = ol.point_tests(outcome, alpha=0.01)
    assert tests["threshold"] == pytest.approx(scipy.stats.chi2.ppf(0.99, 2))
    testable = tests["testable"]
    n = int(testable.sum())
    assert n > 0.7 * testable.size          # the rest: observations of two-ray points (rank-1 R_m)
    lo, hi = scipy.stats.binom.ppf([0.0005, 0.9995], n, 0.01)
    for key in ("flagged", "flagged_apriori"):
        k = int(tests[key].sum())
        assert lo <= k <= hi, (key, k, n)
    assert tests["sigma0"] == pytest.approx(1.0, abs=0.1)
    # the a-priori statistic is χ²₂: mean 2
    assert np.nanmean(tests["statistic_apriori"][testable]) == pytest.approx(2.0, rel=0.1)
    p = tests["p_value"][testable]
    assert np.all((p >= 0) & (p <= 1))
    assert scipy.stats.kstest(tests["p_value_apriori"][testable], "uniform").pvalue > 1e-3


def test_injected_blunder_is_largest_and_flagged(maltese):
    scene = maltese.observed
    lengths = np.bincount(scene.obs_point)
    candidates = np.flatnonzero(lengths[scene.obs_point] >= 5)
    m0 = int(candidates[len(candidates) // 2])
    xy = scene.obs_xy.copy()
    xy[m0] += np.array([12.0, -16.0])                                    # a 20-px blunder
    out = refine_scene(scene.with_changes(obs_xy=xy), OPTIONS)
    tests = ol.point_tests(out, alpha=0.001)
    m = int(np.flatnonzero(out.problem.obs_index == m0)[0])
    assert tests["testable"][m]
    assert int(np.nanargmax(tests["statistic"])) == m
    assert tests["flagged"][m]
    assert np.count_nonzero(tests["flagged"]) <= 0.01 * tests["flagged"].size + 5
    table = ol.outlier_table(out, tests, tests["threshold"])
    assert table[0]["observation"] == m
    assert table[0]["image_name"] == out.scene.image_name[out.problem.obs_image[m]]
    assert table[0]["point_id"] == int(out.scene.point_id[out.problem.obs_point[m]])
    assert table[0]["residual_norm_px"] > 5.0
    stats = [row["statistic"] for row in table]
    assert stats == sorted(stats, reverse=True)
    assert len(table) == int(np.count_nonzero(tests["flagged"]))
    np.testing.assert_allclose(table[0]["residual_px"],
                               out.solution.linearization.residual[m] * out.problem.obs_sigma_px[m])
    assert m0 in ol.rejected_observations(out, tests)
    rep = ol.outlier_report(out, alpha=0.001, max_rows=3)
    assert len(rep["rows"]) == min(3, len(table)) and rep["rows"][0]["observation"] == m
    assert rep["num_flagged"] == len(table)
    assert rep["redundancy_sum"]["total"] == pytest.approx(rep["redundancy_sum"]["counted"], abs=1e-6)
    json.loads(dumps(rep))


def test_point_seen_twice_is_tested_across_the_epipolar_line(outcome):
    """A two-ray point: its 4 residuals have 1 redundancy between them, so every R_m is rank 1; each is
    tested on the redundant component (χ²₁), its statistic the χ²₂ value of the same p-value."""
    tests = ol.point_tests(outcome)
    lin = outcome.solution.linearization
    two = np.bincount(lin.obs_point)[lin.obs_point] == 2
    assert two.any()
    assert np.all(tests["min_eigenvalue"][two] < 1e-9)
    assert np.all(tests["testable"][two])
    R = tests["redundancy"]
    np.testing.assert_allclose(R, np.swapaxes(R, 1, 2))
    m = np.flatnonzero(two)[0]
    lam, vec = np.linalg.eigh(R[m])
    v = np.sqrt(ol.observation_weights(outcome)[m]) * lin.residual[m]
    t1 = (vec[:, 1] @ v) ** 2 / lam[1] / tests["sigma0"] ** 2
    assert tests["p_value"][m] == pytest.approx(scipy.stats.chi2.sf(t1, 1), rel=1e-9)
    assert not np.any(tests["flagged"] & ~tests["testable"])
    assert np.all(np.isnan(tests["statistic"][~tests["testable"]]))


def test_bad_alpha(outcome):
    with pytest.raises(ValueError):
        ol.point_tests(outcome, alpha=1.5)


def test_one_schur_inverse_serves_the_tests_and_the_point_covariances(outcome):
    """S⁻¹ and W_pᵀS⁻¹W_p are computed once for both statistics and give what each computes alone."""
    from colmap_rig.stats import points as pc

    shared = SchurInverse(outcome.solution)
    R = ol.redundancy_blocks(outcome, inverse=shared)
    entries, q = shared.entries, shared.q
    _, cov = pc.point_covariances(outcome, inverse=shared)
    assert shared.entries is entries and shared.q is q                    # not computed again
    np.testing.assert_array_equal(R, ol.redundancy_blocks(outcome))
    np.testing.assert_array_equal(cov, pc.point_covariances(outcome)[1])
    tests = ol.outlier_report_and_tests(outcome, inverse=shared)[1]
    np.testing.assert_array_equal(tests["redundancy"], R)


def test_coupling_products_equal_numpy(outcome):
    """Y_p = S⁻¹[K_p, K_p] W_p and Q_p = W_pᵀ Y_p of the compiled loop (dense S⁻¹) equal numpy's per point,
    and the chunked products on S's pattern equal them."""
    sol = outcome.solution
    dense, sparse = SchurInverse(sol), SchurInverse(sol, dense_inverse_max=0)
    assert dense.entries.dense is not None and sparse.entries.dense is None
    inv = np.linalg.inv(np.asarray(sol.reduced.matrix))
    for (c, y, q), (cs, ys, qs) in zip(dense.coupling_products(), sparse.coupling_products(), strict=True):
        for p in range(c.count.size):           # the reference, point by point
            e = slice(c.start[p], c.start[p] + c.count[p])
            Y = inv[np.ix_(c.column[e], c.column[e])] @ c.w[e]
            np.testing.assert_allclose(y[e], Y, rtol=1e-9, atol=1e-9 * np.abs(Y).max())
            np.testing.assert_allclose(q[p], c.w[e].T @ Y, rtol=1e-9, atol=1e-9 * np.abs(q[p]).max())
        np.testing.assert_array_equal(cs.column, c.column)
        np.testing.assert_allclose(ys, y, rtol=1e-9, atol=1e-9 * np.abs(y).max())
        np.testing.assert_allclose(qs, q, rtol=1e-9, atol=1e-9 * np.abs(q).max())
    rows, cols = np.triu_indices(sol.reduced.matrix.shape[0])
    keep = np.asarray(sol.reduced.matrix)[rows, cols] != 0
    np.testing.assert_allclose(sparse.entries.gather(rows[keep], cols[keep]),
                               dense.entries.gather(rows[keep], cols[keep]), rtol=1e-9, atol=1e-12)


def test_ranges_of_points_give_what_one_range_gives(outcome, monkeypatch):
    """Y and W's rows formed a few rows of W at a time (many ranges of points) give the redundancy blocks
    and Q of one range, bit for bit, and the ranges cover every eliminated point once, in order."""
    from colmap_rig.stats import schur_inverse

    whole = SchurInverse(outcome.solution)
    assert len(list(whole.coupling_products())) == 1
    R = ol.redundancy_blocks(outcome, inverse=whole)
    monkeypatch.setattr(schur_inverse, "CHUNK_ROWS", 50)
    pieces = SchurInverse(outcome.solution)
    ranges = [c.points for c, _, _ in pieces.coupling_products()]
    assert len(ranges) > 10 and ranges[0].start == 0 and ranges[-1].stop == whole.q.shape[0]
    assert all(a.stop == b.start for a, b in zip(ranges[:-1], ranges[1:]))
    np.testing.assert_array_equal(ol.redundancy_blocks(outcome, inverse=pieces), R)
    np.testing.assert_array_equal(pieces.q, whole.q)


def test_coupling_rows_sorted_by_column_within_each_point(outcome):
    """W's rows come point-major; where a point's columns are not ascending they are sorted (the compiled
    loops look them up by bisection), with the same products."""
    from types import SimpleNamespace

    from colmap_rig.stats.schur_inverse import PointCoupling

    sol = outcome.solution
    point, column, w = sol.system.w_rows()
    flip = np.lexsort((-column, point))                                   # columns descending within a point
    everything = slice(0, sol.system.structure.num_eliminated)
    system = SimpleNamespace(V=sol.system.V, structure=sol.system.structure,
                             w_rows=lambda points: (point[flip], column[flip], w[flip]))
    shuffled = PointCoupling.of(system, everything)
    plain = PointCoupling.of(sol.system, everything)
    for name in ("column", "w", "start", "count"):
        np.testing.assert_array_equal(getattr(shuffled, name), getattr(plain, name))


def test_rejection_rounds_report_the_tests_of_the_final_solution(maltese):
    """With --reject-outliers the report's tests reuse the S⁻¹ products of the last round when it removed
    nothing: they equal the tests computed afresh at the final solution, and the blunder is gone."""
    import dataclasses

    from colmap_rig.config import StatisticsOptions

    scene = maltese.observed
    xy = scene.obs_xy.copy()
    m0 = int(np.flatnonzero(np.bincount(scene.obs_point)[scene.obs_point] >= 5)[0])
    xy[m0] += np.array([12.0, -16.0])
    options = dataclasses.replace(OPTIONS, statistics=StatisticsOptions(outlier_tests=True, reject_outliers=13.8))
    out = refine_scene(scene.with_changes(obs_xy=xy), options)
    removed = out.report["outliers"]["removed"]
    blunder = (scene.image_name[scene.obs_image[m0]], int(scene.point_id[scene.obs_point[m0]]))
    assert blunder in [(r["image_name"], r["point_id"]) for r in removed]
    fresh = ol.point_tests(out)
    for key in ("redundancy", "statistic", "p_value"):
        np.testing.assert_array_equal(out.observation_tests[key], fresh[key])


@pytest.mark.parametrize("flip", [False, True])
def test_rejection_of_tied_statistics_does_not_follow_round_off(flip):
    """Two rays of a point seen twice test the same epipolar residual: statistics equal to round-off. The
    ray with the larger residual goes, whichever statistic round-off made larger; elsewhere the largest."""
    from types import SimpleNamespace

    tie = [266.9781746673643, 266.9781748984685][::-1 if flip else 1]
    stat = np.array([tie[0], 50.0, tie[1], 120.0, 90.0, 5.0, np.nan])
    obs_point = np.array([0, 1, 0, 1, 1, 2, 2])
    residual = np.array([[7.43, 0.1], [1.0, 1.0], [0.19, 7.35], [4.0, 0.0], [3.0, 0.0], [0.1, 0.1], [9.0, 9.0]])
    outcome = SimpleNamespace(
        problem=SimpleNamespace(obs_point=obs_point, obs_index=np.arange(7) + 100, obs_sigma_px=np.full(7, 0.5),
                                linearize=lambda state, rows: SimpleNamespace(residual=residual[rows])),
        solution=SimpleNamespace(state=None))
    rows = ol.rejected_observations(outcome, {"statistic": stat, "threshold": 13.8})
    np.testing.assert_array_equal(rows, [100, 103])      # point 0: the larger residual; 1: the largest statistic
