"""COLMAP models (binary or text, via pycolmap) ↔ Scene.

Ids become dense indices sorted by id. A model without ``rigs``/``frames`` files gets
pycolmap's trivial layout: one rig per camera (rig id = camera id) and one frame per image
(frame id = image id). Georeferenced coordinates are moved about a local ``Scene.origin``.
pycolmap quaternions ([x, y, z, w]) never leave this module: poses cross as matrices.
"""

from __future__ import annotations

import logging
import os
import re
import tempfile
from collections.abc import Callable, Sequence
from itertools import chain, islice
from operator import attrgetter
from pathlib import Path

import numpy as np
import pycolmap

from colmap_rig.errors import InputError
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.indexsets import distinct
from colmap_rig.io.binary_layout import check_binary_model
from colmap_rig.io.output import output_folder
from colmap_rig.io.text_layout import check_text_model
from colmap_rig.scene.types import CameraTable, RigLayout, Scene
from colmap_rig.scene.validate import validate_scene

logger = logging.getLogger(__name__)

_CORE = ("cameras", "images", "points3D")
_ALL = ("rigs", "cameras", "frames", "images", "points3D")
_SMALL_COORDINATE = 1e4   # below this (model units) the origin stays zero

FileOf = Callable[[str], "Path | None"]


# ---------------------------------------------------------------------------------------- reading


def read_model(path: Path) -> Scene:
    """Read a COLMAP model folder (binary or text, with or without rigs/frames) into a Scene.

    Raises InputError naming the folder or the offending file.
    """
    path = Path(path)
    ext = _model_format(path)
    if ext == ".bin":   # pycolmap reads past a file's end, and allocates whatever counts it declares
        check_binary_model(path, _ALL)
    else:               # pycolmap names no line, may blame another file, and skips some broken lines
        check_text_model(path, _ALL)
    rec = pycolmap.Reconstruction()
    try:
        (rec.read_binary if ext == ".bin" else rec.read_text)(str(path))
    except Exception as exc:  # pycolmap raises ValueError, IndexError, MemoryError, RuntimeError
        raise _diagnose(path, ext, exc) from None
    scene = _build_scene(rec, lambda name: path / f"{name}{ext}")
    logger.info("read %s: %d cameras, %d rigs, %d frames, %d images, %d points, %d observations",
                path, len(scene.cameras), len(scene.layout.rig_id), scene.layout.num_frames,
                scene.num_images, len(scene.point_id), len(scene.obs_image))
    return scene


def scene_from_reconstruction(rec: pycolmap.Reconstruction) -> Scene:
    """Scene of an in-memory pycolmap Reconstruction (ids sorted into dense indices)."""
    return _build_scene(rec, lambda name: None)


def _model_format(path: Path) -> str:
    """'.bin' or '.txt' from the files present; InputError for a missing or ambiguous model."""
    if not path.exists():
        raise InputError(path, "model folder does not exist")
    if not path.is_dir():
        raise InputError(path, "is not a folder (expected a COLMAP model folder)")
    core = {ext: [n for n in _CORE if (path / f"{n}{ext}").is_file()] for ext in (".bin", ".txt")}
    if core[".bin"] and core[".txt"]:
        raise InputError(path, "holds both binary (.bin) and text (.txt) model files; keep one format")
    if not core[".bin"] and not core[".txt"]:
        raise InputError(path, "no COLMAP model here (cameras, images, points3D as .bin or .txt)")
    ext = ".bin" if core[".bin"] else ".txt"
    for name in _CORE:
        if name not in core[ext]:
            raise InputError(path / f"{name}{ext}", "missing from the model folder")
    for name in _ALL:
        file = path / f"{name}{ext}"
        if ext == ".bin" and file.is_file() and file.stat().st_size == 0:
            raise InputError(file, "is empty (0 bytes)")
    rigs, frames = (path / f"rigs{ext}").is_file(), (path / f"frames{ext}").is_file()
    if rigs != frames:
        missing = "frames" if rigs else "rigs"
        raise InputError(path / f"{missing}{ext}", "missing (rigs and frames files come together)")
    return ext


def _clean_message(exc: BaseException) -> str:
    """pycolmap's error as one short line, without its source-location prefix."""
    msg = re.sub(r"\[[\w./]+:\d+\]\s*", "", str(exc))
    msg = " ".join(msg.split()) or type(exc).__name__
    return msg if len(msg) <= 160 else msg[:157] + "..."


