"""Posterior covariances (colmap_rig.stats.covariance) against a dense inverse, finite differences and
a Monte-Carlo simulation (scripts/monte_carlo_covariance.py)."""

from __future__ import annotations


import numpy as np
import pytest
import scipy.linalg

from colmap_rig.config import Gauge, Loss, Mode, Refine, RefineOptions, SensorOptions, SolverOptions
from colmap_rig.geometry import so3
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.jsonio import dumps
from colmap_rig.pipeline import refine_scene
from colmap_rig.problem import dense_system
from colmap_rig.problem.state import perturb_rigid
from colmap_rig.simulate.generic import generic_block
from colmap_rig.solve.loss import RobustLoss
from colmap_rig.stats import covariance as cv
from tests.script_loader import load_script

TIGHT = SolverOptions(function_tolerance=1e-15, gradient_tolerance=1e-13, parameter_tolerance=1e-13)


@pytest.fixture(scope="module")
def block():
    return generic_block(num_rigs=1, num_cameras_per_rig=3, num_frames_per_rig=6, num_points3D=150,
                         noise_px=0.5, seed=3)


@pytest.fixture(scope="module")
def outcome(block):
    return refine_scene(block.observed, RefineOptions(solver=TIGHT))


def dense_camera_inverse(outcome, loss: Loss = Loss.TRIVIAL, loss_scale_px: float = 1.0) -> np.ndarray:
    """σ0² × the camera-side (n×n) block of (JᵀWJ)⁻¹ with the full dense J, points included
    (W: the loss's IRLS weights at the solution, 1 for prior rows)."""
    lin = outcome.solution.linearization
    _, J = dense_system(lin)
    _, w = RobustLoss.from_pixels(loss, loss_scale_px, outcome.problem.obs_sigma_px).cost_and_weights(lin.residual)
    row_weight = np.concatenate([np.repeat(w, 2), np.ones(lin.prior_residual.shape[0])])
    N = J.T @ (row_weight[:, None] * J)
    d = 1.0 / np.sqrt(np.diag(N))
    factor = scipy.linalg.cho_factor(N * d[:, None] * d[None, :])
    n = outcome.problem.num_columns
    inv = d[:, None] * scipy.linalg.cho_solve(factor, np.diag(d)[:, :n])
    return outcome.report["sigma0"] ** 2 * inv[:n]


