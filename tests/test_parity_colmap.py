"""Parity with COLMAP's own rig bundle adjustment (pycolmap 4.2, ``colmap_rig.io.colmap_ba``).

Seeded rig blocks with fixed intrinsics (PINHOLE, SIMPLE_RADIAL), 3-axis perturbations of frame
poses, points and ``sensor_from_rig``, 0.5 px noise and pruned tracks are adjusted by our engine
(``build_problem`` with ``gauge=Gauge.COLMAP`` + ``solve``) and by pycolmap's rig bundle
adjuster, both with COLMAP's TWO_CAMS_FROM_WORLD gauge and tight tolerances. Same problem and
gauge ⇒ the same minimum: equal initial and final costs (Ceres' ½Σ‖r‖², pixels) and equal
relative orientations, poses and points. Our default gauge against a gauge-free COLMAP run is
compared after a similarity alignment. Observations with negative depth at the start are
removed first (as ``pycolmap.bundle_adjustment`` does): COLMAP zeroes their residuals, our
engine does not, so the problems would differ.

Projections evaluated with pycolmap (``colmap_cost``) use ``img_from_cam(..., check_cheirality=True)``:
a point behind the camera gives NaN there and a zero residual in COLMAP's cost; the tests assert
that no observation is behind its camera, so every residual is compared.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest

from colmap_rig.config import Gauge, GroupingOptions, Loss, RefineOptions, SolverOptions
from colmap_rig.geometry import so3
from colmap_rig.io.colmap_ba import colmap_cost, run_colmap_bundle_adjustment, without_negative_depth
from colmap_rig.pipeline import group_scene
from colmap_rig.problem.problem import build_problem
from colmap_rig.scene.types import Scene
from colmap_rig.simulate.forward_rig import forward_rig_block
from colmap_rig.simulate.generic import generic_block
from colmap_rig.solve.lm import solve

TIGHT = SolverOptions(max_iterations=200, function_tolerance=1e-14, gradient_tolerance=1e-14,
                      parameter_tolerance=1e-14)
COST_RTOL = 1e-6
ORIENTATION_TOL = 1e-6       # rad, and × rig baseline for translations


def _forward_scene(seed: int) -> Scene:
    block = forward_rig_block(seed=seed, num_heads=5, num_exposures=30, points_per_image=80.0)
    options = RefineOptions(grouping=GroupingOptions(frame_pattern=r"(?P<sensor>[^/]+)/(?P<frame>[^/]+)",
                                                     ref_sensor="front"))
    return group_scene(block.observed, options).scene


CASES = {
    "2x3x20-pinhole": lambda: generic_block(num_rigs=2, num_cameras_per_rig=3, num_frames_per_rig=20,
                                            num_points3D=1200, camera_model="PINHOLE", seed=21).observed,
    "2x3x20-radial": lambda: generic_block(num_rigs=2, num_cameras_per_rig=3, num_frames_per_rig=20,
                                           num_points3D=1200, camera_model="SIMPLE_RADIAL", seed=22).observed,
    "1x5x80-radial": lambda: generic_block(num_rigs=1, num_cameras_per_rig=5, num_frames_per_rig=80,
                                           num_points3D=2000, camera_model="SIMPLE_RADIAL", seed=23).observed,
    "forward-pinhole": lambda: _forward_scene(24),
}


@functools.cache
def _run(case: str):
    """(input scene, (our scene, our summary), (COLMAP's scene, COLMAP's result)) of one case."""
    scene = without_negative_depth(CASES[case]())     # as COLMAP's controller: same problem for both
    problem = build_problem(scene, RefineOptions(gauge=Gauge.COLMAP, solver=TIGHT))
    result = solve(problem, problem.initial_state, TIGHT)
    ours, summary = problem.to_scene(result.state, scene), result.summary
    colmap = run_colmap_bundle_adjustment(scene, gauge="two_cams_from_world", tight=True)
    return scene, (ours, summary), colmap


def _rig_baseline(scene: Scene) -> np.ndarray:
    """(S,) the largest sensor-centre distance in each sensor's rig (lever arms −Rᵀt, reference at 0)."""
    lever = scene.sensor_from_rig.target_origin_in_source()
    rig = scene.layout.sensor_rig
    out = np.zeros(len(rig))
    for r in np.unique(rig):
        members = lever[rig == r]
        out[rig == r] = np.max(np.linalg.norm(members[:, None] - members[None], axis=-1))
    return out


