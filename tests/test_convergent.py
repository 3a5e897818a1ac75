"""The convergent self-calibration network (simulate/convergent.py): geometry, visibility, exact
observations through the calibration, the starting model and truth.json."""

import json

import numpy as np
import pytest

from colmap_rig.camera.calibration import ColmapCalibration
from colmap_rig.simulate import write_block
from colmap_rig.simulate.convergent import B1_PAPER, DSLR, HEIGHT, WIDTH, convergent_network, dslr_camera


@pytest.fixture(scope="module", params=["before_distortion", "after_distortion"])
def network(request):
    calibration, params = dslr_camera(request.param)
    return calibration, params, convergent_network(calibration=calibration, params=params, seed=4)


def _points_in_cam(scene):
    cam = scene.cam_from_world()[scene.obs_image]
    return np.einsum("mij,mj->mi", cam.rotation, scene.points_in_world[scene.obs_point]) + cam.translation


def test_dslr_camera_parameters():
    calibration, params = dslr_camera("after_distortion", b1=0.02)
    values = dict(zip(calibration.param_names, params))
    assert values == {**DSLR, "b1": 0.02, "b2": 0.0}
    assert (calibration.width, calibration.height, calibration.pixel_size_mm) == (WIDTH, HEIGHT, 0.006)
    model2, p2 = dslr_camera("none")
    assert "b1" not in model2.param_names and len(p2) == 8
    assert dslr_camera()[1][dslr_camera()[0].param_names.index("b1")] == B1_PAPER


def test_counts_and_layout(network):
    _, _, block = network
    truth, observed = block.truth, block.observed
    assert truth.num_images == observed.num_images == 24
    assert len(truth.point_id) == 100
    m = len(truth.obs_image)
    assert m == block.metadata["num_observations"] > 20 * 100
    assert np.all(np.bincount(truth.obs_point) >= 15)                    # every target in ≥ 15 images
    assert np.all(np.bincount(truth.obs_image, minlength=24) >= 60)
    np.testing.assert_array_equal(truth.obs_image, observed.obs_image)
    np.testing.assert_array_equal(truth.obs_point, observed.obs_point)
    assert np.all(np.diff(truth.obs_image) >= 0)                          # sorted by image
    # ONE camera, no rig: one trivial rig, one frame per image
    assert len(observed.cameras) == 1 and observed.cameras.model == ("OPENCV",)
    assert np.all(observed.image_camera == 0)
    lay = observed.layout
    assert lay.num_sensors == 1 and lay.num_frames == 24
    np.testing.assert_array_equal(lay.image_frame, np.arange(24))


def test_object_and_station_geometry(network):
    _, _, block = network
    pts = block.truth.points_in_world
    extent = pts.max(0) - pts.min(0)
    assert extent.max() == pytest.approx(1.0, abs=1e-12)                  # largest dimension 1 m
    assert extent[2] > 0.25                                               # depth relief
    cam = block.truth.cam_from_world()
    centres = cam.target_origin_in_source()
    centre = np.array([0.0, 0.0, 0.2])
    dist = np.linalg.norm(centres - centre, axis=1)
    assert np.all((dist >= 1.5) & (dist <= 2.5)) and dist.max() - dist.min() > 0.5
    # convergent: every optical axis passes within 10 cm of the object centre
    axis = cam.rotation[:, 2, :]
    to_centre = centre - centres
    miss = np.linalg.norm(to_centre - np.sum(to_centre * axis, 1)[:, None] * axis, axis=1)
    assert np.all(miss < 0.10) and np.all(np.sum(to_centre * axis, 1) > 0)
    # roll: the angle of world up in the image (0 = image up); all eight 45° sectors, each 3 times
    up = cam.rotation @ np.array([0.0, 0.0, 1.0])
    roll = np.rad2deg(np.arctan2(up[:, 0], -up[:, 1])) % 360.0
    sector = np.round(roll / 45.0).astype(int) % 8
    assert np.all(np.abs((roll - 45.0 * sector + 180.0) % 360.0 - 180.0) <= 5.0 + 1e-9)
    np.testing.assert_array_equal(np.bincount(sector, minlength=8), np.full(8, 3))
    elevation = np.rad2deg(np.arcsin((centres[:, 2] - centre[2]) / dist))
    assert elevation.min() > 25.0 and elevation.max() < 65.0 and np.ptp(elevation) > 25.0


