"""Convergence from hard starts (issue 10): every seeded start reaches the optimum reached from the
truth (cost within 1e-6 relative, the same ℓ and redundancy); points behind cameras are set aside,
re-triangulated and re-admitted; gross outliers end within 1.5× of the clean block's object-space error."""

import numpy as np
import pytest

from colmap_rig.config import CameraOptions, Mode, RefineOptions, SolverOptions, StatisticsOptions
from colmap_rig.convergence import BEHIND_AT_START, INCONSISTENT, UNTESTABLE
from colmap_rig.geometry.similarity import helmert_rms
from colmap_rig.pipeline import refine_scene
from colmap_rig.report import html as report_html
from colmap_rig.report.summary import refine_summary
from colmap_rig.simulate.convergent import PIXEL_SIZE_MM, convergent_network, dslr_camera
from colmap_rig.simulate.generic import generic_block

SIGMA_PX = 0.5


def _rig_block(**perturbation):
    return generic_block(num_frames_per_rig=12, num_points3D=600, track_length=(5, 10), seed=1, noise_px=SIGMA_PX,
                         **perturbation)


def _from_truth(block, options):
    """The optimum reached from the true values with the block's own (noisy) observations."""
    start = block.truth.with_changes(obs_xy=block.observed.obs_xy, cameras=block.observed.cameras)
    return refine_scene(start, options)


def _assert_same_optimum(outcome, optimum):
    assert outcome.report["termination"]["converged"]
    assert outcome.problem.counts["observations"] == optimum.problem.counts["observations"]
    assert outcome.problem.counts["redundancy"] == optimum.problem.counts["redundancy"]
    final, best = outcome.solution.summary.final_cost, optimum.solution.summary.final_cost
    assert abs(final - best) <= 1e-6 * best


@pytest.mark.parametrize("perturbation", [
    dict(frame_sigma_deg=1.0), dict(frame_sigma_deg=3.0), dict(frame_sigma_deg=10.0),
    dict(frame_sigma_m=0.05), dict(frame_sigma_m=0.25), dict(frame_sigma_m=1.0),      # 1 %, 5 %, 20 % of 5
    dict(relative_sigma_deg=2.0), dict(relative_sigma_deg=10.0),
], ids=["pose-1deg", "pose-3deg", "pose-10deg", "pose-1pct", "pose-5pct", "pose-20pct", "rig-2deg", "rig-10deg"])
def test_hard_starts_reach_the_optimum_from_the_truth(perturbation):
    block = _rig_block(**perturbation)
    options = RefineOptions(image_sigma_px=SIGMA_PX)
    outcome = refine_scene(block.observed, options)
    _assert_same_optimum(outcome, _from_truth(block, options))
    assert outcome.report["convergence"]["observations"]["excluded"] == 0
    assert "linearization" not in outcome.solution.__dict__     # the tests linearise range by range


def _behind_block(fraction: float, seed: int):
    """The convergent self-calibration block with ``fraction`` of its points mirrored through the centre
    of one camera that sees them (behind it), poses 5 cm / 0.3° off, nominal intrinsics."""
    calibration, params = dslr_camera("none")
    block = convergent_network(calibration=calibration, params=params, seed=seed, noise_px=SIGMA_PX,
                               pose_sigma_m=0.05, pose_sigma_deg=0.3, start_model="SIMPLE_PINHOLE",
                               start_focal_sigma=0.03, start_pp_sigma_px=0.0, start_distortion_sigma=0.0)
    scene = block.observed
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(scene.point_id), max(1, int(fraction * len(scene.point_id))), replace=False)
    first = np.array([np.flatnonzero(scene.obs_point == p)[0] for p in pick])
    centre = scene.cam_from_world().target_origin_in_source()[scene.obs_image[first]]
    points = scene.points_in_world.copy()
    points[pick] = 2.0 * centre - points[pick]
    camera = CameraOptions(camera_id=1, model="photogrammetric", pixel_size_mm=PIXEL_SIZE_MM, radial=2,
                           tangential=0, refine=("focal", "principal_point", "radial"))
    options = RefineOptions(mode=Mode.UNCONSTRAINED, image_sigma_px=SIGMA_PX, cameras=(camera,))
    return block, scene.with_changes(points_in_world=points), options


