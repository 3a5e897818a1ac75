"""Grouping images into rigs, sensors and exposures (frames).

Sources (at most one; none = the rigs and frames already in the model):
a COLMAP rig config (image prefixes), a ``frame_pattern`` regex with named groups ``sensor``
and ``frame``, or a ``frame_map`` CSV. A sensor is one camera (as in COLMAP): a camera shared
by several sensors is split, a sensor spread over several cameras is merged (``merge_cameras``)
or rejected. Images no source matches keep a trivial rig per camera, one frame per image,
unless their camera belongs to exactly one rig sensor: then each joins that rig as a partial
exposure (its own frame, only that sensor).
"""

from __future__ import annotations

import logging
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from colmap_rig.config import GroupingOptions
from colmap_rig.errors import InputError
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.scene.sources import FrameMapRow, RigConfigRig
from colmap_rig.scene.types import CameraTable, RigLayout, Scene

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class GivenRigPoses:
    """Initial relative orientations from a rig config (or the model's own rigs)."""

    sensor_from_rig: Rigid      # (S,) identity where not given
    given: np.ndarray           # (S,) bool: rotation and translation given for this sensor


@dataclass(frozen=True, kw_only=True)
class Grouping:
    """Result of ``group_images``: the new cameras, rig layout and initial relative orientations."""

    cameras: CameraTable        # after splitting / merging / replacement from the rig config
    image_camera: np.ndarray    # (I,) camera index into the new table
    layout: RigLayout           # new rigs/sensors/frames; frame ids 1..F, rig ids 1..R
    given: GivenRigPoses
    report: dict                # JSON-serialisable summary (see group_images)


@dataclass(frozen=True, kw_only=True)
class _Assignment:
    """What a source says: R0 rigs, S0 sensors (reference first in each rig), image → sensor/key."""

    source: str
    path: Path | None                    # file named in errors
    sensor_rig: np.ndarray               # (S0,) int64
    sensor_name: tuple[str, ...]         # (S0,)
    rig_ref_sensor: np.ndarray           # (R0,) int64
    image_sensor: np.ndarray             # (I,) int64, -1 = unmatched
    image_key: tuple[str, ...]           # (I,) exposure key ("" where unmatched)
    sensor_from_rig: Rigid               # (S0,)
    pose_given: np.ndarray               # (S0,) bool
    intrinsics: tuple[tuple[str, tuple[float, ...]] | None, ...]  # (S0,) replacement (model, params)


def group_images(scene: Scene, options: GroupingOptions, *, rig_config: Sequence[RigConfigRig] | None = None,
                 frame_map: Sequence[FrameMapRow] | None = None) -> Grouping:
    """Group the scene's images into rigs and exposures from the source in ``options``.

    The files named in ``options`` are read by the caller (``colmap_rig.io``) and passed parsed
    (``rig_config``, ``frame_map``); the paths in ``options`` name them in errors. A parsed rig
    config may come without a path (the Python API).

    Returns the new CameraTable, ``image_camera (I,)``, RigLayout (rig ids 1..R, frame ids
    1..F), the given relative orientations (S,) and a JSON-serialisable report: source, rigs,
    sensors (name, rig_id, camera_id, num_images, is_reference), num_exposures,
    exposures_missing_sensors [{frame, frame_id, rig_id, missing}], unmatched_images,
    joined_images, camera_splits {old_id: [new ids]}, camera_merges, replaced_intrinsics.
    """
    if (options.rig_config is not None and rig_config is None) or (options.frame_map is not None and frame_map is None):
        raise ValueError("pass the parsed rig_config / frame_map of the files named in options")
    if options.ref_sensor is not None and options.frame_pattern is None and frame_map is None:
        raise InputError(None, "--ref-sensor applies to --frame-pattern and --frame-map only "
                               "(a rig config names its ref_sensor; a model's rigs have theirs)")
    if rig_config is not None:
        assignment = _from_rig_config(scene, rig_config, options.rig_config)
    elif options.frame_pattern is not None:
        assignment = _from_pattern(scene, options.frame_pattern, options.ref_sensor)
    elif frame_map is not None:
        assignment = _from_frame_map(scene, frame_map, options.frame_map, options.ref_sensor)
    else:
        assignment = None
    grouping = _from_model(scene) if assignment is None else _build(scene, assignment, options.merge_cameras)
    rep = grouping.report
    logger.info("grouping from %s: %d rigs, %d sensors, %d exposures (%d missing sensors), %d unmatched images",
                rep["source"], len(rep["rigs"]), len(rep["sensors"]), rep["num_exposures"],
                len(rep["exposures_missing_sensors"]), len(rep["unmatched_images"]))
    return grouping


