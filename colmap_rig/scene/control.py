"""Ground control, image marks and exposure (GNSS/INS) priors, and what the scene does with them.

Plain data (read by :mod:`colmap_rig.io.control_files`) and pure numpy functions: adding marked
points to a Scene (triangulated from their marks), finding control points in a Scene, and the
7-parameter similarity that brings a Scene into the control frame.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from colmap_rig.errors import InputError
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.geometry.similarity import fit_similarity
from colmap_rig.geometry.triangulation import triangulate_rays
from colmap_rig.scene.types import Scene

logger = logging.getLogger(__name__)

MARKED_POINT_COLOR = np.array([255, 0, 255], dtype=np.uint8)   # magenta: marked points stand out in viewers
_COLLINEAR_RATIO = 1e-6   # second / first singular value of the centred control coordinates below this: collinear


@dataclass(frozen=True, kw_only=True)
class ControlPoints:
    """K ground points. Exactly one of point3D_id / name identifies each."""

    label: tuple[str, ...]           # (K,) name, or str(point3D_id) — for reports
    point3D_id: np.ndarray           # (K,) int64, −1 for named points
    name: tuple[str | None, ...]     # (K,) name for marked points, None for point3D_id rows
    xyz: np.ndarray                  # (K, 3) control-frame coordinates (float64, full precision, e.g. UTM)
    sigma: np.ndarray                # (K, 3): 0 = fixed axis, > 0 = weighted, NaN = axis free
    source: Path | None

    def __len__(self) -> int:
        return len(self.label)

    @property
    def full(self) -> np.ndarray:
        """(K,) bool: all three axes given (σ not NaN)."""
        return ~np.any(np.isnan(self.sigma), axis=1)


@dataclass(frozen=True, kw_only=True)
class Marks:
    """Image measurements of named points: L marks."""

    image_name: tuple[str, ...]      # (L,)
    point_name: tuple[str, ...]      # (L,)
    uv: np.ndarray                   # (L, 2) px, COLMAP convention (top-left pixel centre at (0.5, 0.5))
    sigma_px: np.ndarray             # (L,) NaN where not given
    source: Path | None

    def __len__(self) -> int:
        return len(self.image_name)


@dataclass(frozen=True, kw_only=True)
class ExposurePriors:
    """GNSS/INS antenna observations per image name: N rows."""

    image_name: tuple[str, ...]                # (N,)
    xyz: np.ndarray                            # (N, 3) antenna position in the control frame
    sigma: np.ndarray                          # (N, 3) > 0, NaN = axis not observed
    attitude_deg: np.ndarray | None            # (N, 3) omega, phi, kappa in degrees, or None
    attitude_sigma_deg: np.ndarray | None      # (N, 3) > 0, NaN = angle not observed, or None
    source: Path | None

    def __len__(self) -> int:
        return len(self.image_name)


def _first_duplicate(keys: np.ndarray) -> int | None:
    """Row of the first repeated value of ``keys`` (L,), or None."""
    _, first, counts = np.unique(keys, return_index=True, return_counts=True)
    if np.all(counts == 1):
        return None
    seen = np.zeros(len(keys), dtype=bool)
    seen[first] = True
    return int(np.flatnonzero(~seen)[0])


def add_marked_points(scene: Scene, marks: Marks, names: Sequence[str], min_rays: int = 2, *,
                      unproject: Callable[[int, np.ndarray], np.ndarray]) -> tuple[Scene, np.ndarray]:
    """Add each of ``names`` as a new 3-D point observed by its marks, triangulated from the rays
    of its marks on posed images.

    The marks become new keypoints appended to their images' keypoints and new observations
    appended after the scene's, in the order of the marks' rows (marks of other points are
    ignored; marks on unposed images are dropped with a warning). New point ids follow the
    largest id. ``unproject(camera_index, uv (n, 2)) -> rays (n, 3)`` in the camera frame.
    Returns the new scene and the (len(names),) point index of each name in it.
    Marks on images not in the scene, a repeated (image, point) mark, or a point with fewer than
    ``min_rays`` posed marks (or rays that do not intersect) -> InputError naming ``marks.source``.
    """
    names = list(names)
    if len(set(names)) != len(names):
        raise ValueError(f"names repeat a point: {names}")
    num_new = len(names)
    which = {n: k for k, n in enumerate(names)}
    rows = np.array([k for k, p in enumerate(marks.point_name) if p in which], dtype=np.int64)
    image_of = {n: i for i, n in enumerate(scene.image_name)}
    unknown = [k for k in rows if marks.image_name[k] not in image_of]
    if unknown:
        k = unknown[0]
        raise InputError(marks.source, f"mark of point {marks.point_name[k]!r}: image {marks.image_name[k]!r} "
                                       f"is not in the model ({len(unknown)} mark(s) on unknown images)")
    image = np.array([image_of[marks.image_name[k]] for k in rows], dtype=np.int64)
    point = np.array([which[marks.point_name[k]] for k in rows], dtype=np.int64)
    dup = _first_duplicate(image * max(num_new, 1) + point) if len(rows) else None
    if dup is not None:
        raise InputError(marks.source, f"point {names[point[dup]]!r} is marked twice in image "
                                       f"{scene.image_name[image[dup]]!r}")
    posed = scene.image_posed[image]
    if not np.all(posed):
        dropped = sorted({scene.image_name[i] for i in image[~posed]})
        logger.warning("%s: %d mark(s) on unposed images dropped (%s)", marks.source, int(np.sum(~posed)),
                       ", ".join(dropped[:5]) + (" …" if len(dropped) > 5 else ""))
        rows, image, point = rows[posed], image[posed], point[posed]
    counts = np.bincount(point, minlength=num_new)
    few = np.flatnonzero(counts < min_rays)
    if few.size:
        raise InputError(marks.source, f"point {names[few[0]]!r} has {counts[few[0]]} mark(s) on posed images, "
                                       f"needs at least {min_rays} ({few.size} point(s) short)")
    uv = np.asarray(marks.uv, dtype=np.float64)[rows]
    cam = scene.image_camera[image]
    rays = np.empty((len(rows), 3))
    for c in np.unique(cam):
        sel = cam == c
        rays[sel] = unproject(int(c), uv[sel])
    xyz, ok = triangulate_rays(scene.cam_from_world()[image], rays, point, num_new)
    if not np.all(ok):
        bad = np.flatnonzero(~ok)
        raise InputError(marks.source, f"point {names[bad[0]]!r}: its rays do not intersect (parallel, "
                                       f"under 0.5° apart, or behind a camera; {bad.size} point(s) affected)")

    # new keypoints: appended per image, in mark-row order
    order = np.argsort(image, kind="stable")
    img_sorted = image[order]
    first = np.searchsorted(img_sorted, img_sorted)
    num_kp = np.array([len(k) for k in scene.keypoints], dtype=np.int64)
    obs_keypoint = np.empty(len(rows), dtype=np.int64)
    obs_keypoint[order] = num_kp[img_sorted] + np.arange(len(rows)) - first
    keypoints = list(scene.keypoints)
    bounds = np.flatnonzero(np.diff(np.concatenate([[-1], img_sorted, [-1]])))
    for a, b in zip(bounds[:-1], bounds[1:]):
        i = img_sorted[a]
        keypoints[i] = np.concatenate([np.asarray(keypoints[i], dtype=np.float64).reshape(-1, 2), uv[order[a:b]]])

    num_old = len(scene.point_id)
    next_id = int(scene.point_id.max()) + 1 if num_old else 1
    new_scene = scene.with_changes(
        keypoints=tuple(keypoints),
        point_id=np.concatenate([scene.point_id, next_id + np.arange(num_new, dtype=np.int64)]),
        points_in_world=np.concatenate([scene.points_in_world, xyz]),
        point_color=np.concatenate([scene.point_color, np.tile(MARKED_POINT_COLOR, (num_new, 1))]),
        obs_image=np.concatenate([scene.obs_image, image]),
        obs_point=np.concatenate([scene.obs_point, num_old + point]),
        obs_keypoint=np.concatenate([scene.obs_keypoint, obs_keypoint]),
        obs_xy=np.concatenate([scene.obs_xy, uv]))
    logger.info("added %d marked point(s) from %d mark(s) of %s", num_new, len(rows), marks.source)
    return new_scene, num_old + np.arange(num_new, dtype=np.int64)


def control_point_indices(scene: Scene, control: ControlPoints, named_index: dict[str, int]) -> np.ndarray:
    """(K,) point index in ``scene`` of each control point: point3D_id rows looked up in
    ``scene.point_id``, named rows in ``named_index`` (name -> point index, from
    :func:`add_marked_points`). Unknown id or name -> InputError naming ``control.source`` and the label."""
    ids = np.asarray(control.point3D_id, dtype=np.int64)
    out = np.full(len(ids), -1, dtype=np.int64)
    by_id = ids >= 0
    order = np.argsort(scene.point_id, kind="stable")
    sorted_ids = scene.point_id[order]
    pos = np.minimum(np.searchsorted(sorted_ids, ids[by_id]), max(len(sorted_ids) - 1, 0))
    found = sorted_ids[pos] == ids[by_id] if len(sorted_ids) else np.zeros(int(by_id.sum()), dtype=bool)
    if not np.all(found):
        k = np.flatnonzero(by_id)[np.flatnonzero(~found)[0]]
        raise InputError(control.source, f"control point {control.label[k]}: no 3-D point with "
                                         f"point3D_id {ids[k]} in the model")
    out[by_id] = order[pos]
    for k in np.flatnonzero(~by_id):
        name = control.name[k]
        if name not in named_index:
            raise InputError(control.source, f"control point {control.label[k]}: no marks for point {name!r}")
        out[k] = named_index[name]
    return out


def align_scene(scene: Scene, model_local: np.ndarray, control_world: np.ndarray, *, what: str,
                source: Path | None) -> tuple[Scene, dict]:
    """Move ``scene`` into the control frame by the similarity (Helmert, 7 parameters) fitted to
    correspondences: ``model_local`` (n, 3) in the scene's local coordinates, ``control_world`` (n, 3)
    absolute control coordinates (``what`` names them in messages, ``source`` is their file).

    The new ``Scene.origin`` is the centroid of ``control_world`` (coordinates stay small about it).
    Points and ``rig_from_world`` move with the similarity; ``sensor_from_rig`` translations scale
    with it. Returns the new scene and {scale, rotation (3, 3), translation (3,), rms,
    num_positions, residuals (n, 3)}: control ≈ scale · rotation · world + translation (world and
    control frames absolute, not about their origins); rms and residuals in control units.
    Fewer than 3 positions, or collinear ones -> InputError naming ``source``.
    """
    n = len(control_world)
    if n < 3:
        raise InputError(source, f"{what}: {n} positions with x, y and z all given; aligning the model to the "
                                 f"control frame needs at least 3")
    dst_world = np.asarray(control_world, dtype=np.float64)
    origin = dst_world.mean(axis=0)
    dst = dst_world - origin
    sv = np.linalg.svd(dst, compute_uv=False)
    if sv[0] == 0 or sv[1] / sv[0] < _COLLINEAR_RATIO:
        raise InputError(source, f"{what}: the {n} positions with x, y and z all given are "
                                 f"{'coincident' if sv[0] == 0 else 'collinear'}; aligning the model "
                                 f"needs 3 that are not")
    sim = fit_similarity(model_local, dst)               # old local -> new local
    s, R, t = sim.scale, sim.rotation, sim.translation
    residuals = sim.apply(model_local) - dst
    rms = float(np.sqrt(np.mean(np.sum(residuals * residuals, axis=1))))

    # world_old = local_old + origin_old, control = local_new + origin
    Rf, tf = scene.rig_from_world.rotation, scene.rig_from_world.translation
    rig_R = Rf @ R.T
    rig_from_world = Rigid(rig_R, s * tf - rig_R @ t)
    sensor_from_rig = Rigid(scene.sensor_from_rig.rotation, s * scene.sensor_from_rig.translation)
    new_scene = scene.with_changes(points_in_world=sim.apply(scene.points_in_world), rig_from_world=rig_from_world,
                                   sensor_from_rig=sensor_from_rig, origin=origin)
    translation = t + origin - s * R @ np.asarray(scene.origin, dtype=np.float64)
    logger.info("aligned the model to the control frame (%s of %s): scale %.6g, RMS %.4g", what, source, s, rms)
    return new_scene, dict(scale=float(s), rotation=R, translation=translation, rms=rms, num_positions=n,
                           residuals=residuals)


def align_scene_to_control(scene: Scene, point_index: np.ndarray, control: ControlPoints) -> tuple[Scene, dict]:
    """:func:`align_scene` to the control points with all three axes given; point_index (K,) point
    index of each control point in ``scene``. The dict also holds num_points and their labels."""
    point_index = np.asarray(point_index, dtype=np.int64)
    if point_index.shape != (len(control),):
        raise ValueError(f"{point_index.shape=} but expected ({len(control)},)")
    full = control.full
    n_full = int(full.sum())
    if n_full < 3:
        raise InputError(control.source, f"{n_full} control point(s) with x, y and z all given "
                                         f"({len(control)} in all; the others are planimetric, height-only "
                                         f"or free); aligning the model needs at least 3")
    new_scene, info = align_scene(scene, scene.points_in_world[point_index[full]],
                                  np.asarray(control.xyz, dtype=np.float64)[full],
                                  what=f"{n_full} control points", source=control.source)
    return new_scene, dict(info, num_points=n_full, labels=tuple(np.asarray(control.label, dtype=object)[full]))
