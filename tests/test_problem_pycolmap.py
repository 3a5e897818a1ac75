"""Parity with pycolmap's bundle adjuster (TWO_CAMS_FROM_WORLD gauge, fixed intrinsics, trivial loss):
the same held dofs and the same optimum, for rig-constrained and per-image (trivial rig) blocks."""

import numpy as np
import pytest

from colmap_rig.config import Gauge, Mode, RefineOptions
from colmap_rig.problem import build_problem
from test_problem import gauss_newton, make_scene, perturbed_state

pycolmap = pytest.importorskip("pycolmap")


def _rigid(R, t):
    return pycolmap.Rigid3d(pycolmap.Rotation3d(R), t)


def to_reconstruction(scene):
    """A pycolmap Reconstruction with the scene's rigs, frames, images, points (point p gets id p + 1)."""
    rec = pycolmap.Reconstruction()
    lay, cams = scene.layout, scene.cameras
    sensor = [pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA, id=int(cams.camera_id[c])) for c in range(len(cams))]
    for c in range(len(cams)):
        cam = pycolmap.Camera.create_from_model_name(int(cams.camera_id[c]), cams.model[c], 1.0,
                                                     int(cams.width[c]), int(cams.height[c]))
        cam.params = cams.params[c]
        rec.add_camera(cam)
    for r in range(len(lay.rig_id)):
        rig = pycolmap.Rig(rig_id=int(lay.rig_id[r]))
        rig.add_ref_sensor(sensor[lay.sensor_camera[lay.rig_ref_sensor[r]]])
        for s in np.flatnonzero((lay.sensor_rig == r) & ~lay.sensor_is_ref):
            rig.add_sensor(sensor[lay.sensor_camera[s]],
                           _rigid(scene.sensor_from_rig.rotation[s], scene.sensor_from_rig.translation[s]))
        rec.add_rig(rig)
    for f in range(lay.num_frames):
        frame = pycolmap.Frame(frame_id=int(lay.frame_id[f]), rig_id=int(lay.rig_id[lay.frame_rig[f]]))
        frame.rig_from_world = _rigid(scene.rig_from_world.rotation[f], scene.rig_from_world.translation[f])
        for i in np.flatnonzero(lay.image_frame == f):
            frame.add_data_id(pycolmap.data_t(sensor_id=sensor[scene.image_camera[i]], id=int(scene.image_id[i])))
        rec.add_frame(frame)
    point2d_idx = np.empty(len(scene.obs_image), dtype=np.int64)
    for i in range(scene.num_images):
        rows = np.flatnonzero(scene.obs_image == i)
        point2d_idx[rows] = np.arange(len(rows))
        image = pycolmap.Image(name=scene.image_name[i], keypoints=scene.obs_xy[rows],
                               camera_id=int(cams.camera_id[scene.image_camera[i]]), image_id=int(scene.image_id[i]))
        image.frame_id = int(lay.frame_id[lay.image_frame[i]])
        rec.add_image(image)
    for f in range(lay.num_frames):
        rec.register_frame(int(lay.frame_id[f]))
    for p in range(len(scene.point_id)):
        track = pycolmap.Track()
        for m in np.flatnonzero(scene.obs_point == p):
            track.add_element(int(scene.image_id[scene.obs_image[m]]), int(point2d_idx[m]))
        assert rec.add_point3D(scene.points_in_world[p], track) == p + 1
    return rec


def colmap_adjust(scene):
    rec = to_reconstruction(scene)
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = options.refine_principal_point = options.refine_extra_params = False
    solver = options.ceres.solver_options
    solver.gradient_tolerance, solver.function_tolerance, solver.parameter_tolerance = 1e-14, 1e-16, 1e-16
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in scene.image_id:
        config.add_image(int(image_id))
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    pycolmap.create_default_bundle_adjuster(options, config, rec).solve()
    lay = scene.layout
    frames = [rec.frame(int(lay.frame_id[f])).rig_from_world for f in range(lay.num_frames)]
    R = np.stack([fr.rotation.matrix() for fr in frames])
    t = np.stack([fr.translation for fr in frames])
    X = np.stack([rec.point3D(p + 1).xyz for p in range(len(scene.point_id))])
    sensor_t = [rec.rig(int(lay.rig_id[lay.sensor_rig[s]])).sensor_from_rig(
        pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA, id=int(scene.cameras.camera_id[lay.sensor_camera[s]])))
        .translation if not lay.sensor_is_ref[s] else np.zeros(3) for s in range(lay.num_sensors)]
    return R, t, X, np.stack(sensor_t)


@pytest.mark.parametrize("mode", [Mode.CONSTRAINED, Mode.UNCONSTRAINED])
def test_same_gauge_and_optimum_as_pycolmap(mode):
    scene = make_scene(20, n_frames=4, n_points=40, noise_px=0.5)
    problem = build_problem(scene, RefineOptions(mode=mode, gauge=Gauge.COLMAP))
    start = perturbed_state(problem, 20, rot=0.003, trans=0.01, pts=0.02)
    start_scene = problem.to_scene(start, scene)
    R, t, X, sensor_t = colmap_adjust(start_scene)
    # the dofs COLMAP held are exactly ours
    unchanged = np.concatenate([np.all(np.abs(R - start.rig_from_world.rotation) < 1e-12, axis=(1, 2))[:, None]
                                .repeat(3, axis=1), np.abs(t - start.rig_from_world.translation) < 1e-12], axis=1)
    np.testing.assert_array_equal(unchanged, problem.frame_columns < 0)
    assert unchanged.sum() == 7
    # and the optimum is the same
    final = gauss_newton(problem, start, 8)
    np.testing.assert_allclose(final.points, X, atol=1e-6)
    np.testing.assert_allclose(final.rig_from_world.translation, t, atol=1e-6)
    np.testing.assert_allclose(final.rig_from_world.rotation, R, atol=1e-8)
    np.testing.assert_allclose(problem.to_scene(final, scene).sensor_from_rig.translation, sensor_t, atol=1e-6)


def test_fixed_rig_gauge_is_colmaps_minus_its_redundant_scale_dof():
    """COLMAP holds a 7th dof even when held lever arms fix the scale; our minimal gauge holds its first 6."""
    scene = make_scene(21, n_frames=4, n_points=40, noise_px=0.5)
    problem = build_problem(scene, RefineOptions(mode=Mode.FIXED_RIG, gauge=Gauge.COLMAP))
    start = perturbed_state(problem, 21, rot=0.003, trans=0.01, pts=0.02)
    rec = to_reconstruction(problem.to_scene(start, scene))
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = options.refine_principal_point = options.refine_extra_params = False
    options.refine_sensor_from_rig = False
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in scene.image_id:
        config.add_image(int(image_id))
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    pycolmap.create_default_bundle_adjuster(options, config, rec).solve()
    t = np.stack([rec.frame(int(f)).rig_from_world.translation for f in scene.layout.frame_id])
    colmap_held = np.abs(t - start.rig_from_world.translation) < 1e-12
    ours = problem.frame_columns[:, 3:] < 0
    assert colmap_held.sum() == 4 and ours.sum() == 3
    np.testing.assert_array_equal(colmap_held & ours, ours)
    assert problem.counts["datum_defect"] == 6 and problem.expected_rank_deficiency == 0
