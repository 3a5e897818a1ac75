"""The adjustment problem: parameter layout, image residuals and Jacobians, priors, gauge, counting.

One engine for the three modes (``colmap_rig.config.Mode``): ``constrained`` (CRO-BBA),
``fixed-rig`` (every sensor_from_rig held) and ``unconstrained`` (classic BBA, built as one
one-sensor rig per camera and one frame per image, so the same code runs). Conventions —
perturbation, gauge, datum defect — are in docs/conventions.md.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from colmap_rig.config import Gauge, Mode, Refine, RefineOptions, SensorOptions
from colmap_rig.errors import InputError
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.problem.chain import compose_with_jacobians, points_in_cam
from colmap_rig.problem.linearization import CameraBlock, Linearization
from colmap_rig.problem.priors import SensorPriors
from colmap_rig.problem.projection import project
from colmap_rig.problem.state import State, gather_increments, perturb_rigid
from colmap_rig.scene.types import RigLayout, Scene

logger = logging.getLogger(__name__)

# COLMAP's threshold on the baseline component chosen for the 7th gauge dof
_GAUGE_BASELINE_MIN = 1e-9
# a held lever arm fixes the scale when |t| exceeds this fraction of the scene extent
_SCALE_FIXING_TRANSLATION = 1e-9

_REFINE_MASK = {
    Refine.BOTH: np.ones(6, dtype=bool),
    Refine.ROTATION: np.array([True, True, True, False, False, False]),
    Refine.TRANSLATION: np.array([False, False, False, True, True, True]),
    Refine.NONE: np.zeros(6, dtype=bool),
}


@dataclass(frozen=True)
class _ModelGroup:
    """Observations of one camera model: obs (n,) int64 rows, params (n,P)."""

    model: str
    obs: np.ndarray
    params: np.ndarray


def resolve_sensor_options(scene: Scene, options: RefineOptions) -> list[SensorOptions]:
    """Per scene sensor (S,) its SensorOptions; keys of ``options.sensors`` are sensor names or camera ids."""
    lay = scene.layout
    camera_ids = scene.cameras.camera_id[lay.sensor_camera]
    out: list[SensorOptions | None] = [None] * lay.num_sensors
    for key, sensor_options in options.sensors.items():
        hits = [s for s in range(lay.num_sensors) if lay.sensor_name[s] == key or str(camera_ids[s]) == key]
        if not hits:
            known = ", ".join(sorted(set(lay.sensor_name)))
            raise InputError(None, f"sensors.{key}: no sensor of that name or camera id (sensors: {known})")
        for s in hits:
            if out[s] is not None:
                raise InputError(None, f"sensors.{key}: sensor {lay.sensor_name[s]!r} is addressed twice")
            out[s] = sensor_options
    return [o if o is not None else SensorOptions() for o in out]


def _positive(values, what: str) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64)
    if not np.all(arr > 0):
        raise InputError(None, f"{what} must be > 0, got {tuple(arr)}")
    return arr


class Problem:
    """A bundle adjustment problem on a Scene, ready for the solver.

    Attributes: ``mode``; ``initial_state`` (State); ``frame_columns`` (F,6), ``sensor_columns``
    (S,6) int64 column of each dof, −1 where held; ``num_columns``; ``point_free`` (P,);
    ``obs_index`` (M,) rows of the scene's observation arrays used; ``obs_image`` (M,) scene image;
    ``obs_sigma_px`` (M,); ``priors`` (SensorPriors); ``counts`` (dict);
    ``expected_rank_deficiency``; ``initial_behind_camera`` (observations with z_cam ≤ 0 at start).
    """

    def __init__(self, *, mode: Mode, scene_shape: tuple[int, int, int], initial_state: State,
                 sensor_is_ref: np.ndarray, image_sensor: np.ndarray, image_frame: np.ndarray,
                 obs_index: np.ndarray, obs_image: np.ndarray, obs_point: np.ndarray, obs_xy: np.ndarray,
                 obs_sigma_px: np.ndarray, groups: tuple[_ModelGroup, ...], frame_columns: np.ndarray,
                 sensor_columns: np.ndarray, point_free: np.ndarray, priors: SensorPriors,
                 counts: dict, expected_rank_deficiency: int, column_names: tuple[str, ...]):
        self.mode = mode
        self.column_names = column_names         # (n,) what each reduced-system column is, for diagnoses
        self._scene_shape = scene_shape          # (images, frames, sensors) of the source scene
        self.initial_state = initial_state
        self.sensor_is_ref = sensor_is_ref
        self.image_sensor = image_sensor
        self.image_frame = image_frame
        self.obs_index = obs_index
        self.obs_image = obs_image
        self.obs_point = obs_point
        self.obs_sensor = image_sensor[obs_image]
        self.obs_frame = image_frame[obs_image]
        self.obs_xy = obs_xy
        self.obs_sigma_px = obs_sigma_px
        self._inv_sigma = 1.0 / obs_sigma_px
        self._groups = groups
        self.frame_columns = frame_columns
        self.sensor_columns = sensor_columns
        self.num_columns = int(max(frame_columns.max(initial=-1), sensor_columns.max(initial=-1)) + 1)
        self.point_free = point_free
        self.priors = priors
        self.counts = counts
        self.expected_rank_deficiency = expected_rank_deficiency
        sensor_has_free = np.any(sensor_columns >= 0, axis=1)
        self._with_sensor_block = bool(np.any(sensor_has_free))
        self._obs_sensor_block = np.where(sensor_has_free[self.obs_sensor], self.obs_sensor, -1)
        self.initial_behind_camera = int(np.count_nonzero(~self.cheirality(initial_state)))
        if self.initial_behind_camera:
            logger.warning("%d of %d observations have their point behind the camera at the start",
                           self.initial_behind_camera, len(obs_index))

    @property
    def num_observations(self) -> int:
        """M image observations in the problem."""
        return len(self.obs_index)

    def _project(self, p_cam: np.ndarray, jacobian: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """Whitened residuals (M,2) and whitened ∂r/∂p_cam (M,2,3) (None without jacobian)."""
        M = len(p_cam)
        res = np.empty((M, 2))
        J = np.empty((M, 2, 3)) if jacobian else None
        for g in self._groups:
            uv, Jg = project(g.model, p_cam[g.obs], g.params, jacobian)
            res[g.obs] = uv
            if jacobian:
                J[g.obs] = Jg
        res = (res - self.obs_xy) * self._inv_sigma[:, None]
        if jacobian:
            J *= self._inv_sigma[:, None, None]
        return res, J

    def residuals(self, state: State) -> tuple[np.ndarray, np.ndarray]:
        """Whitened image residuals (M,2) and whitened prior residuals (Q,); no Jacobians."""
        p_cam = points_in_cam(state, self.obs_sensor, self.obs_frame, self.obs_point)
        res, _ = self._project(p_cam, jacobian=False)
        return res, self.priors.residual(state.sensor_from_rig)

    def linearize(self, state: State) -> Linearization:
        """Residuals and Jacobians (of the local increments) at ``state``."""
        p_cam, d_frame, d_sensor, d_point = compose_with_jacobians(
            state, self.obs_sensor, self.obs_frame, self.obs_point)
        res, J_cam = self._project(p_cam, jacobian=True)
        blocks = [CameraBlock(name="rig_from_world", obs_block=self.obs_frame,
                              jacobian=J_cam @ d_frame, column=self.frame_columns)]
        if self._with_sensor_block:
            blocks.append(CameraBlock(name="sensor_from_rig", obs_block=self._obs_sensor_block,
                                      jacobian=J_cam @ d_sensor, column=self.sensor_columns))
        return Linearization(
            residual=res, obs_point=self.obs_point, point_jacobian=J_cam @ d_point,
            point_free=self.point_free, camera_blocks=tuple(blocks),
            prior_residual=self.priors.residual(state.sensor_from_rig),
            prior_jacobian=self.priors.jacobian(state.sensor_from_rig, self.sensor_columns, self.num_columns),
            num_columns=self.num_columns)

    def retract(self, state: State, delta_columns: np.ndarray, delta_points: np.ndarray) -> State:
        """Apply a step: delta_columns (n,) over the reduced columns, delta_points (P,3) (held points ignored)."""
        delta_columns = np.asarray(delta_columns, dtype=np.float64)
        delta_points = np.asarray(delta_points, dtype=np.float64)
        if delta_columns.shape != (self.num_columns,):
            raise ValueError(f"{delta_columns.shape=} but expected ({self.num_columns},)")
        if delta_points.shape != state.points.shape:
            raise ValueError(f"{delta_points.shape=} but expected {state.points.shape}")
        return State(
            sensor_from_rig=perturb_rigid(state.sensor_from_rig,
                                          gather_increments(self.sensor_columns, delta_columns)),
            rig_from_world=perturb_rigid(state.rig_from_world,
                                         gather_increments(self.frame_columns, delta_columns)),
            points=state.points + np.where(self.point_free[:, None], delta_points, 0.0))

    def cheirality(self, state: State) -> np.ndarray:
        """(M,) bool: the observation's point is in front of its camera (z_cam > 0)."""
        return points_in_cam(state, self.obs_sensor, self.obs_frame, self.obs_point)[:, 2] > 0

    def cam_from_world(self, state: State) -> Rigid:
        """Pose of every scene image (I,) (meaningless where unposed)."""
        return state.sensor_from_rig[self.image_sensor].compose(state.rig_from_world[self.image_frame])

    def state_from_scene(self, scene: Scene) -> State:
        """The inverse of :meth:`to_scene`: the state of a scene with this problem's images, layout
        (the grouped one, or in unconstrained mode the trivial one ``to_scene`` writes) and points."""
        if (scene.num_images, len(scene.point_id)) != (self._scene_shape[0], self.initial_state.points.shape[0]):
            raise ValueError("scene does not have this problem's images and points")
        if self.mode == Mode.UNCONSTRAINED:
            return State(sensor_from_rig=Rigid.identity(len(self.initial_state.sensor_from_rig)),
                         rig_from_world=scene.cam_from_world(), points=scene.points_in_world.copy())
        return State(sensor_from_rig=scene.sensor_from_rig, rig_from_world=scene.rig_from_world,
                     points=scene.points_in_world.copy())

    def to_scene(self, state: State, scene: Scene) -> Scene:
        """The refined poses and points written into ``scene`` (the scene the problem was built from).

        Unconstrained mode returns trivial rigs: one rig per camera, one frame per image.
        """
        lay = scene.layout
        if (scene.num_images, lay.num_frames, lay.num_sensors) != self._scene_shape:
            raise ValueError(f"scene has (images, frames, sensors) = "
                             f"{(scene.num_images, lay.num_frames, lay.num_sensors)} but the problem was "
                             f"built on {self._scene_shape}")
        if self.mode != Mode.UNCONSTRAINED:
            return scene.with_changes(sensor_from_rig=state.sensor_from_rig,
                                      rig_from_world=state.rig_from_world, points_in_world=state.points)
        cams = scene.cameras
        C, I = len(cams), scene.num_images
        trivial = RigLayout(
            rig_id=cams.camera_id.copy(), rig_ref_sensor=np.arange(C), sensor_rig=np.arange(C),
            sensor_camera=np.arange(C), sensor_name=tuple(f"camera {i}" for i in cams.camera_id),
            frame_id=scene.image_id.copy(), frame_rig=scene.image_camera.copy(),
            frame_name=tuple(scene.image_name), image_sensor=scene.image_camera.copy(),
            image_frame=np.arange(I))
        return scene.with_changes(layout=trivial, sensor_from_rig=Rigid.identity(C),
                                  rig_from_world=state.rig_from_world, frame_posed=scene.image_posed.copy(),
                                  points_in_world=state.points)


