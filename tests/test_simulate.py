"""Synthetic blocks: counts, exact truth (checked through pycolmap), noise statistics, writing."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest

from colmap_rig.errors import InputError
from colmap_rig.geometry import so3
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.io.colmap_model import write_model
from colmap_rig.simulate.block import prune_tracks, rays_in_cam, select_points, triangulate_linear, write_block
from colmap_rig.simulate.forward_rig import forward_rig_block
from colmap_rig.simulate.generic import generic_block, generic_size, simulate_generic
from colmap_rig.simulate.maltese import FOCAL_PX, maltese_block, simulate_maltese


@pytest.fixture(scope="module")
def maltese():
    return maltese_block(noise_px=0.5, seed=0)


@pytest.fixture(scope="module")
def maltese_dir(tmp_path_factory, maltese):
    out = tmp_path_factory.mktemp("maltese") / "block"
    write_block(maltese, out)
    return out


@pytest.fixture(scope="module")
def street():
    return forward_rig_block(seed=1, num_exposures=30, num_heads=6)


@pytest.fixture(scope="module")
def generic_s():
    return generic_size("S", seed=2)


def _points_in_cam(scene):
    cfw = scene.cam_from_world()[scene.obs_image]
    return cfw.apply(scene.points_in_world[scene.obs_point])


def _check_truth_geometry(block, margin=0.0):
    t = block.truth
    pc = _points_in_cam(t)
    assert np.all(pc[:, 2] > 0), "a truth point behind an observing camera"
    w = t.cameras.width[t.image_camera[t.obs_image]]
    h = t.cameras.height[t.image_camera[t.obs_image]]
    for xy in (t.obs_xy, block.observed.obs_xy):
        assert np.all((xy[:, 0] > margin) & (xy[:, 0] < w - margin) & (xy[:, 1] > margin) & (xy[:, 1] < h - margin))
    assert np.all(np.bincount(t.obs_point) >= 2)
    assert np.all(_points_in_cam(block.observed)[:, 2] > 0), "an initial point behind an observing camera"
    # observations sorted by image with point2D_idx = rank, keypoints holding them
    assert np.all(np.diff(t.obs_image) >= 0)
    for scene in (t, block.observed):
        kp = np.concatenate(scene.keypoints)
        starts = np.searchsorted(scene.obs_image, np.arange(scene.num_images))
        np.testing.assert_array_equal(kp[starts[scene.obs_image] + scene.obs_keypoint], scene.obs_xy)


def _pycolmap_reprojection(scene):
    """Max |pycolmap projection of the truth − stored observation| over all observations (px)."""
    pc = _points_in_cam(scene)
    err = np.empty(len(pc))
    for c in range(len(scene.cameras)):
        cam = pycolmap.Camera(model=scene.cameras.model[c], width=int(scene.cameras.width[c]),
                              height=int(scene.cameras.height[c]), params=scene.cameras.params[c])
        rows = np.flatnonzero(scene.image_camera[scene.obs_image] == c)
        uv = cam.img_from_cam(pc[rows])
        err[rows] = np.linalg.norm(uv - scene.obs_xy[rows], axis=1)
    return err.max()


# ---------------------------------------------------------------- Maltese cross


def test_maltese_counts(maltese):
    t, lay = maltese.truth, maltese.layout_truth
    assert lay.num_sensors == 5 and lay.num_frames == 80 and t.num_images == 400
    assert lay.sensor_name == ("nadir/", "forward/", "backward/", "left/", "right/")
    assert t.image_name[0] == "nadir/0001.jpg" and t.image_name[6] == "forward/0002.jpg"
    per_image = np.bincount(t.obs_image, minlength=400)
    assert 25 <= per_image.mean() <= 35 and per_image.min() >= 8 and per_image.max() <= 80
    assert 500 <= len(t.point_id) <= 1200
    _check_truth_geometry(maltese, margin=10.0)
    # observed model is unconstrained: one frame per image, one trivial rig per camera
    obs = maltese.observed
    assert obs.layout.num_frames == 400 and len(obs.cameras) == 5 and obs.layout.num_sensors == 5
    np.testing.assert_array_equal(obs.layout.image_frame, np.arange(400))


def test_maltese_geometry(maltese):
    s_from_r = maltese.sensor_from_rig_truth
    lever = s_from_r.target_origin_in_source()
    np.testing.assert_allclose(np.linalg.norm(lever, axis=1), [0, 0.2, 0.2, 0.2, 0.2], atol=1e-12)
    # optical axes of the obliques 30° from the nadir axis
    axis = np.swapaxes(s_from_r.rotation, 1, 2)[:, :, 2]
    np.testing.assert_allclose(np.degrees(np.arccos(axis[:, 2])), [0, 30, 30, 30, 30], atol=1e-9)
    # nadir: flying height f·GSD above the mean terrain, looking down
    t = maltese.truth
    centres = t.rig_from_world.target_origin_in_source()
    np.testing.assert_allclose(centres[:, 2], FOCAL_PX * 0.06)
    view = np.swapaxes(t.rig_from_world.rotation, 1, 2)[:, :, 2]
    assert np.all(view[:, 2] < -0.99)
    # nadir GSD ≈ 6 cm: depth / f for points seen by nadir images
    nadir = t.layout.image_sensor[t.obs_image] == 0
    gsd = _points_in_cam(t)[nadir, 2] / FOCAL_PX
    assert 0.055 < np.median(gsd) < 0.065


def test_maltese_noise_and_perturbation(maltese):
    t, o = maltese.truth, maltese.observed
    d = o.obs_xy - t.obs_xy
    assert abs(d.std() - 0.5) < 0.02 and abs(d.mean()) < 0.02
    dc = o.cam_from_world().target_origin_in_source() - t.cam_from_world().target_origin_in_source()
    nadir = t.layout.image_sensor == 0
    # nadir: 0.20 m frame + 0.02 m image jitter per axis
    assert abs(dc[nadir].std() - np.hypot(0.2, 0.02)) < 0.03
    ang = np.degrees(so3.angle_between(o.cam_from_world().rotation[nadir], t.cam_from_world().rotation[nadir]))
    # |δ| of a 3-D Gaussian rotation vector: mean σ·sqrt(8/π)
    assert abs(ang.mean() - np.hypot(0.2, 0.01) * np.sqrt(8 / np.pi)) < 0.05
    # triangulated initial points: metres off, not hundreds
    err = np.linalg.norm(o.points_in_world - t.points_in_world, axis=1)
    assert 0.2 < np.median(err) < 20


def test_maltese_deterministic(maltese):
    again = maltese_block(noise_px=0.5, seed=0)
    np.testing.assert_array_equal(again.observed.obs_xy, maltese.observed.obs_xy)
    np.testing.assert_array_equal(again.observed.points_in_world, maltese.observed.points_in_world)
    np.testing.assert_array_equal(again.truth.rig_from_world.rotation, maltese.truth.rig_from_world.rotation)


def test_maltese_written_model_reprojects(maltese, maltese_dir):
    rec = pycolmap.Reconstruction(maltese_dir / "model")
    assert rec.num_images() == 400 and rec.num_cameras() == 5 and rec.num_points3D() == len(maltese.truth.point_id)
    by_name = {im.name: im for im in rec.images.values()}
    obs = maltese.observed
    for i in (0, 1, 137, 399):
        im = by_name[obs.image_name[i]]
        xy = np.array([p.xy for p in im.points2D])
        np.testing.assert_allclose(xy, obs.keypoints[i], atol=1e-9)
        np.testing.assert_allclose(im.cam_from_world().matrix(), np.column_stack(
            [obs.cam_from_world().rotation[i], obs.cam_from_world().translation[i]]), atol=1e-9)


def test_truth_reprojects_exactly_through_pycolmap(maltese, tmp_path):
    assert _pycolmap_reprojection(maltese.truth) < 1e-6
    write_model(maltese.truth, tmp_path / "truth")
    rec = pycolmap.Reconstruction(tmp_path / "truth")
    worst = 0.0
    for im in rec.images.values():
        for p in im.points2D:
            if p.has_point3D():
                uv = im.project_point(rec.points3D[p.point3D_id].xyz)
                worst = max(worst, float(np.linalg.norm(uv - p.xy)))
    assert worst < 1e-6


def test_truth_json_and_rig_config(maltese, maltese_dir):
    truth = json.loads((maltese_dir / "truth.json").read_text())
    t = maltese.truth
    cfw = t.cam_from_world()
    names = list(t.image_name)
    q = np.array([truth["cam_from_world"][n]["quat_wxyz"] for n in names])
    tr = np.array([truth["cam_from_world"][n]["translation"] for n in names])
    np.testing.assert_allclose(so3.matrix_from_quat(q), cfw.rotation, atol=1e-12)
    np.testing.assert_allclose(tr, cfw.translation, atol=1e-9)
    # cam_from_world = sensor_from_rig ∘ rig_from_world, from the JSON alone
    lay = maltese.layout_truth
    sfr = [truth["sensor_from_rig"][lay.sensor_name[s]] for s in lay.image_sensor]
    rfw = [truth["rig_from_world"][lay.frame_name[f]] for f in lay.image_frame]
    def rigid(entries):
        return Rigid.from_quat_wxyz(np.array([e["quat_wxyz"] for e in entries]),
                                    np.array([e["translation"] for e in entries]))

    composed = rigid(sfr).compose(rigid(rfw))
    np.testing.assert_allclose(composed.rotation, so3.matrix_from_quat(q), atol=1e-12)
    np.testing.assert_allclose(composed.translation, tr, atol=1e-9)
    pts = np.array([truth["points3D"][str(i)] for i in t.point_id])
    np.testing.assert_allclose(pts, t.points_in_world)
    assert truth["settings"]["noise_px"] == 0.5 and truth["settings"]["num_images"] == 400
    assert truth["sensor_from_rig"]["nadir/"]["ref_sensor"] is True
    # the rig config, read by COLMAP, holds the initial (perturbed) relative orientations
    rigs = pycolmap.read_rig_config(maltese_dir / "rig_config.json")
    assert len(rigs) == 1 and len(rigs[0].cameras) == 5
    for cam in rigs[0].cameras:
        s = lay.sensor_name.index(cam.image_prefix)
        if cam.ref_sensor:
            assert s == 0
            continue
        initial = maltese.sensor_from_rig_initial
        np.testing.assert_allclose(cam.cam_from_rig.matrix(), np.column_stack(
            [initial.rotation[s], initial.translation[s]]), atol=1e-12)
        # ... which are the truth perturbed by the paper's 0.05 m / 0.05°
        offset = np.linalg.norm(initial.translation[s] - maltese.sensor_from_rig_truth.translation[s])
        assert 0 < offset < 0.25


def test_shared_camera_and_overwrite(tmp_path):
    out = tmp_path / "shared"
    block = simulate_maltese(out, noise_px=1.0, seed=3, shared_camera=True)
    rec = pycolmap.Reconstruction(out / "model")
    assert rec.num_images() == 400 and rec.num_cameras() == 1
    assert len(block.truth.cameras) == 5                       # the true rig still has one camera per head
    assert abs((block.observed.obs_xy - block.truth.obs_xy).std() - 1.0) < 0.04
    with pytest.raises(InputError):
        write_block(block, out)
    write_block(block, out, overwrite=True)
    assert pycolmap.Reconstruction(out / "model").num_images() == 400
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shared"]   # no temporary folder left


# ---------------------------------------------------------------- forward-moving rig


def test_forward_rig(street, tmp_path):
    t = street.truth
    assert street.layout_truth.num_sensors == 6 and street.layout_truth.num_frames == 30 and t.num_images == 180
    lever = np.linalg.norm(street.sensor_from_rig_truth.target_origin_in_source(), axis=1)
    assert lever[0] == 0 and np.all((lever[1:] > 0.1) & (lever[1:] < 1.2))
    _check_truth_geometry(street, margin=5.0)
    pc = _points_in_cam(t)
    assert np.all(pc[:, 2] > 0.5) and np.all(np.linalg.norm(pc, axis=1) <= 30.0 + 1e-9)
    per_image = np.bincount(t.obs_image, minlength=t.num_images)
    assert per_image.min() >= 20 and 50 <= per_image.mean() <= 150
    assert _pycolmap_reprojection(t) < 1e-6
    # nearly straight path: rig centres within the weave of the x axis
    c = t.rig_from_world.target_origin_in_source()
    assert np.all(np.abs(c[:, 1]) < 1.0) and np.all(np.diff(c[:, 0]) > 0)
    write_block(street, tmp_path / "street")
    assert pycolmap.Reconstruction(tmp_path / "street" / "model").num_images() == 180


def test_forward_rig_seeds(street):
    again = forward_rig_block(seed=1, num_exposures=30, num_heads=6)
    np.testing.assert_array_equal(again.observed.obs_xy, street.observed.obs_xy)
    other = forward_rig_block(seed=2, num_exposures=30, num_heads=6)
    assert other.truth.points_in_world.shape != street.truth.points_in_world.shape or \
        not np.allclose(other.truth.points_in_world, street.truth.points_in_world)


# ---------------------------------------------------------------- generic rigs


def test_generic_s(generic_s):
    t, o = generic_s.truth, generic_s.observed
    assert t.num_images == 100 and generic_s.layout_truth.num_sensors == 5
    assert 7000 <= len(t.obs_image) <= 13000
    track = np.bincount(t.obs_point)
    assert track.min() >= 2 and track.max() <= 8
    _check_truth_geometry(generic_s)
    assert _pycolmap_reprojection(t) < 1e-6
    # full 3-axis sensor rotations (pycolmap alone turns them only about z)
    R = generic_s.sensor_from_rig_truth.rotation
    ref = generic_s.layout_truth.sensor_is_ref
    assert np.all(R[~ref, 2, 2] < 1 - 1e-5)
    # observed with rigs: same layout, perturbed relative orientations and frames
    assert o.layout.num_frames == generic_s.layout_truth.num_frames
    ang = so3.angle_between(o.sensor_from_rig.rotation, R)
    assert np.all(ang[ref] == 0) and np.all(ang[~ref] > 0)
    np.testing.assert_array_equal(o.sensor_from_rig.rotation[ref], np.broadcast_to(np.eye(3), (ref.sum(), 3, 3)))
    assert abs((o.obs_xy - t.obs_xy).std() - 0.5) < 0.02


def test_generic_unconstrained_simple_radial(tmp_path):
    block = generic_block(num_frames_per_rig=6, num_points3D=300, camera_model="SIMPLE_RADIAL",
                          with_rigs=False, seed=4, track_length=(3, 5))
    track = np.bincount(block.truth.obs_point)
    assert track.max() <= 5 and track.min() >= 2
    assert block.observed.layout.num_frames == block.truth.num_images
    assert _pycolmap_reprojection(block.truth) < 1e-6
    write_block(block, tmp_path / "g")
    rec = pycolmap.Reconstruction(tmp_path / "g" / "model")
    assert rec.num_images() == 30 and rec.num_points3D() == len(block.truth.point_id)


def test_generic_deterministic(generic_s):
    again = generic_size("S", seed=2)
    np.testing.assert_array_equal(again.observed.obs_xy, generic_s.observed.obs_xy)
    np.testing.assert_array_equal(again.truth.sensor_from_rig.rotation, generic_s.truth.sensor_from_rig.rotation)


def test_triangulate_linear_is_exact_without_noise(generic_s):
    t = generic_s.truth
    rays = rays_in_cam(t.cameras, t.image_camera[t.obs_image], t.obs_xy)
    points = triangulate_linear(t.cam_from_world(), t.obs_image, t.obs_point, rays, len(t.point_id))
    np.testing.assert_allclose(points, t.points_in_world, atol=1e-8)


def test_prune_tracks_and_select_points():
    rng = np.random.default_rng(5)
    n_img, n_pts = 40, 300
    vis = rng.random((n_pts, n_img)) < 0.3
    pp, ii = np.nonzero(vis)
    lengths = rng.integers(2, 9, n_pts)
    keep = prune_tracks(ii, pp, n_pts, lengths, rng)
    np.testing.assert_array_equal(np.bincount(pp[keep], minlength=n_pts), np.minimum(lengths, vis.sum(1)))
    # selection: about the target per image, from a dense candidate set
    sel = select_points(ii, pp, n_img, n_pts, 20.0, rng)
    per_image = vis[sel].sum(0)
    assert abs(per_image.mean() - 20) < 3 and sel.sum() < n_pts / 2


def test_simulate_generic_writes_unconstrained(tmp_path):
    block = simulate_generic(tmp_path / "s", size="S", seed=6)
    rec = pycolmap.Reconstruction(tmp_path / "s" / "model")
    assert rec.num_images() == 100 and rec.num_frames() == 100 and rec.num_cameras() == 5
    assert block.metadata["with_rigs"] is False
    # the rig config groups the written images back into the true rig
    rigs = pycolmap.read_rig_config(tmp_path / "s" / "rig_config.json")
    prefixes = [cam.image_prefix for cam in rigs[0].cameras]
    assert prefixes == list(block.layout_truth.sensor_name)
    assert all(sum(im.name.startswith(p) for p in prefixes) == 1 for im in rec.images.values())
