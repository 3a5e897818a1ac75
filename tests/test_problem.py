"""The adjustment problem: Jacobians (finite differences, paper 000 closed forms), modes, priors, gauge, counts."""

import numpy as np
import pytest

from colmap_rig.config import Mode, Refine, RefineOptions, SensorOptions
from colmap_rig.errors import InputError
from colmap_rig.geometry import so3
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.problem import State, build_problem, dense_system, points_step
from colmap_rig.problem.priors import left_jacobian_inverse
from colmap_rig.scene.types import CameraTable, RigLayout, Scene

MODEL_PARAMS = {"PINHOLE": [400.0, 410.0, 320.0, 240.0], "SIMPLE_RADIAL": [400.0, 320.0, 240.0, -0.05]}


def make_scene(seed=0, n_rigs=2, n_sensors=3, n_frames=10, n_points=80, noise_px=0.0,
               models=("PINHOLE", "SIMPLE_RADIAL")) -> Scene:
    """Random rig block: n_rigs × n_sensors sensors (one camera each), n_frames exposures per rig,
    points in a slab in front of the rigs; all in-view observations (+ Gaussian pixel noise)."""
    rng = np.random.default_rng(seed)
    S, F = n_rigs * n_sensors, n_rigs * n_frames
    cam_model = tuple(models[s % len(models)] for s in range(S))
    cameras = CameraTable(camera_id=np.arange(S) + 11, model=cam_model, width=np.full(S, 640),
                          height=np.full(S, 480), params=tuple(np.array(MODEL_PARAMS[m]) for m in cam_model))
    sensor_rig = np.repeat(np.arange(n_rigs), n_sensors)
    ref = np.arange(n_rigs) * n_sensors
    rot = so3.exp(rng.normal(0, 0.15, (S, 3)))
    trans = rng.normal(0, 0.3, (S, 3))
    rot[ref], trans[ref] = np.eye(3), 0.0
    sensor_from_rig = Rigid(rot, trans)
    frame_rig = np.repeat(np.arange(n_rigs), n_frames)
    centres = np.column_stack([rng.uniform(-4, 4, F), rng.uniform(-4, 4, F), rng.normal(0, 0.3, F)])
    R_f = so3.exp(rng.normal(0, 0.1, (F, 3)))
    rig_from_world = Rigid(R_f, -np.einsum("nij,nj->ni", R_f, centres))
    image_frame = np.repeat(np.arange(F), n_sensors)
    image_sensor = (frame_rig[image_frame] * n_sensors + np.tile(np.arange(n_sensors), F))
    I = len(image_frame)
    image_id = rng.permutation(I) + 1
    layout = RigLayout(rig_id=np.arange(n_rigs) + 1, rig_ref_sensor=ref, sensor_rig=sensor_rig,
                       sensor_camera=np.arange(S), sensor_name=tuple(f"rig{r}/cam{s % n_sensors}" for s, r in
                                                                   enumerate(sensor_rig)),
                       frame_id=np.arange(F) + 1, frame_rig=frame_rig,
                       frame_name=tuple(f"f{f:03d}" for f in range(F)), image_sensor=image_sensor,
                       image_frame=image_frame)
    points = np.column_stack([rng.uniform(-6, 6, n_points), rng.uniform(-6, 6, n_points),
                              rng.uniform(8, 14, n_points)])
    cam = sensor_from_rig[image_sensor].compose(rig_from_world[image_frame])
    obs_image, obs_point = [a.ravel() for a in np.meshgrid(np.arange(I), np.arange(n_points), indexing="ij")]
    p_cam = cam[obs_image].apply(points[obs_point])
    xy = np.empty((len(obs_image), 2))
    for c in range(S):
        rows = np.flatnonzero(image_sensor[obs_image] == c)
        u, v = p_cam[rows, 0] / p_cam[rows, 2], p_cam[rows, 1] / p_cam[rows, 2]
        pr = cameras.params[c]
        if cam_model[c] == "PINHOLE":
            xy[rows] = np.column_stack([pr[0] * u + pr[2], pr[1] * v + pr[3]])
        else:
            d = 1 + pr[3] * (u * u + v * v)
            xy[rows] = np.column_stack([pr[0] * d * u + pr[1], pr[0] * d * v + pr[2]])
    inside = (p_cam[:, 2] > 0) & (xy[:, 0] > 0) & (xy[:, 0] < 640) & (xy[:, 1] > 0) & (xy[:, 1] < 480)
    obs_image, obs_point, xy = obs_image[inside], obs_point[inside], xy[inside]
    xy = xy + rng.normal(0, noise_px, xy.shape)
    M = len(obs_image)
    return Scene(cameras=cameras, image_id=image_id, image_name=tuple(f"img{i}" for i in image_id),
                 image_camera=image_sensor.copy(), keypoints=tuple(np.zeros((0, 2)) for _ in range(I)),
                 layout=layout, sensor_from_rig=sensor_from_rig, rig_from_world=rig_from_world,
                 frame_posed=np.ones(F, dtype=bool), point_id=np.arange(n_points) + 100,
                 points_in_world=points, point_color=np.zeros((n_points, 3), np.uint8), obs_image=obs_image,
                 obs_point=obs_point, obs_keypoint=np.arange(M), obs_xy=xy)