@pytest.mark.parametrize("seed", [0, 1])
def test_points_behind_cameras_are_set_aside_and_readmitted(seed):
    """Without the policy this block stalls at σ0 ≈ 170 px with c ≈ 2–5 mm (100 iterations); with it
    every observation comes back and the optimum is the one reached from the truth."""
    block, scene, options = _behind_block(0.05, seed)
    outcome = refine_scene(scene, options)
    conv = outcome.report["convergence"]
    reasons = {s["reason"] for s in conv["stages"] if s["stage"] == "set_aside"}
    assert BEHIND_AT_START in reasons
    assert conv["observations"]["readmitted"] == conv["observations"]["set_aside"] > 0
    assert conv["observations"]["excluded"] == 0 and conv["excluded"] == []
    assert conv["observations"]["image_points_adjusted"] == conv["observations"]["image_points_total"]
    assert [s["stage"] for s in conv["stages"]][:4] == ["set_aside", "set_aside", "adjust", "retriangulate"]
    assert outcome.report["behind_camera"] == {"initial": conv["stages"][0]["observations"], "final": 0}
    _assert_same_optimum(outcome, _from_truth(block, options))
    text = refine_summary(outcome.report)
    assert f"convergence: {conv['observations']['set_aside']} image points set aside" in text
    assert "behind_camera_at_start" in text
    section = report_html._convergence(outcome.report)        # the page's section (its figures take seconds)
    assert 'id="convergence"' in section and "readmit" in section and "behind_camera_at_start" in section


def test_report_of_several_adjustments_counts_from_the_input(monkeypatch):
    """With set-aside rounds the report's initial RMSRE is at the input's values (not at the last round's
    start), the summary gives the iterations of all the adjustments, and timing_s sums their solves."""
    from colmap_rig import pipeline

    summaries = []

    def recorded(*args, **kwargs):
        solution = solve(*args, **kwargs)
        summaries.append(solution.summary)
        return solution

    solve = pipeline.solve
    monkeypatch.setattr(pipeline, "solve", recorded)
    _, scene, options = _behind_block(0.05, 0)
    outcome = refine_scene(scene, options)
    conv, report = outcome.report["convergence"], outcome.report
    assert conv["adjustments"] == len(summaries) >= 2
    problem = outcome.problem                       # all the input's observations (every one re-admitted)
    assert conv["observations"]["image_points_adjusted"] == len(problem.obs_image)
    v0 = problem.residuals(problem.initial_state)[0] * problem.obs_sigma_px[:, None]
    assert report["initial_rmsre_px"] == pytest.approx(np.sqrt(np.mean(v0 ** 2)), rel=1e-12)
    assert report["initial_rmsre_px"] > 10 * report["rmsre_px"]
    assert f"{conv['iterations_total']} iterations in {conv['adjustments']} adjustments" in refine_summary(report)
    for stage in ("linearize", "schur", "factorize", "evaluate"):
        assert report["timing_s"]["solve_stages"][stage] == pytest.approx(
            sum(getattr(s.timings, stage) for s in summaries), rel=1e-12)
    assert set(report["timing_s"]) == {"total", "grouping", "averaging", "build", "solve", "statistics",
                                       "solve_stages"}


def test_retriangulate_recovers_stale_points():
    """``retriangulate``: points moved far off (stale) and some rays replaced by gross outliers are
    triangulated robustly from the poses; the block then reaches the optimum."""
    block = _rig_block()
    scene = block.observed
    rng = np.random.default_rng(5)
    stale = scene.points_in_world + rng.normal(0.0, 0.5, scene.points_in_world.shape)
    options = RefineOptions(image_sigma_px=SIGMA_PX, retriangulate=True)
    outcome = refine_scene(scene.with_changes(points_in_world=stale), options)
    info = outcome.report["convergence"]["retriangulated_at_start"]
    assert info["triangulated"] == info["points"] == len(scene.point_id)
    _assert_same_optimum(outcome, _from_truth(block, options))


