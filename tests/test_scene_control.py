"""Marked points, control point look-up and the similarity alignment to control, on synthetic scenes."""

from pathlib import Path

import numpy as np
import pytest

from colmap_rig.camera.models import get_model
from colmap_rig.errors import InputError
from colmap_rig.geometry import so3
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.scene.control import (ControlPoints, Marks, add_marked_points, align_scene_to_control,
                                      control_point_indices)
from colmap_rig.simulate.generic import generic_block


@pytest.fixture(scope="module")
def scene():
    return generic_block(num_frames_per_rig=4, num_cameras_per_rig=3, num_points3D=60, seed=1).truth


def _unproject(scene):
    def unproject(c, uv):
        return get_model(scene.cameras.model[c]).unproject(uv, scene.cameras.params[c])
    return unproject


def _project(scene, points):
    """uv (I, P, 2) of every point in every image and a visibility mask (I, P)."""
    cams = scene.cam_from_world()
    uv, vis = [], []
    for i in range(scene.num_images):
        x = cams[np.full(len(points), i)].apply(points)
        c = scene.image_camera[i]
        uv.append(get_model(scene.cameras.model[c]).project(x, scene.cameras.params[c])[0])
        vis.append((x[:, 2] > 0.1) & np.all((uv[-1] > 0) & (uv[-1] < [scene.cameras.width[c],
                                                                        scene.cameras.height[c]]), axis=1))
    return np.stack(uv), np.stack(vis)


def _marks(scene, names, points, source=Path("marks.csv")):
    uv, vis = _project(scene, points)
    img, pt = np.nonzero(vis)
    return Marks(image_name=tuple(scene.image_name[i] for i in img), point_name=tuple(names[p] for p in pt),
                 uv=uv[img, pt], sigma_px=np.full(len(img), np.nan), source=source)


def test_add_marked_points_recovers_true_points(scene):
    rng = np.random.default_rng(0)
    truth = rng.uniform(-0.8, 0.8, (3, 3))
    marks = _marks(scene, ["A", "B", "C"], truth)
    # an extra point's marks are ignored when it is not asked for
    marks_all = Marks(image_name=marks.image_name + (scene.image_name[0],), point_name=marks.point_name + ("Z",),
                      uv=np.vstack([marks.uv, [[10.0, 10.0]]]), sigma_px=np.append(marks.sigma_px, 1.0),
                      source=marks.source)
    new, index = add_marked_points(scene, marks_all, ["C", "A", "B"], unproject=_unproject(scene))
    P = len(scene.point_id)
    np.testing.assert_array_equal(index, P + np.arange(3))
    np.testing.assert_allclose(new.points_in_world[index], truth[[2, 0, 1]], atol=1e-9)
    np.testing.assert_array_equal(new.points_in_world[:P], scene.points_in_world)
    assert new.point_id[P:].min() > scene.point_id.max() and len(set(new.point_id)) == P + 3
    # observations: appended, and their keypoints hold their uv
    M = len(scene.obs_image)
    assert len(new.obs_image) == M + len(marks)
    kp = np.stack([new.keypoints[i][k] for i, k in zip(new.obs_image, new.obs_keypoint)])
    np.testing.assert_array_equal(kp, new.obs_xy)
    np.testing.assert_array_equal(new.obs_xy[M:], marks.uv)
    np.testing.assert_array_equal(new.obs_point[M:], P + np.array([{"C": 0, "A": 1, "B": 2}[n]
                                                                   for n in marks.point_name]))
    for i in range(scene.num_images):
        np.testing.assert_array_equal(new.keypoints[i][:len(scene.keypoints[i])], scene.keypoints[i])
    np.testing.assert_array_equal(new.obs_keypoint[:M], scene.obs_keypoint)