def perturbed_state(problem, seed, rot=0.01, trans=0.05, pts=0.05):
    """The initial state moved by a random step on every free dof."""
    rng = np.random.default_rng(seed)
    step = rng.normal(0, 1, problem.num_columns)
    cols = np.concatenate([problem.frame_columns.ravel(), problem.sensor_columns.ravel()])
    is_rot = np.concatenate([np.tile([1, 1, 1, 0, 0, 0], len(problem.frame_columns)),
                             np.tile([1, 1, 1, 0, 0, 0], len(problem.sensor_columns))]).astype(bool)
    scale = np.zeros(problem.num_columns)
    scale[cols[(cols >= 0) & is_rot]] = rot
    scale[cols[(cols >= 0) & ~is_rot]] = trans
    s0 = problem.initial_state
    return problem.retract(s0, step * scale, rng.normal(0, pts, s0.points.shape))


def gauss_newton(problem, state, iterations=8):
    for _ in range(iterations):
        lin = problem.linearize(state)
        r, J = dense_system(lin)
        step = np.linalg.lstsq(J, -r, rcond=None)[0]
        state = problem.retract(state, *points_step(lin, step))
    return state


def all_residuals(problem, state):
    res, prior = problem.residuals(state)
    return np.concatenate([res.ravel(), prior])


def arbitrary_attitudes(problem, seed):
    """State with rotations near 0, near π and random; random points (derivatives hold on either side of a camera)."""
    rng = np.random.default_rng(seed)
    s0 = problem.initial_state

    def rotations(n):
        axes = rng.normal(size=(n, 3))
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        angles = rng.choice([1e-9, 1e-5, np.pi - 1e-7, np.pi, rng.uniform(0, np.pi)], n)
        return so3.exp(axes * angles[:, None])

    S, F = len(s0.sensor_from_rig), len(s0.rig_from_world)
    sensor = Rigid(rotations(S), rng.normal(0, 0.5, (S, 3)))
    sensor.rotation[problem.sensor_is_ref] = np.eye(3)
    sensor.translation[problem.sensor_is_ref] = 0.0
    return State(sensor_from_rig=sensor, rig_from_world=Rigid(rotations(F), rng.normal(0, 2, (F, 3))),
                 points=rng.normal(0, 5, s0.points.shape))


# ------------------------------------------------------------------ Jacobians