def test_huber_irls_converges_on_outliers():
    """From the truth, 10 % of the image points 10–60 px off, Huber at 1 px and no rejection: IRLS alone
    crawled (gain ratio 2.000, 100 iterations without converging); with the second-order
    model for points mostly beyond the scale it converges."""
    block = _rig_block()
    rng = np.random.default_rng(7)
    scene = block.truth.with_changes(obs_xy=block.observed.obs_xy)
    bad = rng.choice(len(scene.obs_image), len(scene.obs_image) // 10, replace=False)
    xy = scene.obs_xy.copy()
    angle = rng.uniform(0, 2 * np.pi, len(bad))
    xy[bad] += np.column_stack([np.cos(angle), np.sin(angle)]) * rng.uniform(10, 60, len(bad))[:, None]
    options = RefineOptions(image_sigma_px=SIGMA_PX, solver=SolverOptions(loss="huber", loss_scale_px=1.0))
    outcome = refine_scene(scene.with_changes(obs_xy=xy), options)
    assert outcome.report["termination"]["converged"]
    assert outcome.report["iterations"] < 100


def _adjusted_points_rms(outcome, truth):
    """Helmert RMS of the points in the final adjustment against the truth."""
    free = np.zeros(len(truth.point_id), dtype=bool)
    free[outcome.problem.obs_point] = True
    return helmert_rms(outcome.scene.points_in_world[free], truth.points_in_world[free])[0]


@pytest.fixture(scope="module")
def clean_rms():
    block = _rig_block()
    return _adjusted_points_rms(refine_scene(block.observed, RefineOptions(image_sigma_px=SIGMA_PX)), block.truth)


@pytest.mark.parametrize("fraction", [0.05, 0.10, 0.20])
def test_gross_outliers_end_near_the_clean_block(fraction, clean_rms):
    """A fraction of the image points moved by 10–60 px; Huber, χ² rejection rounds, then the rays that
    disagree with their robustly re-triangulated points: within 1.5× of the clean block's error."""
    block = _rig_block()
    scene = block.observed
    rng = np.random.default_rng(7)
    bad = rng.choice(len(scene.obs_image), int(fraction * len(scene.obs_image)), replace=False)
    angle, size = rng.uniform(0, 2 * np.pi, len(bad)), rng.uniform(10, 60, len(bad))
    xy = scene.obs_xy.copy()
    xy[bad] += np.column_stack([np.cos(angle), np.sin(angle)]) * size[:, None]
    options = RefineOptions(image_sigma_px=SIGMA_PX, solver=SolverOptions(loss="huber", loss_scale_px=1.0),
                            statistics=StatisticsOptions(reject_outliers=13.8, max_rejection_rounds=10))
    outcome = refine_scene(scene.with_changes(obs_xy=xy), options)
    assert outcome.report["termination"]["converged"]
    assert _adjusted_points_rms(outcome, block.truth) <= 1.5 * clean_rms
    out = outcome.report["outliers"]
    assert len(out["removed"]) >= 0.8 * len(bad)
    assert {r["reason"] for r in out["removed_after_tests"]} <= {INCONSISTENT, UNTESTABLE}
    assert all({"input_row", "image_name", "point_id"} <= set(r) for r in out["readmitted"])


@pytest.mark.parametrize("command", ["refine", "compare"])
def test_retriangulate_flag(command):
    """``--retriangulate`` on refine and compare sets ``RefineOptions.retriangulate`` (default off)."""
    from colmap_rig.cli import _options, build_parser

    args = ["in", "out"] if command == "refine" else ["in"]
    parser = build_parser()
    assert _options(parser.parse_args([command, *args, "--retriangulate"])).retriangulate is True
    assert _options(parser.parse_args([command, *args])).retriangulate is False


def test_rounds_before_the_last_draw_up_no_report(monkeypatch):
    """converge draws up the report (refine_report, network, covariances) of its last adjustment only; the
    σ0 a round records (and re-admits with) is the one its report would have had."""
    from colmap_rig import pipeline

    reports = []

    def counted(solved, **kwargs):
        reports.append(solved.sigma0)
        return outcome_of(solved, **kwargs)

    outcome_of = pipeline._adjustment_outcome
    monkeypatch.setattr(pipeline, "_adjustment_outcome", counted)
    _, scene, options = _behind_block(0.05, 0)
    outcome = refine_scene(scene, options)
    adjustments = [s for s in outcome.report["convergence"]["stages"] if s["stage"] == "adjust"]
    assert len(adjustments) >= 2 and len(reports) == 1
    assert adjustments[-1]["sigma0"] == reports[0] == outcome.report["sigma0"]
    assert all(isinstance(a["sigma0"], float) and a["sigma0"] > 0 for a in adjustments)

