"""Self-calibration, control points and exposure priors in the engine: Jacobians, counts, datum."""

import numpy as np
import pytest

from colmap_rig.config import CameraOptions, ImageVariantOptions, Mode, RefineOptions
from colmap_rig.errors import InputError
from colmap_rig.geometry import so3
from colmap_rig.problem import build_problem, dense_system
from colmap_rig.problem.problem import ExposureControl, PointControl
from colmap_rig.solve.lm import solve
from colmap_rig.config import SolverOptions
from tests.test_problem import all_residuals, make_scene


def _cameras(photogrammetric: bool):
    if photogrammetric:
        first = CameraOptions(camera_id=11, model="photogrammetric", pixel_size_mm=0.005, radial=2, tangential=2,
                              affinity="before_distortion", refine=("focal", "principal_point", "K1", "P1", "b1"),
                              priors={"focal_mm": (2.0, 0.01)})
    else:
        first = CameraOptions(camera_id=11, refine=("focal", "principal_point"), priors={"fx": (400.0, 2.0)})
    second = CameraOptions(camera_id=12, refine=("radial",), image_variant=ImageVariantOptions(
        params=("focal",), groups=r"img(?P<group>\d)", prior_sigma={"focal_px": 0.5}))
    return (first, second)


def _control(scene):
    pts = scene.points_in_world
    sigma = np.array([[0.01, 0.01, 0.02], [0.0, 0.0, 0.0], [np.nan, np.nan, 0.03], [0.02, 0.02, np.nan],
                      [0.0, 0.0, np.nan]])
    idx = np.array([0, 1, 2, 3, 4])
    return PointControl(point=idx, value=pts[idx] + 0.01, sigma=sigma)


def _exposure(scene):
    images = np.arange(0, scene.num_images, 2)
    centres = scene.cam_from_world()[images].target_origin_in_source()
    sigma = np.tile([0.05, 0.05, 0.1], (len(images), 1))
    sigma[0, 2] = np.nan
    rng = np.random.default_rng(7)
    attitude = so3.exp(rng.normal(0, 0.01, (len(images), 3))) @ scene.rig_from_world.rotation[
        scene.layout.image_frame[images]]
    attitude_sigma = np.tile(np.deg2rad([0.05, 0.05, 0.1]), (len(images), 1))
    attitude_sigma[1] = np.nan                    # an image without attitude
    return ExposureControl(image=images, value=centres + 0.02, sigma=sigma, antenna=np.array([0.1, -0.2, 0.3]),
                           attitude=attitude, attitude_sigma=attitude_sigma)


