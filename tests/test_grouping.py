"""Grouping images into rigs and exposures (scene/grouping.py) and the frame map CSV (io/frame_map.py)."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest

from colmap_rig.config import GroupingOptions
from colmap_rig.errors import InputError
from colmap_rig.geometry import so3
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.io.frame_map import read_frame_map
from colmap_rig.io.grouping_sources import read_grouping_sources
from colmap_rig.scene.grouping import group_images as _group_images
from colmap_rig.scene.types import CameraTable, RigLayout, Scene


def group_images(scene, options):
    """Read the files the options name, as the pipeline does, then group."""
    return _group_images(scene, options, **read_grouping_sources(options))

SR = "SIMPLE_RADIAL"


def make_scene(names, cam_ids, cameras=None, layout=None, sensor_from_rig=None) -> Scene:
    """A Scene of named images without points; a trivial rig per camera, a frame per image
    (as COLMAP writes models made without rigs) unless ``layout`` is given.
    ``cameras``: {id: (model, width, height, params)}, default SIMPLE_RADIAL 640x480 per id."""
    cam_ids = np.asarray(cam_ids, np.int64)
    if cameras is None:
        cameras = {int(c): (SR, 640, 480, [500.0 + c, 320.0, 240.0, 0.01 * c]) for c in np.unique(cam_ids)}
    ids = np.array(sorted(cameras), np.int64)
    table = CameraTable(camera_id=ids, model=tuple(cameras[c][0] for c in ids),
                        width=np.array([cameras[c][1] for c in ids], np.int64),
                        height=np.array([cameras[c][2] for c in ids], np.int64),
                        params=tuple(np.array(cameras[c][3], float) for c in ids))
    image_camera = np.searchsorted(ids, cam_ids)
    I, C = len(names), len(ids)
    if layout is None:
        layout = RigLayout(rig_id=np.arange(1, C + 1), rig_ref_sensor=np.arange(C), sensor_rig=np.arange(C),
                           sensor_camera=np.arange(C), sensor_name=tuple(f"camera {c}" for c in ids),
                           frame_id=np.arange(1, I + 1), frame_rig=image_camera.copy(), frame_name=tuple(names),
                           image_sensor=image_camera.copy(), image_frame=np.arange(I))
    S, F = layout.num_sensors, layout.num_frames
    return Scene(cameras=table, image_id=np.arange(1, I + 1), image_name=tuple(names), image_camera=image_camera,
                 keypoints=tuple(np.zeros((0, 2)) for _ in range(I)), layout=layout,
                 sensor_from_rig=sensor_from_rig if sensor_from_rig is not None else Rigid.identity(S),
                 rig_from_world=Rigid.identity(F), frame_posed=np.ones(F, bool),
                 point_id=np.zeros(0, np.int64), points_in_world=np.zeros((0, 3)),
                 point_color=np.zeros((0, 3), np.uint8), obs_image=np.zeros(0, np.int64),
                 obs_point=np.zeros(0, np.int64), obs_keypoint=np.zeros(0, np.int64), obs_xy=np.zeros((0, 2)))


def check_consistent(scene: Scene, g) -> None:
    """Invariants every grouping must satisfy."""
    lay, cams = g.layout, g.cameras
    I = scene.num_images
    assert g.image_camera.shape == (I,) and lay.image_sensor.shape == (I,) and lay.image_frame.shape == (I,)
    np.testing.assert_array_equal(lay.rig_id, np.arange(1, len(lay.rig_id) + 1))
    np.testing.assert_array_equal(lay.frame_id, np.arange(1, lay.num_frames + 1))
    np.testing.assert_array_equal(g.image_camera, lay.sensor_camera[lay.image_sensor])
    assert len(np.unique(lay.sensor_camera)) == lay.num_sensors          # one camera per sensor
    assert len(np.unique(cams.camera_id)) == len(cams)
    np.testing.assert_array_equal(lay.frame_rig[lay.image_frame], lay.sensor_rig[lay.image_sensor])
    pairs = np.stack([lay.image_frame, lay.image_sensor], axis=1)
    assert len(np.unique(pairs, axis=0)) == I                           # one image per sensor per frame
    np.testing.assert_array_equal(lay.sensor_rig[lay.rig_ref_sensor], np.arange(len(lay.rig_id)))
    assert np.all(np.bincount(lay.image_frame, minlength=lay.num_frames) > 0)
    assert np.all(np.bincount(lay.image_sensor, minlength=lay.num_sensors) > 0)
    assert len(g.given.sensor_from_rig) == lay.num_sensors and g.given.given.shape == (lay.num_sensors,)
    assert not np.any(g.given.given[lay.rig_ref_sensor])
    np.testing.assert_allclose(g.given.sensor_from_rig.rotation[lay.rig_ref_sensor], np.eye(3)[None].repeat(len(lay.rig_id), 0))
    assert json.loads(json.dumps(g.report)) == g.report


def frames_as_sets(scene, layout):
    return {frozenset(scene.image_name[i] for i in np.flatnonzero(layout.image_frame == f))
            for f in range(layout.num_frames)}


def write_json(tmp_path, data, name="rig.json"):
    p = tmp_path / name
    p.write_text(json.dumps(data))
    return p


def sensor_of(g, scene, name):
    return g.layout.sensor_name[g.layout.image_sensor[scene.image_name.index(name)]]


# ---------------------------------------------------------------- rig config


def five_head_config():
    rng = np.random.default_rng(3)
    cams = [{"image_prefix": "nadir/", "ref_sensor": True}]
    poses = {}
    for name in ("fwd/", "back/", "left/", "right/"):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        t = rng.normal(size=3)
        poses[name] = (q, t)
        cams.append({"image_prefix": name, "cam_from_rig_rotation": q.tolist(), "cam_from_rig_translation": t.tolist()})
    # reference listed last: allowed here, unlike COLMAP
    return [{"cameras": cams[1:] + cams[:1]}], poses


def test_rig_config_shared_exif_camera_is_split(tmp_path):
    config, poses = five_head_config()
    heads = ["nadir/", "fwd/", "back/", "left/", "right/"]
    names = [h + f"{k:04d}.jpg" for k in range(4) for h in heads if not (k == 2 and h == "left/")]
    names.append("extra.jpg")
    cam_ids = [7] * (len(names) - 1) + [9]                                  # all heads share camera 7 (EXIF)
    scene = make_scene(names, cam_ids)
    g = group_images(scene, GroupingOptions(rig_config=write_json(tmp_path, config)))
    check_consistent(scene, g)
    lay = g.layout
    assert len(lay.rig_id) == 2 and lay.num_sensors == 6                   # the rig + trivial rig of camera 9
    assert lay.sensor_name[lay.rig_ref_sensor[0]] == "nadir/"
    assert lay.sensor_name[:5] == ("nadir/", "fwd/", "back/", "left/", "right/")
    # camera 7 split into 5 new ids above the max (9); camera 7 is no longer used and dropped
    assert g.report["camera_splits"] == {"7": [10, 11, 12, 13, 14]}
    assert sorted(g.cameras.camera_id.tolist()) == [9, 10, 11, 12, 13, 14]
    old = scene.cameras.params[scene.cameras.index_of(7)]
    for k in range(5):
        np.testing.assert_array_equal(g.cameras.params[lay.sensor_camera[k]], old)
    # exposures: one per key, plus the trivial frame of extra.jpg
    assert frames_as_sets(scene, lay) == {frozenset(h + f"{k:04d}.jpg" for h in heads if not (k == 2 and h == "left/"))
                                          for k in range(4)} | {frozenset({"extra.jpg"})}
    assert g.report["exposures_missing_sensors"] == [{"frame": "0002.jpg", "frame_id": 3, "rig_id": 1, "missing": ["left/"]}]
    assert g.report["unmatched_images"] == ["extra.jpg"]
    assert g.report["num_exposures"] == 5
    # given poses
    for k, name in enumerate(lay.sensor_name[:5]):
        if name == "nadir/":
            assert not g.given.given[k]
            continue
        q, t = poses[name]
        assert g.given.given[k]
        np.testing.assert_allclose(g.given.sensor_from_rig.rotation[k], so3.matrix_from_quat(q[None])[0], atol=1e-12)
        np.testing.assert_allclose(g.given.sensor_from_rig.translation[k], t)
    assert not g.given.given[5]
    ref_row = next(r for r in g.report["sensors"] if r["name"] == "nadir/")
    assert ref_row == {"name": "nadir/", "rig_id": 1, "camera_id": 10, "num_images": 4, "is_reference": True}


def test_rig_config_frames_match_colmap(tmp_path):
    """Same images, one camera per head (COLMAP's own use): frames and rigs as pycolmap.apply_rig_config."""
    rng = np.random.default_rng(11)
    config = [{"cameras": [{"image_prefix": "a/", "ref_sensor": True}, {"image_prefix": "b/"}, {"image_prefix": "c/"}]},
              {"cameras": [{"image_prefix": "rig2/x_", "ref_sensor": True}, {"image_prefix": "rig2/y_"}]}]
    prefixes = {"a/": 1, "b/": 2, "c/": 3, "rig2/x_": 4, "rig2/y_": 5}
    names, cam_ids = [], []
    for prefix, cid in prefixes.items():
        for k in np.flatnonzero(rng.random(12) < 0.7):
            names.append(f"{prefix}{k:03d}.png")
            cam_ids.append(cid)
    names += ["loose1.png", "loose2.png"]
    cam_ids += [6, 6]
    order = rng.permutation(len(names))
    names, cam_ids = [names[i] for i in order], [cam_ids[i] for i in order]
    path = write_json(tmp_path, config)
    scene = make_scene(names, cam_ids)
    g = group_images(scene, GroupingOptions(rig_config=path))
    check_consistent(scene, g)
    assert g.report["camera_splits"] == {}

    db = pycolmap.Database.open(str(tmp_path / "t.db"))
    for cid in range(1, 7):
        db.write_camera(pycolmap.Camera.create_from_model_name(cid, SR, 500.0, 640, 480), use_camera_id=True)
    for name, cid in zip(names, cam_ids):
        db.write_image(pycolmap.Image(name=name, camera_id=cid))
    pycolmap.apply_rig_config(pycolmap.read_rig_config(path), db)
    by_id = {im.image_id: im.name for im in db.read_all_images()}
    colmap_frames = {frozenset(by_id[d.id] for d in f.data_ids) for f in db.read_all_frames()}
    assert frames_as_sets(scene, g.layout) == colmap_frames
    colmap_rigs = {frozenset([r.ref_sensor_id.id] + [s.id for s in r.non_ref_sensors]) for r in db.read_all_rigs()}
    ours = {frozenset(int(g.cameras.camera_id[g.layout.sensor_camera[k]]) for k in np.flatnonzero(g.layout.sensor_rig == r))
            for r in range(len(g.layout.rig_id))}
    assert ours == colmap_rigs
    db.close()


def test_rig_config_replaces_intrinsics(tmp_path):
    config = [{"cameras": [{"image_prefix": "L/", "ref_sensor": True},
                           {"image_prefix": "R/", "cam_from_rig_rotation": [1, 0, 0, 0], "cam_from_rig_translation": [0.5, 0, 0],
                            "camera_model_name": "PINHOLE", "camera_params": [800, 801, 330, 250]}]}]
    names = ["L/1", "R/1", "L/2", "R/2"]
    scene = make_scene(names, [1, 2, 1, 2])
    g = group_images(scene, GroupingOptions(rig_config=write_json(tmp_path, config)))
    check_consistent(scene, g)
    c = g.image_camera[1]
    assert g.cameras.model[c] == "PINHOLE" and g.cameras.camera_id[c] == 2
    np.testing.assert_array_equal(g.cameras.params[c], [800, 801, 330, 250])
    assert (g.cameras.width[c], g.cameras.height[c]) == (640, 480)
    rep = g.report["replaced_intrinsics"]
    assert rep == [{"sensor": "R/", "camera_id": 2, "old_model": SR, "old_params": [502.0, 320.0, 240.0, 0.02],
                    "model": "PINHOLE", "params": [800.0, 801.0, 330.0, 250.0]}]
    # the untouched camera is unchanged
    np.testing.assert_array_equal(g.cameras.params[g.image_camera[0]], scene.cameras.params[0])


def test_rig_config_per_image_cameras_need_merge(tmp_path):
    config = [{"cameras": [{"image_prefix": "A_", "ref_sensor": True}, {"image_prefix": "B_"}]}]
    rng = np.random.default_rng(5)
    names = [f"{p}{k}" for k in range(5) for p in ("A_", "B_")]
    cams = {i + 1: (SR, 640, 480, [500 + rng.normal(), 320 + rng.normal(), 240.0, 0.01 * rng.normal()]) for i in range(10)}
    scene = make_scene(names, np.arange(1, 11), cams)
    path = write_json(tmp_path, config)
    with pytest.raises(InputError, match="--merge-cameras"):
        group_images(scene, GroupingOptions(rig_config=path))
    g = group_images(scene, GroupingOptions(rig_config=path, merge_cameras=True))
    check_consistent(scene, g)
    assert sorted(g.cameras.camera_id.tolist()) == [11, 12]                 # 10 per-image cameras merged into 2
    merges = {m["sensor"]: m for m in g.report["camera_merges"]}
    for sensor, first in (("A_", 1), ("B_", 2)):
        p = np.array([cams[c][3] for c in range(first, 11, 2)])
        med = np.array([sorted(col)[2] for col in p.T])                     # median of 5
        m = merges[sensor]
        assert m["old_camera_ids"] == list(range(first, 11, 2)) and m["num_images"] == 5
        np.testing.assert_allclose(m["median"], med)
        np.testing.assert_allclose(m["mad"], [sorted(np.abs(col - mc))[2] for col, mc in zip(p.T, med)])
        np.testing.assert_allclose(m["max_deviation"], np.abs(p - med).max(axis=0))
        c = g.image_camera[scene.image_name.index(f"{sensor}0")]
        np.testing.assert_allclose(g.cameras.params[c], med)
        assert g.cameras.camera_id[c] == m["camera_id"]


def test_merge_rejects_different_model_or_size(tmp_path):
    config = [{"cameras": [{"image_prefix": "A_", "ref_sensor": True}]}]
    path = write_json(tmp_path, config)
    for other in ((SR, 640, 481, [500, 320, 240, 0]), ("PINHOLE", 640, 480, [500, 500, 320, 240])):
        cams = {1: (SR, 640, 480, [500, 320, 240, 0]), 2: other}
        scene = make_scene(["A_1", "A_2"], [1, 2], cams)
        with pytest.raises(InputError, match="different model or size"):
            group_images(scene, GroupingOptions(rig_config=path, merge_cameras=True))


def test_unmatched_image_joins_its_cameras_sensor(tmp_path):
    """An unmatched image whose camera is one rig sensor's joins that rig as a partial exposure;
    one whose camera is shared by two sensors (split) keeps a trivial rig on the old camera."""
    config = [{"cameras": [{"image_prefix": "A_", "ref_sensor": True}, {"image_prefix": "B_"}, {"image_prefix": "C_"}]}]
    names = ["A_1", "B_1", "C_1", "A_2", "B_2", "C_2", "loneA", "loneBC", "other"]
    cam_ids = [1, 2, 2, 1, 2, 2, 1, 2, 3]                                      # B and C share camera 2
    scene = make_scene(names, cam_ids)
    g = group_images(scene, GroupingOptions(rig_config=write_json(tmp_path, config)))
    check_consistent(scene, g)
    lay = g.layout
    assert sensor_of(g, scene, "loneA") == "A_"
    assert g.report["joined_images"] == [{"image": "loneA", "sensor": "A_"}]
    assert g.report["unmatched_images"] == ["loneA", "loneBC", "other"]
    assert g.report["camera_splits"] == {"2": [4, 5]}
    # camera 2 still used by loneBC: kept, as the sensor of a trivial rig
    assert sensor_of(g, scene, "loneBC") == "camera 2" and sensor_of(g, scene, "other") == "camera 3"
    assert sorted(g.cameras.camera_id.tolist()) == [1, 2, 3, 4, 5]
    assert len(lay.rig_id) == 3 and lay.num_frames == 5
    missing = {m["frame"]: m["missing"] for m in g.report["exposures_missing_sensors"]}
    assert missing == {"loneA": ["B_", "C_"]}
    assert [r["sensors"] for r in g.report["rigs"]] == [["A_", "B_", "C_"], ["camera 2"], ["camera 3"]]


def test_rig_config_errors(tmp_path):
    scene = make_scene(["A_1", "AB_1", "B_1"], [1, 2, 3])
    two = [{"cameras": [{"image_prefix": "A", "ref_sensor": True}, {"image_prefix": "AB"}]}]
    with pytest.raises(InputError, match=r"'AB_1' matches two prefixes, 'A' and 'AB'"):
        group_images(scene, GroupingOptions(rig_config=write_json(tmp_path, two)))
    empty = [{"cameras": [{"image_prefix": "A_", "ref_sensor": True}, {"image_prefix": "Z_"}]}]
    with pytest.raises(InputError, match="sensor 'Z_' has no images"):
        group_images(scene, GroupingOptions(rig_config=write_json(tmp_path, empty)))
    with pytest.raises(InputError, match="--ref-sensor applies"):
        group_images(scene, GroupingOptions(rig_config=write_json(tmp_path, empty), ref_sensor="A_"))


def test_more_than_one_source_is_an_error(tmp_path):
    scene = make_scene(["a"], [1])
    with pytest.raises(InputError, match="give at most one of --rig-config, --frame-pattern, --frame-map") as exc:
        group_images(scene, GroupingOptions(frame_pattern="(?P<sensor>a)(?P<frame>)", frame_map=tmp_path / "x.csv"))
    assert exc.value.path is None


# ---------------------------------------------------------------- frame pattern


def test_frame_pattern_multispectral_single_exif_camera():
    """Five bands IMG_0042_<band>.tif sharing one camera; band 3 has the most images → reference."""
    names, rng = [], np.random.default_rng(2)
    for k in range(40, 46):
        for band in range(1, 6):
            if band == 3 or (rng.random() < 0.8 and k != 40 + band):
                names.append(f"IMG_{k:04d}_{band}.tif")
    names += ["IMG_0099.tif"]
    scene = make_scene(names, [4] * len(names))
    g = group_images(scene, GroupingOptions(frame_pattern=r"IMG_(?P<frame>\d+)_(?P<sensor>\d)\.tif"))
    check_consistent(scene, g)
    lay = g.layout
    assert lay.sensor_name[lay.rig_ref_sensor[0]] == "3"
    assert lay.sensor_name[:5] == ("3", "1", "2", "4", "5")
    assert g.report["camera_splits"]["4"] == [5, 6, 7, 8, 9]
    # IMG_0099 uses camera 4, shared by five sensors: trivial rig on camera 4
    assert g.report["unmatched_images"] == ["IMG_0099.tif"] and g.report["joined_images"] == []
    assert sensor_of(g, scene, "IMG_0099.tif") == "camera 4"
    expected = {}
    for name in names[:-1]:
        expected.setdefault(name[4:8], set()).add(name)
    assert frames_as_sets(scene, lay) == {frozenset(v) for v in expected.values()} | {frozenset({"IMG_0099.tif"})}
    for m in g.report["exposures_missing_sensors"]:
        present = {n[-5] for n in expected[m["frame"]]}
        assert sorted(m["missing"]) == sorted({"1", "2", "3", "4", "5"} - present)
    assert len(g.report["exposures_missing_sensors"]) == sum(len(v) < 5 for v in expected.values())


def test_frame_pattern_reference_choice():
    names = ["cam2/seq/000001.png", "cam1/seq/000001.png", "cam2/seq/000002.png", "cam1/seq/000002.png"]
    scene = make_scene(names, [2, 1, 2, 1])
    pattern = r"(?P<sensor>cam\d)/seq/(?P<frame>\d+)\.png"
    g = group_images(scene, GroupingOptions(frame_pattern=pattern))           # tie → first in sorted order
    check_consistent(scene, g)
    assert g.layout.sensor_name == ("cam1", "cam2") and g.layout.rig_ref_sensor.tolist() == [0]
    assert g.layout.frame_name == ("000001", "000002")
    g = group_images(scene, GroupingOptions(frame_pattern=pattern, ref_sensor="cam2"))
    assert g.layout.sensor_name == ("cam2", "cam1")
    assert g.report["camera_splits"] == {} and g.cameras is not scene.cameras
    np.testing.assert_array_equal(g.cameras.camera_id, [1, 2])
    with pytest.raises(InputError, match="'cam3' is not a sensor"):
        group_images(scene, GroupingOptions(frame_pattern=pattern, ref_sensor="cam3"))


def test_frame_pattern_errors():
    scene = make_scene(["IMG_1_1.tif", "IMG_1_1.TIF", "IMG_2_1.tif"], [1, 1, 1])
    with pytest.raises(InputError, match="does not compile"):
        group_images(scene, GroupingOptions(frame_pattern=r"(?P<sensor>\d"))
    with pytest.raises(InputError, match="lacks the named group.*frame"):
        group_images(scene, GroupingOptions(frame_pattern=r"IMG_\d+_(?P<sensor>\d)\.tif"))
    with pytest.raises(InputError, match=r"'IMG_1_1.tif' and 'IMG_1_1.TIF' are both sensor '1'"):
        group_images(scene, GroupingOptions(frame_pattern=r"IMG_(?P<frame>\d+)_(?P<sensor>\d)\.(tif|TIF)"))
    with pytest.raises(InputError, match="no image matches"):
        group_images(scene, GroupingOptions(frame_pattern=r"(?P<frame>x)(?P<sensor>y)"))


# ---------------------------------------------------------------- frame map


def test_frame_map_with_rigs(tmp_path):
    names = ["p.jpg", "q.jpg", "r.jpg", "s.jpg", "t.jpg", "u.jpg", "v.jpg"]
    csv = ("image_name, sensor, frame, rig\n"
           "p.jpg,left,1,car\nq.jpg,right,1,car\nr.jpg,left,2,car\n\n"
           "s.jpg,left,1,pack\nt.jpg,up,1,pack\nu.jpg,up,2,pack\n")
    path = tmp_path / "map.csv"
    path.write_text(csv)
    rows = read_frame_map(path)
    assert [(r.line, r.image_name, r.sensor, r.frame, r.rig) for r in rows][3] == (6, "s.jpg", "left", "1", "pack")
    scene = make_scene(names, [1, 2, 1, 3, 4, 4, 5])
    g = group_images(scene, GroupingOptions(frame_map=path, ref_sensor="left"))
    check_consistent(scene, g)
    lay = g.layout
    assert lay.sensor_name == ("car/left", "car/right", "pack/left", "pack/up", "camera 5")
    assert frames_as_sets(scene, lay) == {frozenset(s) for s in (["p.jpg", "q.jpg"], ["r.jpg"], ["s.jpg", "t.jpg"],
                                                                 ["u.jpg"], ["v.jpg"])}
    assert {(m["rig_id"], m["frame"]): m["missing"] for m in g.report["exposures_missing_sensors"]} == \
        {(1, "2"): ["car/right"], (2, "2"): ["pack/left"]}
    assert g.report["unmatched_images"] == ["v.jpg"]


def test_frame_map_errors(tmp_path):
    scene = make_scene(["a.jpg", "b.jpg"], [1, 2])
    path = tmp_path / "m.csv"
    path.write_text("image_name,sensor,frame\na.jpg,s1,1\nnope.jpg,s2,1\n")
    with pytest.raises(InputError, match=r"m.csv: line 3: image 'nope.jpg' is not in the model"):
        group_images(scene, GroupingOptions(frame_map=path))
    for text, pattern in (("image_name,frame\na.jpg,1\n", "missing column.*sensor"),
                          ("image_name,sensor,frame,extra\na.jpg,s,1,x\n", "unknown column 'extra'"),
                          ("image_name,sensor,frame\na.jpg,s,1\na.jpg,t,1\n", "line 3: image 'a.jpg' already listed on line 2"),
                          ("image_name,sensor,frame\na.jpg,s\n", "line 2: 2 cells"),
                          ("image_name,sensor,frame\na.jpg,,1\n", "line 2: empty sensor"),
                          ("", "empty frame map")):
        path.write_text(text)
        with pytest.raises(InputError, match=pattern) as exc:
            read_frame_map(path)
        assert exc.value.path == path and "\n" not in str(exc.value)
    with pytest.raises(InputError, match="cannot read"):
        read_frame_map(tmp_path / "missing.csv")


# ---------------------------------------------------------------- model source


def test_model_source_keeps_layout():
    names = ["a0", "b0", "a1", "b1"]
    layout = RigLayout(rig_id=np.array([1]), rig_ref_sensor=np.array([0]), sensor_rig=np.array([0, 0]),
                       sensor_camera=np.array([0, 1]), sensor_name=("camera 1", "camera 2"),
                       frame_id=np.array([1, 2]), frame_rig=np.array([0, 0]), frame_name=("f0", "f1"),
                       image_sensor=np.array([0, 1, 0, 1]), image_frame=np.array([0, 0, 1, 1]))
    rel = Rigid.concatenate([Rigid.identity(1), Rigid(so3.exp(np.array([[0.1, 0.2, 0.3]])), np.array([[1.0, 0, 0]]))])
    scene = make_scene(names, [1, 2, 1, 2], layout=layout, sensor_from_rig=rel)
    g = group_images(scene, GroupingOptions())
    check_consistent(scene, g)
    assert g.layout is scene.layout and g.cameras is scene.cameras
    np.testing.assert_array_equal(g.given.given, [False, True])
    np.testing.assert_array_equal(g.given.sensor_from_rig.rotation, rel.rotation)
    assert g.report["source"] == "model" and g.report["unmatched_images"] == []
    assert g.report["exposures_missing_sensors"] == [] and g.report["num_exposures"] == 2
    with pytest.raises(InputError, match="--ref-sensor"):
        group_images(scene, GroupingOptions(ref_sensor="camera 1"))
