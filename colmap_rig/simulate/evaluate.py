"""A model reconstructed from rendered images against the rendered block's truth (truth.json).

SfM's model is in its own frame and scale: exposure centres are compared after the 7-parameter
similarity (Helmert) onto the true ones; relative rotations (invariant under it) directly; lever
arms by direction, and by length after the similarity's scale. Sensors and exposures are matched by
image name (``<sensor>/<frame>``), so models of any rig numbering compare.
"""

from __future__ import annotations

import numpy as np

from colmap_rig.geometry import so3
from colmap_rig.geometry.averaging import chordal_mean
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.geometry.similarity import helmert_rms
from colmap_rig.scene.types import Scene
from colmap_rig.simulate.scene_surface import distance_to_surface

_ARCSEC = 180.0 / np.pi * 3600.0


def _true_poses(entries: dict, names) -> Rigid:
    q = np.array([entries[n]["quat_wxyz"] for n in names])
    t = np.array([entries[n]["translation"] for n in names])
    return Rigid.from_quat_wxyz(q, t)


def relative_orientations(scene: Scene, ref_folder: str) -> dict[str, Rigid]:
    """sensor folder ('nadir/') → ``sensor_from_ref`` (1,) relative to the images of ``ref_folder``, implied
    by each posed exposure of the scene and averaged per sensor: the rotation by the chordal mean, the
    lever arm (centre of the sensor in the reference camera's frame) by the median (for a rig model
    whose reference is ``ref_folder`` that is its ``sensor_from_rig``)."""
    cam_from_world = scene.cam_from_world()
    names = np.asarray(scene.image_name)
    folder = np.array([n.rsplit("/", 1)[0] + "/" for n in names])
    frame = np.array([n.rsplit("/", 1)[1] for n in names])
    posed = scene.image_posed
    ref_index = {f: i for i, (fo, f) in enumerate(zip(folder, frame)) if fo == ref_folder and posed[i]}
    out = {}
    for sensor in sorted(set(folder)):
        rows = [i for i in np.flatnonzero((folder == sensor) & posed) if frame[i] in ref_index]
        if not rows:
            continue
        refs = [ref_index[frame[i]] for i in rows]
        rel = cam_from_world[np.array(rows)].compose(cam_from_world[np.array(refs)].inverse())
        R = chordal_mean(rel.rotation[None], np.ones((1, len(rows)), bool))[0]
        lever = np.median(rel.target_origin_in_source(), axis=0)
        out[sensor] = Rigid(R[None], -(R @ lever)[None])
    return out


def errors_against_truth(scene: Scene, truth: dict) -> dict:
    """Exposure-centre Helmert RMS (world units), per sensor: rotation error (arcsec), lever-arm direction
    error (deg) and length error (world units, after the similarity's scale); points' distance to the
    rendered surface after the similarity (median, 90th percentile)."""
    posed = scene.image_posed
    names = [n for n, p in zip(scene.image_name, posed) if p]
    centres = scene.cam_from_world()[np.flatnonzero(posed)].target_origin_in_source() + scene.origin
    true_centres = _true_poses(truth["cam_from_world"], names).target_origin_in_source()
    rms, similarity = helmert_rms(centres, true_centres)
    sensors = []
    true_rig = truth["sensor_from_rig"]
    ref_folder = next(name for name, entry in true_rig.items() if entry["ref_sensor"])
    for sensor, rel in relative_orientations(scene, ref_folder).items():
        if sensor not in true_rig:
            continue
        t = _true_poses(true_rig, [sensor])
        angle = float(so3.angle_between(rel.rotation, t.rotation)[0] * _ARCSEC)
        lever = similarity.scale * rel.target_origin_in_source()[0]
        lever_true = t.target_origin_in_source()[0]
        entry = {"sensor": sensor, "rotation_error_arcsec": angle}
        if np.linalg.norm(lever_true) > 0:
            cos = lever @ lever_true / max(np.linalg.norm(lever) * np.linalg.norm(lever_true), 1e-300)
            entry["lever_arm_direction_error_deg"] = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
            entry["lever_arm_error"] = float(np.linalg.norm(lever - lever_true))
        sensors.append(entry)
    points = similarity.apply(scene.points_in_world + scene.origin)
    d = distance_to_surface(truth["surface"], points) if len(points) else np.zeros(0)
    return {"exposure_centre_rms": float(rms), "similarity_scale": float(similarity.scale),
            "registered_images": int(posed.sum()), "sensors": sensors,
            "points_to_surface_median": float(np.median(d)) if d.size else None,
            "points_to_surface_p90": float(np.percentile(d, 90)) if d.size else None}


def image_figures(scene: Scene, *, rig: bool, intrinsics_per_camera: int) -> dict:
    """RMSRE (per coordinate, px) and σ0_px of a model's reprojection residuals, counted as the project
    counts (ℓ = 2·image points, d = 7): p = 6·images (``rig`` False) or 6·exposures + 6·non-reference
    sensors, + 3·points + ``intrinsics_per_camera``·cameras; a unit a-priori σ of 1 px."""
    from colmap_rig.simulate.block import project

    cam_from_world = scene.cam_from_world()
    i, p = scene.obs_image, scene.obs_point
    pc = np.einsum("nij,nj->ni", cam_from_world.rotation[i], scene.points_in_world[p]) + cam_from_world.translation[i]
    v = scene.obs_xy - project(scene.cameras, scene.image_camera[i], pc)
    lay = scene.layout
    n_pose = 6 * (lay.num_frames + int((~lay.sensor_is_ref).sum())) if rig else 6 * int(scene.image_posed.sum())
    unknowns = n_pose + 3 * len(scene.point_id) + intrinsics_per_camera * len(scene.cameras)
    redundancy = v.size - unknowns + 7
    return {"rmsre_px": float(np.sqrt(np.mean(v ** 2))), "sigma0_px": float(np.sqrt(np.sum(v ** 2) / redundancy)),
            "image_points": int(len(v)), "redundancy": int(redundancy)}
