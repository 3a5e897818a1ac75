"""COLMAP rig config JSON (``colmap rig_configurator`` format): strict reading and writing.

The file is a list of rigs, each ``{"cameras": [camera, ...]}``; a camera is
``{"image_prefix", "ref_sensor", "cam_from_rig_rotation" [w,x,y,z], "cam_from_rig_translation",
"camera_model_name", "camera_params"}``. Unlike COLMAP, the reference camera need not be first,
a rotation without a translation (or the reverse) is an error, and so are unknown keys.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np

from colmap_rig.errors import InputError
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.scene.sources import RigConfigCamera, RigConfigRig
from colmap_rig.scene.types import CameraTable, RigLayout

logger = logging.getLogger(__name__)

_CAMERA_KEYS = ("image_prefix", "ref_sensor", "cam_from_rig_rotation", "cam_from_rig_translation",
                "camera_model_name", "camera_params")


def _num_model_params(model_name: str) -> int | None:
    """Number of parameters of a COLMAP camera model, None if the name is unknown."""
    import pycolmap

    if model_name not in pycolmap.CameraModelId.__members__ or model_name == "INVALID":
        return None
    return len(pycolmap.Camera.create_from_model_name(0, model_name, 1.0, 1, 1).params)


def _numbers(value, n: int | None, fail) -> tuple[float, ...]:
    if not isinstance(value, list) or (n is not None and len(value) != n):
        fail(f"must be a list of {n} numbers" if n is not None else "must be a list of numbers")
    if any(isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in value):
        fail("must contain finite numbers only")
    return tuple(float(v) for v in value)


def _parse_camera(data, where: str, path) -> RigConfigCamera:
    def fail(problem: str):
        raise InputError(path, f"{where}: {problem}")

    if not isinstance(data, dict):
        fail("must be an object")
    unknown = sorted(set(data) - set(_CAMERA_KEYS))
    if unknown:
        fail(f"unknown key {unknown[0]!r} (allowed: {', '.join(_CAMERA_KEYS)})")
    prefix = data.get("image_prefix")
    if not isinstance(prefix, str) or not prefix:
        fail("image_prefix must be a non-empty string")
    ref = data.get("ref_sensor", False)
    if not isinstance(ref, bool):
        fail("ref_sensor must be true or false")

    has_rot, has_trans = "cam_from_rig_rotation" in data, "cam_from_rig_translation" in data
    if has_rot != has_trans:
        given, missing = ("cam_from_rig_rotation", "cam_from_rig_translation")[:: 1 if has_rot else -1]
        fail(f"{given} given without {missing} (give both or neither)")
    rotation = translation = None
    if has_rot:
        q = np.array(_numbers(data["cam_from_rig_rotation"], 4,
                              lambda p: fail(f"cam_from_rig_rotation {p} [w, x, y, z]")))
        norm = np.linalg.norm(q)
        if norm < 1e-12:
            fail("cam_from_rig_rotation is a zero quaternion")
        rotation = tuple(float(v) for v in q / norm)
        translation = _numbers(data["cam_from_rig_translation"], 3,
                               lambda p: fail(f"cam_from_rig_translation {p}"))
        if ref and (abs(abs(rotation[0]) - 1.0) > 1e-9 or max(map(abs, translation)) > 1e-12):
            fail("the reference sensor's cam_from_rig must be the identity (or left out)")

    has_model, has_params = "camera_model_name" in data, "camera_params" in data
    if has_model != has_params:
        fail("camera_model_name and camera_params must be given together")
    model = params = None
    if has_model:
        model = data["camera_model_name"]
        if not isinstance(model, str):
            fail("camera_model_name must be a string")
        n = _num_model_params(model)
        if n is None:
            fail(f"unknown camera_model_name {model!r}")
        params = _numbers(data["camera_params"], n, lambda p: fail(f"camera_params for {model} {p}"))
    return RigConfigCamera(image_prefix=prefix, ref_sensor=ref, cam_from_rig_rotation=rotation,
                           cam_from_rig_translation=translation, camera_model_name=model,
                           camera_params=params)


def rig_config_dict(rig) -> dict:
    """One rig of ``pycolmap.read_rig_config`` (a ``pycolmap.RigConfig``) as the JSON object COLMAP's
    file holds: image_prefix, ref_sensor, cam_from_rig ([w, x, y, z], translation), camera."""
    if not hasattr(rig, "cameras"):
        raise InputError("rig config", f"a rig must be an object with key 'cameras' or a pycolmap.RigConfig, "
                                       f"not {type(rig).__name__}")
    cameras = []
    for cam in rig.cameras:
        entry: dict = {"image_prefix": cam.image_prefix}
        if cam.ref_sensor:
            entry["ref_sensor"] = True
        if cam.cam_from_rig is not None:
            x, y, z, w = (float(v) for v in cam.cam_from_rig.rotation.quat)     # pycolmap: [x, y, z, w]
            entry["cam_from_rig_rotation"] = [w, x, y, z]
            entry["cam_from_rig_translation"] = [float(v) for v in cam.cam_from_rig.translation]
        if cam.camera is not None:
            entry["camera_model_name"] = cam.camera.model.name
            entry["camera_params"] = [float(v) for v in cam.camera.params]
        cameras.append(entry)
    return {"cameras": cameras}


def read_rig_config(path_or_list: str | Path | list) -> list[RigConfigRig]:
    """Read and validate a rig config (a JSON file, or its already-parsed list of rigs: JSON objects
    or the ``pycolmap.RigConfig`` objects of ``pycolmap.read_rig_config``).

    Errors (InputError naming the file, rig and camera index): JSON syntax, wrong types,
    unknown keys, not exactly one ref_sensor per rig, rotation without translation (or the
    reverse), intrinsics of the wrong length, an image_prefix used twice.
    """
    if isinstance(path_or_list, (list, tuple)):
        path, data = "rig config", [rig if isinstance(rig, dict) else rig_config_dict(rig) for rig in path_or_list]
    else:
        path = Path(path_or_list)
        try:
            text = path.read_text(encoding="utf-8-sig")
        except OSError as exc:
            raise InputError(path, f"cannot read rig config: {exc.strerror}") from None
        except UnicodeDecodeError:
            raise InputError(path, "the rig config is not UTF-8 text") from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(path, f"invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    if not isinstance(data, list) or not data:
        raise InputError(path, "a rig config must be a non-empty list of rigs")

    rigs: list[RigConfigRig] = []
    seen: dict[str, str] = {}
    for r, rig in enumerate(data):
        if not isinstance(rig, dict):
            raise InputError(path, f"rig {r}: must be an object with key 'cameras'")
        unknown = sorted(set(rig) - {"cameras"})
        if unknown:
            raise InputError(path, f"rig {r}: unknown key {unknown[0]!r} (allowed: cameras)")
        cams = rig.get("cameras")
        if not isinstance(cams, list) or not cams:
            raise InputError(path, f"rig {r}: cameras must be a non-empty list")
        parsed = tuple(_parse_camera(cam, f"rig {r} camera {k}", path) for k, cam in enumerate(cams))
        refs = [k for k, cam in enumerate(parsed) if cam.ref_sensor]
        if len(refs) != 1:
            raise InputError(path, f"rig {r}: needs exactly one camera with ref_sensor true, found {len(refs)}")
        for k, cam in enumerate(parsed):
            where = f"rig {r} camera {k}"
            if cam.image_prefix in seen:
                raise InputError(path, f"{where}: image_prefix {cam.image_prefix!r} already used by {seen[cam.image_prefix]}")
            seen[cam.image_prefix] = where
        rigs.append(RigConfigRig(cameras=parsed))
    logger.debug("read %d rigs from %s", len(rigs), path)
    return rigs


def write_rig_config(path: Path, layout: RigLayout, cameras: CameraTable, sensor_from_rig: Rigid,
                     *, with_poses: bool = True) -> None:
    """Write the layout's rigs in COLMAP's format, readable by ``pycolmap.read_rig_config``.

    One entry per rig, reference sensor first; ``image_prefix`` is the sensor name; every
    camera carries ``camera_model_name``/``camera_params``; non-reference sensors carry
    ``cam_from_rig`` ([w, x, y, z] and translation) when ``with_poses``. sensor_from_rig (S,).
    """
    path = Path(path)
    if len(sensor_from_rig) != layout.num_sensors:
        raise ValueError(f"len(sensor_from_rig)={len(sensor_from_rig)} but expected {layout.num_sensors}")
    quats = sensor_from_rig.quat_wxyz()
    out = []
    for r in range(len(layout.rig_id)):
        ref = int(layout.rig_ref_sensor[r])
        others = [int(s) for s in np.flatnonzero(layout.sensor_rig == r) if s != ref]
        entries = []
        for s in [ref, *others]:
            c = int(layout.sensor_camera[s])
            entry = {"image_prefix": layout.sensor_name[s]}
            if s == ref:
                entry["ref_sensor"] = True
            elif with_poses:
                entry["cam_from_rig_rotation"] = [float(v) for v in quats[s]]
                entry["cam_from_rig_translation"] = [float(v) for v in sensor_from_rig.translation[s]]
            entry["camera_model_name"] = cameras.model[c]
            entry["camera_params"] = [float(v) for v in cameras.params[c]]
            entries.append(entry)
        out.append({"cameras": entries})
    # callers write into an io.output.output_folder, which makes the whole output atomic
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2) + "\n")
    logger.info("wrote %d rigs to %s", len(out), path)