def test_add_marked_points_errors(scene):
    truth = np.array([[0.1, 0.2, 0.3], [0.0, -0.3, 0.2]])
    marks = _marks(scene, ["A", "B"], truth)
    unproject = _unproject(scene)
    bad = Marks(image_name=("nope.jpg",) + marks.image_name[1:], point_name=marks.point_name, uv=marks.uv,
                sigma_px=marks.sigma_px, source=marks.source)
    with pytest.raises(InputError, match=r"^marks.csv: .*image 'nope.jpg' is not in the model"):
        add_marked_points(scene, bad, ["A", "B"], unproject=unproject)
    n_a = marks.point_name.count("A")
    with pytest.raises(InputError, match=rf"point 'A' has {n_a} mark\(s\) on posed images, needs at least {n_a + 1}"):
        add_marked_points(scene, marks, ["A", "B"], n_a + 1, unproject=unproject)
    with pytest.raises(InputError, match="point 'Q' has 0 mark"):
        add_marked_points(scene, marks, ["A", "Q"], unproject=unproject)
    twice = Marks(image_name=marks.image_name + marks.image_name[:1],
                  point_name=marks.point_name + marks.point_name[:1],
                  uv=np.vstack([marks.uv, marks.uv[:1]]), sigma_px=np.append(marks.sigma_px, np.nan),
                  source=marks.source)
    with pytest.raises(InputError, match="marked twice"):
        add_marked_points(scene, twice, ["A"], unproject=unproject)
    with pytest.raises(InputError, match=r"point 'A': its rays do not intersect .*2 point\(s\) affected"):
        add_marked_points(scene, marks, ["A", "B"], unproject=lambda c, uv: -unproject(c, uv))   # behind
    one = Marks(image_name=(scene.image_name[0],) * 2, point_name=("A", "B"), uv=marks.uv[:2],
                sigma_px=np.full(2, np.nan), source=marks.source)
    with pytest.raises(InputError, match="has 1 mark"):
        add_marked_points(scene, one, ["A", "B"], unproject=unproject)


def test_marks_on_unposed_images_are_dropped(scene):
    truth = np.array([[0.1, 0.2, 0.3]])
    marks = _marks(scene, ["A"], truth)
    unposed_frame = scene.layout.image_frame[scene.image_name.index(marks.image_name[0])]
    posed = scene.frame_posed.copy()
    posed[unposed_frame] = False
    sub = scene.with_changes(frame_posed=posed)
    new, index = add_marked_points(sub, marks, ["A"], unproject=_unproject(scene))
    kept = ~np.isin(np.array([scene.image_name.index(n) for n in marks.image_name]),
                    np.flatnonzero(scene.layout.image_frame == unposed_frame))
    assert len(new.obs_image) == len(scene.obs_image) + kept.sum() < len(scene.obs_image) + len(marks)
    np.testing.assert_allclose(new.points_in_world[index[0]], truth[0], atol=1e-9)


def _control(labels, ids, names, xyz, sigma, source=Path("gcp.csv")):
    return ControlPoints(label=tuple(labels), point3D_id=np.asarray(ids, dtype=np.int64), name=tuple(names),
                         xyz=np.asarray(xyz, dtype=np.float64), sigma=np.asarray(sigma, dtype=np.float64),
                         source=source)


def test_control_point_indices(scene):
    ids = scene.point_id[[5, 0, 17]]
    control = _control(["p", "G1", "q", "r"], [ids[0], -1, ids[1], ids[2]], [None, "G1", None, None],
                       np.zeros((4, 3)), np.ones((4, 3)))
    np.testing.assert_array_equal(control_point_indices(scene, control, {"G1": 99}), [5, 99, 0, 17])
    with pytest.raises(InputError, match=r"^gcp.csv: control point G1: no marks for point 'G1'"):
        control_point_indices(scene, control, {})
    missing = _control(["123456"], [123456], [None], np.zeros((1, 3)), np.ones((1, 3)))
    with pytest.raises(InputError, match="control point 123456: no 3-D point with point3D_id 123456"):
        control_point_indices(scene, missing, {})


def _transformed(scene, scale, R, t):
    """The scene moved by x -> scale R x + t (rig in the new units), origin kept at zero."""
    Rf, tf = scene.rig_from_world.rotation, scene.rig_from_world.translation
    rig = Rigid(Rf @ R.T, scale * tf - np.einsum("nij,j->ni", Rf @ R.T, t))
    sensor = Rigid(scene.sensor_from_rig.rotation, scale * scene.sensor_from_rig.translation)
    return scene.with_changes(points_in_world=scale * scene.points_in_world @ R.T + t, rig_from_world=rig,
                              sensor_from_rig=sensor)


def test_transform_helper_moves_cameras_rigidly(scene):
    """The test's own similarity keeps every image's projections (the check the alignment relies on)."""
    moved = _transformed(scene, 3.0, so3.exp(np.array([[0.3, -0.2, 0.5]]))[0], np.array([1.0, 2.0, 3.0]))
    a = scene.cam_from_world()[scene.obs_image].apply(scene.points_in_world[scene.obs_point])
    b = moved.cam_from_world()[moved.obs_image].apply(moved.points_in_world[moved.obs_point])
    np.testing.assert_allclose(b / b[:, 2:], a / a[:, 2:], atol=1e-12)