@pytest.mark.parametrize("mode", [Mode.CONSTRAINED, Mode.UNCONSTRAINED])
@pytest.mark.parametrize("seed", [0, 1])
def test_jacobians_match_finite_differences_on_the_manifold(mode, seed):
    scene = make_scene(seed, n_frames=4, n_points=30)
    opts = RefineOptions(mode=mode, sensors={"rig1/cam1": SensorOptions(prior_rotation_sigma_deg=(0.1, 0.2, 0.3),
                                                                        prior_translation_sigma=(0.01, 0.01, 0.02))})
    problem = build_problem(scene, opts)
    state = arbitrary_attitudes(problem, seed)
    r, J = dense_system(problem.linearize(state))
    np.testing.assert_allclose(r, all_residuals(problem, state))
    n = problem.num_columns
    h = 1e-6
    zero_pts = np.zeros_like(state.points)
    for c in range(n):
        e = np.zeros(n)
        e[c] = h
        num = (all_residuals(problem, problem.retract(state, e, zero_pts))
               - all_residuals(problem, problem.retract(state, -e, zero_pts))) / (2 * h)
        np.testing.assert_allclose(J[:, c], num, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(num).max()))
    # points: moving coordinate k of every point at once gives each observation's own ∂r/∂X_k
    lin = problem.linearize(state)
    for k in range(3):
        d = np.zeros_like(state.points)
        d[:, k] = h
        num = (problem.residuals(problem.retract(state, np.zeros(n), d))[0]
               - problem.residuals(problem.retract(state, np.zeros(n), -d))[0]) / (2 * h)
        np.testing.assert_allclose(lin.point_jacobian[:, :, k], num, rtol=1e-5,
                                   atol=1e-5 * max(1.0, np.abs(num).max()))


def _dR_left(R):
    """9×3 Jacobian of vec(R) (column-stacked) wrt the left increment: vec([e_k]× R)."""
    return np.stack([(so3.hat(np.eye(3)[k]) @ R).ravel(order="F") for k in range(3)], axis=1)


def _df_p(W):
    x, y, z = W
    return np.array([[1 / z, 0, -x / z**2], [0, 1 / z, -y / z**2]])