def blocks_of(full: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """(K,6,6) blocks of an n×n matrix at columns (K,6) (−1: 0 rows/columns)."""
    c = np.maximum(columns, 0)
    valid = (columns[:, :, None] >= 0) & (columns[:, None, :] >= 0)
    return np.where(valid, full[c[:, :, None], c[:, None, :]], 0.0)


def assert_blocks_close(ours: np.ndarray, reference: np.ndarray, rtol: float) -> None:
    """Each element within rtol of sqrt(Σ_ii Σ_jj) (relative to the scale of its row and column)."""
    std = np.sqrt(np.diagonal(reference, axis1=1, axis2=2))
    scale = std[:, :, None] * std[:, None, :]
    assert np.all(np.abs(ours - reference) <= rtol * scale + 1e-300)


@pytest.mark.parametrize("dense_max_unknowns, loss", [(6000, Loss.TRIVIAL), (0, Loss.TRIVIAL), (6000, Loss.CAUCHY)],
                         ids=["dense", "sparse", "dense-cauchy"])
def test_blocks_equal_the_dense_inverse_of_the_normal_matrix(block, dense_max_unknowns, loss):
    options = RefineOptions(solver=SolverOptions(function_tolerance=1e-15, gradient_tolerance=1e-13,
                                                 parameter_tolerance=1e-13, dense_max_unknowns=dense_max_unknowns,
                                                 loss=loss, loss_scale_px=0.5))
    out = refine_scene(block.observed, options)
    assert out.solution.summary.linear_solver.value == ("dense" if dense_max_unknowns else "sparse")
    reference = dense_camera_inverse(out, loss, 0.5)
    problem = out.problem
    is_ref = out.rig_scene.layout.sensor_is_ref
    sensors = cv.sensor_from_rig_covariance(out)
    assert np.all(np.isnan(sensors[is_ref])) and not np.any(np.isnan(sensors[~is_ref]))
    assert_blocks_close(sensors[~is_ref], blocks_of(reference, problem.sensor_columns[~is_ref]), 1e-8)
    frames = np.arange(problem.frame_columns.shape[0])
    poses = cv.rig_from_world_covariance(out, frames)
    adjusted = np.any(problem.frame_columns >= 0, axis=1)
    assert np.count_nonzero(~adjusted) == 1                     # the gauge's first exposure
    assert np.all(np.isnan(poses[~adjusted]))
    assert_blocks_close(poses[adjusted], blocks_of(reference, problem.frame_columns[adjusted]), 1e-8)
    # the gauge's held translation component of the second exposure: zero row and column
    held = (problem.frame_columns < 0) & adjusted[:, None]
    f, k = np.argwhere(held)[0]
    assert np.all(poses[f, k] == 0) and np.all(poses[f, :, k] == 0) and np.count_nonzero(held) == 1
    # a-priori covariance: σ0 = 1
    prior = cv.sensor_from_rig_covariance(out, sigma0=1.0)
    np.testing.assert_allclose(prior[~is_ref] * out.report["sigma0"] ** 2, sensors[~is_ref], rtol=1e-12)


def test_standard_deviations_and_correlations(outcome):
    cov = cv.sensor_from_rig_covariance(outcome)
    s = 1
    np.testing.assert_allclose(cv.rotation_std_arcsec(cov)[s], np.sqrt(np.diag(cov[s])[:3]) * 206264.80624709636,
                               rtol=1e-12)
    np.testing.assert_allclose(cv.translation_std(cov)[s], np.sqrt(np.diag(cov[s])[3:]), rtol=1e-12)
    rho = cv.correlation(cov)[s]
    np.testing.assert_allclose(np.diag(rho), 1.0, rtol=1e-12)
    np.testing.assert_allclose(rho[1, 4] * np.sqrt(cov[s, 1, 1] * cov[s, 4, 4]), cov[s, 1, 4], rtol=1e-12)
    with pytest.raises(ValueError, match="expected"):
        cv.rotation_std_arcsec(cov[:, :3, :3])
    with pytest.raises(ValueError, match="expected"):
        cv.rig_from_world_covariance(outcome, [outcome.problem.frame_columns.shape[0]])


def test_lever_arm_jacobian_matches_finite_differences():
    rng = np.random.default_rng(7)
    rotvec = rng.normal(size=(4, 3))
    rotvec[0] *= 1e-12                                   # near the identity
    rotvec[1] *= (np.pi - 1e-6) / np.linalg.norm(rotvec[1])   # near π
    pose = Rigid(so3.exp(rotvec), rng.normal(size=(4, 3)))
    J = cv.lever_arm_jacobian(pose)
    h = 1e-6
    numeric = np.empty((4, 3, 6))
    for k in range(6):                                  # a loop over the 6 increment dofs
        step = np.zeros((4, 6))
        step[:, k] = h
        plus = perturb_rigid(pose, step).target_origin_in_source()
        minus = perturb_rigid(pose, -step).target_origin_in_source()
        numeric[:, :, k] = (plus - minus) / (2 * h)
    np.testing.assert_allclose(J, numeric, rtol=0, atol=1e-8)
    # propagated covariance of the lever arm = J Σ Jᵀ
    A = rng.normal(size=(4, 6, 6))
    cov = A @ np.swapaxes(A, 1, 2)
    np.testing.assert_allclose(cv.lever_arm_covariance(pose, cov), numeric @ cov @ np.swapaxes(numeric, 1, 2),
                               rtol=1e-6)


def test_held_dofs_are_zero_and_flagged(block):
    names = block.observed.layout.sensor_name
    options = RefineOptions(solver=TIGHT, sensors={names[1]: SensorOptions(refine=Refine.ROTATION)})
    out = refine_scene(block.observed, options)
    assert out.problem.counts["datum_defect"] == 6            # the held lever arm fixes the scale
    cov = cv.sensor_from_rig_covariance(out)
    held = cv.held_dofs(out)
    np.testing.assert_array_equal(held[1], [False] * 3 + [True] * 3)
    assert not held[2].any() and held[0].all()
    assert np.all(cov[1, 3:] == 0) and np.all(cov[1, :, 3:] == 0) and np.all(np.diag(cov[1])[:3] > 0)
    reference = dense_camera_inverse(out)
    assert_blocks_close(cov[1:], blocks_of(reference, out.problem.sensor_columns[1:]), 1e-8)
    # a rotation step turns the lever arm −Rᵀt (t held): its std is not zero
    assert np.all(cv.lever_arm_std(out.rig_scene.sensor_from_rig, cov)[1] > 0)
    # d = 6: the gauge holds the first exposure only; every other exposure is fully adjusted
    poses = cv.rig_from_world_covariance(out, np.arange(out.problem.frame_columns.shape[0]))
    nan = np.all(np.isnan(poses), axis=(1, 2))
    assert nan.sum() == 1 and np.all(np.diagonal(poses[~nan], axis1=1, axis2=2) > 0)
    report = cv.covariance_report(out)
    assert report["sensors"][1]["held_dofs"] == ["tx", "ty", "tz"]
    assert report["sensors"][1]["sensor_from_rig_std"]["translation"] == [0.0, 0.0, 0.0]
    assert report["sensors"][0]["correlation"] is None


def test_rotation_covariance_is_datum_invariant(block):
    farthest = refine_scene(block.observed, RefineOptions(solver=TIGHT, gauge=Gauge.FARTHEST))
    colmap = refine_scene(block.observed, RefineOptions(solver=TIGHT, gauge=Gauge.COLMAP))
    assert farthest.problem.counts["gauge"] != colmap.problem.counts["gauge"]
    a, b = cv.sensor_from_rig_covariance(farthest), cv.sensor_from_rig_covariance(colmap)
    np.testing.assert_allclose(a[1:, :3, :3], b[1:, :3, :3], rtol=1e-5)
    # translations (scale) and exposure poses depend on the datum
    assert not np.allclose(a[1:, 3:, 3:], b[1:, 3:, 3:], rtol=1e-3)


def test_report_flags_high_correlations(outcome):
    report = cv.covariance_report(outcome, correlation_threshold=0.95)
    cov = cv.sensor_from_rig_covariance(outcome)
    assert [s["name"] for s in report["sensors"]] == list(outcome.rig_scene.layout.sensor_name)
    flagged = 0
    for s, entry in enumerate(report["sensors"][1:], start=1):
        rho = cv.correlation(cov)[s]
        expected = {(cv.DOF_NAMES[i], cv.DOF_NAMES[j]) for i in range(6) for j in range(i + 1, 6)
                    if abs(rho[i, j]) > 0.95}
        assert {tuple(h["dofs"]) for h in entry["high_correlations"]} == expected
        flagged += len(expected)
        np.testing.assert_allclose(entry["lever_arm_std"],
                                   cv.lever_arm_std(outcome.rig_scene.sensor_from_rig, cov)[s], rtol=1e-12)
        assert len(entry["correlation"]) == 6 and len(entry["sensor_from_rig_std"]["rotation_arcsec"]) == 3
    assert flagged > 0          # a narrow-angle rig: rotation about x and translation along y go together
    assert '"rotation_arcsec": [\n          null' in dumps(report)        # the reference sensor


def test_unconstrained_mode_has_no_relative_orientation_covariance(block):
    out = refine_scene(block.observed, RefineOptions(mode=Mode.UNCONSTRAINED))
    assert np.all(np.isnan(cv.sensor_from_rig_covariance(out)))
    assert cv.held_dofs(out).all()
    poses = cv.rig_from_world_covariance(out, np.arange(3))
    assert np.all(np.isnan(poses[0])) and np.all(np.diagonal(poses[1], axis1=0, axis2=1) > 0)


@pytest.fixture(scope="module")
def script():
    return load_script("monte_carlo_covariance")


def test_monte_carlo_errors_match_the_covariance(script, block):
    """200 noise realisations (the script runs ≥ 50, 200 by default) of the small block, started from the
    truth so that the held gauge values are the true ones (the estimate's datum is the truth's).

    Band 0.8–1.25 for the pooled per-sensor ratios mean‖e‖²/mean tr Σ; at 200 realisations of 3-dof
    blocks their standard error is ≈ 0.06, checked below, so the band is ≥ 3 standard errors wide.
    """
    R = 200
    result = script.monte_carlo(block, realisations=R, noise_px=0.5, seed=11)
    table = script.ratios(result)
    assert len(table["sensors"]) == 2
    for name, r in table["sensors"].items():
        for key in ("rotation", "translation", "lever_arm"):
            ratio, standard_error = r[key]
            assert standard_error < 0.07, (name, key, standard_error)
            assert 0.8 <= ratio <= 1.25, (name, key, ratio)
        assert 0.8 <= r["nees"] <= 1.25, (name, r["nees"])
    e = table["exposures"]
    assert e["count"] == 5
    for key in ("rotation", "translation"):
        assert 0.8 <= e[key][0] <= 1.25, (key, e[key])
    assert 0.8 <= e["nees"] <= 1.25
    # negative control: without the σ0² scaling (σ0 ≈ 0.5 here) the same errors give ≈ 0.25
    s = np.flatnonzero(~result["is_reference"])[0]
    unscaled = result["sensor_cov"][:, s] / result["sigma0"][:, None, None] ** 2
    ratio, _ = script.pooled_ratio(result["sensor_error"][:, s, :3], unscaled[:, :3, :3])
    assert 0.15 < ratio < 0.4


def test_inner_constraint_centres_do_not_depend_on_the_gauge():
    from colmap_rig.config import Gauge, GroupingOptions
    from colmap_rig.geometry.similarity import fit_similarity
    from colmap_rig.pipeline import refine_scene
    from colmap_rig.simulate.maltese import maltese_block
    from colmap_rig.stats.covariance import exposure_centres_inner_constraint, lever_arm_jacobian, joint_covariance

    grouping = GroupingOptions(frame_pattern=r"(?P<sensor>[a-z]+/)(?P<frame>.*)", ref_sensor="nadir/")
    block = maltese_block(noise_px=0.5, seed=2, num_strips=2, exposures_per_strip=5)
    traces, centres, gauge_traces = {}, {}, {}
    for gauge in (Gauge.FARTHEST, Gauge.COLMAP):
        outcome = refine_scene(block.observed, RefineOptions(grouping=grouping, gauge=gauge))
        frames, cov = exposure_centres_inner_constraint(outcome)
        assert cov.shape == (len(frames), 3, 3) and len(frames) == 10
        pose = outcome.solution.state.rig_from_world[frames]
        centres[gauge] = pose.target_origin_in_source()
        traces[gauge] = np.trace(cov, axis1=1, axis2=2).sum()
        # the gauge datum's own centre covariance has a larger trace (the minimum-trace property)
        K = len(frames)
        joint = joint_covariance(outcome.problem, outcome.solution, outcome.problem.frame_columns[frames],
                                 outcome.report["sigma0"]).reshape(K, 6, K, 6)
        J = lever_arm_jacobian(pose)
        gauge_traces[gauge] = np.einsum("iab,ibic,iac->", J, joint, J)
        assert traces[gauge] < gauge_traces[gauge]
    # the two gauges hold different exposures: their gauge-datum covariances differ, the inner-constraint
    # ones agree once the free network's scale between the two solutions is accounted for
    scale = fit_similarity(centres[Gauge.COLMAP], centres[Gauge.FARTHEST]).scale
    assert abs(traces[Gauge.FARTHEST] / (scale ** 2 * traces[Gauge.COLMAP]) - 1) < 1e-6
    assert abs(gauge_traces[Gauge.FARTHEST] / (scale ** 2 * gauge_traces[Gauge.COLMAP]) - 1) > 1e-3