def _rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    return np.linalg.norm(so3.log(R_a @ np.swapaxes(R_b, 1, 2)), axis=1)


def _similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares s, R, t with dst ≈ s R src + t (Umeyama), src/dst (N, 3)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    U, sing, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = float(np.trace(np.diag(sing) @ D) / np.mean(np.sum(a * a, axis=1)))
    return s, R, mu_d - s * R @ mu_s


@pytest.mark.parametrize("case", CASES)
def test_same_problem_same_initial_cost(case):
    scene, (ours, summary), (_, res) = _run(case)
    assert res.num_residuals == 2 * len(scene.obs_image)
    assert summary.initial_cost == pytest.approx(res.initial_cost, rel=1e-10)
    assert colmap_cost(scene) == pytest.approx(res.initial_cost, rel=1e-10)
    assert res.initial_cost > 10 * res.final_cost          # the perturbation is not trivial


@pytest.mark.parametrize("case", CASES)
def test_final_cost_parity(case):
    scene, (ours, summary), (theirs, res) = _run(case)
    assert res.usable
    assert summary.final_cost == pytest.approx(res.final_cost, rel=COST_RTOL)
    # our result evaluated by COLMAP's camera models: every point in front, same cost
    cam = ours.cam_from_world()[ours.obs_image]
    assert np.all(cam.apply(ours.points_in_world[ours.obs_point])[:, 2] > 0)
    assert colmap_cost(ours) == pytest.approx(summary.final_cost, rel=1e-9)
    # at the minimum: cost ≈ ½ σ² (ℓ − p + d) within a generous band
    redundancy = 2 * len(scene.obs_image) - 3 * len(scene.point_id) - 6 * scene.layout.num_frames \
        - 6 * int(np.count_nonzero(~scene.layout.sensor_is_ref)) + 7
    assert 0.5 * 0.25 * redundancy * 0.8 < res.final_cost < 0.5 * 0.25 * redundancy * 1.2


@pytest.mark.parametrize("case", CASES)
def test_relative_orientation_parity(case):
    scene, (ours, _), (theirs, _) = _run(case)
    free = ~scene.layout.sensor_is_ref
    angle = _rotation_angle(ours.sensor_from_rig.rotation, theirs.sensor_from_rig.rotation)[free]
    shift = np.linalg.norm(ours.sensor_from_rig.translation - theirs.sensor_from_rig.translation, axis=1)[free]
    assert np.max(angle) < ORIENTATION_TOL
    assert np.all(shift < ORIENTATION_TOL * _rig_baseline(scene)[free])
    # and they moved: the initial relative orientations were perturbed
    moved = _rotation_angle(scene.sensor_from_rig.rotation, theirs.sensor_from_rig.rotation)[free]
    assert np.min(moved) > 100 * ORIENTATION_TOL


@pytest.mark.parametrize("case", CASES)
def test_same_gauge_same_poses_and_points(case):
    scene, (ours, _), (theirs, _) = _run(case)
    extent = np.sqrt(np.mean(np.sum((scene.points_in_world - scene.points_in_world.mean(0)) ** 2, axis=1)))
    angle = _rotation_angle(ours.rig_from_world.rotation, theirs.rig_from_world.rotation)
    centres = ours.rig_from_world.target_origin_in_source() - theirs.rig_from_world.target_origin_in_source()
    assert np.max(angle) < 1e-6
    assert np.max(np.linalg.norm(centres, axis=1)) < 1e-6 * extent
    assert np.max(np.linalg.norm(ours.points_in_world - theirs.points_in_world, axis=1)) < 1e-6 * extent
    # the gauge: frame 1 (of COLMAP's first image, a reference sensor) held, and one translation
    # coordinate of frame 2: the same four translation coordinates kept their values in both
    first = int(np.argsort(scene.image_id)[0])
    f1 = scene.layout.image_frame[first]
    held = []
    for out in (ours, theirs):
        assert np.max(np.abs(out.rig_from_world.rotation[f1] - scene.rig_from_world.rotation[f1])) < 1e-14
        held.append(np.argwhere(np.abs(out.rig_from_world.translation - scene.rig_from_world.translation) < 1e-12))
    np.testing.assert_array_equal(held[0], held[1])
    assert len(held[0]) == 4 and np.count_nonzero(held[0][:, 0] == f1) == 3