def _select_observations(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Rows of the observation arrays kept (posed image, point seen in ≥ 2 posed images) and point_free (P,)."""
    P = len(scene.point_id)
    posed = np.flatnonzero(scene.image_posed[scene.obs_image])
    pairs = np.unique(scene.obs_point[posed] * scene.num_images + scene.obs_image[posed])
    views = np.bincount(pairs // scene.num_images, minlength=P)
    point_free = views >= 2
    keep = posed[point_free[scene.obs_point[posed]]]
    dropped = len(posed) - len(keep)
    if dropped:
        logger.info("%d observations of %d points seen in fewer than 2 posed images left out",
                    dropped, int(np.count_nonzero((views > 0) & ~point_free)))
    return keep, point_free


def _choose_gauge(image_order: np.ndarray, image_sensor: np.ndarray, image_frame: np.ndarray,
                  const_sensor: np.ndarray, frame_free: np.ndarray, image_used: np.ndarray,
                  rig_from_world: Rigid, datum_defect: int, rule: Gauge) -> tuple[int, int, int]:
    """A minimal gauge on well-conditioned parameters: (frame1, frame2, axis) with −1 where none.

    frame1: frame of the first image (by image id) of a held sensor, as COLMAP's
    TWO_CAMS_FROM_WORLD; frame2, axis: with ``Gauge.FARTHEST`` the frame of such an image farthest
    from frame1, with ``Gauge.COLMAP`` (COLMAP's exact choice) the first later such image in another
    frame whose baseline has a component > 1e-9 — in a rig block often a neighbour a few decimetres
    away, over which a held scale lets the block's scale drift and slows convergence (measured on the
    Maltese block: 41–100+ iterations unconstrained vs 8–9); axis: the largest component of that
    baseline (frame1_from_frame2's translation). frame2 only when the scale is free (datum_defect 7).
    """
    ok = const_sensor[image_sensor[image_order]] & frame_free[image_frame[image_order]] & image_used[image_order]
    candidates = image_order[ok]
    if candidates.size == 0:
        return -1, -1, -1
    frame1 = int(image_frame[candidates[0]])
    if datum_defect < 7:
        return frame1, -1, -1
    others = candidates[image_frame[candidates] != frame1]
    frames2 = image_frame[others]
    f1 = rig_from_world[np.array([frame1])]
    baseline = f1.compose(rig_from_world[frames2].inverse()).translation if len(frames2) else np.zeros((0, 3))
    big = np.flatnonzero(np.max(np.abs(baseline), axis=1) > _GAUGE_BASELINE_MIN)
    if big.size == 0:
        return frame1, -1, -1
    k = big[0] if rule == Gauge.COLMAP else int(np.argmax(np.linalg.norm(baseline, axis=1)))
    return frame1, int(frames2[k]), int(np.argmax(np.abs(baseline[k])))


def _sensor_priors(sensor_name: tuple[str, ...], sensor_options: list[SensorOptions], mode: Mode,
                   sensor_is_ref: np.ndarray, sensor_used: np.ndarray, sensor_mask: np.ndarray,
                   prior_value: Rigid) -> SensorPriors:
    """Priors on sensor_from_rig (constrained mode, non-reference sensors, free dofs only)."""
    rot_s, rot_v, rot_w, tr_s, tr_v, tr_w = [], [], [], [], [], []
    for s, o in enumerate(sensor_options):
        if o.prior_rotation_sigma_deg is None and o.prior_translation_sigma is None:
            continue
        if mode != Mode.CONSTRAINED or sensor_is_ref[s] or not sensor_used[s]:
            logger.info("sensor %r: sensor_from_rig prior ignored (%s)", sensor_name[s],
                        f"mode {mode}" if mode != Mode.CONSTRAINED
                        else "reference sensor" if sensor_is_ref[s] else "no observations")
            continue
        if o.prior_rotation_sigma_deg is not None:
            sig = _positive(o.prior_rotation_sigma_deg, f"sensors.{sensor_name[s]}.prior_rotation_sigma_deg")
            if sensor_mask[s, :3].all():
                rot_s.append(s)
                rot_v.append(prior_value.rotation[s])
                rot_w.append(1.0 / np.deg2rad(sig))
            else:
                logger.info("sensor %r: rotation held, its rotation prior is ignored", sensor_name[s])
        if o.prior_translation_sigma is not None:
            sig = _positive(o.prior_translation_sigma, f"sensors.{sensor_name[s]}.prior_translation_sigma")
            if sensor_mask[s, 3:].all():
                tr_s.append(s)
                tr_v.append(prior_value.translation[s])
                tr_w.append(1.0 / sig)
            else:
                logger.info("sensor %r: translation held, its translation prior is ignored", sensor_name[s])
    return SensorPriors(
        rot_sensor=np.array(rot_s, dtype=np.int64), rot_value=np.array(rot_v).reshape(-1, 3, 3),
        rot_inv_sigma=np.array(rot_w).reshape(-1, 3), trans_sensor=np.array(tr_s, dtype=np.int64),
        trans_value=np.array(tr_v).reshape(-1, 3), trans_inv_sigma=np.array(tr_w).reshape(-1, 3))


def build_problem(scene: Scene, options: RefineOptions, *, given_sensor_from_rig: Rigid | None = None,
                  fix_gauge: bool = True) -> Problem:
    """The adjustment problem of ``scene`` in ``options.mode``.

    given_sensor_from_rig (S,): value of the sensor_from_rig priors (default: the scene's).
    fix_gauge=False holds no gauge dofs (the system then has rank deficiency ``counts['datum_defect']``).
    """
    lay = scene.layout
    mode = Mode(options.mode)
    S_scene = lay.num_sensors
    if given_sensor_from_rig is not None and len(given_sensor_from_rig) != S_scene:
        raise ValueError(f"len(given_sensor_from_rig)={len(given_sensor_from_rig)} but expected ({S_scene},)")
    prior_value = scene.sensor_from_rig if given_sensor_from_rig is None else given_sensor_from_rig
    sensor_options = resolve_sensor_options(scene, options)
    sigma_scene_sensor = np.array([o.image_sigma_px if o.image_sigma_px is not None else options.image_sigma_px
                                   for o in sensor_options])
    _positive(sigma_scene_sensor, "image_sigma_px")

    # -- the engine's own layout: the scene's rigs, or one one-sensor rig per camera and a frame per image
    if mode == Mode.UNCONSTRAINED:
        C = len(scene.cameras)
        image_sensor = scene.image_camera.astype(np.int64)
        image_frame = np.arange(scene.num_images)
        sensor_is_ref = np.ones(C, dtype=bool)
        frame_posed = scene.image_posed
        frame_name = tuple(scene.image_name)
        state = State(sensor_from_rig=Rigid.identity(C), rig_from_world=scene.cam_from_world(),
                      points=scene.points_in_world.copy())
    else:
        image_sensor = lay.image_sensor.astype(np.int64)
        image_frame = lay.image_frame.astype(np.int64)
        sensor_is_ref = lay.sensor_is_ref
        frame_posed = scene.frame_posed
        frame_name = tuple(lay.frame_name)
        state = State(sensor_from_rig=scene.sensor_from_rig, rig_from_world=scene.rig_from_world,
                      points=scene.points_in_world.copy())
    S, F = len(state.sensor_from_rig), len(state.rig_from_world)

    keep, point_free = _select_observations(scene)
    if keep.size == 0:
        raise InputError(None, "no observations of points seen in at least 2 posed images: nothing to adjust")
    obs_image = scene.obs_image[keep].astype(np.int64)
    obs_point = scene.obs_point[keep].astype(np.int64)
    image_used = np.bincount(obs_image, minlength=scene.num_images) > 0
    frame_used = np.bincount(image_frame[obs_image], minlength=F) > 0
    sensor_used = np.bincount(image_sensor[obs_image], minlength=S) > 0

    # -- free dofs (before the gauge)
    frame_free = frame_posed & frame_used
    frame_mask = np.repeat(frame_free[:, None], 6, axis=1)
    sensor_mask = np.zeros((S, 6), dtype=bool)
    if mode == Mode.CONSTRAINED:
        for s in range(S):
            if not sensor_is_ref[s] and sensor_used[s]:
                sensor_mask[s] = _REFINE_MASK[Refine(sensor_options[s].refine)]

    priors = _sensor_priors(lay.sensor_name, sensor_options, mode, sensor_is_ref, sensor_used, sensor_mask,
                            prior_value)

    # -- datum defect: 7, or 6 when a held or prior'd non-zero sensor_from_rig translation fixes the scale
    pts = state.points[point_free]
    extent = float(np.sqrt(np.mean(np.sum((pts - pts.mean(axis=0)) ** 2, axis=1)))) if len(pts) else 1.0
    tol = _SCALE_FIXING_TRANSLATION * max(extent, np.finfo(float).tiny)
    t_norm = np.linalg.norm(state.sensor_from_rig.translation, axis=1)
    held_lever = (~sensor_is_ref) & sensor_used & ~sensor_mask[:, 3:].all(axis=1) & (t_norm > tol)
    prior_lever = np.linalg.norm(priors.trans_value, axis=1) > tol
    scale_fixed = bool(np.any(held_lever) or np.any(prior_lever))
    datum_defect = 6 if scale_fixed else 7

    # -- gauge (COLMAP's TWO_CAMS_FROM_WORLD, minimal)
    gauge: list[str] = []
    if fix_gauge:
        const_sensor = sensor_is_ref | ~sensor_mask.any(axis=1)
        frame1, frame2, axis = _choose_gauge(np.argsort(scene.image_id, kind="stable"), image_sensor,
                                             image_frame, const_sensor, frame_free, image_used,
                                             state.rig_from_world, datum_defect, Gauge(options.gauge))
        if frame1 >= 0:
            frame_mask[frame1] = False
            gauge.append(f"rig_from_world of frame {frame_name[frame1]!r}: rotation and translation")
        if frame2 >= 0:
            frame_mask[frame2, 3 + axis] = False
            gauge.append(f"rig_from_world of frame {frame_name[frame2]!r}: translation {'xyz'[axis]}")
        if datum_defect == 7 and frame2 < 0:
            logger.warning("no second frame with a baseline for the gauge: the scale is left free")
    num_gauge = 6 * (len(gauge) > 0) + (len(gauge) > 1)

    # -- columns: frames (frame-major, 6 each), then sensors
    n_frame = int(frame_mask.sum())
    frame_columns = np.full((F, 6), -1, dtype=np.int64)
    frame_columns[frame_mask] = np.arange(n_frame)
    sensor_columns = np.full((S, 6), -1, dtype=np.int64)
    sensor_columns[sensor_mask] = n_frame + np.arange(int(sensor_mask.sum()))

    # -- observation tables per camera model
    obs_camera = scene.image_camera[obs_image]
    groups = []
    for model in sorted(set(scene.cameras.model[c] for c in np.unique(obs_camera))):
        cams = [c for c in range(len(scene.cameras)) if scene.cameras.model[c] == model]
        table = np.stack([scene.cameras.params[c] for c in cams])
        row_of_camera = np.full(len(scene.cameras), -1)
        row_of_camera[cams] = np.arange(len(cams))
        rows = np.flatnonzero(row_of_camera[obs_camera] >= 0)
        groups.append(_ModelGroup(model=model, obs=rows, params=table[row_of_camera[obs_camera[rows]]]))
    obs_sigma = sigma_scene_sensor[lay.image_sensor[obs_image]]

    M, Q = len(keep), priors.num_rows
    num_params = int(frame_free.sum()) * 6 + int(sensor_mask.sum()) + 3 * int(point_free.sum())
    counts = dict(observations=2 * M + Q, parameters=num_params, datum_defect=datum_defect,
                  redundancy=2 * M + Q - num_params + datum_defect, gauge=gauge)
    logger.info("problem (%s): %d observations, %d image points, %d prior rows, %d unknowns, datum defect %d, "
                "redundancy %d; gauge: %s", mode, counts["observations"], M, Q, num_params, datum_defect,
                counts["redundancy"], "; ".join(gauge) or "none")
    return Problem(
        mode=mode, scene_shape=(scene.num_images, lay.num_frames, S_scene), initial_state=state,
        sensor_is_ref=sensor_is_ref, image_sensor=image_sensor, image_frame=image_frame, obs_index=keep,
        obs_image=obs_image, obs_point=obs_point, obs_xy=np.asarray(scene.obs_xy, dtype=np.float64)[keep],
        obs_sigma_px=obs_sigma, groups=tuple(groups), frame_columns=frame_columns,
        sensor_columns=sensor_columns, point_free=point_free, priors=priors, counts=counts,
        expected_rank_deficiency=datum_defect - num_gauge,
        column_names=_column_names(frame_columns, sensor_columns, frame_name,
                                   lay.sensor_name if mode != Mode.UNCONSTRAINED else tuple(
                                       f"camera {i}" for i in scene.cameras.camera_id),
                                   "image" if mode == Mode.UNCONSTRAINED else "exposure"))


_DOF_NAMES = ("rotation x", "rotation y", "rotation z", "translation x", "translation y", "translation z")


def _column_names(frame_columns: np.ndarray, sensor_columns: np.ndarray, frame_name: tuple[str, ...],
                  sensor_name: tuple[str, ...], frame_kind: str) -> tuple[str, ...]:
    """(n,) a readable name per reduced-system column, e.g. "rig_from_world of exposure '0042.jpg': rotation x"."""
    n = int(max(frame_columns.max(initial=-1), sensor_columns.max(initial=-1)) + 1)
    names = [""] * n
    for f, j in zip(*np.nonzero(frame_columns >= 0)):
        names[frame_columns[f, j]] = f"rig_from_world of {frame_kind} {frame_name[f]!r}: {_DOF_NAMES[j]}"
    for k, j in zip(*np.nonzero(sensor_columns >= 0)):
        names[sensor_columns[k, j]] = f"sensor_from_rig of sensor {sensor_name[k]!r}: {_DOF_NAMES[j]}"
    return tuple(names)
