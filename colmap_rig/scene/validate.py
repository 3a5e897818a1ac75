"""What a model says, checked before anything is adjusted: one InputError naming the file and the record.

Cameras of a positive size (at most ``MAX_IMAGE_SIZE`` px a side) with finite parameters, finite
poses, finite points of a plausible magnitude, finite image points, unique non-empty image
names. Points merely far from the
block (near-parallel rays) are the adjustment's business, not refused here; only magnitudes no
float64 adjustment can use are: a point farther from the block than ``MAX_RELATIVE_DISTANCE``
times the block's extent subtends less than 1e-8 rad of parallax over the block (1e-4 px at a
focal length of 10⁴ px), and coordinates beyond ``MAX_COORDINATE`` keep no sub-unit precision.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from colmap_rig.errors import InputError
from colmap_rig.scene.types import Scene

MAX_RELATIVE_DISTANCE = 1e8
MAX_COORDINATE = 1e12
MAX_IMAGE_SIZE = 1_000_000   # pixels per side: ten times the widest stitched panoramas


def _first(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def validate_scene(scene: Scene, files: Mapping[str, Path | None]) -> None:
    """Refuse a scene no adjustment can start from; ``files`` names the source of each part
    (keys cameras, images, rigs, frames, points3D; None for an in-memory model)."""
    cams = scene.cameras
    bad = (cams.width <= 0) | (cams.height <= 0) | (cams.width > MAX_IMAGE_SIZE) | (cams.height > MAX_IMAGE_SIZE)
    if bad.any():
        c = _first(bad)
        raise InputError(files.get("cameras"), f"camera {cams.camera_id[c]}: image size {cams.width[c]}×"
                                               f"{cams.height[c]} (must be positive, at most {MAX_IMAGE_SIZE} px)")
    for c, p in enumerate(cams.params):
        if not np.all(np.isfinite(p)):
            raise InputError(files.get("cameras"), f"camera {cams.camera_id[c]}: parameters {p.tolist()} are not "
                                                   f"all finite")
    _check_names(scene, files.get("images"))
    s2r = scene.sensor_from_rig
    bad = ~(np.isfinite(s2r.rotation).all(axis=(1, 2)) & np.isfinite(s2r.translation).all(axis=1))
    if bad.any():
        s = _first(bad)
        cam = cams.camera_id[scene.layout.sensor_camera[s]]
        raise InputError(files.get("rigs"), f"rig {scene.layout.rig_id[scene.layout.sensor_rig[s]]}: camera {cam}'s "
                                            f"sensor_from_rig is not finite")
    r2w = scene.rig_from_world
    bad = scene.frame_posed & ~(np.isfinite(r2w.rotation).all(axis=(1, 2)) & np.isfinite(r2w.translation).all(axis=1))
    if bad.any():
        raise InputError(files.get("frames"), f"frame {scene.layout.frame_id[_first(bad)]}: rig_from_world is not "
                                              f"finite (NaN or infinite rotation or translation)")
    bad = ~np.isfinite(scene.points_in_world).all(axis=1)
    if bad.any():
        p = _first(bad)
        raise InputError(files.get("points3D"), f"3D point {scene.point_id[p]}: coordinates "
                                                f"{scene.points_in_world[p].tolist()} are not finite")
    bad = ~np.isfinite(scene.obs_xy).all(axis=1)
    if bad.any():
        o = _first(bad)
        raise InputError(files.get("images"), f"image {scene.image_id[scene.obs_image[o]]}: point2D "
                                              f"{scene.obs_keypoint[o]} at {scene.obs_xy[o].tolist()} is not finite")
    _check_magnitudes(scene, files)


def _check_names(scene: Scene, images_file: Path | None) -> None:
    names = np.array(scene.image_name, dtype=object)
    empty = names == ""
    if empty.any():
        raise InputError(images_file, f"image {scene.image_id[_first(empty)]} has an empty name")
    order = np.argsort(names, kind="stable")
    same = names[order][1:] == names[order][:-1]
    if same.any():
        k = _first(same)
        a, b = scene.image_id[order[k]], scene.image_id[order[k + 1]]
        raise InputError(images_file, f"images {a} and {b} are both named {names[order[k]]!r} (image names must "
                                      f"be unique)")


def _check_magnitudes(scene: Scene, files: Mapping[str, Path | None]) -> None:
    """Points and projection centres within MAX_COORDINATE and MAX_RELATIVE_DISTANCE × the block extent."""
    centres = scene.cam_from_world().target_origin_in_source()[scene.image_posed]
    points = scene.points_in_world
    for what, xyz, file, ids in (("3D point", points, files.get("points3D"), scene.point_id),
                                 ("projection centre of image", centres, files.get("frames"),
                                  scene.image_id[scene.image_posed])):
        bad = np.abs(xyz + scene.origin).max(axis=1, initial=0.0) > MAX_COORDINATE if len(xyz) else np.zeros(0, bool)
        if bad.any():
            k = _first(bad)
            raise InputError(file, f"{what} {ids[k]} at {(xyz[k] + scene.origin).tolist()}: coordinates beyond "
                                   f"{MAX_COORDINATE:g} model units cannot be adjusted")
    ref = centres if len(centres) > 1 else points
    if len(ref) == 0:
        return
    middle = np.median(ref, axis=0)
    extent = float(np.median(np.linalg.norm(ref - middle, axis=1)))
    if not extent > 0:
        return
    for what, xyz, file, ids in (("3D point", points, files.get("points3D"), scene.point_id),
                                 ("projection centre of image", centres, files.get("frames"),
                                  scene.image_id[scene.image_posed])):
        distance = np.linalg.norm(xyz - middle, axis=1)
        bad = distance > MAX_RELATIVE_DISTANCE * extent
        if bad.any():
            k = _first(bad)
            raise InputError(file, f"{what} {ids[k]} lies {distance[k] / extent:.3g} block extents from the block "
                                   f"(extent {extent:.4g}): farther than {MAX_RELATIVE_DISTANCE:g} extents, where "
                                   f"no ray pair intersects measurably")