def test_omega_phi_kappa_convention():
    """ω = φ = κ = 0 is a nadir view, image x east and image y south; R = R_x(ω)R_y(φ)R_z(κ)·diag(1,−1,−1)."""
    R0 = so3.world_from_rig_omega_phi_kappa(np.zeros((1, 3)))[0]
    np.testing.assert_allclose(R0 @ [0, 0, 1], [0, 0, -1], atol=1e-15)     # viewing direction: down
    np.testing.assert_allclose(R0 @ [1, 0, 0], [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(R0 @ [0, 1, 0], [0, -1, 0], atol=1e-15)
    w, p, k = 0.3, -0.2, 1.1
    Rx = np.array([[1, 0, 0], [0, np.cos(w), -np.sin(w)], [0, np.sin(w), np.cos(w)]])
    Ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    Rz = np.array([[np.cos(k), -np.sin(k), 0], [np.sin(k), np.cos(k), 0], [0, 0, 1]])
    R = so3.world_from_rig_omega_phi_kappa(np.array([[w, p, k]]))[0]
    np.testing.assert_allclose(R, Rx @ Ry @ Rz @ np.diag([1, -1, -1]), atol=1e-15)
    angles = np.random.default_rng(0).uniform(-1.5, 1.5, (20, 3))
    np.testing.assert_allclose(so3.omega_phi_kappa_from_world_from_rig(so3.world_from_rig_omega_phi_kappa(angles)),
                               angles, atol=1e-12)


@pytest.mark.parametrize("mode", [Mode.CONSTRAINED, Mode.UNCONSTRAINED])
@pytest.mark.parametrize("photogrammetric", [False, True])
def test_jacobians_of_intrinsics_deltas_priors_control_and_gnss(mode, photogrammetric):
    scene = make_scene(1, n_frames=4, n_points=30)
    opts = RefineOptions(mode=mode, cameras=_cameras(photogrammetric))
    problem = build_problem(scene, opts, control=_control(scene), exposure=_exposure(scene))
    assert problem.counts["datum_defect"] == 0 and problem.counts["gauge"] == []
    names = problem.column_names
    assert any("delta" in n for n in names) and any("intrinsics of camera 11" in n for n in names)
    rng = np.random.default_rng(2)
    state = problem.retract(problem.initial_state, rng.normal(0, 1e-3, problem.num_columns),
                            rng.normal(0, 0.01, problem.initial_state.points.shape))
    lin = problem.linearize(state)
    r, J = dense_system(lin)
    np.testing.assert_allclose(r, all_residuals(problem, state))
    n, h = problem.num_columns, 1e-6
    zero = np.zeros_like(state.points)
    for c in range(n):
        e = np.zeros(n)
        e[c] = h
        num = (all_residuals(problem, problem.retract(state, e, zero))
               - all_residuals(problem, problem.retract(state, -e, zero))) / (2 * h)
        np.testing.assert_allclose(J[:, c], num, rtol=1e-5, atol=1e-6 * max(1.0, np.abs(num).max()),
                                   err_msg=names[c])
    free = np.flatnonzero(lin.point_free)
    for k in range(3):           # every point's coordinate k at once: the point columns are disjoint
        d = np.zeros_like(state.points)
        d[:, k] = h
        num = (all_residuals(problem, problem.retract(state, np.zeros(n), d))
               - all_residuals(problem, problem.retract(state, np.zeros(n), -d))) / (2 * h)
        analytic = J[:, n + 3 * np.arange(free.size) + k].sum(axis=1)
        np.testing.assert_allclose(analytic, num, rtol=1e-5, atol=1e-6 * max(1.0, np.abs(num).max()))


def test_counts_with_control_and_held_axes():
    scene = make_scene(1, n_frames=4, n_points=30)
    control = _control(scene)
    problem = build_problem(scene, RefineOptions(), control=control)
    held = problem.point_priors.held
    assert held[1].all() and not problem.point_free[1]          # fully fixed: not an unknown
    assert held[4, :2].all() and not held[4, 2] and problem.point_free[4]
    weighted = int(np.count_nonzero(control.sigma > 0))
    M = problem.num_observations
    p = 6 * len(problem.initial_state.rig_from_world) + int((problem.sensor_columns >= 0).sum()) \
        + 3 * int(problem.point_free.sum()) - 2
    assert problem.counts["observations"] == 2 * M + weighted
    assert problem.counts["parameters"] == p
    assert problem.counts["redundancy"] == 2 * M + weighted - p
    np.testing.assert_allclose(problem.initial_state.points[1], control.value[1])


def test_partial_control_is_an_error_naming_what_is_missing():
    scene = make_scene(1, n_frames=4, n_points=30)
    control = PointControl(point=np.array([0, 1]), value=scene.points_in_world[:2], sigma=np.full((2, 3), 0.01))
    with pytest.raises(InputError, match="2 planimetric and 2 height"):
        build_problem(scene, RefineOptions(), control=control)


def test_control_defines_the_datum_whatever_the_start():
    """With control, the solution does not depend on a similarity applied to the start."""
    scene = make_scene(4, n_frames=5, n_points=60, noise_px=0.3)
    pts = scene.points_in_world
    idx = np.arange(8)
    control = PointControl(point=idx, value=pts[idx], sigma=np.full((8, 3), 0.01))
    solver = SolverOptions(max_iterations=50, function_tolerance=1e-15)    # the optimum, not the stopping point
    pa = build_problem(scene, RefineOptions(), control=control)
    a = solve(pa, pa.initial_state, solver)
    from colmap_rig.geometry import so3
    from colmap_rig.geometry.se3 import Rigid
    R, s, t = so3.exp(np.array([[0.02, -0.01, 0.03]]))[0], 1.01, np.array([0.1, -0.2, 0.05])
    moved = scene.with_changes(points_in_world=s * pts @ R.T + t,
                               rig_from_world=Rigid(scene.rig_from_world.rotation @ R.T,
                                                    s * scene.rig_from_world.translation
                                                    - scene.rig_from_world.rotation @ R.T @ t),
                               sensor_from_rig=Rigid(scene.sensor_from_rig.rotation, s * scene.sensor_from_rig.translation))
    pb = build_problem(moved, RefineOptions(), control=control)
    b = solve(pb, pb.initial_state, solver)
    np.testing.assert_allclose(a.state.points, b.state.points, atol=1e-7)
    np.testing.assert_allclose(a.summary.final_cost, b.summary.final_cost, rtol=1e-8)


def test_intrinsics_covariance_equals_the_dense_inverse():
    """σ0²·S⁻¹ over intrinsics columns from the factored reduced system = the block of (JᵀJ)⁻¹."""
    from colmap_rig.stats.covariance import columns_covariance

    scene = make_scene(5, n_frames=5, n_points=50, noise_px=0.3)
    opts = RefineOptions(cameras=_cameras(False))
    problem = build_problem(scene, opts, control=_control(scene), exposure=_exposure(scene))
    solution = solve(problem, problem.initial_state, SolverOptions(max_iterations=30))
    columns = np.array([i for i, n in enumerate(problem.column_names) if n.startswith("intrinsics")])
    ours = columns_covariance(problem, solution, columns, 1.0)
    _, J = dense_system(problem.linearize(solution.state))
    used = np.flatnonzero(np.any(J != 0, axis=0))            # held control-point axes are zero columns
    inverse = np.linalg.inv(J[:, used].T @ J[:, used])
    at = np.searchsorted(used, columns)
    reference = inverse[np.ix_(at, at)]
    np.testing.assert_allclose(ours, reference, rtol=1e-7, atol=1e-12 * np.abs(reference).max())


def test_image_groups_from_a_csv_and_starting_values(tmp_path):
    scene = make_scene(1, n_frames=4, n_points=30)
    groups = tmp_path / "groups.csv"
    groups.write_text("image_name,group\n" + "".join(f"{n},{'early' if i < 6 else 'late'}\n"
                                                     for i, n in enumerate(scene.image_name)))
    camera = CameraOptions(camera_id=12, refine=("focal",), image_values={"late": {"f": 402.5}},
                           image_variant=ImageVariantOptions(params=("focal",), group_file=groups,
                                                             prior_sigma={"focal_px": 1.0}))
    problem = build_problem(scene, RefineOptions(cameras=(camera,)))
    (group,) = [g for g in problem.intrinsics.groups if g.delta_columns.size]
    assert set(group.delta_label) <= {"early", "late"} and len(group.delta_label) == 2
    g = problem.intrinsics.groups.index(group)
    late = group.delta_label.index("late")
    block = problem.initial_state.intrinsics[g][group.delta_camera[late], 0]
    assert problem.initial_state.intrinsics_delta[g][late, 0] == pytest.approx(402.5 - block)
    missing = tmp_path / "missing.csv"
    missing.write_text("image_name,group\nimg1,a\n")
    camera = CameraOptions(camera_id=12, image_variant=ImageVariantOptions(params=("focal",), group_file=missing,
                                                                           prior_sigma={"focal_px": 1.0}))
    with pytest.raises(InputError, match="missing.csv.*has no group"):
        build_problem(scene, RefineOptions(cameras=(camera,)))


def test_sparse_and_dense_reduced_systems_agree_with_intrinsics_and_control():
    scene = make_scene(6, n_frames=5, n_points=50, noise_px=0.3)
    opts = RefineOptions(cameras=_cameras(True))
    results = []
    for dense_max in (6000, 0):
        problem = build_problem(scene, opts, control=_control(scene), exposure=_exposure(scene))
        results.append(solve(problem, problem.initial_state, SolverOptions(max_iterations=40,
                                                                            dense_max_unknowns=dense_max)))
    dense, sparse = results
    assert str(dense.summary.linear_solver) != str(sparse.summary.linear_solver)
    assert dense.summary.status.converged and sparse.summary.status.converged
    np.testing.assert_allclose(sparse.summary.final_cost, dense.summary.final_cost, rtol=1e-9)
    for a, b in zip(dense.state.intrinsics, sparse.state.intrinsics):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("photogrammetric", [False, True])
def test_observation_rays_of_rows_are_those_of_all(photogrammetric):
    """Problem.observation_rays(state, rows): the rays of all observations at ``rows`` (any order),
    image-variant focal lengths included; to round-off, as the Newton inverse of a distortion stops when
    every ray of its batch has converged (measured: 2e-14 relative, SIMPLE_RADIAL)."""
    import dataclasses

    scene = make_scene(1, n_frames=4, n_points=30)
    problem = build_problem(scene, RefineOptions(cameras=_cameras(photogrammetric)))
    state = problem.initial_state
    state = dataclasses.replace(state, intrinsics_delta=tuple(d + 3.0 for d in state.intrinsics_delta))
    assert any(d.size for d in state.intrinsics_delta)
    rows = np.random.default_rng(0).permutation(problem.num_observations)[:40]
    rays, per_px = problem.observation_rays(state)
    sub_rays, sub_per_px = problem.observation_rays(state, rows)
    np.testing.assert_allclose(sub_rays, rays[rows], rtol=1e-12, atol=0)
    np.testing.assert_allclose(sub_per_px, per_px[rows], rtol=1e-12, atol=0)
    assert not np.array_equal(rays, problem.observation_rays(problem.initial_state)[0])    # the deltas count


@pytest.mark.parametrize("mode", [Mode.CONSTRAINED, Mode.UNCONSTRAINED])
@pytest.mark.parametrize("photogrammetric", [False, True])
def test_linearization_of_rows_is_those_rows_of_all(mode, photogrammetric):
    """Problem.linearize(state, rows): residuals, point and camera-side Jacobians and their blocks of the
    observations ``rows`` (any order), bit for bit those rows of the whole linearisation: adjusted and
    image-variant intrinsics, held point axes (control), exposure priors; the prior rows all of them."""
    scene = make_scene(1, n_frames=4, n_points=30)
    problem = build_problem(scene, RefineOptions(mode=mode, cameras=_cameras(photogrammetric)),
                            control=_control(scene), exposure=_exposure(scene))
    rng = np.random.default_rng(3)
    state = problem.retract(problem.initial_state, rng.normal(0, 1e-3, problem.num_columns),
                            rng.normal(0, 0.01, problem.initial_state.points.shape))
    full = problem.linearize(state)
    assert len(full.camera_blocks) > 3 and full.point_axis_held is not None
    for rows in (rng.permutation(problem.num_observations)[:57], np.arange(0), np.arange(problem.num_observations)):
        sub = problem.linearize(state, rows)
        np.testing.assert_array_equal(sub.residual, full.residual[rows])
        np.testing.assert_array_equal(sub.obs_point, full.obs_point[rows])
        np.testing.assert_array_equal(sub.point_jacobian, full.point_jacobian[rows])
        assert [b.name for b in sub.camera_blocks] == [b.name for b in full.camera_blocks]
        for a, b in zip(sub.camera_blocks, full.camera_blocks):
            np.testing.assert_array_equal(a.obs_block, b.obs_block[rows])
            mine = b.obs_block[rows] >= 0
            np.testing.assert_array_equal(a.jacobian[mine], b.jacobian[rows][mine])
        np.testing.assert_array_equal(sub.prior_residual, full.prior_residual)
        assert (sub.prior_jacobian != full.prior_jacobian).nnz == 0


def test_group_members_of_rows():
    """_group_members(group_obs, rows): exactly the rows in the group, ``rows[out] == group_obs[at]``, for a
    group of every observation (0 … M_g − 1, found without a search) and for one of some."""
    from colmap_rig.problem.problem import _group_members

    rows = np.random.default_rng(4).permutation(20)[:9]
    for group_obs in (np.arange(20), np.array([1, 4, 5, 9, 12, 13, 19]), np.zeros(0, dtype=np.int64)):
        at, out = _group_members(group_obs, rows)
        np.testing.assert_array_equal(rows[out], group_obs[at])
        np.testing.assert_array_equal(np.sort(rows[out]), np.intersect1d(rows, group_obs))
    at, out = _group_members(np.arange(20), None)
    assert at == slice(None)