def test_observations_inside_and_exact_through_the_calibration(network):
    calibration, params, block = network
    truth = block.truth
    pc = _points_in_cam(truth)
    assert np.all(pc[:, 2] > 1.0)
    uv = truth.obs_xy
    assert np.all((uv >= 10.0) & (uv <= [WIDTH - 10.0, HEIGHT - 10.0]))
    assert uv[:, 0].max() - uv[:, 0].min() > 0.6 * WIDTH and uv[:, 1].max() - uv[:, 1].min() > 0.9 * HEIGHT
    r, _, _ = calibration.residual(pc, uv, params)
    assert np.abs(r).max() < 1e-9
    # and not a tautology: the wrong affinity placement leaves residuals
    other = "after_distortion" if calibration.affinity == "before_distortion" else "before_distortion"
    wrong, wrong_params = dslr_camera(other)
    assert np.abs(wrong.residual(pc, uv, wrong_params)[0]).max() > 0.05
    # noise-free: observed = truth; keypoints are the observations
    np.testing.assert_array_equal(block.observed.obs_xy, uv)
    kp = np.concatenate(block.observed.keypoints)
    np.testing.assert_array_equal(kp, uv)


def test_noise_and_perturbed_start():
    calibration, params = dslr_camera("before_distortion")
    block = convergent_network(calibration=calibration, params=params, seed=1, noise_px=0.5)
    d = block.observed.obs_xy - block.truth.obs_xy
    assert d.std() == pytest.approx(0.5, rel=0.05) and abs(d.mean()) < 0.03
    # starting camera: close to the truth, not equal (a few px)
    cams = block.observed.cameras
    colmap = ColmapCalibration(cams.model[0], int(cams.width[0]), int(cams.height[0]))
    start_px = colmap.project(_points_in_cam(block.truth), cams.params[0])
    dist = np.linalg.norm(start_px - block.truth.obs_xy, axis=1)
    assert 1.0 < np.sqrt(np.mean(dist ** 2)) < 60.0
    # poses and points perturbed (cm level)
    c_true = block.truth.cam_from_world().target_origin_in_source()
    c0 = block.observed.cam_from_world().target_origin_in_source()
    assert 0.005 < np.sqrt(np.mean(np.sum((c0 - c_true) ** 2, 1))) < 0.1
    p_err = np.linalg.norm(block.observed.points_in_world - block.truth.points_in_world, axis=1)
    assert 1e-3 < np.median(p_err) < 0.2
    # seeded
    again = convergent_network(calibration=calibration, params=params, seed=1, noise_px=0.5)
    np.testing.assert_array_equal(again.observed.obs_xy, block.observed.obs_xy)


def test_truth_json_holds_the_calibration(tmp_path, network):
    calibration, params, block = network
    write_block(block, tmp_path / "out")
    truth = json.loads((tmp_path / "out" / "truth.json").read_text())
    calib = truth["settings"]["calibration"]
    assert calib["param_names"] == list(calibration.param_names)
    np.testing.assert_array_equal(calib["params"], params)
    assert calib["affinity"] == calibration.affinity and calib["pixel_size_mm"] == 0.006
    assert len(truth["cam_from_world"]) == 24 and len(truth["points3D"]) == 100
    first = truth["points3D"]["1"]
    np.testing.assert_allclose(first, block.truth.points_in_world[0])
    assert (tmp_path / "out" / "model" / "cameras.bin").exists()


def test_bad_arguments():
    calibration, params = dslr_camera()
    with pytest.raises(ValueError, match="params.shape"):
        convergent_network(calibration=calibration, params=params[:-1])
    with pytest.raises(ValueError, match="num_stations"):
        convergent_network(calibration=calibration, params=params, num_stations=2)