def test_different_gauges_agree_after_similarity_alignment():
    """Our default gauge (scale held over the farthest frame) against COLMAP without any gauge (it
    drifts in the 7-dof null space): align COLMAP's to ours by a similarity fitted on the points,
    then relative orientations agree (rotations as they are, translations × s)."""
    scene, _, _ = _run("2x3x20-radial")
    problem = build_problem(scene, RefineOptions(solver=TIGHT))
    assert Gauge(RefineOptions().gauge) is not Gauge.COLMAP
    result = solve(problem, problem.initial_state, TIGHT)
    ours, summary = problem.to_scene(result.state, scene), result.summary
    theirs, res = run_colmap_bundle_adjustment(scene, gauge=None, tight=True)
    assert summary.final_cost == pytest.approx(res.final_cost, rel=COST_RTOL)
    s, R, t = _similarity(theirs.points_in_world, ours.points_in_world)
    extent = np.sqrt(np.mean(np.sum((ours.points_in_world - ours.points_in_world.mean(0)) ** 2, axis=1)))
    aligned = s * theirs.points_in_world @ R.T + t
    assert np.max(np.linalg.norm(aligned - ours.points_in_world, axis=1)) < 1e-6 * extent
    free = ~scene.layout.sensor_is_ref
    angle = _rotation_angle(ours.sensor_from_rig.rotation, theirs.sensor_from_rig.rotation)[free]
    shift = np.linalg.norm(ours.sensor_from_rig.translation - s * theirs.sensor_from_rig.translation, axis=1)[free]
    assert np.max(angle) < ORIENTATION_TOL
    assert np.all(shift < ORIENTATION_TOL * _rig_baseline(scene)[free])


# ---------------------------------------------------------------- the adapter itself


def test_defaults_run_reaches_the_tight_minimum_roughly():
    """``defaults=True`` (pycolmap.bundle_adjustment, gradient tolerance 1e-4): same problem, a final
    cost at or just above the tight minimum; the intrinsics and the input scene stay untouched."""
    scene, _, (_, tight) = _run("2x3x20-pinhole")
    before = scene.points_in_world.copy()
    out, res = run_colmap_bundle_adjustment(scene, defaults=True)
    assert res.iterations is None and res.usable is None
    assert res.initial_cost == pytest.approx(tight.initial_cost, rel=1e-10)
    assert tight.final_cost * (1 - 1e-12) <= res.final_cost < tight.final_cost * (1 + 1e-4)
    assert res.num_residuals == tight.num_residuals
    assert np.array_equal(scene.points_in_world, before)
    for a, b in zip(out.cameras.params, scene.cameras.params):
        assert np.array_equal(a, b)


def test_held_sensor_from_rig_and_single_observation_points():
    """refine_sensor_from_rig=False keeps every relative orientation; a point seen once (COLMAP
    would fail its track-length check) is left out and comes back unchanged."""
    scene, _, _ = _run("2x3x20-pinhole")
    # cut the track of point 0 down to one observation
    obs0 = np.flatnonzero(scene.obs_point == 0)
    keep = np.ones(len(scene.obs_point), dtype=bool)
    keep[obs0[1:]] = False
    cut = scene.with_changes(obs_image=scene.obs_image[keep], obs_point=scene.obs_point[keep],
                             obs_keypoint=scene.obs_keypoint[keep], obs_xy=scene.obs_xy[keep])
    out, res = run_colmap_bundle_adjustment(cut, refine_sensor_from_rig=False)
    assert res.usable
    assert res.num_residuals == 2 * (len(cut.obs_point) - 1)
    np.testing.assert_array_equal(out.points_in_world[0], cut.points_in_world[0])
    assert np.max(np.abs(out.points_in_world[1:] - cut.points_in_world[1:])) > 1e-6
    np.testing.assert_allclose(out.sensor_from_rig.rotation, cut.sensor_from_rig.rotation, atol=1e-14)
    np.testing.assert_allclose(out.sensor_from_rig.translation, cut.sensor_from_rig.translation, atol=1e-14)