def test_align_brings_back_a_similarity_with_utm_coordinates(scene):
    """Truth in UTM-like coordinates (10⁶ m), 50 m across; the model in arbitrary units about zero."""
    utm = np.array([512_345.678, 5_123_456.789, 321.0])
    truth_local = 25.0 * scene.points_in_world                                  # metres about utm
    truth_centres = 25.0 * scene.cam_from_world().target_origin_in_source()
    truth_R = scene.cam_from_world().rotation
    R = so3.exp(np.array([[0.4, -1.1, 2.0]]))[0]
    model = _transformed(scene, 0.37, R, np.array([3.0, -2.0, 7.0]))
    pick = np.array([3, 8, 21, 30, 44, 50])
    sigma = np.zeros((6, 3))
    sigma[4, :2] = np.nan                                                       # height-only: not used in the fit
    sigma[5, 2] = np.nan                                                        # planimetric: not used
    xyz = utm + truth_local[pick]
    xyz[4, :2] = np.nan
    control = _control([f"g{k}" for k in range(6)], model.point_id[pick], [None] * 6, xyz, sigma)
    out, info = align_scene_to_control(model, pick, control)
    assert info["num_points"] == 4 and info["labels"] == ("g0", "g1", "g2", "g3")
    assert info["scale"] == pytest.approx(25.0 / 0.37, rel=1e-10)   # UTM rounding 1e-9 m over 50 m
    assert info["rms"] < 1e-9
    np.testing.assert_allclose(out.origin, xyz[:4].mean(axis=0), rtol=0, atol=1e-9)
    shift = out.origin - utm                                                    # small, computed from large numbers
    np.testing.assert_allclose(out.points_in_world + shift, truth_local, rtol=0, atol=50 * 1e-9)
    np.testing.assert_allclose(out.cam_from_world().target_origin_in_source() + shift, truth_centres,
                               rtol=0, atol=50 * 1e-9)
    np.testing.assert_allclose(out.cam_from_world().rotation, truth_R, atol=1e-12)
    np.testing.assert_allclose(out.sensor_from_rig.translation, 25.0 * scene.sensor_from_rig.translation, atol=1e-9)
    # the reported similarity maps absolute model coordinates onto absolute control coordinates
    world = model.points_in_world[pick[:4]] + model.origin
    mapped = info["scale"] * world @ info["rotation"].T + info["translation"]
    np.testing.assert_allclose(mapped, xyz[:4], rtol=0, atol=1e-7)
    assert info["residuals"].shape == (4, 3)


def test_align_from_a_georeferenced_model_keeps_the_similarity_absolute(scene):
    """A model that already has a large origin: the reported translation is between absolute frames."""
    model = scene.with_changes(origin=np.array([1e5, 2e5, 0.0]))
    pick = np.arange(5)
    xyz = (model.points_in_world[pick] + model.origin) * 2.0 + np.array([10.0, 0.0, 0.0])
    out, info = align_scene_to_control(model, pick, _control(list("abcde"), model.point_id[pick], [None] * 5,
                                                             xyz, np.ones((5, 3))))
    assert info["scale"] == pytest.approx(2.0)
    np.testing.assert_allclose(info["rotation"], np.eye(3), atol=1e-9)   # xyz rounded at 2e5
    np.testing.assert_allclose(info["translation"], [10.0, 0.0, 0.0], atol=1e-5)   # rotation error × 2e5
    np.testing.assert_allclose(out.points_in_world + out.origin, (model.points_in_world + model.origin) * 2.0
                               + [10.0, 0.0, 0.0], rtol=0, atol=1e-9)


def test_align_errors(scene):
    pick = np.arange(4)
    xyz = scene.points_in_world[pick]
    sigma = np.ones((4, 3))
    sigma[1:3, 2] = np.nan
    with pytest.raises(InputError, match=r"^gcp.csv: 2 control point\(s\) with x, y and z all given "
                                         r"\(4 in all.*at least 3"):
        align_scene_to_control(scene, pick, _control(list("abcd"), scene.point_id[pick], [None] * 4, xyz, sigma))
    line = np.outer(np.arange(4.0), [1.0, 2.0, 3.0]) + 1e6
    with pytest.raises(InputError, match="are collinear"):
        align_scene_to_control(scene, pick, _control(list("abcd"), scene.point_id[pick], [None] * 4, line,
                                                     np.zeros((4, 3))))
    with pytest.raises(ValueError, match="point_index.shape"):
        align_scene_to_control(scene, pick[:3], _control(list("abcd"), scene.point_id[pick], [None] * 4, xyz,
                                                         np.zeros((4, 3))))
