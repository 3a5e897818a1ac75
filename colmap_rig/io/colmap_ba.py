"""COLMAP's own (rig) bundle adjustment on a Scene: the reference for parity tests and benchmarks.

This is a thin adapter over pycolmap (COLMAP ≥ 3.12 parametrises rigs like CRO-BBA: one
``sensor_from_rig`` per non-reference sensor, one ``rig_from_world`` per frame). The scene goes
in through ``colmap_model.reconstruction_from_scene`` and the adjusted poses, points (and
intrinsics) come back through ``colmap_model.scene_from_reconstruction``, matched by COLMAP ids.

Cost, as COLMAP/Ceres define it: ``cost = ½ Σ_i ρ(‖r_i‖²)`` over the 2-D image residual blocks
``r_i = projected − observed`` in pixels (ρ the loss; ½Σ‖r‖² for the trivial loss). A point
behind the camera (the model's projection fails) contributes a zero residual, as in COLMAP's
``ReprojErrorCostFunctor``. This is neither σ0 nor COLMAP's printed "Final cost"
(``sqrt(cost / #residuals)``).

Gauge ``TWO_CAMS_FROM_WORLD`` (``FixGaugeWithTwoCamsFromWorld`` in COLMAP's
``src/colmap/estimators/bundle_adjustment_ceres.cc``), 7 degrees of freedom:

- nothing is fixed when ``refine_rig_from_world`` is off (all frames are then constant);
- images are visited in ascending image id. An image qualifies when its sensor is its rig's
  reference sensor, or its ``sensor_from_rig`` is held constant (``refine_sensor_from_rig``
  off or set constant in the config);
- image 1 is the first qualifying image: its frame's ``rig_from_world`` is held constant
  (all 6 dof);
- image 2 is the next qualifying image in a *different* frame whose ``rig_from_world`` is in
  the problem and whose baseline ``b = (frame1_from_world ∘ frame2_from_world⁻¹).translation``
  (frame 2's origin in frame 1) has ``max|b_k| > 1e-9``; in frame 2's ``rig_from_world`` the
  one translation coordinate ``k = argmax|b_k|`` is held constant (a subset manifold on the
  translation; its rotation and the other two translation coordinates stay free);
- if no such pair exists COLMAP logs a warning and falls back to ``THREE_POINTS`` (three
  point positions held constant).

(Read in COLMAP's sources of 2026-08, main branch; pycolmap 4.2.1 is built from commit bd1fcf6 of
2026-09-29. ``problem.build_problem`` makes the same choice with ``RefineOptions(gauge=Gauge.COLMAP)``
(its default holds the scale over the farthest frame instead); ``tests/test_parity_colmap.py``
checks that the same four translation coordinates and frame-1 rotation stay put in both.)

With ``gauge=None`` no gauge is fixed and Ceres' Levenberg–Marquardt damping copes with the
7-dof null space (the cost is gauge invariant; the parameters drift within the null space).

``defaults=True`` runs ``pycolmap.bundle_adjustment(rec, BundleAdjustmentOptions())`` (COLMAP's
BundleAdjustmentController: removes observations with negative depth, adds every registered
image, fixes the TWO_CAMS_FROM_WORLD gauge, auto-selects the Ceres linear solver, all cores,
gradient tolerance 1e-4, at most 100 iterations) with the intrinsics held fixed and the summary
printing switched off. It returns no Ceres summary, so costs are evaluated here with COLMAP's
camera models (:func:`colmap_cost`) and ``iterations`` is None.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import pycolmap

from colmap_rig.config import Loss
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.io.colmap_model import reconstruction_from_scene, scene_from_reconstruction
from colmap_rig.scene.types import CameraTable, Scene

log = logging.getLogger(__name__)

_LOSS = {
    Loss.TRIVIAL: pycolmap.LossFunctionType.TRIVIAL,
    Loss.HUBER: pycolmap.LossFunctionType.HUBER,
    Loss.CAUCHY: pycolmap.LossFunctionType.CAUCHY,
    Loss.SOFT_L1: pycolmap.LossFunctionType.SOFT_L1,
}
_GAUGE = {
    "two_cams_from_world": pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD,
    "three_points": pycolmap.BundleAdjustmentGauge.THREE_POINTS,
    None: pycolmap.BundleAdjustmentGauge.UNSPECIFIED,
}
_TIGHT_TOLERANCE = 1e-14
_TIGHT_MAX_ITERATIONS = 1000
_DENSE_SCHUR_MAX_IMAGES = 50      # COLMAP's max_num_images_direct_dense_cpu_solver


@dataclass(frozen=True, kw_only=True)
class ColmapBAResult:
    """Outcome of one COLMAP bundle adjustment.

    Costs are Ceres' ``½ Σ ρ(‖r_i‖²)`` over the image residual blocks in pixels (see the module
    docstring). ``iterations`` counts Ceres' successful + unsuccessful steps and ``usable`` is
    Ceres' verdict (both None for ``defaults=True``, where pycolmap returns no summary; the costs
    are then evaluated by :func:`colmap_cost` before and after). ``wall_time_s`` covers building the
    Ceres problem and solving it (``defaults=True``: the whole ``pycolmap.bundle_adjustment`` call),
    not the Scene ↔ Reconstruction conversion. ``linear_solver``: the Ceres linear solver used
    ("auto" for ``defaults=True``: COLMAP picks dense Schur up to 50 images, sparse Schur up to
    1000, iterative Schur above). ``kept_observations`` (M,) bool over the input scene's observations:
    those COLMAP's output still holds. It drops the observations of points seen fewer than twice and,
    with ``defaults=True``, those with negative depth and the points this leaves seen once; such a
    point comes back at its input position, unadjusted, so compare costs over these observations
    (``colmap_cost(scene, kept_observations)``), over which ``final_cost`` is taken.
    """

    initial_cost: float
    final_cost: float
    iterations: int | None
    termination: str
    usable: bool | None
    wall_time_s: float
    num_residuals: int
    linear_solver: str
    kept_observations: np.ndarray


def run_colmap_bundle_adjustment(
    scene: Scene,
    *,
    refine_sensor_from_rig: bool = True,
    refine_rig_from_world: bool = True,
    fix_intrinsics: bool = True,
    gauge: str | None = "two_cams_from_world",
    loss: Loss | str = Loss.TRIVIAL,
    loss_scale_px: float = 1.0,
    tight: bool = True,
    defaults: bool = False,
) -> tuple[Scene, ColmapBAResult]:
    """Adjust ``scene`` with pycolmap's rig bundle adjuster; return the adjusted scene and the summary.

    Points observed fewer than twice are left out of the adjustment (COLMAP requires track
    length > 1) and come back unchanged. ``fix_intrinsics=False`` refines focal lengths and
    extra (distortion) parameters, the principal point stays fixed (COLMAP's default).
    ``tight`` sets Ceres' function/gradient/parameter tolerances to 1e-14, at most 1000
    iterations, and an exact Schur solver (dense up to 50 images, sparse above) so that the
    minimum is reached to round-off. ``defaults=True`` ignores every other option but
    ``fix_intrinsics`` and runs ``pycolmap.bundle_adjustment`` as COLMAP ships it.
    """
    loss = Loss(loss)
    if gauge not in _GAUGE:
        raise ValueError(f"gauge={gauge!r} but expected one of {sorted(map(str, _GAUGE))}")
    kept = _with_adjustable_points(scene)
    rec = reconstruction_from_scene(kept)

    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    options.refine_focal_length = not fix_intrinsics
    options.refine_extra_params = not fix_intrinsics
    options.refine_principal_point = False

    if defaults:
        initial_cost = colmap_cost(kept)
        t0 = time.perf_counter()
        pycolmap.bundle_adjustment(rec, options)
        wall = time.perf_counter() - t0
        out = scene_from_reconstruction(rec)
        adjusted = _merge_back(scene, out)
        result = ColmapBAResult(initial_cost=initial_cost, final_cost=colmap_cost(out), iterations=None,
                                termination="pycolmap.bundle_adjustment (no summary returned)", usable=None,
                                wall_time_s=wall, num_residuals=2 * int(rec.compute_num_observations()),
                                linear_solver="auto", kept_observations=observations_held(scene, out))
    else:
        options.refine_sensor_from_rig = refine_sensor_from_rig
        options.refine_rig_from_world = refine_rig_from_world
        options.ceres.loss_function_type = _LOSS[loss]
        options.ceres.loss_function_scale = float(loss_scale_px)
        if tight:
            solver = options.ceres.solver_options
            solver.function_tolerance = _TIGHT_TOLERANCE
            solver.gradient_tolerance = _TIGHT_TOLERANCE
            solver.parameter_tolerance = _TIGHT_TOLERANCE
            solver.max_num_iterations = _TIGHT_MAX_ITERATIONS
            options.ceres.auto_select_solver_type = False
            kind = type(solver.linear_solver_type)
            solver.linear_solver_type = (kind.DENSE_SCHUR if rec.num_reg_images() <= _DENSE_SCHUR_MAX_IMAGES
                                         else kind.SPARSE_SCHUR)
        config = pycolmap.BundleAdjustmentConfig()
        for image_id in rec.reg_image_ids():
            config.add_image(image_id)
        config.fix_gauge(_GAUGE[gauge])
        t0 = time.perf_counter()
        adjuster = pycolmap.create_default_bundle_adjuster(options, config, rec)
        summary = adjuster.solve()
        wall = time.perf_counter() - t0
        ceres = summary.ceres_summary
        out = scene_from_reconstruction(rec)
        adjusted = _merge_back(scene, out)
        result = ColmapBAResult(
            initial_cost=float(ceres.initial_cost), final_cost=float(ceres.final_cost),
            iterations=int(ceres.num_successful_steps + ceres.num_unsuccessful_steps),
            termination=str(ceres.message), usable=bool(summary.is_solution_usable()),
            wall_time_s=wall, num_residuals=int(ceres.num_residuals),
            linear_solver=str(ceres.linear_solver_type_used).rpartition(".")[2],
            kept_observations=observations_held(scene, out))
    log.info("COLMAP bundle adjustment: cost %.6g -> %.6g, %s iterations, %.3f s (%s)",
             result.initial_cost, result.final_cost, result.iterations, result.wall_time_s, result.termination)
    return adjusted, result


def colmap_cost(scene: Scene, observations: np.ndarray | None = None) -> float:
    """Ceres' trivial-loss cost ½ Σ ‖projected − observed‖² (pixels) of every observation in a
    posed image (of those ``observations`` (M,) bool marks, if given), projected with COLMAP's camera
    models (``Camera.img_from_cam`` with ``check_cheirality=True``: a point behind the camera
    contributes 0, as in COLMAP's cost)."""
    xyz_cam, cam = _points_in_cam(scene)
    uv = np.full((len(xyz_cam), 2), np.nan)
    for c in np.unique(cam):
        sel = cam == c
        uv[sel] = _pycolmap_camera(scene, int(c)).img_from_cam(xyz_cam[sel], check_cheirality=True)
    used = scene.image_posed[scene.obs_image]
    if observations is not None:
        used = used & observations
    r = (uv - scene.obs_xy)[used]
    r = r[np.all(np.isfinite(r), axis=1)]
    return 0.5 * float(np.sum(r * r))


def observation_keys(scene: Scene) -> np.ndarray:
    """(M,) int64 key COLMAP image id · 2³² + point2D index of every observation."""
    return scene.image_id[scene.obs_image] * (1 << 32) + scene.obs_keypoint


def observations_held(scene: Scene, out: Scene) -> np.ndarray:
    """(M,) bool: the observations of ``scene`` that ``out`` holds too (matched by :func:`observation_keys`)."""
    return np.isin(observation_keys(scene), observation_keys(out))


def _points_in_cam(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Every observed point in its camera frame (M, 3) and the camera index of each observation (M,)."""
    cam_from_world = scene.cam_from_world()[scene.obs_image]
    return cam_from_world.apply(scene.points_in_world[scene.obs_point]), scene.image_camera[scene.obs_image]


def _pycolmap_camera(scene: Scene, c: int) -> pycolmap.Camera:
    cams = scene.cameras
    return pycolmap.Camera(camera_id=int(cams.camera_id[c]), model=cams.model[c], width=int(cams.width[c]),
                           height=int(cams.height[c]), params=np.asarray(cams.params[c], dtype=np.float64))


def without_negative_depth(scene: Scene) -> Scene:
    """COLMAP's ``FilterObservationsWithNegativeDepth`` (run by ``pycolmap.bundle_adjustment`` first):
    the scene without observations whose point has depth z < 2.2e-16 in its posed camera, nor the
    points this leaves with fewer than two observations (COLMAP deletes a track that short)."""
    z = scene.cam_from_world()[scene.obs_image].apply(scene.points_in_world[scene.obs_point])[:, 2]
    keep = (z >= np.finfo(np.float64).eps) | ~scene.image_posed[scene.obs_image]
    if not np.all(keep):
        log.info("leaving %d observations with negative depth out", int(np.count_nonzero(~keep)))
    return _keep_observations(scene, keep)


def _with_adjustable_points(scene: Scene) -> Scene:
    """The scene without points observed fewer than twice (and their observations)."""
    return _keep_observations(scene, np.ones(len(scene.obs_image), dtype=bool))


def _keep_observations(scene: Scene, keep_obs: np.ndarray) -> Scene:
    """The observations ``keep_obs`` (M,) bool of the scene, without the points they leave observed
    fewer than twice."""
    counts = np.bincount(scene.obs_point[keep_obs], minlength=len(scene.point_id))
    keep_point = counts >= 2
    keep_obs = keep_obs & keep_point[scene.obs_point]
    if np.all(keep_obs) and np.all(keep_point):
        return scene
    if not np.all(keep_point):
        log.info("leaving %d points with fewer than two observations out", int(np.count_nonzero(~keep_point)))
    new_index = np.cumsum(keep_point) - 1
    return scene.with_changes(
        point_id=scene.point_id[keep_point], points_in_world=scene.points_in_world[keep_point],
        point_color=scene.point_color[keep_point], obs_image=scene.obs_image[keep_obs],
        obs_point=new_index[scene.obs_point[keep_obs]], obs_keypoint=scene.obs_keypoint[keep_obs],
        obs_xy=scene.obs_xy[keep_obs])


def _match(ids_out: np.ndarray, ids_in: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Indices (into ids_in, into ids_out) of the ids present in both."""
    common, i_in, i_out = np.intersect1d(ids_in, ids_out, assume_unique=True, return_indices=True)
    if what != "point" and len(common) != len(ids_in):
        raise RuntimeError(f"COLMAP's reconstruction lost {len(ids_in) - len(common)} {what}s")
    return i_in, i_out


def _merge_back(scene: Scene, out: Scene) -> Scene:
    """``scene`` with the poses, points and intrinsics of ``out`` (COLMAP's result), matched by ids.

    Everything else (observations, layout, points left out of COLMAP's adjustment) stays as in ``scene``.
    """
    shift = out.origin - scene.origin   # both local; world = local + origin
    f_in, f_out = _match(out.layout.frame_id, scene.layout.frame_id, "frame")
    rig_from_world = _shift_rig_from_world(out.rig_from_world[f_out], shift)
    R = scene.rig_from_world.rotation.copy()
    t = scene.rig_from_world.translation.copy()
    R[f_in], t[f_in] = rig_from_world.rotation, rig_from_world.translation

    sensor_key_in = _sensor_keys(scene)
    sensor_key_out = _sensor_keys(out)
    s_in, s_out = _match(sensor_key_out, sensor_key_in, "sensor")
    sR = scene.sensor_from_rig.rotation.copy()
    st = scene.sensor_from_rig.translation.copy()
    sR[s_in], st[s_in] = out.sensor_from_rig.rotation[s_out], out.sensor_from_rig.translation[s_out]

    p_in, p_out = _match(out.point_id, scene.point_id, "point")
    points = scene.points_in_world.copy()
    points[p_in] = out.points_in_world[p_out] + shift

    c_in, c_out = _match(out.cameras.camera_id, scene.cameras.camera_id, "camera")
    params = list(scene.cameras.params)
    for ci, co in zip(c_in, c_out):
        params[ci] = np.asarray(out.cameras.params[co], dtype=np.float64).copy()
    cameras = CameraTable(camera_id=scene.cameras.camera_id, model=scene.cameras.model,
                          width=scene.cameras.width, height=scene.cameras.height, params=tuple(params))
    return scene.with_changes(rig_from_world=Rigid(R, t), sensor_from_rig=Rigid(sR, st),
                              points_in_world=points, cameras=cameras)


def _shift_rig_from_world(rig_from_world: Rigid, shift: np.ndarray) -> Rigid:
    """Re-express rig_from_world (local about out.origin) about scene.origin: x_out = x_in − shift."""
    t = rig_from_world.translation - np.einsum("nij,j->ni", rig_from_world.rotation, shift)
    return Rigid(rig_from_world.rotation, t)


def _sensor_keys(scene: Scene) -> np.ndarray:
    """(S,) int64 key rig_id · 2³² + camera_id of every sensor (COLMAP: a sensor is a camera of a rig)."""
    lay = scene.layout
    return lay.rig_id[lay.sensor_rig] * (1 << 32) + scene.cameras.camera_id[lay.sensor_camera]