def test_without_negative_depth_drops_points_behind_and_short_tracks():
    scene, _, _ = _run("2x3x20-pinhole")
    cam = scene.cam_from_world()
    # move point 0 behind the camera of its first observation (on the optical axis, depth −1)
    m = int(np.flatnonzero(scene.obs_point == 0)[0])
    behind = cam[scene.obs_image[m:m + 1]].inverse().apply(np.array([[0.0, 0.0, -1.0]]))[0]
    points = scene.points_in_world.copy()
    points[0] = behind
    moved = scene.with_changes(points_in_world=points)
    z = moved.cam_from_world()[moved.obs_image].apply(moved.points_in_world[moved.obs_point])[:, 2]
    n_behind = int(np.count_nonzero(z < 0))
    assert n_behind >= 1
    kept = without_negative_depth(moved)
    z_kept = kept.cam_from_world()[kept.obs_image].apply(kept.points_in_world[kept.obs_point])[:, 2]
    assert np.all(z_kept > 0)
    assert len(kept.obs_point) <= len(moved.obs_point) - n_behind
    assert np.all(np.bincount(kept.obs_point) >= 2)
    # COLMAP's cost counts a point behind the camera as a zero residual
    front = z > 0
    in_front = moved.with_changes(obs_image=moved.obs_image[front], obs_point=moved.obs_point[front],
                                  obs_keypoint=moved.obs_keypoint[front], obs_xy=moved.obs_xy[front])
    assert colmap_cost(moved) == pytest.approx(colmap_cost(in_front), rel=1e-12)
    assert colmap_cost(moved) != pytest.approx(colmap_cost(scene), rel=1e-6)


def test_defaults_run_tells_which_observations_it_kept():
    """pycolmap.bundle_adjustment drops an observation with negative depth, then the point it leaves
    seen once: that point comes back at its input position while the cameras moved, so its other
    observation is stale, and the costs of two outputs compare over ``kept_observations`` (benchmark sfm)."""
    scene, _, _ = _run("2x3x20-pinhole")
    p = int(np.flatnonzero(np.bincount(scene.obs_point) == 2)[0])
    obs = np.flatnonzero(scene.obs_point == p)
    cam = scene.cam_from_world()
    a, b = cam[scene.obs_image[obs[:1]]], cam[scene.obs_image[obs[1:]]]

    def on_axis_of_b(s: float) -> np.ndarray:
        return b.inverse().apply(np.array([[0.0, 0.0, s]]))

    d1, d2 = (a.apply(on_axis_of_b(s))[0, 2] for s in (1.0, 2.0))
    s = 1.0 + (-1.0 - d1) / (d2 - d1)            # depth −1 in the first image, s in front of the second
    assert s > 0
    points = scene.points_in_world.copy()
    points[p] = on_axis_of_b(s)[0]
    moved = scene.with_changes(points_in_world=points)
    out, res = run_colmap_bundle_adjustment(moved, defaults=True)
    assert not np.any(res.kept_observations[obs])
    assert np.count_nonzero(res.kept_observations) == len(moved.obs_point) - 2
    assert res.num_residuals == 2 * (len(moved.obs_point) - 2)
    np.testing.assert_array_equal(out.points_in_world[p], moved.points_in_world[p])
    assert colmap_cost(out, res.kept_observations) == pytest.approx(res.final_cost, rel=1e-12)
    stale = colmap_cost(out, ~res.kept_observations)
    assert stale > 1.0
    assert colmap_cost(out) == pytest.approx(res.final_cost + stale, rel=1e-12)


@pytest.mark.parametrize("case, loss, scale_px", [("2x3x20-pinhole", "huber", 2.0), ("2x3x20-radial", "cauchy", 3.0)])
def test_robust_loss_parity(case, loss, scale_px):
    """Ceres' Huber / Cauchy (cost ½Σρ(‖r‖²), scale in pixels) against our IRLS losses."""
    scene, _, _ = _run(case)
    options = dataclasses.replace(TIGHT, loss=Loss(loss), loss_scale_px=scale_px)
    problem = build_problem(scene, RefineOptions(gauge=Gauge.COLMAP, solver=options))
    result = solve(problem, problem.initial_state, options)
    ours = problem.to_scene(result.state, scene)
    theirs, res = run_colmap_bundle_adjustment(scene, loss=loss, loss_scale_px=scale_px)
    assert result.summary.initial_cost == pytest.approx(res.initial_cost, rel=1e-10)
    assert result.summary.final_cost == pytest.approx(res.final_cost, rel=COST_RTOL)
    free = ~scene.layout.sensor_is_ref
    assert np.max(_rotation_angle(ours.sensor_from_rig.rotation, theirs.sensor_from_rig.rotation)[free]) \
        < ORIENTATION_TOL
    shift = np.linalg.norm(ours.sensor_from_rig.translation - theirs.sensor_from_rig.translation, axis=1)[free]
    assert np.all(shift < ORIENTATION_TOL * _rig_baseline(scene)[free])