def _diagnose(path: Path, ext: str, exc: BaseException) -> InputError:
    """Re-read the model file by file (others empty) to name the file pycolmap fails on."""
    has_rigs = (path / f"rigs{ext}").is_file()
    steps = [("cameras", ()), ("images", ("cameras",))]   # (file read now, files already read)
    if has_rigs:
        steps += [("rigs", ("cameras",)), ("frames", ("cameras", "rigs", "images"))]
    with tempfile.TemporaryDirectory(prefix="colmap-rig-diagnose-") as tmp:
        tmp = Path(tmp)
        empty = tmp / "empty"
        empty.mkdir()
        (pycolmap.Reconstruction.write_binary if ext == ".bin"
         else pycolmap.Reconstruction.write_text)(pycolmap.Reconstruction(), str(empty))
        for k, (blamed, before) in enumerate(steps):
            names = (blamed,) + before
            trial = tmp / f"step{k}"
            trial.mkdir()
            with_rigs = "rigs" in names
            for name in _ALL:
                if name in ("rigs", "frames") and not with_rigs:
                    continue
                src = (path / f"{name}{ext}").resolve() if name in names else empty / f"{name}{ext}"
                os.symlink(src, trial / f"{name}{ext}")
            try:
                pycolmap.Reconstruction(str(trial))
            except Exception as step_exc:
                return InputError(path / f"{blamed}{ext}", _problem(step_exc, before, ext))
    others = [n for n in _ALL if n != "points3D" and (path / f"{n}{ext}").is_file()]
    return InputError(path / f"points3D{ext}", _problem(exc, others, ext))


def _problem(exc: BaseException, read_before: Sequence[str], ext: str) -> str:
    """The problem text of a failed read, naming the files it was read with."""
    cause = f"truncated, corrupt, or inconsistent with {', '.join(n + ext for n in read_before)}" \
        if read_before else "truncated or corrupt"
    return f"cannot be read ({cause}?): {_clean_message(exc)}"


def _index_of(ids: np.ndarray, sorted_ids: np.ndarray, where: Path | None, what: str) -> np.ndarray:
    """Dense indices of ``ids`` in ``sorted_ids``; InputError ``"<where>: <what> <id> not found"`` otherwise."""
    idx = np.searchsorted(sorted_ids, ids)
    bad = (idx >= len(sorted_ids)) | (sorted_ids[np.minimum(idx, len(sorted_ids) - 1)] != ids) \
        if len(sorted_ids) else np.ones(len(ids), dtype=bool)
    if np.any(bad):
        raise InputError(where, f"{what} {ids[np.flatnonzero(bad)[0]]} not found")
    return idx.astype(np.int64)


def _groups(labels: np.ndarray, n: int) -> list[np.ndarray]:
    """Indices of each label 0..n-1 in ``labels`` (M,), ascending within a group."""
    if n == 0:
        return []
    order = np.argsort(labels, kind="stable")
    return np.split(order, np.searchsorted(labels[order], np.arange(1, n)))


def _rigid_from_pycolmap(items: Sequence[pycolmap.Rigid3d]) -> Rigid:
    """Rigid (N,) from pycolmap Rigid3d objects (through their 3x4 matrices)."""
    if not items:
        return Rigid.identity(0)
    m = np.stack([r.matrix() for r in items])
    return Rigid(m[:, :, :3], m[:, :, 3])


def _sensor_names(cam_ids: Sequence[int], names_per_sensor: Sequence[list[str]]) -> list[str]:
    """Per sensor of one rig: the images' common folder prefix when distinct, else 'camera <id>'."""
    prefixes = []
    for names in names_per_sensor:
        dirs = {n.rpartition("/")[0] for n in names}
        prefixes.append(dirs.pop() + "/" if len(dirs) == 1 and "" not in dirs else None)
    if len(cam_ids) > 1 and None not in prefixes and len(set(prefixes)) == len(prefixes):
        return prefixes
    return [f"camera {c}" for c in cam_ids]


