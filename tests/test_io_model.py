"""COLMAP model I/O: round trips through pycolmap, rigs, georeferencing, errors, atomic output."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from colmap_rig.errors import InputError
from colmap_rig.io.colmap_model import (read_model, reconstruction_from_scene, scene_from_reconstruction,
                                        write_model)
from colmap_rig.io import colmap_model
from colmap_rig.io.output import output_folder

GEO_OFFSET = np.array([4.2e6, 1.1e6, 4.7e6])


def _synth(cameras_per_rig: int, seed: int) -> pycolmap.Reconstruction:
    pycolmap.set_random_seed(seed)
    opts = pycolmap.SyntheticDatasetOptions(num_rigs=2, num_cameras_per_rig=cameras_per_rig,
                                            num_frames_per_rig=3, num_points3D=40)
    return pycolmap.synthesize_dataset(opts)


def _write(rec: pycolmap.Reconstruction, folder: Path, text: bool) -> Path:
    folder.mkdir(parents=True)
    (rec.write_text if text else rec.write_binary)(str(folder))
    return folder


@pytest.fixture
def rig_model(tmp_path) -> Path:
    return _write(_synth(3, 1), tmp_path / "rig_in", text=False)


def _hashes(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def _assert_same(a: pycolmap.Reconstruction, b: pycolmap.Reconstruction, rtol: float = 1e-12) -> None:
    assert sorted(a.images) == sorted(b.images)
    for i in a.images:
        ma, mb = a.images[i].cam_from_world().matrix(), b.images[i].cam_from_world().matrix()
        assert np.max(np.abs(ma[:, :3] - mb[:, :3])) <= rtol
        assert np.linalg.norm(ma[:, 3] - mb[:, 3]) <= rtol * max(np.linalg.norm(ma[:, 3]), 1.0)
        assert a.images[i].name == b.images[i].name
        pa = np.array([p.xy for p in a.images[i].points2D])
        pb = np.array([p.xy for p in b.images[i].points2D])
        np.testing.assert_array_equal(pa, pb)
        assert [p.point3D_id for p in a.images[i].points2D] == [p.point3D_id for p in b.images[i].points2D]
    assert sorted(a.points3D) == sorted(b.points3D)
    for p in a.points3D:
        xa, xb = a.points3D[p].xyz, b.points3D[p].xyz
        assert np.linalg.norm(xa - xb) <= rtol * max(np.linalg.norm(xa), 1.0)
        np.testing.assert_array_equal(a.points3D[p].color, b.points3D[p].color)
        assert a.points3D[p].track.length() == b.points3D[p].track.length()
    for c in a.cameras:
        assert a.cameras[c].model_name == b.cameras[c].model_name
        np.testing.assert_array_equal(a.cameras[c].params, b.cameras[c].params)


@pytest.mark.parametrize("text_in", [False, True])
@pytest.mark.parametrize("text_out", [False, True])
def test_round_trip_with_rigs(tmp_path, text_in, text_out):
    src = _write(_synth(3, 2), tmp_path / "in", text_in)
    before = _hashes(src)
    scene = read_model(src)
    write_model(scene, tmp_path / "out", text=text_out)
    assert _hashes(src) == before
    out = tmp_path / "out"
    ext = ".txt" if text_out else ".bin"
    assert sorted(p.name for p in out.iterdir()) == sorted(
        n + ext for n in ("cameras", "images", "points3D", "rigs", "frames"))
    original, back = pycolmap.Reconstruction(str(src)), pycolmap.Reconstruction(str(out))
    _assert_same(original, back)
    # the rigs.bin / frames.bin layout is honoured
    assert sorted(back.rigs) == sorted(original.rigs) and sorted(back.frames) == sorted(original.frames)
    for rid, rig in original.rigs.items():
        assert back.rigs[rid].ref_sensor_id == rig.ref_sensor_id
        for sensor, pose in rig.non_ref_sensors.items():
            got = back.rigs[rid].sensor_from_rig(sensor)
            np.testing.assert_allclose(got.matrix(), pose.matrix(), rtol=0, atol=1e-14)
    for fid, frame in original.frames.items():
        assert back.frames[fid].rig_id == frame.rig_id
        assert {d.id for d in back.frames[fid].data_ids} == {d.id for d in frame.data_ids}


@pytest.mark.parametrize("chunk", [7, 4096])
def test_scene_layout_matches_pycolmap(rig_model, chunk, monkeypatch):
    """Also read 7 keypoints at a time: chunks that end inside an image and span several."""
    monkeypatch.setattr(colmap_model, "_POINTS2D_CHUNK", chunk)
    rec = pycolmap.Reconstruction(str(rig_model))
    scene = read_model(rig_model)
    lay = scene.layout
    assert len(lay.rig_id) == 2 and lay.num_sensors == 6 and lay.num_frames == 6 and scene.num_images == 18
    assert np.all(scene.frame_posed) and np.all(np.isfinite(scene.points_in_world))
    np.testing.assert_array_equal(scene.origin, np.zeros(3))
    # reference sensors are the identity, non-reference ones are pycolmap's sensor_from_rig
    for s in range(lay.num_sensors):
        rig = rec.rigs[int(lay.rig_id[lay.sensor_rig[s]])]
        sensor = pycolmap.sensor_t(pycolmap.SensorType.CAMERA, int(scene.cameras.camera_id[lay.sensor_camera[s]]))
        expect = np.eye(3, 4) if lay.sensor_is_ref[s] else rig.sensor_from_rig(sensor).matrix()
        got = np.hstack([scene.sensor_from_rig.rotation[s], scene.sensor_from_rig.translation[s][:, None]])
        np.testing.assert_allclose(got, expect, rtol=0, atol=1e-15)
    # composed poses equal pycolmap's, observations equal the tracks
    cfw = scene.cam_from_world()
    for i, iid in enumerate(scene.image_id):
        m = rec.images[int(iid)].cam_from_world().matrix()
        np.testing.assert_allclose(cfw.rotation[i], m[:, :3], rtol=0, atol=1e-14)
        np.testing.assert_allclose(cfw.translation[i], m[:, 3], rtol=0, atol=1e-13)
    assert len(scene.obs_image) == sum(p.track.length() for p in rec.points3D.values())
    obs_iid = scene.image_id[scene.obs_image]
    obs_pid = scene.point_id[scene.obs_point]
    for k in np.random.default_rng(0).choice(len(obs_iid), 50, replace=False):
        p2d = rec.images[int(obs_iid[k])].points2D[int(scene.obs_keypoint[k])]
        assert p2d.point3D_id == obs_pid[k]
        np.testing.assert_array_equal(p2d.xy, scene.obs_xy[k])
    # all keypoints are kept, including those without a 3-D point
    assert sum(len(k) for k in scene.keypoints) == sum(im.num_points2D() for im in rec.images.values())
    assert sum(len(k) for k in scene.keypoints) > len(scene.obs_image)
    assert lay.frame_name[0] == f"frame {lay.frame_id[0]}"


@pytest.mark.parametrize("text", [False, True])
def test_without_rigs_and_frames(tmp_path, text):
    ext = ".txt" if text else ".bin"
    src = _write(_synth(3, 3), tmp_path / "in", text)
    (src / f"rigs{ext}").unlink()
    (src / f"frames{ext}").unlink()
    rec = pycolmap.Reconstruction(str(src))
    scene = read_model(src)
    lay = scene.layout
    assert len(lay.rig_id) == len(scene.cameras) and lay.num_frames == scene.num_images
    np.testing.assert_array_equal(lay.rig_id, scene.cameras.camera_id)
    np.testing.assert_array_equal(lay.frame_id, scene.image_id)
    assert np.all(lay.sensor_is_ref)
    assert lay.sensor_name == tuple(f"camera {c}" for c in scene.cameras.camera_id)
    write_model(scene, tmp_path / "out", text=text)
    _assert_same(rec, pycolmap.Reconstruction(str(tmp_path / "out")))


def test_georeferenced_round_trip(tmp_path):
    rec = _synth(3, 4)
    rec.transform(pycolmap.Sim3d(1.0, pycolmap.Rotation3d(np.array([0.1, -0.2, 0.3])), GEO_OFFSET))
    src = _write(rec, tmp_path / "in", text=False)
    original = pycolmap.Reconstruction(str(src))
    scene = read_model(src)
    assert np.all(np.abs(scene.origin - GEO_OFFSET) < 100.0)
    assert np.all(scene.origin == np.round(scene.origin))
    assert np.max(np.abs(scene.points_in_world)) < 100.0
    centres_local = scene.cam_from_world().target_origin_in_source()
    assert np.max(np.abs(centres_local)) < 100.0
    centres = np.array([original.images[int(i)].projection_center() for i in scene.image_id])
    np.testing.assert_allclose(centres_local + scene.origin, centres, rtol=0, atol=1e-8)
    # local poses map local points exactly as world poses map world points
    world_pts = np.array([original.points3D[int(p)].xyz for p in scene.point_id])
    i0 = int(scene.image_id[0])
    in_cam = np.array([original.images[i0].cam_from_world() * x for x in world_pts])
    local = scene.cam_from_world()[np.zeros(len(world_pts), dtype=int)].apply(scene.points_in_world)
    np.testing.assert_allclose(local, in_cam, rtol=0, atol=1e-8)
    write_model(scene, tmp_path / "out")
    _assert_same(original, pycolmap.Reconstruction(str(tmp_path / "out")))


def test_in_memory_conversion_and_unposed_frames():
    rec = _synth(2, 5)
    fid = sorted(rec.frames)[1]
    rec.deregister_frame(fid)
    scene = scene_from_reconstruction(rec)
    f = int(np.flatnonzero(scene.layout.frame_id == fid)[0])
    assert not scene.frame_posed[f] and np.sum(scene.frame_posed) == scene.layout.num_frames - 1
    assert np.all(scene.image_posed[scene.obs_image])  # deregistering drops those observations
    back = reconstruction_from_scene(scene)
    assert back.num_frames() == rec.num_frames() and back.num_reg_frames() == rec.num_reg_frames()
    assert not back.frames[fid].has_pose()
    for iid, im in rec.images.items():
        if im.has_pose:
            np.testing.assert_allclose(back.images[iid].cam_from_world().matrix(),
                                       im.cam_from_world().matrix(), rtol=0, atol=1e-13)
    errors = np.array([p.error for p in back.points3D.values()])
    assert np.all(errors < 1e-9) and back.compute_mean_reprojection_error() < 1e-9


def test_tracks_made_a_chunk_of_points_at_a_time(monkeypatch):
    """Track elements made a few at a time give every point the track they give made at once."""
    from colmap_rig.io import colmap_model

    scene = scene_from_reconstruction(_synth(2, 5))
    first = scene.obs_point == 0                            # the first point's track empty, the others shorter
    posed = scene.frame_posed.copy()
    posed[scene.layout.image_frame[scene.obs_image[first]]] = False
    scene = scene.with_changes(frame_posed=posed)
    whole = reconstruction_from_scene(scene)
    monkeypatch.setattr(colmap_model, "_TRACK_CHUNK", 3)
    pieces = reconstruction_from_scene(scene)
    assert sorted(pieces.points3D) == sorted(whole.points3D) == sorted(scene.point_id.tolist())
    assert whole.points3D[int(scene.point_id[0])].track.length() == 0
    for pid, point in whole.points3D.items():
        assert [(e.image_id, e.point2D_idx) for e in pieces.points3D[pid].track.elements] == \
            [(e.image_id, e.point2D_idx) for e in point.track.elements]
        np.testing.assert_array_equal(pieces.points3D[pid].xyz, point.xyz)


def test_point_errors_recomputed():
    scene = scene_from_reconstruction(_synth(2, 6))
    shifted = scene.with_changes(points_in_world=scene.points_in_world + 0.01)
    rec = reconstruction_from_scene(shifted)
    assert rec.compute_mean_reprojection_error() > 0.1
    # the stored point errors are the mean reprojection error of each track
    p = rec.points3D[int(scene.point_id[0])]
    errs = [np.linalg.norm(rec.images[e.image_id].project_point(p.xyz)
                           - rec.images[e.image_id].points2D[e.point2D_idx].xy) for e in p.track.elements]
    assert p.error == pytest.approx(np.mean(errs), rel=1e-9)


# ------------------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("name", ["cameras.bin", "images.bin", "points3D.bin", "frames.bin", "rigs.bin"])
def test_truncated_binary_file_is_named(rig_model, name):
    f = rig_model / name
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    with pytest.raises(InputError) as err:
        read_model(rig_model)
    assert err.value.path == f
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("name", ["cameras.txt", "images.txt", "points3D.txt", "rigs.txt", "frames.txt"])
def test_garbage_text_file_is_named(tmp_path, name):
    src = _write(_synth(2, 7), tmp_path / "in", text=True)
    (src / name).write_text("this is not\na COLMAP file\n")
    with pytest.raises(InputError) as err:
        read_model(src)
    assert err.value.path == src / name
    assert "\n" not in str(err.value)


def test_missing_and_ambiguous_models(tmp_path, rig_model):
    with pytest.raises(InputError, match="does not exist"):
        read_model(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no COLMAP model"):
        read_model(tmp_path / "empty")
    (rig_model / "points3D.bin").write_bytes(b"")
    with pytest.raises(InputError, match="empty") as err:
        read_model(rig_model)
    assert err.value.path == rig_model / "points3D.bin"
    (rig_model / "images.bin").unlink()
    with pytest.raises(InputError) as err:
        read_model(rig_model)
    assert err.value.path == rig_model / "images.bin"
    both = _write(_synth(2, 8), tmp_path / "both", text=True)
    pycolmap.Reconstruction(str(both)).write_binary(str(both))
    with pytest.raises(InputError) as err:
        read_model(both)
    assert err.value.path == both and "both" in err.value.problem
    (tmp_path / "rigs_only").mkdir()
    rec = _synth(2, 9)
    rec.write_binary(str(tmp_path / "rigs_only"))
    (tmp_path / "rigs_only" / "frames.bin").unlink()
    with pytest.raises(InputError) as err:
        read_model(tmp_path / "rigs_only")
    assert err.value.path == tmp_path / "rigs_only" / "frames.bin"


# ---------------------------------------------------------------------------------- atomic output


def test_output_refused_overwritten_and_never_the_input(tmp_path, rig_model):
    scene = read_model(rig_model)
    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("old")
    with pytest.raises(InputError, match="--overwrite") as err:
        write_model(scene, out)
    assert err.value.path == out.resolve() and (out / "old.txt").exists()
    write_model(scene, out, overwrite=True)
    assert not (out / "old.txt").exists() and (out / "rigs.bin").exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    before = _hashes(rig_model)
    for bad in (rig_model, rig_model / "sub", rig_model.parent):
        with pytest.raises(InputError, match="input"):
            write_model(scene, bad, overwrite=True, inputs=[rig_model])
    assert _hashes(rig_model) == before


def test_failure_mid_write_leaves_nothing(tmp_path, rig_model, monkeypatch):
    scene = read_model(rig_model)
    out = tmp_path / "out"

    def failing_write(self, path):
        (Path(path) / "cameras.bin").write_bytes(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(pycolmap.Reconstruction, "write_binary", failing_write)
    with pytest.raises(OSError, match="disk full"):
        write_model(scene, out)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == [rig_model]
    # an existing folder survives a failed overwrite untouched
    out.mkdir()
    (out / "keep.txt").write_text("keep")
    with pytest.raises(OSError):
        write_model(scene, out, overwrite=True)
    assert [p.name for p in out.iterdir()] == ["keep.txt"]


def test_output_folder_empty_existing_and_exception(tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    with output_folder(out, overwrite=False) as tmp:
        assert tmp.parent == out.parent.resolve() and tmp.name.startswith(".o.tmp-")
        (tmp / "a.json").write_text("{}")
    assert (out / "a.json").read_text() == "{}"
    with pytest.raises(RuntimeError):
        with output_folder(tmp_path / "p", overwrite=False) as tmp:
            (tmp / "x").write_text("x")
            raise RuntimeError("boom")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o"]


def test_observations_of_unposed_images_left_out_of_tracks():
    scene = scene_from_reconstruction(_synth(2, 10))
    posed = scene.frame_posed.copy()
    posed[0] = False
    rec = reconstruction_from_scene(scene.with_changes(frame_posed=posed))
    unposed_images = scene.image_id[scene.layout.image_frame == 0]
    assert not rec.frames[int(scene.layout.frame_id[0])].has_pose()
    for iid in unposed_images:
        im = rec.images[int(iid)]
        assert not im.has_pose and im.num_points3D == 0
        assert im.num_points2D() == len(scene.keypoints[int(np.flatnonzero(scene.image_id == iid)[0])])
    kept = ~np.isin(scene.image_id[scene.obs_image], unposed_images)
    assert sum(p.track.length() for p in rec.points3D.values()) == int(np.sum(kept))


def test_sensor_names_from_image_folders(tmp_path):
    scene = scene_from_reconstruction(_synth(3, 11))
    lay = scene.layout
    names = tuple(f"cam{lay.sensor_camera[s] % 3}/{n}" for s, n in zip(lay.image_sensor, scene.image_name))
    write_model(scene.with_changes(image_name=names), tmp_path / "named")
    back = read_model(tmp_path / "named")
    assert back.image_name == names
    assert back.layout.sensor_name == tuple(f"cam{c % 3}/" for c in back.layout.sensor_camera)


def test_sensor_of_images_by_rig_and_camera():
    from colmap_rig.io.colmap_model import _sensor_of_images

    sensor_rig, sensor_camera = np.array([0, 0, 1, 1]), np.array([2, 0, 0, 1])
    image_rig, image_camera = np.array([1, 0, 0, 1, 1, 0]), np.array([1, 0, 2, 0, 2, 1])
    np.testing.assert_array_equal(_sensor_of_images(sensor_rig, sensor_camera, image_rig, image_camera),
                                  [3, 1, 0, 2, -1, -1])
    np.testing.assert_array_equal(_sensor_of_images(sensor_rig[:0], sensor_camera[:0], image_rig, image_camera),
                                  [-1] * 6)
