"""Control points, check points and GNSS exposure priors around the adjustment.

Before it (:func:`georeference`): read the files, add the marked (named) control points to the
scene, move the scene into the control frame by a 7-parameter similarity fitted to the full
control points and the GNSS positions (camera centres; the antenna offset is left to the
adjustment), and hand the engine its :class:`PointControl` / :class:`ExposureControl` in local
coordinates. Attitudes (ω, φ, κ in degrees) are of the rig frame with photogrammetric axes, Kraus's
convention (``geometry.so3.world_from_rig_omega_phi_kappa``); σ about the rig axes. After it (:func:`control_report`): residuals of the control points and exposure
priors, and the check points — by point3D_id the adjusted tie point, by name the forward
intersection of their marks from the adjusted poses (check points never enter the adjustment).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from colmap_rig.camera.models import get_model
from colmap_rig.config import RefineOptions
from colmap_rig.errors import InputError
from colmap_rig.geometry import so3
from colmap_rig.io.control_files import read_control_points, read_database_pose_priors, read_exposure_priors, read_marks
from colmap_rig.problem.problem import ExposureControl, PointControl
from colmap_rig.scene.control import (ControlPoints, ExposurePriors, Marks, add_marked_points, align_scene,
                                      control_point_indices)
from colmap_rig.scene.types import Scene

logger = logging.getLogger(__name__)

@dataclass(frozen=True, kw_only=True)
class Georeference:
    """The scene in the control frame and what the engine and the report need."""

    scene: Scene
    control: PointControl | None
    exposure: ExposureControl | None
    control_points: ControlPoints | None
    exposure_priors: ExposurePriors | None
    check_points: ControlPoints | None
    marks: Marks | None
    marks_sigma_px: np.ndarray | None    # (M,) per scene observation: a mark's σ, NaN for the others
    report: dict


def _unproject(scene: Scene):
    def unproject(camera: int, uv: np.ndarray) -> np.ndarray:
        return get_model(scene.cameras.model[camera]).unproject(uv, scene.cameras.params[camera])
    return unproject


def _image_index(scene: Scene, priors: ExposurePriors) -> np.ndarray:
    index = {n: i for i, n in enumerate(scene.image_name)}
    missing = [n for n in priors.image_name if n not in index]
    if missing:
        raise InputError(priors.source, f"exposure prior of image {missing[0]!r}: no such image in the model "
                                        f"({len(missing)} of {len(priors.image_name)} rows)")
    return np.array([index[n] for n in priors.image_name], dtype=np.int64)


def georeference(scene: Scene, options: RefineOptions) -> Georeference:
    """Read control / check / marks / exposure priors of ``options`` and prepare the scene."""
    control = read_control_points(options.control_points) if options.control_points is not None else None
    check = read_control_points(options.check_points) if options.check_points is not None else None
    marks = read_marks(options.marks) if options.marks is not None else None
    if options.exposure_priors is not None:
        priors = read_exposure_priors(options.exposure_priors)
    elif options.database is not None:
        priors = read_database_pose_priors(options.database, dict(zip(scene.image_id.tolist(), scene.image_name)))
    else:
        priors = None
    if control is None and priors is None:
        if check is not None:
            raise InputError(options.check_points, "check points need control points or exposure priors "
                                                   "(a free network has no control frame to check against)")
        return Georeference(scene=scene, control=None, exposure=None, control_points=None, exposure_priors=None,
                            check_points=None, marks=marks, marks_sigma_px=None, report={})

    named_control = [n for n in (control.name if control is not None else ()) if n is not None]
    named_check = [n for n in (check.name if check is not None else ()) if n is not None]
    if (named_control or named_check) and marks is None:
        raise InputError(options.control_points if named_control else options.check_points,
                         "points given by name need a marks file (marks: image_name,point_name,u,v)")
    both = sorted(set(named_control) & set(named_check))
    if both:
        raise InputError(options.check_points, f"point {both[0]!r} is both a control and a check point")
    marks_sigma = None
    named_index: dict[str, int] = {}
    if named_control:
        before = len(scene.obs_image)
        scene, index = add_marked_points(scene, marks, named_control, unproject=_unproject(scene))
        named_index = dict(zip(named_control, index.tolist()))
        image_of = {n: i for i, n in enumerate(scene.image_name)}
        kept = [k for k, (img, p) in enumerate(zip(marks.image_name, marks.point_name))
                if p in named_index and scene.image_posed[image_of[img]]]
        marks_sigma = np.full(len(scene.obs_image), np.nan)
        marks_sigma[before:] = np.asarray(marks.sigma_px, dtype=np.float64)[kept]

    pieces_model, pieces_control, what = [], [], []
    point_control = None
    if control is not None:
        index = control_point_indices(scene, control, named_index)
        full = control.full
        pieces_model.append(scene.points_in_world[index[full]])
        pieces_control.append(np.asarray(control.xyz, dtype=np.float64)[full])
        what.append(f"{int(full.sum())} control points")
    if priors is not None:
        images = _image_index(scene, priors)
        full = np.all(np.isfinite(priors.sigma), axis=1) & scene.image_posed[images]
        pieces_model.append(scene.cam_from_world()[images[full]].target_origin_in_source())
        pieces_control.append(np.asarray(priors.xyz, dtype=np.float64)[full])
        what.append(f"{int(full.sum())} exposure positions")
    scene, alignment = align_scene(scene, np.concatenate(pieces_model), np.concatenate(pieces_control),
                                   what=" and ".join(what),
                                   source=control.source if control is not None else priors.source)
    alignment = {"from": " and ".join(what), "scale": alignment["scale"], "rotation": alignment["rotation"].tolist(),
                 "translation": alignment["translation"].tolist(), "rms": alignment["rms"],
                 "num_positions": alignment["num_positions"]}

    if control is not None:
        point_control = PointControl(point=index, value=np.asarray(control.xyz) - scene.origin, sigma=control.sigma)
    exposure = None
    if priors is not None:
        if options.exposure_priors is not None:
            antenna = np.broadcast_to(np.asarray(options.antenna_lever_arm, dtype=np.float64), (len(images), 3))
        else:   # database priors are camera centres: the antenna is the image's sensor centre in the rig
            antenna = scene.sensor_from_rig[scene.layout.image_sensor[images]].target_origin_in_source()
        attitude = attitude_sigma = None
        if priors.attitude_deg is not None:     # ω, φ, κ of the rig frame (photogrammetric axes), degrees
            angles = np.deg2rad(np.asarray(priors.attitude_deg, dtype=np.float64))
            attitude = np.swapaxes(so3.world_from_rig_omega_phi_kappa(np.nan_to_num(angles)), 1, 2)
            attitude[~np.isfinite(angles).all(axis=1)] = np.nan
            attitude_sigma = np.deg2rad(np.asarray(priors.attitude_sigma_deg, dtype=np.float64))
        exposure = ExposureControl(image=images, value=np.asarray(priors.xyz) - scene.origin, sigma=priors.sigma,
                                   antenna=antenna, attitude=attitude, attitude_sigma=attitude_sigma)
    return Georeference(scene=scene, control=point_control, exposure=exposure, control_points=control,
                        exposure_priors=priors, check_points=check, marks=marks, marks_sigma_px=marks_sigma,
                        report={"alignment": alignment})


def _residual_table(labels, adjusted: np.ndarray, given: np.ndarray, sigma: np.ndarray | None) -> dict:
    """Per row adjusted − given (NaN where the axis is not given) and the RMS per axis."""
    d = adjusted - given
    if sigma is not None:
        d = np.where(np.isfinite(sigma), d, np.nan)
    with np.errstate(invalid="ignore"):
        rms = [float(np.sqrt(np.nanmean(d[:, k] ** 2))) if np.isfinite(d[:, k]).any() else None for k in range(3)]
    return {"rms": {"x": rms[0], "y": rms[1], "z": rms[2]},
            "points": [{"label": str(label), "adjusted": a.tolist(),
                        "residual": [float(x) if np.isfinite(x) else None for x in row]}
                       for label, a, row in zip(labels, adjusted, d)]}


def control_report(geo: Georeference, refined: Scene, state, problem) -> dict:
    """Residuals of control, exposure priors and check points after the adjustment (control units)."""
    out = dict(geo.report)
    origin = refined.origin
    if geo.control is not None:
        adjusted = refined.points_in_world[geo.control.point] + origin
        out["control_points"] = {"source": str(geo.control_points.source),
                                 **_residual_table(geo.control_points.label, adjusted,
                                                   np.asarray(geo.control_points.xyz), geo.control.sigma)}
    if problem.exposure_priors is not None:
        ep = problem.exposure_priors
        antenna = ep.antenna_in_world(state.rig_from_world) + origin
        observed = ep.inv_sigma > 0
        names = [refined.layout.frame_name[f] for f in ep.frame]    # problem frames are the refined scene's
        out["exposure_priors"] = {"source": str(geo.exposure_priors.source), "num_exposures": int(len(ep.frame)),
                                  **_residual_table(names, antenna, ep.value + origin,
                                                    np.where(observed, 1.0, np.nan))}
        if len(ep.rot_frame):
            angle = so3.log(state.rig_from_world.rotation[ep.rot_frame] @ np.swapaxes(ep.rot_value, 1, 2))
            rms = np.sqrt(np.mean(np.rad2deg(angle) ** 2, axis=0)) * 3600.0
            out["exposure_priors"]["attitude"] = {
                "num_exposures": int(len(ep.rot_frame)),
                "rms_arcsec": {"x": float(rms[0]), "y": float(rms[1]), "z": float(rms[2])},
                "definition": "Log(R_adjusted · R_priorᵀ) of rig_from_world, about the rig axes (COLMAP camera axes)"}
    if geo.check_points is not None:
        check = geo.check_points
        labels, adjusted, given, sigma = [], [], [], []
        by_id = np.flatnonzero(np.asarray(check.point3D_id) >= 0)
        if by_id.size:
            sub = ControlPoints(label=tuple(check.label[k] for k in by_id), point3D_id=check.point3D_id[by_id],
                                name=tuple(check.name[k] for k in by_id), xyz=check.xyz[by_id],
                                sigma=check.sigma[by_id], source=check.source)
            idx = control_point_indices(refined, sub, {})
            labels += list(sub.label)
            adjusted.append(refined.points_in_world[idx] + origin)
            given.append(sub.xyz)
            sigma.append(sub.sigma)
        named = [k for k in range(len(check.label)) if check.name[k] is not None]
        if named:
            names = [check.name[k] for k in named]
            with_marks, index = add_marked_points(refined, geo.marks, names, unproject=_unproject(refined))
            labels += [check.label[k] for k in named]
            adjusted.append(with_marks.points_in_world[index] + origin)
            given.append(check.xyz[named])
            sigma.append(check.sigma[named])
        out["check_points"] = {"source": str(check.source),
                               "note": "not used in the adjustment; named points intersected from the adjusted poses",
                               **_residual_table(labels, np.concatenate(adjusted), np.concatenate(given),
                                                 np.concatenate(sigma))}
    return out