def _build_scene(rec: pycolmap.Reconstruction, file_of: FileOf) -> Scene:
    cams_map, rigs_map, frames_map = rec.cameras, rec.rigs, rec.frames
    images_map, points_map = rec.images, rec.points3D

    files = _sources(file_of)
    cam_ids = np.array(sorted(cams_map), dtype=np.int64)
    cams = [cams_map[int(c)] for c in cam_ids]
    cameras = CameraTable(
        camera_id=cam_ids, model=tuple(c.model_name for c in cams),
        width=_int64([c.width for c in cams], files["cameras"], "camera width"),
        height=_int64([c.height for c in cams], files["cameras"], "camera height"),
        params=tuple(np.array(c.params, dtype=np.float64) for c in cams))

    for c in cams:
        focal = np.array(c.params, dtype=np.float64)[list(c.focal_length_idxs())]
        if not np.all(focal > 0):   # NaN too
            raise InputError(files["cameras"], f"camera {c.camera_id} ({c.model_name}): focal length "
                                               f"{' '.join(f'{f:g}' for f in focal)} (must be positive)")

    image_ids = np.array(sorted(images_map), dtype=np.int64)
    images = [images_map[int(i)] for i in image_ids]
    image_names = tuple(im.name for im in images)
    image_camera = _index_of(np.array([im.camera_id for im in images], dtype=np.int64), cam_ids,
                             file_of("cameras"), "camera (of an image)")

    # rigs and sensors: reference sensor first, then the others by camera id
    rig_ids = np.array(sorted(rigs_map), dtype=np.int64)
    sensor_rig, sensor_cam_id, rig_ref, sensor_poses = [], [], [], []
    for r, rid in enumerate(rig_ids):
        rig = rigs_map[int(rid)]
        others = sorted(rig.non_ref_sensors.items(), key=lambda kv: kv[0].id)
        for s in [rig.ref_sensor_id] + [s for s, _ in others]:
            if s.type != pycolmap.SensorType.CAMERA:
                raise InputError(file_of("rigs"), f"rig {rid} has a {s.type.name} sensor; only cameras are supported")
        rig_ref.append(len(sensor_rig))
        sensor_rig.append(r)
        sensor_cam_id.append(rig.ref_sensor_id.id)
        sensor_poses.append(pycolmap.Rigid3d())
        for s, pose in others:
            if pose is None:
                raise InputError(file_of("rigs"), f"rig {rid}: camera {s.id} has no sensor_from_rig")
            _check_quaternion(pose, files["rigs"], f"rig {rid}: camera {s.id}'s sensor_from_rig")
            sensor_rig.append(r)
            sensor_cam_id.append(s.id)
            sensor_poses.append(pose)
    sensor_rig_arr = np.array(sensor_rig, dtype=np.int64)
    sensor_camera = _index_of(np.array(sensor_cam_id, dtype=np.int64), cam_ids, file_of("cameras"),
                              "camera (of a rig sensor)")

    frame_ids = np.array(sorted(frames_map), dtype=np.int64)
    frames = [frames_map[int(f)] for f in frame_ids]
    frame_rig = _index_of(np.array([f.rig_id for f in frames], dtype=np.int64), rig_ids, file_of("rigs"),
                          "rig (of a frame)")
    frame_posed = np.array([f.has_pose() for f in frames], dtype=bool)
    for f, posed in zip(frames, frame_posed):
        if posed:
            _check_quaternion(f.rig_from_world, files["frames"], f"frame {f.frame_id}: rig_from_world")
    rig_from_world = _rigid_from_pycolmap(
        [f.rig_from_world if posed else pycolmap.Rigid3d() for f, posed in zip(frames, frame_posed)])

    image_frame = _index_of(np.array([im.frame_id for im in images], dtype=np.int64), frame_ids,
                            file_of("frames"), "frame (of an image)")
    image_sensor = _sensor_of_images(sensor_rig_arr, sensor_camera, frame_rig[image_frame], image_camera)
    if np.any(image_sensor < 0):
        i = int(np.flatnonzero(image_sensor < 0)[0])
        f, c = image_frame[i], image_camera[i]
        raise InputError(file_of("frames"), f"image {image_ids[i]} in frame {frame_ids[f]}: camera "
                                            f"{cam_ids[c]} is not a sensor of rig {rig_ids[frame_rig[f]]}")
    pairs = image_frame * max(len(sensor_rig), 1) + image_sensor
    if len(distinct(pairs)) != len(pairs):
        dup = np.flatnonzero(np.bincount(pairs) > 1)[0] // max(len(sensor_rig), 1)
        raise InputError(file_of("frames"), f"frame {frame_ids[dup]} holds two images of one sensor")

    sensor_names: list[str] = [""] * len(sensor_rig)
    images_of_sensor = _groups(image_sensor, len(sensor_rig))
    for members in _groups(sensor_rig_arr, len(rig_ids)):
        names = [[image_names[i] for i in images_of_sensor[s]] for s in members]
        for s, name in zip(members, _sensor_names([int(cam_ids[sensor_camera[s]]) for s in members], names)):
            sensor_names[s] = name

    layout = RigLayout(
        rig_id=rig_ids, rig_ref_sensor=np.array(rig_ref, dtype=np.int64), sensor_rig=sensor_rig_arr,
        sensor_camera=sensor_camera, sensor_name=tuple(sensor_names), frame_id=frame_ids,
        frame_rig=frame_rig, frame_name=tuple(f"frame {f}" for f in frame_ids),
        image_sensor=image_sensor, image_frame=image_frame)

    point_id, points_world, point_color = _points(points_map, files["points3D"])
    keypoints, obs_image_arr, obs_keypoint_arr, obs_pid, obs_xy = _observations(images, files["images"])
    obs_point = _index_of(obs_pid, point_id, file_of("points3D"), "3D point (observed in an image)")

    sensor_from_rig = _rigid_from_pycolmap(sensor_poses)
    centres = sensor_from_rig[image_sensor].compose(rig_from_world[image_frame]).target_origin_in_source()
    finite = np.isfinite(points_world).all(axis=1)
    origin = _choose_origin(points_world[finite], centres[frame_posed[image_frame] & np.isfinite(centres).all(axis=1)])
    scene = Scene(
        cameras=cameras, image_id=image_ids, image_name=image_names, image_camera=image_camera,
        keypoints=tuple(keypoints), layout=layout, sensor_from_rig=sensor_from_rig,
        rig_from_world=_shift_rig_from_world(rig_from_world, frame_posed, -origin),
        frame_posed=frame_posed, point_id=point_id, points_in_world=points_world - origin,
        point_color=point_color, obs_image=obs_image_arr, obs_point=obs_point,
        obs_keypoint=obs_keypoint_arr, obs_xy=obs_xy, origin=origin)
    validate_scene(scene, files)
    return scene


