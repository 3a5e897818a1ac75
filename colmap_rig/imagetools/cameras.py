"""The exact camera of every image of a refined output: calibration and parameter vector.

``refine`` writes the COLMAP model (a photogrammetric camera there is only its closest
FULL_OPENCV), ``cameras.yaml`` with the adjusted calibrations themselves (block values and, for
image-variant intrinsics, the values per image group) and ``image_groups.csv`` (which group each
image is in). :func:`image_cameras` puts them together: the camera an image was adjusted with.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from colmap_rig.camera.calibration import Calibration, ColmapCalibration, PhotogrammetricCalibration
from colmap_rig.config import CameraModelKind, load_options
from colmap_rig.csvtable import read_image_groups
from colmap_rig.errors import InputError
from colmap_rig.scene.types import Scene

logger = logging.getLogger(__name__)

CAMERAS_YAML = "cameras.yaml"
IMAGE_GROUPS_CSV = "image_groups.csv"


@dataclass(frozen=True)
class ImageCamera:
    """The camera of one image: ``calibration`` with ``params`` (P,); ``key`` names it (camera id and
    image group) — images with equal keys share the camera."""

    calibration: Calibration
    params: np.ndarray
    key: str


def nominal_pinhole(calibration: Calibration, params: np.ndarray) -> np.ndarray:
    """(4,) fx, fy, cx, cy [px] of the camera without its distortion (and affinity)."""
    p = np.asarray(params, dtype=np.float64)
    if isinstance(calibration, PhotogrammetricCalibration):
        s = calibration.pixel_size_mm
        return np.array([p[0] / s, p[0] / s, calibration.width / 2 + p[1] / s, calibration.height / 2 + p[2] / s])
    names = calibration.param_names
    f = [p[names.index(n)] for n in ("f", "fx", "fy") if n in names]
    fx, fy = (f[0], f[0]) if len(f) == 1 else (f[0], f[1])
    return np.array([fx, fy, p[names.index("cx")], p[names.index("cy")]])


def image_cameras(scene: Scene, refined: Path) -> list[ImageCamera]:
    """(I,) the camera of every image of ``scene`` (read from the refined folder ``refined``)."""
    refined = Path(refined)
    cams = scene.cameras
    entries = {}
    if (refined / CAMERAS_YAML).exists():
        entries = {int(e.camera_id): e for e in load_options(refined / CAMERAS_YAML).cameras
                   if e.camera_id != "all"}
    groups = read_image_groups(refined / IMAGE_GROUPS_CSV) if (refined / IMAGE_GROUPS_CSV).exists() else {}
    per_camera: list[tuple[Calibration, np.ndarray, dict]] = []
    for c in range(len(cams)):
        cid, w, h = int(cams.camera_id[c]), int(cams.width[c]), int(cams.height[c])
        entry = entries.get(cid)
        if entry is None or entry.model == CameraModelKind.COLMAP:
            calibration: Calibration = ColmapCalibration(cams.model[c], w, h)
            params = np.asarray(cams.params[c], dtype=np.float64).copy()
        else:
            calibration = PhotogrammetricCalibration(
                formulation=str(entry.model), pixel_size_mm=entry.pixel_size_mm or entry.sensor_size_mm[0] / w,
                width=w, height=h, radial=entry.radial, tangential=entry.tangential, affinity=str(entry.affinity))
            params = np.full(calibration.num_params, np.nan)
        if entry is not None:
            for name, value in entry.values.items():
                if name not in calibration.param_names:
                    raise InputError(refined / CAMERAS_YAML, f"camera {cid}: {name!r} is not a parameter of "
                                                             f"{calibration.name}")
                params[calibration.param_names.index(name)] = float(value)
        if not np.all(np.isfinite(params)):
            missing = [n for n, v in zip(calibration.param_names, params) if not np.isfinite(v)]
            raise InputError(refined / CAMERAS_YAML, f"camera {cid}: no value for {', '.join(missing)}")
        per_camera.append((calibration, params, dict(entry.image_values) if entry is not None else {}))

    out = []
    for i, name in enumerate(scene.image_name):
        c = int(scene.image_camera[i])
        calibration, params, image_values = per_camera[c]
        cid = int(cams.camera_id[c])
        group = groups.get(name)
        if image_values and group is None:
            raise InputError(refined / IMAGE_GROUPS_CSV, f"image {name!r} of camera {cid} (image-variant "
                                                         f"intrinsics) has no group")
        if group is not None and group in image_values:
            own = params.copy()
            for pname, value in image_values[group].items():
                own[calibration.param_names.index(pname)] = float(value)
            out.append(ImageCamera(calibration, own, f"camera {cid}, group {group}"))
        else:
            out.append(ImageCamera(calibration, params, f"camera {cid}"))
    return out
