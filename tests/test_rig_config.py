"""COLMAP rig config JSON reading and writing (io/rig_config.py), checked against pycolmap."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest

from colmap_rig.errors import InputError
from colmap_rig.geometry import so3
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.io.rig_config import RigConfigCamera, read_rig_config, write_rig_config
from colmap_rig.scene.types import CameraTable, RigLayout


def random_rigs(seed: int):
    """Two rigs (3 + 2 sensors, reference not at index 0 in rig 0), cameras and sensor_from_rig."""
    rng = np.random.default_rng(seed)
    S = 5
    layout = RigLayout(rig_id=np.array([1, 2]), rig_ref_sensor=np.array([1, 3]), sensor_rig=np.array([0, 0, 0, 1, 1]),
                       sensor_camera=np.array([4, 0, 1, 2, 3]), sensor_name=("cam_b/", "cam_a/", "cam_c/", "r2/x", "r2/y"),
                       frame_id=np.array([1]), frame_rig=np.array([0]), frame_name=("f",),
                       image_sensor=np.array([1]), image_frame=np.array([0]))
    cameras = CameraTable(camera_id=np.array([1, 2, 3, 4, 5]),
                          model=("SIMPLE_RADIAL", "PINHOLE", "OPENCV", "SIMPLE_PINHOLE", "RADIAL"),
                          width=np.full(5, 640), height=np.full(5, 480),
                          params=(rng.normal(size=4), rng.normal(size=4), rng.normal(size=8), rng.normal(size=3),
                                  rng.normal(size=5)))
    rel = Rigid(so3.exp(rng.normal(size=(S, 3))), rng.normal(size=(S, 3)))
    ident = Rigid.identity(S)
    is_ref = layout.sensor_is_ref
    rel = Rigid(np.where(is_ref[:, None, None], ident.rotation, rel.rotation),
                np.where(is_ref[:, None], 0.0, rel.translation))
    return layout, cameras, rel


def test_written_config_reads_back_in_pycolmap(tmp_path):
    layout, cameras, rel = random_rigs(0)
    path = tmp_path / "out" / "rig_config.json"
    write_rig_config(path, layout, cameras, rel)
    theirs = pycolmap.read_rig_config(path)
    assert len(theirs) == 2
    expected_order = [[1, 0, 2], [3, 4]]                                    # reference first
    for rig, order in zip(theirs, expected_order):
        assert [c.image_prefix for c in rig.cameras] == [layout.sensor_name[s] for s in order]
        assert [c.ref_sensor for c in rig.cameras] == [True] + [False] * (len(order) - 1)
        for cam, s in zip(rig.cameras, order):
            c = layout.sensor_camera[s]
            assert cam.camera.model.name == cameras.model[c]
            np.testing.assert_allclose(cam.camera.params, cameras.params[c], rtol=0, atol=1e-15)
            if cam.ref_sensor:
                assert cam.cam_from_rig is None
                continue
            np.testing.assert_allclose(cam.cam_from_rig.rotation.matrix(), rel.rotation[s], atol=1e-12)
            np.testing.assert_allclose(cam.cam_from_rig.translation, rel.translation[s], atol=1e-15)
            # pycolmap quaternions are [x, y, z, w]; ours in the file are [w, x, y, z]
            np.testing.assert_allclose(np.abs(np.roll(cam.cam_from_rig.rotation.quat, 1) @ rel.quat_wxyz()[s]), 1.0,
                                       atol=1e-12)
    # and our own reader gives the same
    ours = read_rig_config(path)
    for rig, order in zip(ours, expected_order):
        for cam, s in zip(rig.cameras, order):
            if not cam.ref_sensor:
                np.testing.assert_allclose(so3.matrix_from_quat(np.array([cam.cam_from_rig_rotation]))[0],
                                           rel.rotation[s], atol=1e-12)
                np.testing.assert_allclose(cam.cam_from_rig_translation, rel.translation[s])
            np.testing.assert_allclose(cam.camera_params, cameras.params[layout.sensor_camera[s]])
    assert not list(path.parent.glob(".*.tmp"))


def test_write_without_poses(tmp_path):
    layout, cameras, rel = random_rigs(1)
    path = tmp_path / "rig.json"
    write_rig_config(path, layout, cameras, rel, with_poses=False)
    data = json.loads(path.read_text())
    assert all("cam_from_rig_rotation" not in c for rig in data for c in rig["cameras"])
    assert all(c.cam_from_rig is None for rig in pycolmap.read_rig_config(path) for c in rig.cameras)
    with pytest.raises(ValueError, match="len"):
        write_rig_config(path, layout, cameras, rel[:3])


def test_read_accepts_reference_anywhere_and_normalises():
    data = [{"cameras": [{"image_prefix": "b/", "cam_from_rig_rotation": [2, 0, 0, 0], "cam_from_rig_translation": [1, 2, 3],
                          "camera_model_name": "PINHOLE", "camera_params": [1, 2, 3, 4]},
                         {"image_prefix": "a/", "ref_sensor": True}]}]
    (rig,) = read_rig_config(data)
    assert rig.ref_index == 1
    assert rig.cameras[0] == RigConfigCamera(image_prefix="b/", cam_from_rig_rotation=(1.0, 0.0, 0.0, 0.0),
                                             cam_from_rig_translation=(1.0, 2.0, 3.0), camera_model_name="PINHOLE",
                                             camera_params=(1.0, 2.0, 3.0, 4.0))
    assert rig.cameras[1] == RigConfigCamera(image_prefix="a/", ref_sensor=True)


def _cam(**kw):
    return {"image_prefix": "x/", **kw}


@pytest.mark.parametrize("data, message", [
    ({"cameras": []}, "non-empty list of rigs"),
    ([], "non-empty list of rigs"),
    ([{"cameras": [_cam(ref_sensor=True)], "name": 1}], "rig 0: unknown key 'name'"),
    ([{"cameras": []}], "rig 0: cameras must be a non-empty list"),
    ([{"cameras": [_cam(ref_sensor=True)]}, {"cameras": [{"image_prefix": "y/"}]}], "rig 1: needs exactly one"),
    ([{"cameras": [_cam(ref_sensor=True), {"image_prefix": "y/", "ref_sensor": True}]}], "found 2"),
    ([{"cameras": [_cam(ref_sensor=True), {"image_prefix": "y/", "cam_from_rig_rotation": [1, 0, 0, 0]}]}],
     "rig 0 camera 1: cam_from_rig_rotation given without cam_from_rig_translation"),
    ([{"cameras": [_cam(ref_sensor=True), {"image_prefix": "y/", "cam_from_rig_translation": [1, 0, 0]}]}],
     "rig 0 camera 1: cam_from_rig_translation given without cam_from_rig_rotation"),
    ([{"cameras": [_cam(ref_sensor=True, colour="red")]}], "rig 0 camera 0: unknown key 'colour'"),
    ([{"cameras": [_cam(ref_sensor="yes")]}], "ref_sensor must be true or false"),
    ([{"cameras": [{"image_prefix": 3, "ref_sensor": True}]}], "image_prefix must be a non-empty string"),
    ([{"cameras": [_cam(ref_sensor=True, cam_from_rig_rotation=[1, 0, 0], cam_from_rig_translation=[0, 0, 0])]}],
     "list of 4 numbers"),
    ([{"cameras": [_cam(ref_sensor=True), {"image_prefix": "y/", "cam_from_rig_rotation": [0, 0, 0, 0],
                                           "cam_from_rig_translation": [0, 0, 0]}]}], "zero quaternion"),
    ([{"cameras": [_cam(ref_sensor=True), {"image_prefix": "y/", "cam_from_rig_rotation": [1, 0, 0, 0],
                                           "cam_from_rig_translation": [0, "a", 0]}]}], "finite numbers"),
    ([{"cameras": [_cam(ref_sensor=True, cam_from_rig_rotation=[0, 1, 0, 0], cam_from_rig_translation=[0, 0, 0])]}],
     "reference sensor's cam_from_rig must be the identity"),
    ([{"cameras": [_cam(ref_sensor=True, camera_model_name="PINHOLE")]}], "given together"),
    ([{"cameras": [_cam(ref_sensor=True, camera_model_name="PINHOLE", camera_params=[1, 2, 3])]}],
     "camera_params for PINHOLE must be a list of 4 numbers"),
    ([{"cameras": [_cam(ref_sensor=True, camera_model_name="NOPE", camera_params=[1])]}], "unknown camera_model_name 'NOPE'"),
    ([{"cameras": [_cam(ref_sensor=True)]}, {"cameras": [_cam(ref_sensor=True)]}],
     "rig 1 camera 0: image_prefix 'x/' already used by rig 0 camera 0"),
    ([{"cameras": ["x/"]}], "rig 0 camera 0: must be an object"),
])
def test_read_errors_name_file_rig_and_camera(tmp_path, data, message):
    path = tmp_path / "rig.json"
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match=message) as exc:
        read_rig_config(path)
    assert exc.value.path == path and str(exc.value).startswith(str(path)) and "\n" not in str(exc.value)


def test_read_syntax_error_and_missing_file(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text('[{"cameras": [\n {"image_prefix": "a/",}]}]')
    with pytest.raises(InputError, match="invalid JSON at line 2 column"):
        read_rig_config(path)
    with pytest.raises(InputError, match="cannot read rig config"):
        read_rig_config(tmp_path / "absent.json")