# ---------------------------------------------------------------- sources


def _from_model(scene: Scene) -> Grouping:
    lay = scene.layout
    given = GivenRigPoses(sensor_from_rig=scene.sensor_from_rig, given=~lay.sensor_is_ref)
    report = _report(scene, scene.cameras, lay, source="model", matched=np.ones(scene.num_images, bool),
                     joined=np.zeros(scene.num_images, bool), splits={}, merges=[], replaced=[])
    return Grouping(cameras=scene.cameras, image_camera=scene.image_camera.copy(), layout=lay,
                    given=given, report=report)


def _from_rig_config(scene: Scene, rigs: Sequence[RigConfigRig], path: Path | None) -> _Assignment:
    names = np.array(scene.image_name, dtype=str)
    sensor_rig, sensor_name, refs, poses, given, intrinsics = [], [], [], [], [], []
    for r, rig in enumerate(rigs):
        ref = rig.ref_index
        order = [ref] + [k for k in range(len(rig.cameras)) if k != ref]
        refs.append(len(sensor_name))
        for k in order:
            cam = rig.cameras[k]
            sensor_rig.append(r)
            sensor_name.append(cam.image_prefix)
            given.append(cam.has_pose and not cam.ref_sensor)
            poses.append((cam.cam_from_rig_rotation, cam.cam_from_rig_translation) if given[-1]
                         else ((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
            intrinsics.append(None if cam.camera_model_name is None
                              else (cam.camera_model_name, cam.camera_params))
    # (I, S0) prefix matches
    hits = np.stack([np.char.startswith(names, p) for p in sensor_name], axis=1) if len(names) \
        else np.zeros((0, len(sensor_name)), bool)
    multi = np.flatnonzero(hits.sum(axis=1) > 1)
    if multi.size:
        i = int(multi[0])
        a, b = (sensor_name[k] for k in np.flatnonzero(hits[i])[:2])
        raise InputError(path, f"image {scene.image_name[i]!r} matches two prefixes, {a!r} and {b!r}")
    image_sensor = np.where(hits.any(axis=1), hits.argmax(axis=1), -1).astype(np.int64)
    keys = tuple(name[len(sensor_name[s]):] if s >= 0 else "" for name, s in zip(scene.image_name, image_sensor))
    q = np.array([p[0] for p in poses], dtype=float).reshape(-1, 4)
    t = np.array([p[1] for p in poses], dtype=float).reshape(-1, 3)
    return _Assignment(source="rig_config", path=path, sensor_rig=np.array(sensor_rig, np.int64),
                       sensor_name=tuple(sensor_name), rig_ref_sensor=np.array(refs, np.int64),
                       image_sensor=image_sensor, image_key=keys, sensor_from_rig=Rigid.from_quat_wxyz(q, t),
                       pose_given=np.array(given, bool), intrinsics=tuple(intrinsics))


def _from_pattern(scene: Scene, pattern: str, ref_sensor: str | None) -> _Assignment:
    where = f"--frame-pattern {pattern!r}"
    try:
        rx = re.compile(pattern)
    except re.error as exc:
        raise InputError(None, f"{where} does not compile: {exc}") from None
    missing = [g for g in ("sensor", "frame") if g not in rx.groupindex]
    if missing:
        raise InputError(None, f"{where} lacks the named group(s) {', '.join(missing)} "
                               f"(write them as (?P<sensor>...) and (?P<frame>...))")
    labels: list[tuple[str, str, str] | None] = []
    for name in scene.image_name:
        m = rx.fullmatch(name)
        if m is None or m["sensor"] is None or m["frame"] is None:
            labels.append(None)
            continue
        if not m["sensor"] or not m["frame"]:
            raise InputError(None, f"{where}: image {name!r} gives an empty "
                                   f"{'sensor' if not m['sensor'] else 'frame'} group")
        labels.append(("", m["sensor"], m["frame"]))
    return _from_labels(scene, labels, ref_sensor, source="frame_pattern", path=None, where=where,
                        qualify=False)


def _from_frame_map(scene: Scene, rows: Sequence[FrameMapRow], path: Path | None,
                    ref_sensor: str | None) -> _Assignment:
    index = {name: i for i, name in enumerate(scene.image_name)}
    labels: list[tuple[str, str, str] | None] = [None] * scene.num_images
    for row in rows:
        i = index.get(row.image_name)
        if i is None:
            raise InputError(path, f"line {row.line}: image {row.image_name!r} is not in the model")
        labels[i] = (row.rig or "", row.sensor, row.frame)
    return _from_labels(scene, labels, ref_sensor, source="frame_map", path=path, where="frame map",
                        qualify=rows[0].rig is not None)


def _from_labels(scene: Scene, labels: list, ref_sensor: str | None, *, source: str, path: Path | None,
                 where: str, qualify: bool) -> _Assignment:
    """Rigs and sensors from (rig, sensor, frame) labels per image (None = unmatched).

    Rigs and sensors in sorted order; the reference (``ref_sensor`` or the sensor with the most
    images, ties → first in sorted order) first in each rig. With a rig column (``qualify``)
    sensors are named "rig/sensor"."""
    matched = [i for i, lab in enumerate(labels) if lab is not None]
    if not matched:
        raise InputError(path, f"{where}: no image matches")
    pairs = sorted({labels[i][:2] for i in matched})
    counts: dict[tuple[str, str], int] = dict.fromkeys(pairs, 0)
    for i in matched:
        counts[labels[i][:2]] += 1
    rig_labels = sorted({rig for rig, _ in pairs})
    sensor_index: dict[tuple[str, str], int] = {}
    sensor_rig, sensor_name, refs = [], [], []
    for r, rig in enumerate(rig_labels):
        sensors = [s for g, s in pairs if g == rig]
        if ref_sensor is not None:
            if ref_sensor not in sensors:
                rig_text = f" of rig {rig!r}" if qualify else ""
                raise InputError(path, f"--ref-sensor {ref_sensor!r} is not a sensor{rig_text} "
                                       f"({where}; sensors: {', '.join(sensors)})")
            ref = ref_sensor
        else:
            n = np.array([counts[(rig, s)] for s in sensors])
            ref = sensors[int(np.argmax(n))]
        refs.append(len(sensor_name))
        for s in [ref] + [s for s in sensors if s != ref]:
            sensor_index[(rig, s)] = len(sensor_name)
            sensor_rig.append(r)
            sensor_name.append(f"{rig}/{s}" if qualify else s)
    image_sensor = np.array([-1 if lab is None else sensor_index[lab[:2]] for lab in labels], np.int64)
    keys = tuple("" if lab is None else lab[2] for lab in labels)
    S0 = len(sensor_name)
    return _Assignment(source=source, path=path, sensor_rig=np.array(sensor_rig, np.int64),
                       sensor_name=tuple(sensor_name), rig_ref_sensor=np.array(refs, np.int64),
                       image_sensor=image_sensor, image_key=keys, sensor_from_rig=Rigid.identity(S0),
                       pose_given=np.zeros(S0, bool), intrinsics=(None,) * S0)


# ---------------------------------------------------------------- building the layout


def _build(scene: Scene, a: _Assignment, merge_cameras: bool) -> Grouping:
    cams = scene.cameras
    C, I, S0, R0 = len(cams), scene.num_images, len(a.sensor_rig), len(a.rig_ref_sensor)
    cam = scene.image_camera
    names = scene.image_name
    s = a.image_sensor
    matched = s >= 0

    empty = np.flatnonzero(np.bincount(s[matched], minlength=S0) == 0)
    if empty.size:
        raise InputError(a.path, f"sensor {a.sensor_name[empty[0]]!r} has no images")

    # exposures of the matched images: (rig, key) sorted by rig then key
    m_idx = np.flatnonzero(matched)
    key_code = np.unique(np.array([a.image_key[i] for i in m_idx], dtype=str), return_inverse=True)[1]
    rig_key, m_frame = np.unique(np.stack([a.sensor_rig[s[m_idx]], key_code.ravel()], axis=1),
                                 axis=0, return_inverse=True)
    m_frame = m_frame.ravel()
    m_key = {int(f): a.image_key[i] for f, i in zip(m_frame, m_idx)}
    _, pair, pair_count = np.unique(np.stack([m_frame, s[m_idx]], axis=1), axis=0,
                                    return_inverse=True, return_counts=True)
    pair = pair.ravel()
    if np.any(pair_count > 1):
        both = m_idx[pair == np.flatnonzero(pair_count > 1)[0]][:2]
        raise InputError(a.path, f"images {names[both[0]]!r} and {names[both[1]]!r} are both sensor "
                                 f"{a.sensor_name[s[both[0]]]!r} in exposure {a.image_key[both[0]]!r}")

    # unmatched images join the one sensor that uses their camera, if there is exactly one
    cam_sensor_pairs = np.unique(np.stack([cam[m_idx], s[m_idx]], axis=1), axis=0)
    n_sensors_of_cam = np.bincount(cam_sensor_pairs[:, 0], minlength=C)
    single_sensor = np.full(C, -1, np.int64)
    one = n_sensors_of_cam[cam_sensor_pairs[:, 0]] == 1
    single_sensor[cam_sensor_pairs[one, 0]] = cam_sensor_pairs[one, 1]
    image_sensor = s.copy()
    join_to = np.where(matched, -1, single_sensor[cam])
    joined = join_to >= 0
    image_sensor[joined] = join_to[joined]
    trivial = image_sensor < 0

    cameras, image_camera, sensor_camera, splits, merges, replaced = _sensor_cameras(
        scene, a, image_sensor, n_sensors_of_cam, merge_cameras)

    # trivial rigs: one per camera of the trivial images, by camera id; one frame per image
    t_idx = np.flatnonzero(trivial)
    t_cams = np.unique(image_camera[t_idx])
    t_cams = t_cams[np.argsort(cameras.camera_id[t_cams], kind="stable")]
    R = R0 + len(t_cams)
    t_rank = np.empty(len(cameras), np.int64)
    t_rank[t_cams] = np.arange(len(t_cams))
    layout_sensor = image_sensor.copy()
    layout_sensor[t_idx] = S0 + t_rank[image_camera[t_idx]]
    sensor_rig = np.concatenate([a.sensor_rig, R0 + np.arange(len(t_cams))])
    sensor_camera = np.concatenate([sensor_camera, t_cams]).astype(np.int64)
    sensor_name = a.sensor_name + tuple(f"camera {int(cameras.camera_id[c])}" for c in t_cams)

    # frames: matched exposures, then one per joined image (by name), then one per trivial image
    j_idx = np.flatnonzero(joined)
    j_idx = j_idx[np.argsort(np.array([names[i] for i in j_idx], dtype=str), kind="stable")] if j_idx.size else j_idx
    F_m = len(rig_key)
    frame_rig = np.concatenate([rig_key[:, 0], a.sensor_rig[image_sensor[j_idx]],
                                sensor_rig[layout_sensor[t_idx]]]).astype(np.int64)
    frame_name = tuple(m_key[f] for f in range(F_m)) + tuple(names[i] for i in j_idx) \
        + tuple(names[i] for i in t_idx)
    image_frame_unsorted = np.empty(I, np.int64)
    image_frame_unsorted[m_idx] = m_frame
    image_frame_unsorted[j_idx] = F_m + np.arange(len(j_idx))
    image_frame_unsorted[t_idx] = F_m + len(j_idx) + np.arange(len(t_idx))
    order = np.argsort(frame_rig, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))

    layout = RigLayout(
        rig_id=np.arange(1, R + 1, dtype=np.int64),
        rig_ref_sensor=np.concatenate([a.rig_ref_sensor, S0 + np.arange(len(t_cams))]).astype(np.int64),
        sensor_rig=sensor_rig.astype(np.int64), sensor_camera=sensor_camera, sensor_name=sensor_name,
        frame_id=np.arange(1, len(order) + 1, dtype=np.int64), frame_rig=frame_rig[order],
        frame_name=tuple(frame_name[f] for f in order),
        image_sensor=layout_sensor, image_frame=rank[image_frame_unsorted])
    given = GivenRigPoses(
        sensor_from_rig=Rigid.concatenate([a.sensor_from_rig, Rigid.identity(len(t_cams))]),
        given=np.concatenate([a.pose_given, np.zeros(len(t_cams), bool)]))
    report = _report(scene, cameras, layout, source=a.source, matched=matched, joined=joined,
                     splits=splits, merges=merges, replaced=replaced)
    return Grouping(cameras=cameras, image_camera=image_camera, layout=layout, given=given, report=report)


def _sensor_cameras(scene: Scene, a: _Assignment, image_sensor: np.ndarray, n_sensors_of_cam: np.ndarray,
                    merge_cameras: bool):
    """One camera per sensor: keep, split (shared camera → a new one per sensor) or merge
    (median intrinsics); then the rig config's intrinsics replace the sensor's.

    Returns the new CameraTable, image_camera (I,), sensor_camera (S0,), and report entries."""
    cams = scene.cameras
    cam = scene.image_camera
    S0 = len(a.sensor_rig)
    ids = list(map(int, cams.camera_id))
    models, widths, heights = list(cams.model), list(map(int, cams.width)), list(map(int, cams.height))
    params = [np.array(p, dtype=np.float64) for p in cams.params]
    next_id = max(ids, default=0) + 1
    sensor_camera = np.empty(S0, np.int64)
    splits: dict[str, list[int]] = {}
    merges: list[dict] = []
    replaced: list[dict] = []

    def add_camera(model: str, width: int, height: int, p: np.ndarray) -> int:
        nonlocal next_id
        ids.append(next_id)
        models.append(model)
        widths.append(width)
        heights.append(height)
        params.append(p)
        next_id += 1
        return len(ids) - 1

    for k in range(S0):
        imgs = np.flatnonzero(image_sensor == k)
        used, inverse = np.unique(cam[imgs], return_inverse=True)
        name = a.sensor_name[k]
        if used.size == 1 and n_sensors_of_cam[used[0]] == 1:
            sensor_camera[k] = used[0]
        elif used.size == 1:
            c = int(used[0])
            sensor_camera[k] = add_camera(models[c], widths[c], heights[c], params[c].copy())
            splits.setdefault(str(ids[c]), []).append(ids[sensor_camera[k]])
        else:
            used_ids = [ids[c] for c in used]
            if not merge_cameras:
                shown = ", ".join(map(str, used_ids[:8])) + (", ..." if used.size > 8 else "")
                raise InputError(a.path, f"sensor {name!r} has images with {used.size} cameras (ids {shown}); "
                                         f"a sensor is one camera in COLMAP: pass --merge-cameras "
                                         "(grouping.merge_cameras: true) to merge them")
            kinds = {(models[c], widths[c], heights[c]) for c in used}
            if len(kinds) > 1:
                shown = "; ".join(f"{m} {w}x{h}" for m, w, h in sorted(kinds))
                raise InputError(a.path, f"sensor {name!r}: cannot merge cameras of different model or size ({shown})")
            per_image = np.stack([params[c] for c in used])[inverse.ravel()]     # (n, P)
            median = np.median(per_image, axis=0)
            dev = np.abs(per_image - median)
            c0 = int(used[0])
            sensor_camera[k] = add_camera(models[c0], widths[c0], heights[c0], median)
            merges.append({"sensor": name, "camera_id": ids[sensor_camera[k]], "old_camera_ids": used_ids,
                           "model": models[c0], "num_images": int(imgs.size),
                           "median": median.tolist(), "mad": np.median(dev, axis=0).tolist(),
                           "max_deviation": dev.max(axis=0).tolist()})
        if a.intrinsics[k] is not None:
            c = int(sensor_camera[k])
            model, new = a.intrinsics[k]
            replaced.append({"sensor": name, "camera_id": ids[c], "old_model": models[c],
                             "old_params": params[c].tolist(), "model": model, "params": list(new)})
            models[c], params[c] = model, np.array(new, dtype=np.float64)

    # drop original cameras that no image uses any more (split or merged away)
    new_image_camera = cam.copy()
    on_sensor = image_sensor >= 0
    new_image_camera[on_sensor] = sensor_camera[image_sensor[on_sensor]]
    C = len(cams)
    used_before = np.zeros(C, bool)
    used_before[cam] = True
    used_after = np.zeros(len(ids), bool)
    used_after[new_image_camera] = True
    keep = np.concatenate([~used_before | used_after[:C], np.ones(len(ids) - C, bool)])
    remap = np.cumsum(keep) - 1
    kept = np.flatnonzero(keep)
    table = CameraTable(camera_id=np.array(ids, np.int64)[kept], model=tuple(models[c] for c in kept),
                        width=np.array(widths, np.int64)[kept], height=np.array(heights, np.int64)[kept],
                        params=tuple(params[c] for c in kept))
    return table, remap[new_image_camera], remap[sensor_camera], splits, merges, replaced


# ---------------------------------------------------------------- report


def _report(scene: Scene, cameras: CameraTable, layout: RigLayout, *, source: str, matched: np.ndarray,
            joined: np.ndarray, splits: dict, merges: list, replaced: list) -> dict:
    """JSON-serialisable summary of a grouping."""
    S, F = layout.num_sensors, layout.num_frames
    is_ref = layout.sensor_is_ref
    n_img = np.bincount(layout.image_sensor, minlength=S)
    n_frames = np.bincount(layout.frame_rig, minlength=len(layout.rig_id))
    # frames holding fewer sensors than their rig has
    frame_sensor = np.unique(np.stack([layout.image_frame, layout.image_sensor], axis=1), axis=0)
    n_present = np.bincount(frame_sensor[:, 0], minlength=F)
    n_rig_sensors = np.bincount(layout.sensor_rig, minlength=len(layout.rig_id))
    rig_sensors = np.split(np.argsort(layout.sensor_rig, kind="stable"), np.cumsum(n_rig_sensors)[:-1])
    short = np.flatnonzero(n_present < n_rig_sensors[layout.frame_rig])
    present = {int(f): set() for f in short}
    for f, k in frame_sensor[np.isin(frame_sensor[:, 0], short)]:
        present[int(f)].add(int(k))
    rigs = [{"rig_id": int(layout.rig_id[r]),
             "sensors": [layout.sensor_name[k] for k in rig_sensors[r]],
             "ref_sensor": layout.sensor_name[layout.rig_ref_sensor[r]],
             "num_exposures": int(n_frames[r])} for r in range(len(layout.rig_id))]
    sensors = [{"name": layout.sensor_name[k], "rig_id": int(layout.rig_id[layout.sensor_rig[k]]),
                "camera_id": int(cameras.camera_id[layout.sensor_camera[k]]), "num_images": int(n_img[k]),
                "is_reference": bool(is_ref[k])} for k in range(S)]
    incomplete = [{"frame": layout.frame_name[f], "frame_id": int(layout.frame_id[f]),
                   "rig_id": int(layout.rig_id[layout.frame_rig[f]]),
                   "missing": [layout.sensor_name[k] for k in rig_sensors[layout.frame_rig[f]]
                               if k not in present[int(f)]]}
                  for f in short]
    return {
        "source": source,
        "rigs": rigs,
        "sensors": sensors,
        "num_exposures": int(F),
        "exposures_missing_sensors": incomplete,
        "unmatched_images": [scene.image_name[i] for i in np.flatnonzero(~matched)],
        "joined_images": [{"image": scene.image_name[i], "sensor": layout.sensor_name[layout.image_sensor[i]]}
                          for i in np.flatnonzero(joined)],
        "camera_splits": splits,
        "camera_merges": merges,
        "replaced_intrinsics": replaced,
    }