def test_blocks_match_paper_000_closed_forms():
    scene = make_scene(3, n_frames=4, n_points=30, models=("PINHOLE",))
    problem = build_problem(scene, RefineOptions(image_sigma_px=0.5))
    state = perturbed_state(problem, 3)
    lin = problem.linearize(state)
    frame_block, sensor_block = lin.camera_blocks
    assert (frame_block.name, sensor_block.name) == ("rig_from_world", "sensor_from_rig")
    rng = np.random.default_rng(0)
    I3 = np.eye(3)
    checked_ref = checked_oblique = 0
    for m in rng.choice(problem.num_observations, 60, replace=False):
        s, f, p = problem.obs_sensor[m], problem.obs_frame[m], problem.obs_point[m]
        fx, fy = scene.cameras.params[scene.image_camera[problem.obs_image[m]]][:2]
        K = np.diag([fx, fy]) / 0.5
        X = state.points[p]
        R_nu, t_nu = state.rig_from_world.rotation[f], state.rig_from_world.translation[f]
        R_tau, t_tau = state.sensor_from_rig.rotation[s], state.sensor_from_rig.translation[s]
        if problem.sensor_is_ref[s]:
            W = R_nu @ X + t_nu
            J_A = K @ _df_p(W) @ np.hstack([np.kron(X[None, :], I3) @ _dR_left(R_nu), I3])   # eq. 10
            J_B = K @ _df_p(W) @ R_nu                                                           # eq. 11
            np.testing.assert_allclose(frame_block.jacobian[m], J_A, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(lin.point_jacobian[m], J_B, rtol=1e-9, atol=1e-9)
            assert sensor_block.obs_block[m] == -1
            checked_ref += 1
        else:
            Xp = R_tau @ R_nu @ X + R_tau @ t_nu + t_tau
            D = K @ _df_p(Xp)
            J_D = D @ np.hstack([np.kron((R_nu @ X + t_nu)[None, :], I3) @ _dR_left(R_tau), I3])  # eqs. 12–14
            J_C = D @ np.hstack([np.kron(X[None, :], R_tau) @ _dR_left(R_nu), R_tau])               # eqs. 15–17
            J_E = D @ R_tau @ R_nu                                                                    # eq. 18
            np.testing.assert_allclose(frame_block.jacobian[m], J_C, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(sensor_block.jacobian[m], J_D, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(lin.point_jacobian[m], J_E, rtol=1e-9, atol=1e-9)
            assert sensor_block.obs_block[m] == s
            checked_oblique += 1
    assert checked_ref > 5 and checked_oblique > 5


def test_left_jacobian_inverse_by_finite_differences():
    rng = np.random.default_rng(4)
    phi = np.concatenate([rng.normal(0, 1, (5, 3)), 1e-6 * rng.normal(size=(2, 3)), np.zeros((1, 3))])
    Jinv = left_jacobian_inverse(phi)
    h = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        num = (so3.log(so3.exp(np.tile(e, (len(phi), 1))) @ so3.exp(phi))
               - so3.log(so3.exp(np.tile(-e, (len(phi), 1))) @ so3.exp(phi))) / (2 * h)
        np.testing.assert_allclose(Jinv[:, :, k], num, atol=1e-7)


# ------------------------------------------------------------------ solving, modes


def test_noise_free_block_is_recovered_from_a_perturbed_start():
    scene = make_scene(5, n_frames=5, n_points=50)
    problem = build_problem(scene, RefineOptions())
    start = perturbed_state(problem, 5)
    assert np.abs(problem.residuals(start)[0]).max() > 1.0
    final = gauss_newton(problem, start)
    assert np.abs(problem.residuals(final)[0]).max() < 1e-6
    # the step never moves the gauge dofs, which stayed at their true values: the datum is the truth's
    # and every unknown is recovered (a wrong Jacobian or gauge would stall or drift)
    truth = problem.initial_state
    assert np.all(problem.frame_columns < 0, axis=1).sum() == 1 and (problem.frame_columns < 0).sum() == 7
    np.testing.assert_allclose(final.sensor_from_rig.rotation, truth.sensor_from_rig.rotation, atol=1e-9)
    np.testing.assert_allclose(final.sensor_from_rig.translation, truth.sensor_from_rig.translation, atol=1e-8)
    np.testing.assert_allclose(final.rig_from_world.translation, truth.rig_from_world.translation, atol=1e-7)
    np.testing.assert_allclose(final.points, truth.points, atol=1e-6)


def test_unconstrained_mode_is_per_image_and_maps_back_to_trivial_rigs():
    scene = make_scene(6, n_frames=4, n_points=40, noise_px=0.5)
    con = build_problem(scene, RefineOptions())
    unc = build_problem(scene, RefineOptions(mode=Mode.UNCONSTRAINED))
    np.testing.assert_allclose(unc.residuals(unc.initial_state)[0], con.residuals(con.initial_state)[0],
                               atol=1e-9)
    assert len(unc.initial_state.rig_from_world) == scene.num_images
    assert not any(b.name == "sensor_from_rig" for b in unc.linearize(unc.initial_state).camera_blocks)
    P = len(scene.point_id)
    assert unc.counts["parameters"] == 6 * scene.num_images + 3 * P
    assert con.counts["parameters"] == 6 * scene.layout.num_frames + 6 * 4 + 3 * P
    final = gauss_newton(unc, unc.initial_state, 4)
    out = unc.to_scene(final, scene)
    assert out.layout.num_sensors == len(scene.cameras) and out.layout.num_frames == scene.num_images
    np.testing.assert_allclose(out.cam_from_world().rotation, unc.cam_from_world(final).rotation)
    np.testing.assert_array_equal(out.layout.frame_id, scene.image_id)
    # the residuals of the written scene are the solved ones
    back = build_problem(out, RefineOptions())
    np.testing.assert_allclose(back.residuals(back.initial_state)[0], unc.residuals(final)[0], atol=1e-9)
    # unconstrained fits better than (or as well as) the rig-constrained model
    con_final = gauss_newton(con, con.initial_state, 4)
    assert np.sum(unc.residuals(final)[0] ** 2) <= np.sum(con.residuals(con_final)[0] ** 2) + 1e-9


def test_fixed_rig_and_per_sensor_refine_hold_the_right_dofs():
    scene = make_scene(7, n_frames=3, n_points=30)
    fixed = build_problem(scene, RefineOptions(mode=Mode.FIXED_RIG))
    assert np.all(fixed.sensor_columns == -1)
    assert [b.name for b in fixed.linearize(fixed.initial_state).camera_blocks] == ["rig_from_world"]
    opts = RefineOptions(sensors={"rig0/cam1": SensorOptions(refine=Refine.ROTATION),
                                  "rig0/cam2": SensorOptions(refine=Refine.TRANSLATION),
                                  "15": SensorOptions(refine=Refine.NONE)})          # camera id of rig1/cam1
    problem = build_problem(scene, opts)
    held = problem.sensor_columns < 0
    np.testing.assert_array_equal(held[1], [0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(held[2], [1, 1, 1, 0, 0, 0])
    assert held[4].all() and not held[5].any() and held[0].all() and held[3].all()
    # a full step leaves held parts exactly unchanged: t of a rotation-only sensor, R of a translation-only one
    s1 = problem.retract(problem.initial_state, np.full(problem.num_columns, 0.01), np.zeros((30, 3)))
    s0 = problem.initial_state
    np.testing.assert_array_equal(s1.sensor_from_rig.translation[1], s0.sensor_from_rig.translation[1])
    assert not np.allclose(s1.sensor_from_rig.rotation[1], s0.sensor_from_rig.rotation[1])
    np.testing.assert_array_equal(s1.sensor_from_rig.rotation[2], s0.sensor_from_rig.rotation[2])
    np.testing.assert_array_equal(s1.sensor_from_rig[4].rotation, s0.sensor_from_rig[4].rotation)
    # held non-zero lever arms fix the scale: datum defect 6, the gauge holds one frame only
    assert problem.counts["datum_defect"] == 6 and len(problem.counts["gauge"]) == 1
    assert fixed.counts["datum_defect"] == 6
    assert build_problem(scene, RefineOptions()).counts["datum_defect"] == 7


@pytest.mark.parametrize("mode, refine, defect", [
    (Mode.CONSTRAINED, Refine.BOTH, 7), (Mode.FIXED_RIG, Refine.BOTH, 6),
    (Mode.UNCONSTRAINED, Refine.BOTH, 7), (Mode.CONSTRAINED, Refine.ROTATION, 6),
    (Mode.CONSTRAINED, Refine.TRANSLATION, 7)])
def test_datum_defect_is_the_numerical_rank_defect(mode, refine, defect):
    scene = make_scene(8, n_frames=3, n_points=25)
    opts = RefineOptions(mode=mode, sensors={"rig1/cam2": SensorOptions(refine=refine)})
    free = build_problem(scene, opts, fix_gauge=False)
    gauged = build_problem(scene, opts)
    assert free.counts["datum_defect"] == defect and free.expected_rank_deficiency == defect
    assert gauged.expected_rank_deficiency == 0
    state = perturbed_state(free, 8)
    for problem, expected in ((free, defect), (gauged, 0)):
        _, J = dense_system(problem.linearize(state))
        sv = np.linalg.svd(J, compute_uv=False)
        assert J.shape[1] - np.count_nonzero(sv > 1e-9 * sv[0]) == expected
    c = gauged.counts
    M = gauged.num_observations
    assert c["observations"] == 2 * M and c["redundancy"] == 2 * M - c["parameters"] + defect
    assert c == {**free.counts, "gauge": c["gauge"]} and free.counts["gauge"] == []


def test_gauge_is_colmaps_two_cams_from_world_choice():
    scene = make_scene(9, n_frames=4, n_points=30)
    problem = build_problem(scene, RefineOptions())
    lay = scene.layout
    ref_images = np.flatnonzero(lay.sensor_is_ref[lay.image_sensor])
    ordered = ref_images[np.argsort(scene.image_id[ref_images])]
    frame1 = lay.image_frame[ordered[0]]
    frame2 = next(lay.image_frame[i] for i in ordered if lay.image_frame[i] != frame1)
    baseline = scene.rig_from_world[[frame1]].compose(scene.rig_from_world[[frame2]].inverse()).translation[0]
    axis = int(np.argmax(np.abs(baseline)))
    held = problem.frame_columns < 0
    assert held[frame1].all()
    expected = np.zeros(6, dtype=bool)
    expected[3 + axis] = True
    np.testing.assert_array_equal(held[frame2], expected)
    assert held.sum() == 7
    assert problem.counts["gauge"][1].endswith(f"translation {'xyz'[axis]}")


# ------------------------------------------------------------------ priors


def test_tiny_prior_sigma_gives_the_fixed_rig_result():
    scene = make_scene(10, n_frames=4, n_points=40, noise_px=0.5)
    tiny = SensorOptions(prior_rotation_sigma_deg=(1e-7,) * 3, prior_translation_sigma=(1e-9,) * 3)
    names = [n for n, ref in zip(scene.layout.sensor_name, scene.layout.sensor_is_ref) if not ref]
    soft = build_problem(scene, RefineOptions(sensors={n: tiny for n in names}))
    hard = build_problem(scene, RefineOptions(mode=Mode.FIXED_RIG))
    assert soft.counts["datum_defect"] == hard.counts["datum_defect"] == 6
    assert soft.counts["observations"] == hard.counts["observations"] + 6 * len(names)
    assert soft.counts["redundancy"] == hard.counts["redundancy"]
    a, b = gauss_newton(soft, soft.initial_state, 5), gauss_newton(hard, hard.initial_state, 5)
    np.testing.assert_allclose(a.points, b.points, atol=1e-6)
    np.testing.assert_allclose(a.rig_from_world.translation, b.rig_from_world.translation, atol=1e-6)
    np.testing.assert_allclose(a.sensor_from_rig.rotation, b.sensor_from_rig.rotation, atol=1e-8)
    # and a loose prior lets the rig move (the fit improves on the fixed rig)
    loose = SensorOptions(prior_rotation_sigma_deg=(1.0,) * 3, prior_translation_sigma=(0.1,) * 3)
    free = build_problem(scene, RefineOptions(sensors={n: loose for n in names}))
    c = gauss_newton(free, free.initial_state, 5)
    assert np.sum(free.residuals(c)[0] ** 2) < np.sum(hard.residuals(b)[0] ** 2)


def test_prior_residual_is_zero_at_the_given_pose_and_uses_given_value():
    scene = make_scene(11, n_frames=3, n_points=25)
    opts = RefineOptions(sensors={"rig0/cam1": SensorOptions(prior_rotation_sigma_deg=(0.5, 0.5, 0.5),
                                                             prior_translation_sigma=(0.02, 0.02, 0.02))})
    problem = build_problem(scene, opts)
    assert problem.counts["observations"] == 2 * problem.num_observations + 6
    np.testing.assert_allclose(problem.residuals(problem.initial_state)[1], 0.0, atol=1e-12)
    given = Rigid(scene.sensor_from_rig.rotation.copy(), scene.sensor_from_rig.translation.copy())
    given.translation[1] += [0.02, 0.0, -0.04]
    given.rotation[1] = so3.exp(np.array([[np.deg2rad(0.5), 0, 0]]))[0] @ given.rotation[1]
    moved = build_problem(scene, opts, given_sensor_from_rig=given)
    np.testing.assert_allclose(moved.residuals(moved.initial_state)[1], [-1, 0, 0, -1, 0, 2], atol=1e-9)


# ------------------------------------------------------------------ observation set, cheirality, input errors


def test_unposed_frames_are_held_and_their_observations_left_out():
    scene = make_scene(15, n_frames=3, n_points=25)
    posed = np.ones(scene.layout.num_frames, dtype=bool)
    posed[2] = False
    scene = scene.with_changes(frame_posed=posed)
    for mode in Mode:
        problem = build_problem(scene, RefineOptions(mode=mode))
        assert scene.image_posed[problem.obs_image].all()
        assert problem.num_observations == np.count_nonzero(scene.image_posed[scene.obs_image])
        unposed_images = np.flatnonzero(~scene.image_posed)
        held = problem.frame_columns[unposed_images if mode == Mode.UNCONSTRAINED else [2]]
        assert (held == -1).all()
        assert problem.counts["parameters"] == (6 * (scene.num_images - 3) if mode == Mode.UNCONSTRAINED else
                                                6 * 5 + (24 if mode == Mode.CONSTRAINED else 0)) + 3 * 25


def test_cheirality_and_single_view_points():
    scene = make_scene(12, n_frames=3, n_points=30)
    # keep point 0 in one image only: it is held and its observation left out
    first = np.flatnonzero(scene.obs_point == 0)
    drop = np.setdiff1d(np.arange(len(scene.obs_point)), first[1:])
    scene = scene.with_changes(obs_image=scene.obs_image[drop], obs_point=scene.obs_point[drop],
                               obs_keypoint=scene.obs_keypoint[drop], obs_xy=scene.obs_xy[drop])
    problem = build_problem(scene, RefineOptions())
    assert not problem.point_free[0] and problem.point_free[1:].all()
    assert 0 not in problem.obs_point and problem.num_observations == len(drop) - 1
    assert problem.counts["parameters"] == 6 * 6 + 6 * 4 + 3 * 29
    assert problem.initial_behind_camera == 0 and problem.cheirality(problem.initial_state).all()
    # carry point 1 behind the camera centre of its first observing image: those observations flip
    s0 = problem.initial_state
    m = np.flatnonzero(problem.obs_point == 1)[0]
    centre = problem.cam_from_world(s0)[[problem.obs_image[m]]].target_origin_in_source()[0]
    delta = np.zeros_like(s0.points)
    delta[1] = 2 * (centre - s0.points[1])
    moved = problem.retract(s0, np.zeros(problem.num_columns), delta)
    ok = problem.cheirality(moved)
    assert not ok[m] and ok[problem.obs_point != 1].all()
    # the same scene starting there counts its behind-camera observations
    behind = build_problem(scene.with_changes(points_in_world=moved.points), RefineOptions())
    assert behind.initial_behind_camera == np.count_nonzero(~ok)
    # the start's cheirality is found once: equal to a state with the same values, and read-only
    kept = behind.cheirality(behind.initial_state)
    assert np.array_equal(kept, behind.cheirality(behind.retract(behind.initial_state, np.zeros(behind.num_columns),
                                                                 np.zeros_like(moved.points))))
    with pytest.raises(ValueError):
        kept[0] = not kept[0]


def test_per_sensor_sigma_whitens_and_unknown_sensor_is_an_input_error():
    scene = make_scene(13, n_frames=3, n_points=25, noise_px=1.0)
    base = build_problem(scene, RefineOptions(image_sigma_px=2.0))
    over = build_problem(scene, RefineOptions(image_sigma_px=2.0,
                                              sensors={"rig0/cam0": SensorOptions(image_sigma_px=0.5)}))
    rb, ro = base.residuals(base.initial_state)[0], over.residuals(over.initial_state)[0]
    is_s0 = base.obs_sensor == 0
    np.testing.assert_allclose(ro[is_s0], 4 * rb[is_s0])
    np.testing.assert_allclose(ro[~is_s0], rb[~is_s0])
    with pytest.raises(InputError, match="sensors.nosuch"):
        build_problem(scene, RefineOptions(sensors={"nosuch": SensorOptions()}))
    with pytest.raises(InputError, match="must be > 0"):
        build_problem(scene, RefineOptions(sensors={"rig0/cam1": SensorOptions(prior_translation_sigma=(0, 1, 1))}))


def test_to_scene_constrained_round_trip():
    scene = make_scene(14, n_frames=3, n_points=25, noise_px=0.3)
    problem = build_problem(scene, RefineOptions())
    final = gauss_newton(problem, problem.initial_state, 3)
    out = problem.to_scene(final, scene)
    assert out.layout is scene.layout
    again = build_problem(out, RefineOptions())
    np.testing.assert_allclose(again.residuals(again.initial_state)[0], problem.residuals(final)[0], atol=1e-12)
    with pytest.raises(ValueError):
        problem.retract(final, np.zeros(problem.num_columns + 1), final.points)


def test_priors_on_held_parts_are_dropped_and_double_addressing_is_an_error():
    scene = make_scene(16, n_frames=3, n_points=25)
    both = SensorOptions(refine=Refine.ROTATION, prior_rotation_sigma_deg=(1.0, 1.0, 1.0),
                         prior_translation_sigma=(0.1, 0.1, 0.1))
    problem = build_problem(scene, RefineOptions(sensors={"rig0/cam1": both, "rig0/cam0": both}))
    assert problem.priors.num_rows == 3 and list(problem.priors.rot_sensor) == [1]   # ref sensor: none
    assert problem.counts["observations"] == 2 * problem.num_observations + 3
    fixed = build_problem(scene, RefineOptions(mode=Mode.FIXED_RIG, sensors={"rig0/cam1": both}))
    assert fixed.priors.num_rows == 0
    with pytest.raises(InputError, match="addressed twice"):
        build_problem(scene, RefineOptions(sensors={"rig0/cam1": SensorOptions(), "12": SensorOptions()}))