_XYZ, _COLOR = attrgetter("xyz"), attrgetter("color")
_POINT3D_ID, _POINTS2D = attrgetter("point3D_id"), attrgetter("points2D")
# Point2D wrappers held at once while reading: each is about 290 bytes (M benchmark: 39 850 of them at
# once took 9 MiB of resident memory, 4 096 at a time 3 MiB, in the same time)
_POINTS2D_CHUNK = 4096


def _points(points_map, file: Path | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ids (P,) int64 ascending, positions (P, 3) and colours (P, 3) uint8 of pycolmap's 3-D points.

    pycolmap has no array accessor: one attribute read per point and value, no Python loop body.
    """
    ids = _int64(list(points_map.keys()), file, "3D point id")
    values = list(points_map.values())       # the keys' order; items() took 2.6× as long (sfm: 0.38 s)
    order = np.argsort(ids, kind="stable")
    points = [values[k] for k in order.tolist()]
    xyz = np.fromiter(map(_XYZ, points), dtype=np.dtype((np.float64, 3)), count=len(points))
    color = np.fromiter(map(_COLOR, points), dtype=np.dtype((np.uint8, 3)), count=len(points))
    return ids[order], xyz.reshape(-1, 3), color.reshape(-1, 3)


def _observations(images: Sequence[pycolmap.Image], file: Path | None):
    """Keypoints of each image (tuple of (K_i, 2)) and the observations, image by image in keypoint
    order: image index (M,), keypoint index (M,), 3-D point id (M,) int64 and xy (M, 2).

    Every image's Point2D in one pass, ``_POINTS2D_CHUNK`` at a time, read by ``Point2D.x``, ``.y``,
    ``.point3D_id`` (floats and ints: no array per keypoint, as ``.xy`` makes); a keypoint is an
    observation when its point3D_id is valid (``Image.get_observation_point2D_idxs``).
    """
    counts = np.array([im.num_points2D() for im in images], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)])
    total = int(starts[-1])
    xy, pid = np.empty((total, 2)), np.empty(total, dtype=np.uint64)
    points2D = chain.from_iterable(map(_POINTS2D, images))
    for begin in range(0, total, _POINTS2D_CHUNK):
        chunk = list(islice(points2D, _POINTS2D_CHUNK))
        end = begin + len(chunk)
        xy[begin:end, 0] = np.fromiter(map(pycolmap.Point2D.x, chunk), dtype=np.float64, count=len(chunk))
        xy[begin:end, 1] = np.fromiter(map(pycolmap.Point2D.y, chunk), dtype=np.float64, count=len(chunk))
        pid[begin:end] = np.fromiter(map(_POINT3D_ID, chunk), dtype=np.uint64, count=len(chunk))
    keypoints = tuple(np.split(xy, starts[1:-1])) if len(images) else ()
    observed = np.flatnonzero(pid != np.uint64(pycolmap.INVALID_POINT3D_ID))
    obs_image = np.repeat(np.arange(len(images), dtype=np.int64), counts)[observed]
    obs_keypoint = observed - starts[obs_image]
    return keypoints, obs_image, obs_keypoint, _int64(pid[observed], file, "3D point id"), xy[observed]


def _sensor_of_images(sensor_rig: np.ndarray, sensor_camera: np.ndarray, image_rig: np.ndarray,
                      image_camera: np.ndarray) -> np.ndarray:
    """The sensor (S,) of each image (I,): the one of the image's rig with the image's camera; −1 if none."""
    if len(sensor_rig) == 0:
        return np.full(len(image_rig), -1, dtype=np.int64)
    width = int(max(sensor_camera.max(initial=0), image_camera.max(initial=0))) + 1
    keys = sensor_rig * width + sensor_camera
    order = np.argsort(keys, kind="stable")
    wanted = image_rig * width + image_camera
    pos = np.minimum(np.searchsorted(keys[order], wanted), len(keys) - 1)
    return np.where(keys[order][pos] == wanted, order[pos], -1).astype(np.int64)


def _int64(values: Sequence[int], file: Path | None, what: str) -> np.ndarray:
    """(N,) int64 of pycolmap's unsigned 64-bit values; InputError for one beyond int64."""
    a = np.array(values, dtype=np.uint64)
    if a.size and a.max() > np.iinfo(np.int64).max:
        raise InputError(file, f"{what} {int(a.max())} is out of range (at most {np.iinfo(np.int64).max})")
    return a.astype(np.int64)


def _sources(file_of: FileOf) -> dict[str, Path | None]:
    """The file each part of the model comes from (None in memory); without rigs/frames files,
    pycolmap made one rig per camera and one frame per image from cameras and images."""
    files = {name: file_of(name) for name in _ALL}
    for name, made_from in (("rigs", "cameras"), ("frames", "images")):
        if files[name] is not None and not files[name].is_file():
            files[name] = files[made_from]
    return files


def _check_quaternion(pose: pycolmap.Rigid3d, file: Path | None, what: str) -> None:
    """Refuse a zero or far from unit quaternion (pycolmap turns a zero one into the identity)."""
    with np.errstate(over="ignore"):
        norm = float(np.linalg.norm(pose.rotation.quat))
    if not abs(norm - 1.0) < 1e-3:
        raise InputError(file, f"{what} has a quaternion of norm {norm:g} ({'zero' if norm == 0 else 'not unit'}; "
                               f"[w, x, y, z] must be a unit quaternion)")


def _choose_origin(points_in_world: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(3,) zero for small coordinates, else the median projection centre rounded to 1 unit.

    points_in_world (P, 3), centres (I, 3) of the posed images, world coordinates.
    """
    coords = np.concatenate([points_in_world, centres])
    if len(coords) == 0 or np.max(np.abs(coords)) < _SMALL_COORDINATE:
        return np.zeros(3)
    ref = centres if len(centres) else points_in_world
    return np.round(np.median(ref, axis=0))


def _shift_rig_from_world(rig_from_world: Rigid, posed: np.ndarray, shift: np.ndarray) -> Rigid:
    """rig_from_world (F,) for world' = world + shift (3,), via the centre: t' = −R (C + shift)."""
    centre = rig_from_world.target_origin_in_source() + shift
    t = np.where(posed[:, None], -np.einsum("nij,nj->ni", rig_from_world.rotation, centre),
                 rig_from_world.translation)
    return Rigid(rig_from_world.rotation, t)


# ---------------------------------------------------------------------------------------- writing


def _rigid3d(R: np.ndarray, t: np.ndarray) -> pycolmap.Rigid3d:
    return pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(R)), np.asarray(t))


def _camera_sensor(camera_id: int) -> pycolmap.sensor_t:
    return pycolmap.sensor_t(pycolmap.SensorType.CAMERA, int(camera_id))


def reconstruction_from_scene(scene: Scene) -> pycolmap.Reconstruction:
    """pycolmap Reconstruction of a Scene in world coordinates (local + origin), point errors updated.

    Built in the order pycolmap 4.2 requires: cameras, rigs, frames (with their data ids),
    images (frame_id set), 3-D points with their ids and tracks. Observations in unposed
    images are left out of the tracks (COLMAP tracks need posed images).
    """
    lay, cams = scene.layout, scene.cameras
    if not np.array_equal(lay.sensor_camera[lay.image_sensor], scene.image_camera):
        raise ValueError("image_camera differs from the camera of the image's sensor")
    ref = scene.sensor_from_rig[lay.rig_ref_sensor]
    if len(ref) and (np.max(np.abs(ref.rotation - np.eye(3))) > 1e-12 or np.max(np.abs(ref.translation)) > 1e-12):
        raise ValueError("a reference sensor's sensor_from_rig is not the identity")

    rec = pycolmap.Reconstruction()
    for c in range(len(cams)):
        rec.add_camera(pycolmap.Camera(camera_id=int(cams.camera_id[c]), model=cams.model[c],
                                       width=int(cams.width[c]), height=int(cams.height[c]),
                                       params=np.asarray(cams.params[c], dtype=np.float64)))
    sensor_cam_id = cams.camera_id[lay.sensor_camera]
    for r, (rid, members) in enumerate(zip(lay.rig_id, _groups(lay.sensor_rig, len(lay.rig_id)))):
        rig = pycolmap.Rig(rig_id=int(rid))
        rig.add_ref_sensor(_camera_sensor(sensor_cam_id[lay.rig_ref_sensor[r]]))
        for s in members:
            if s != lay.rig_ref_sensor[r]:
                rig.add_sensor(_camera_sensor(sensor_cam_id[s]),
                               _rigid3d(scene.sensor_from_rig.rotation[s], scene.sensor_from_rig.translation[s]))
        rec.add_rig(rig)

    rig_from_world = _shift_rig_from_world(scene.rig_from_world, scene.frame_posed, scene.origin)
    image_cam_id = cams.camera_id[scene.image_camera]
    for f, (fid, members) in enumerate(zip(lay.frame_id, _groups(lay.image_frame, lay.num_frames))):
        frame = pycolmap.Frame(frame_id=int(fid), rig_id=int(lay.rig_id[lay.frame_rig[f]]))
        if scene.frame_posed[f]:
            frame.rig_from_world = _rigid3d(rig_from_world.rotation[f], rig_from_world.translation[f])
        for i in members:
            frame.add_data_id(pycolmap.data_t(sensor_id=_camera_sensor(image_cam_id[i]), id=int(scene.image_id[i])))
        rec.add_frame(frame)
    for i in range(scene.num_images):
        image = pycolmap.Image(name=scene.image_name[i], keypoints=np.asarray(scene.keypoints[i], dtype=np.float64),
                               camera_id=int(image_cam_id[i]), image_id=int(scene.image_id[i]))
        image.frame_id = int(lay.frame_id[lay.image_frame[i]])
        rec.add_image(image)

    keep = scene.image_posed[scene.obs_image]
    if not np.all(keep):
        logger.warning("%d observations in unposed images left out of the tracks", int(np.sum(~keep)))
    obs = np.flatnonzero(keep)
    obs = obs[np.argsort(scene.obs_point[obs], kind="stable")]
    element_image, element_keypoint = scene.image_id[scene.obs_image[obs]], scene.obs_keypoint[obs]
    bounds = np.concatenate([[0], np.cumsum(np.bincount(scene.obs_point[obs], minlength=len(scene.point_id)))])
    points_world = scene.points_in_world + scene.origin
    cuts = np.unique(np.concatenate([[0], np.searchsorted(bounds, np.arange(0, bounds[-1], _TRACK_CHUNK), side="right") - 1,
                                     [len(scene.point_id)]]))
    for p0, p1 in zip(cuts[:-1].tolist(), cuts[1:].tolist()):   # the track elements of a chunk of points at a time
        lo = bounds[p0]
        elements = [pycolmap.TrackElement(a, b) for a, b in
                    zip(element_image[lo:bounds[p1]].tolist(), element_keypoint[lo:bounds[p1]].tolist())]
        for p, pid in zip(range(p0, p1), scene.point_id[p0:p1].tolist()):
            point = pycolmap.Point3D(xyz=points_world[p], color=scene.point_color[p],
                                     track=pycolmap.Track(elements[bounds[p] - lo:bounds[p + 1] - lo]))
            rec.add_point3D_with_id(pid, point)
    rec.update_point_3d_errors()
    return rec


_TRACK_CHUNK = 50_000   # track elements made at once (as Python objects, ~100 B each)


def _same_structure(a: Scene, b: Scene) -> bool:
    """The two scenes have the same images, rigs, sensors, frames, points and tracks (values aside)."""
    la, lb = a.layout, b.layout
    pairs = [(a.image_id, b.image_id), (a.image_camera, b.image_camera), (a.cameras.camera_id, b.cameras.camera_id),
             (la.rig_id, lb.rig_id), (la.rig_ref_sensor, lb.rig_ref_sensor), (la.sensor_rig, lb.sensor_rig),
             (la.sensor_camera, lb.sensor_camera), (la.frame_id, lb.frame_id), (la.image_sensor, lb.image_sensor),
             (la.image_frame, lb.image_frame), (a.frame_posed, b.frame_posed), (a.point_id, b.point_id),
             (a.obs_image, b.obs_image), (a.obs_point, b.obs_point), (a.obs_keypoint, b.obs_keypoint)]
    return all(x.shape == y.shape and np.array_equal(x, y) for x, y in pairs)


def updated_reconstruction(rec: pycolmap.Reconstruction, before: Scene, after: Scene) -> pycolmap.Reconstruction:
    """The Reconstruction of ``after``: a copy of ``rec`` (read as ``before``) with the cameras, sensor
    poses, frame poses and points of ``after`` set in place when the two scenes have the same structure
    (:func:`reconstruction_from_scene` otherwise); point errors updated. ``rec`` is not modified."""
    if not _same_structure(before, after):
        return reconstruction_from_scene(after)
    out = pycolmap.Reconstruction(rec)
    cams = after.cameras
    for c in range(len(cams)):
        camera = out.cameras[int(cams.camera_id[c])]
        if camera.model_name != cams.model[c]:
            camera.model = getattr(pycolmap.CameraModelId, cams.model[c])
        camera.params = np.asarray(cams.params[c], dtype=np.float64)
    lay = after.layout
    for r, rid in enumerate(lay.rig_id.tolist()):
        rig = out.rigs[rid]
        for s in np.flatnonzero(lay.sensor_rig == r):
            if s != lay.rig_ref_sensor[r]:
                rig.set_sensor_from_rig(_camera_sensor(cams.camera_id[lay.sensor_camera[s]]),
                                        _rigid3d(after.sensor_from_rig.rotation[s], after.sensor_from_rig.translation[s]))
    rig_from_world = _shift_rig_from_world(after.rig_from_world, after.frame_posed, after.origin)
    frames = out.frames
    for f in np.flatnonzero(after.frame_posed):
        frames[int(lay.frame_id[f])].rig_from_world = _rigid3d(rig_from_world.rotation[f], rig_from_world.translation[f])
    points = out.points3D
    for pid, xyz in zip(after.point_id.tolist(), after.points_in_world + after.origin):
        points[pid].xyz = xyz
    out.update_point_3d_errors()
    return out


def write_model_files(scene: Scene, folder: Path, *, text: bool = False) -> None:
    """Write cameras, images, points3D, rigs, frames (binary, or text) into an existing folder.

    COLMAP's writers keep registered frames and images only.
    """
    rec = reconstruction_from_scene(scene)
    _write(rec, Path(folder), text)


def _write(rec: pycolmap.Reconstruction, folder: Path, text: bool) -> None:
    dropped = rec.num_frames() - rec.num_reg_frames()
    if dropped:
        logger.warning("%d unposed frames (and their images) are not written (COLMAP keeps registered ones)", dropped)
    (rec.write_text if text else rec.write_binary)(str(folder))


def write_model(scene: Scene, out_dir: Path, *, text: bool = False, overwrite: bool = False,
                inputs: Sequence[Path] = ()) -> None:
    """Write the model atomically into ``out_dir`` (see ``output.output_folder``)."""
    rec = reconstruction_from_scene(scene)
    with output_folder(Path(out_dir), overwrite=overwrite, inputs=inputs) as tmp:
        _write(rec, tmp, text)
