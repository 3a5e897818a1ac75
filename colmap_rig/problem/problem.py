"""The adjustment problem: parameter layout, image residuals and Jacobians, priors, gauge, counting.

One engine for the three modes (``colmap_rig.config.Mode``): ``constrained`` (CRO-BBA),
``fixed-rig`` (every sensor_from_rig held) and ``unconstrained`` (classic BBA, built as one
one-sensor rig per camera and one frame per image, so the same code runs). Conventions —
perturbation, gauge, datum defect — are in docs/conventions.md.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from colmap_rig.config import Gauge, Mode, Refine, RefineOptions, SensorOptions
from colmap_rig.errors import InputError
from colmap_rig.geometry import so3
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.indexsets import distinct, member
from colmap_rig.problem.chain import chain_jacobians, points_in_cam
from colmap_rig.problem.intrinsics import Intrinsics, build_intrinsics, write_back_cameras
from colmap_rig.problem.linearization import CameraBlock, Linearization
from colmap_rig.problem.priors import ExposurePriors, PointPriors, SensorPriors
from colmap_rig.problem.projection import fused_residuals, project_fused
from colmap_rig.problem.state import State, gather_increments, perturb_rigid
from colmap_rig.scene.types import CameraTable, RigLayout, Scene

if TYPE_CHECKING:
    import scipy.sparse as sp

logger = logging.getLogger(__name__)

# COLMAP's threshold on the baseline component chosen for the 7th gauge dof
_GAUGE_BASELINE_MIN = 1e-9
# a held lever arm fixes the scale when |t| exceeds this fraction of the scene extent
_SCALE_FIXING_TRANSLATION = 1e-9
# residuals within this many ulps of the measured coordinates count as exact (LM stops there)
_ROUND_OFF_ULPS = 4.0

_REFINE_MASK = {
    Refine.BOTH: np.ones(6, dtype=bool),
    Refine.ROTATION: np.array([True, True, True, False, False, False]),
    Refine.TRANSLATION: np.array([False, False, False, True, True, True]),
    Refine.NONE: np.zeros(6, dtype=bool),
}


@dataclass(frozen=True, kw_only=True)
class PointControl:
    """Control points for build_problem: point index (K,), value (K,3) in the scene's local
    coordinates, sigma (K,3): 0 held, > 0 weighted, NaN free."""

    point: np.ndarray
    value: np.ndarray
    sigma: np.ndarray


@dataclass(frozen=True, kw_only=True)
class ExposureControl:
    """GNSS/INS data for build_problem: scene image (N,), value (N,3) local, sigma (N,3) (> 0, NaN where
    not observed), antenna (N,3) or (3,) in the rig frame; optionally the attitude rig_from_world
    (N,3,3) with σ (N,3) rad about the rig axes (NaN rows: no attitude)."""

    image: np.ndarray
    value: np.ndarray
    sigma: np.ndarray
    antenna: np.ndarray
    attitude: np.ndarray | None = None
    attitude_sigma: np.ndarray | None = None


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
                 obs_sigma_px: np.ndarray, intrinsics: Intrinsics, frame_columns: np.ndarray,
                 sensor_columns: np.ndarray, point_free: np.ndarray, priors: SensorPriors,
                 exposure_priors: ExposurePriors | None, point_priors: PointPriors,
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
        self.intrinsics = intrinsics
        self.frame_columns = frame_columns
        self.sensor_columns = sensor_columns
        self.num_columns = len(column_names)
        self.point_free = point_free
        self.priors = priors
        self.exposure_priors = exposure_priors
        self.point_priors = point_priors
        held = point_priors.held
        self._point_axis_held = held if held.any() else None
        self.counts = counts
        self.expected_rank_deficiency = expected_rank_deficiency
        sensor_has_free = np.any(sensor_columns >= 0, axis=1)
        self._with_sensor_block = bool(np.any(sensor_has_free))
        self._obs_sensor_block = np.where(sensor_has_free[self.obs_sensor], self.obs_sensor, -1)
        self._initial_in_front = self._in_front(initial_state)
        self._initial_in_front.flags.writeable = False
        self.initial_behind_camera = int(np.count_nonzero(~self._initial_in_front))
        if self.initial_behind_camera:
            logger.warning("%d of %d observations have their point behind the camera at the start",
                           self.initial_behind_camera, len(obs_index))

    @property
    def round_off_cost(self) -> float:
        """½Σ(k·ε·|observed|/σ)² over the image coordinates, k = 4: below this cost the residuals are at
        the floating-point resolution of the measurements (reached only by error-free data)."""
        return 0.5 * float(np.sum((_ROUND_OFF_ULPS * np.finfo(float).eps * np.abs(self.obs_xy)
                                   * self._inv_sigma[:, None]) ** 2))

    @property
    def num_observations(self) -> int:
        """M image observations in the problem."""
        return len(self.obs_index)

    def _complete(self, state: State) -> State:
        """``state`` with the initial intrinsics where it carries none (a State built by pose only)."""
        if len(state.intrinsics) == len(self.intrinsics.groups):
            return state
        return replace(state, intrinsics=self.initial_state.intrinsics,
                       intrinsics_delta=self.initial_state.intrinsics_delta)

    def _project(self, p_cam: np.ndarray, state: State, jacobian: bool, rows: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray | None, list[np.ndarray | None], list[tuple]]:
        """Whitened residuals (M,2), whitened ∂r/∂p_cam (M,2,3) (None without jacobian) and per
        intrinsics group the whitened ∂r/∂params (M_g,2,P) of its observations (None when held), and
        where each group's observations are: (at, out), ``at`` their rows of the group's arrays and
        ``out`` of the result. ``rows``: of those observations only ((M,) distinct, p_cam theirs)."""
        M = len(p_cam)
        res = np.empty((M, 2))
        J = np.empty((M, 2, 3)) if jacobian else None
        inv_sigma = self._inv_sigma if rows is None else self._inv_sigma[rows]
        J_params: list[np.ndarray | None] = []
        members = [_group_members(group.obs, rows) for group in self.intrinsics.groups]
        whiten = np.ones(M, dtype=bool)             # rows not whitened by the fused kernel
        for g, (group, (at, out)) in enumerate(zip(self.intrinsics.groups, members)):
            observed = self.obs_xy[group.obs[at]]
            if group.fused and not group.delta_columns.size:     # whitened in the kernel
                fused_residuals(group.calibration.name, p_cam, state.intrinsics[g], group.obs_camera[at], out,
                                observed, inv_sigma, res, J)
                whiten[out] = False
                J_params.append(None)
                continue
            params = _observation_params(group, state.intrinsics[g], state.intrinsics_delta[g], at)
            if group.fused:
                uv, Jg = project_fused(group.calibration.name, p_cam[out], params, jacobian)
                res[out] = uv - observed
                Jp = None
            else:
                r, Jg, Jp = group.calibration.residual(p_cam[out], observed, params)
                res[out] = r
                Jp = Jp * inv_sigma[out, None, None] if (jacobian and group.adjusted) else None
            if jacobian:
                J[out] = Jg
            J_params.append(Jp)
        if whiten.any():
            unwhitened = np.flatnonzero(whiten)
            res[unwhitened] *= inv_sigma[unwhitened, None]
            if jacobian:
                J[unwhitened] *= inv_sigma[unwhitened, None, None]
        return res, J, J_params, members

    def _prior_residual(self, state: State) -> np.ndarray:
        """Whitened camera-side prior rows (Q,): rig, intrinsics, exposure positions."""
        parts = [self.priors.residual(state.sensor_from_rig),
                 self.intrinsics.priors.residual(state.intrinsics, state.intrinsics_delta)]
        if self.exposure_priors is not None:
            parts.append(self.exposure_priors.residual(state.rig_from_world))
        return np.concatenate(parts)

    def _prior_jacobian(self, state: State) -> sp.csr_matrix | None:
        """Sparse (Q, n) ∂r/∂x of :meth:`_prior_residual`'s rows; None when there are none (no scipy.sparse)."""
        n = self.num_columns
        ip = self.intrinsics.priors
        if not (self.priors.num_rows or ip.num_rows or (self.exposure_priors is not None
                                                        and self.exposure_priors.num_rows)):
            return None
        import scipy.sparse as sp

        parts = [sp.csr_matrix(self.priors.jacobian(state.sensor_from_rig, self.sensor_columns, n)),
                 sp.csr_matrix((ip.inv_sigma, (np.arange(ip.num_rows), ip.column)), shape=(ip.num_rows, n))]
        if self.exposure_priors is not None:
            parts.append(self.exposure_priors.jacobian(state.rig_from_world, self.frame_columns, n))
        return sp.vstack(parts, format="csr")

    def residuals(self, state: State) -> tuple[np.ndarray, np.ndarray]:
        """Whitened image residuals (M,2) and every whitened prior row (Q + 3K,); no Jacobians."""
        return self.evaluate(state)[:2]

    def evaluate(self, state: State) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`residuals` and :meth:`cheirality` from one pose composition: (M,2), (Q + 3K,), (M,) bool."""
        state = self._complete(state)
        p_cam = points_in_cam(state, self.obs_sensor, self.obs_frame, self.obs_point)
        res = self._project(p_cam, state, jacobian=False)[0]
        prior = np.concatenate([self._prior_residual(state), self.point_priors.residual(state.points).ravel()])
        return res, prior, p_cam[:, 2] > 0

    def linearize(self, state: State, rows: np.ndarray | None = None) -> Linearization:
        """Residuals and Jacobians (of the local increments) at ``state``; of the image observations
        ``rows`` only ((R,) distinct, in their order) when given, the same numbers as those rows of the
        whole, with every prior row (the outlier tests take them range by range: at once they were
        43 MiB of L's command)."""
        state = self._complete(state)
        rows = None if rows is None else np.asarray(rows, dtype=np.int64)
        at = slice(None) if rows is None else rows
        obs_sensor, obs_frame, obs_point = self.obs_sensor[at], self.obs_frame[at], self.obs_point[at]
        p_cam = points_in_cam(state, obs_sensor, obs_frame, obs_point)
        res, J_cam, J_params, members = self._project(p_cam, state, jacobian=True, rows=rows)
        J_frame, J_sensor, point_jacobian = chain_jacobians(state, obs_sensor, obs_frame, obs_point, J_cam)
        M = len(p_cam)
        blocks = [CameraBlock(name="rig_from_world", obs_block=obs_frame,
                              jacobian=J_frame, column=self.frame_columns)]
        if self._with_sensor_block:
            blocks.append(CameraBlock(name="sensor_from_rig", obs_block=self._obs_sensor_block[at],
                                      jacobian=J_sensor, column=self.sensor_columns))
        for g, (group, Jp, (mine, out)) in enumerate(zip(self.intrinsics.groups, J_params, members)):
            if Jp is None:
                continue
            jac = np.zeros((M, 2, Jp.shape[2]))
            jac[out] = Jp
            for name, instance, columns in ((f"intrinsics {g}", group.obs_camera, group.columns),
                                            (f"intrinsics deltas {g}", group.obs_delta, group.delta_columns)):
                if not np.any(columns >= 0):
                    continue
                obs_block = np.full(M, -1, dtype=np.int64)
                obs_block[out] = instance[mine]
                blocks.append(CameraBlock(name=name, obs_block=obs_block, jacobian=jac, column=columns))
        if self._point_axis_held is not None:
            point_jacobian *= ~self._point_axis_held[obs_point][:, None, :]
        pp = self.point_priors
        return Linearization(
            residual=res, obs_point=obs_point, point_jacobian=point_jacobian,
            point_free=self.point_free, camera_blocks=tuple(blocks),
            prior_residual=self._prior_residual(state), prior_jacobian=self._prior_jacobian(state),
            num_columns=self.num_columns, point_prior_point=pp.point,
            point_prior_residual=pp.residual(state.points), point_prior_inv_sigma=pp.inv_sigma,
            point_axis_held=self._point_axis_held)

    def retract(self, state: State, delta_columns: np.ndarray, delta_points: np.ndarray) -> State:
        """Apply a step: delta_columns (n,) over the reduced columns, delta_points (P,3) (held points ignored)."""
        delta_columns = np.asarray(delta_columns, dtype=np.float64)
        delta_points = np.asarray(delta_points, dtype=np.float64)
        if delta_columns.shape != (self.num_columns,):
            raise ValueError(f"{delta_columns.shape=} but expected ({self.num_columns},)")
        if delta_points.shape != state.points.shape:
            raise ValueError(f"{delta_points.shape=} but expected {state.points.shape}")
        state = self._complete(state)
        point_step = np.where(self.point_free[:, None], delta_points, 0.0)
        if self._point_axis_held is not None:
            point_step = np.where(self._point_axis_held, 0.0, point_step)
        groups = self.intrinsics.groups
        return State(
            sensor_from_rig=perturb_rigid(state.sensor_from_rig,
                                          gather_increments(self.sensor_columns, delta_columns)),
            rig_from_world=perturb_rigid(state.rig_from_world,
                                         gather_increments(self.frame_columns, delta_columns)),
            points=state.points + point_step,
            intrinsics=tuple(v + gather_increments(g.columns, delta_columns)
                             for v, g in zip(state.intrinsics, groups)),
            intrinsics_delta=tuple(d + gather_increments(g.delta_columns, delta_columns)
                                   for d, g in zip(state.intrinsics_delta, groups)))

    def cheirality(self, state: State) -> np.ndarray:
        """(M,) bool: the observation's point is in front of its camera (z_cam > 0). That of ``initial_state``
        is found once, with the problem, and returned read-only: the convergence rounds and the solver ask
        for it again. (Its residuals are not kept: held from the build on, the (M, 2) array raised the sfm
        benchmark's peak by 17 MiB, the heap's layout changing.)"""
        return self._initial_in_front if state is self.initial_state else self._in_front(state)

    def _in_front(self, state: State) -> np.ndarray:
        return points_in_cam(state, self.obs_sensor, self.obs_frame, self.obs_point)[:, 2] > 0

    def observation_rays(self, state: State, rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Per observation the unit ray (M, 3) through its measured pixel in its camera's frame, under the
        intrinsics of ``state``, and the angle (M,) one pixel subtends there (radians per px); of the
        observations ``rows`` only ((K,) distinct, in their order) when given (the same to round-off: a
        distortion's Newton inverse stops when all rays of its batch have converged)."""
        state = self._complete(state)
        rows = None if rows is None else np.asarray(rows, dtype=np.int64)
        M = self.num_observations if rows is None else len(rows)
        rays, ray_dx = np.empty((M, 3)), np.empty((M, 3))
        for g, group in enumerate(self.intrinsics.groups):
            at, out = _group_members(group.obs, rows)
            params = _observation_params(group, state.intrinsics[g], state.intrinsics_delta[g], at)
            xy = self.obs_xy[group.obs[at]]
            rays[out] = group.calibration.unproject(xy, params)
            ray_dx[out] = group.calibration.unproject(xy + [1.0, 0.0], params)
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        ray_dx /= np.linalg.norm(ray_dx, axis=1, keepdims=True)
        per_px = np.arctan2(np.linalg.norm(np.cross(rays, ray_dx), axis=1), np.einsum("mi,mi->m", rays, ray_dx))
        return rays, per_px

    def cam_from_world(self, state: State) -> Rigid:
        """Pose of every scene image (I,) (meaningless where unposed)."""
        return state.sensor_from_rig[self.image_sensor].compose(state.rig_from_world[self.image_frame])

    def state_from_scene(self, scene: Scene) -> State:
        """The inverse of :meth:`to_scene`: the state of a scene with this problem's images, layout
        (the grouped one, or in unconstrained mode the trivial one ``to_scene`` writes) and points."""
        if (scene.num_images, len(scene.point_id)) != (self._scene_shape[0], self.initial_state.points.shape[0]):
            raise ValueError("scene does not have this problem's images and points")
        held = dict(intrinsics=self.initial_state.intrinsics, intrinsics_delta=self.initial_state.intrinsics_delta)
        if self.mode == Mode.UNCONSTRAINED:
            return State(sensor_from_rig=Rigid.identity(len(self.initial_state.sensor_from_rig)),
                         rig_from_world=scene.cam_from_world(), points=scene.points_in_world.copy(), **held)
        return State(sensor_from_rig=scene.sensor_from_rig, rig_from_world=scene.rig_from_world,
                     points=scene.points_in_world.copy(), **held)

    def to_scene(self, state: State, scene: Scene, *, cameras: CameraTable | None = None) -> Scene:
        """The refined poses, points and intrinsics written into ``scene`` (the scene the problem was
        built from); photogrammetric cameras as their closest COLMAP model (``write_back_cameras``, or
        ``cameras`` when the caller has written them back already).

        Unconstrained mode returns trivial rigs: one rig per camera, one frame per image.
        """
        if cameras is not None:
            scene = scene.with_changes(cameras=cameras)
        elif self.intrinsics.adjusted or self.intrinsics.converted:
            scene = scene.with_changes(cameras=write_back_cameras(self.intrinsics, state, scene.cameras)[0])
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


def _group_members(group_obs: np.ndarray, rows: np.ndarray | None) -> tuple[slice | np.ndarray, np.ndarray]:
    """(at, out): a group's observations among ``rows`` ((R,) distinct; None: all observations), ``at``
    their rows of the group's arrays and ``out`` their places in ``rows`` (``group_obs`` ascending)."""
    if rows is None:
        return slice(None), group_obs
    if group_obs.size and group_obs[0] == 0 and group_obs[-1] == group_obs.size - 1:     # 0 … M_g − 1: all
        return rows, np.arange(rows.size)
    pos = np.minimum(np.searchsorted(group_obs, rows), max(group_obs.size - 1, 0))
    out = np.flatnonzero(group_obs[pos] == rows) if group_obs.size else np.zeros(0, dtype=np.int64)
    return pos[out], out


def _observation_params(group, values: np.ndarray, deltas: np.ndarray, at: slice | np.ndarray = slice(None)
                        ) -> np.ndarray:
    """(M_g, P) the intrinsics of each observation of ``group`` (of those ``at`` only): its camera's ``values``
    (C_g, P) plus its image-variant delta (``deltas`` (G_g, P)) where it has one."""
    params = values[group.obs_camera[at]]
    if group.delta_columns.size:
        obs_delta = group.obs_delta[at]
        has = obs_delta >= 0
        params = params.copy()
        params[has] += deltas[obs_delta[has]]
    return params


def _select_observations(scene: Scene, controlled: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of the observation arrays kept (posed image; point seen in ≥ 2 posed images, or in one
    when all its coordinates are controlled: ``controlled (P,)``) and point_free (P,)."""
    P = len(scene.point_id)
    posed = np.flatnonzero(scene.image_posed[scene.obs_image])
    pairs = distinct(scene.obs_point[posed] * scene.num_images + scene.obs_image[posed])
    views = np.bincount(pairs // scene.num_images, minlength=P)
    point_free = (views >= 2) | (controlled & (views >= 1))
    keep = posed[point_free[scene.obs_point[posed]]]
    dropped = len(posed) - len(keep)
    if dropped:
        logger.info("%d observations of %d points seen in fewer than 2 posed images left out",
                    dropped, int(np.count_nonzero((views > 0) & ~point_free)))
    return keep, point_free


def _point_priors(control: PointControl | None, points: np.ndarray) -> PointPriors:
    """Control rows on points (P,3): σ > 0 weighted, σ = 0 held (at the control value), NaN free."""
    P = len(points)
    if control is None or len(control.point) == 0:
        return PointPriors.none(P)
    sigma = np.asarray(control.sigma, dtype=np.float64)
    held = np.zeros((P, 3), dtype=bool)
    held[control.point] = sigma == 0
    weighted = sigma > 0
    inv = np.where(weighted, 1.0 / np.where(weighted, sigma, 1.0), 0.0)
    value = np.where(weighted | (sigma == 0), np.asarray(control.value, dtype=np.float64), 0.0)   # free axes: no value
    return PointPriors(point=np.asarray(control.point, dtype=np.int64), value=value, inv_sigma=inv, held=held)


def _exposure_priors(exposure: ExposureControl | None, scene: Scene, mode: Mode, image_frame: np.ndarray,
                     frame_free: np.ndarray) -> ExposurePriors | None:
    """GNSS/INS rows per free frame; rows of one exposure (the images of a rig) are averaged."""
    if exposure is None or len(exposure.image) == 0:
        return None
    image = np.asarray(exposure.image, dtype=np.int64)
    antenna = np.broadcast_to(np.asarray(exposure.antenna, dtype=np.float64), (len(image), 3))
    attitude = exposure.attitude
    if mode == Mode.UNCONSTRAINED:           # a frame is an image: antenna and attitude of that camera
        sensor = scene.sensor_from_rig[scene.layout.image_sensor[image]]
        antenna = sensor.apply(antenna)
        attitude = None if attitude is None else sensor.rotation @ attitude
    frame = image_frame[image]
    use = frame_free[frame]
    if not use.all():
        logger.info("%d exposure priors on unposed or unobserved exposures ignored", int(np.count_nonzero(~use)))
    frame, antenna = frame[use], antenna[use]
    value, sigma = np.asarray(exposure.value, dtype=np.float64)[use], np.asarray(exposure.sigma, dtype=np.float64)[use]
    frames, inverse, count = np.unique(frame, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    if np.any(count > 1):
        logger.info("%d exposures have several priors (one per image): averaged", int(np.sum(count > 1)))

    def mean(a: np.ndarray, weight: np.ndarray) -> np.ndarray:
        out = np.zeros((len(frames),) + a.shape[1:])
        np.add.at(out, inverse, np.nan_to_num(a) * weight.reshape((-1,) + (1,) * (a.ndim - 1)))
        total = np.bincount(inverse, weights=weight, minlength=len(frames))
        return out / np.maximum(total, 1e-300).reshape((-1,) + (1,) * (a.ndim - 1))

    ones = np.ones(len(frame))
    observed = np.zeros((len(frames), 3), dtype=bool)
    np.logical_or.at(observed, inverse, np.isfinite(sigma) & (sigma > 0))
    sig = mean(np.where(np.isfinite(sigma), sigma, 0.0), ones)
    rot = dict(rot_frame=np.zeros(0, np.int64), rot_value=np.zeros((0, 3, 3)), rot_inv_sigma=np.zeros((0, 3)))
    if attitude is not None:
        a_sig = np.asarray(exposure.attitude_sigma, dtype=np.float64)[use]
        has = np.all(np.isfinite(a_sig) & (a_sig > 0), axis=1) & np.all(np.isfinite(attitude[use]), axis=(1, 2))
        if has.any():
            w = has.astype(np.float64)
            with_rot = np.bincount(inverse, weights=w, minlength=len(frames)) > 0
            R = so3.project_to_so3(mean(np.where(has[:, None, None], attitude[use], 0.0), w)[with_rot])
            rot = dict(rot_frame=frames[with_rot], rot_value=R, rot_inv_sigma=1.0 / mean(a_sig, w)[with_rot])
    return ExposurePriors(frame=frames, antenna=mean(antenna, ones), value=mean(value, ones),
                          inv_sigma=np.where(observed, 1.0 / np.where(observed, sig, 1.0), 0.0), **rot)


def _control_defines_datum(positions: np.ndarray, has_xy: np.ndarray, has_z: np.ndarray) -> tuple[bool, str]:
    """Whether controlled positions (n,3) (their model coordinates) define the datum: ≥ 2 planimetric and
    ≥ 3 height positions, not all on one line. Returns (ok, what is there)."""
    n_xy, n_z = int(np.count_nonzero(has_xy)), int(np.count_nonzero(has_z))
    used = positions[has_xy | has_z]
    spread = np.linalg.svd(used - used.mean(axis=0), compute_uv=False) if len(used) >= 2 else np.zeros(3)
    non_collinear = len(spread) >= 2 and spread[1] > 1e-6 * max(spread[0], np.finfo(float).tiny)
    ok = n_xy >= 2 and n_z >= 3 and non_collinear
    return ok, f"{n_xy} planimetric and {n_z} height positions{'' if non_collinear else ', collinear'}"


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
                  fix_gauge: bool = True, control: PointControl | None = None,
                  exposure: ExposureControl | None = None, observation_sigma_px: np.ndarray | None = None) -> Problem:
    """The adjustment problem of ``scene`` in ``options.mode``, self-calibrating per ``options.cameras``.

    given_sensor_from_rig (S,): value of the sensor_from_rig priors (default: the scene's).
    fix_gauge=False holds no gauge dofs (the system then has rank deficiency ``counts['datum_defect']``).
    control, exposure: control points and GNSS exposure positions in the scene's local coordinates;
    when they define the datum (≥ 2 planimetric and 3 height positions, not collinear) d = 0 and no
    gauge is held. observation_sigma_px (scene observations,): a σ per image point (marks), NaN: the
    sensor's.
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

    point_priors = _point_priors(control, state.points)
    controlled = np.zeros(len(state.points), dtype=bool)
    if len(point_priors.point):
        given = (point_priors.inv_sigma > 0) | point_priors.held[point_priors.point]
        controlled[point_priors.point[given.all(axis=1)]] = True
        held = point_priors.held[point_priors.point]
        state.points[point_priors.point] = np.where(held, point_priors.value, state.points[point_priors.point])
    keep, point_free = _select_observations(scene, controlled)
    point_free &= ~point_priors.held.all(axis=1)
    if keep.size == 0:
        raise InputError(None, "no observations of points seen in at least 2 posed images: nothing to adjust")
    def kept(values: np.ndarray, dtype) -> np.ndarray:
        """The kept rows of a scene observation array: the array itself when every row is kept (the
        problem never writes into them)."""
        values = np.asarray(values, dtype=dtype)
        return values if keep.size == len(scene.obs_image) else values[keep]

    obs_image = kept(scene.obs_image, np.int64)
    obs_point = kept(scene.obs_point, np.int64)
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
    exposure_priors = _exposure_priors(exposure, scene, mode, image_frame, frame_free)
    if len(point_priors.point) or exposure_priors is not None:
        observed = member(point_priors.point, obs_point)
        positions = [state.points[point_priors.point[observed]]]     # where they are in the model: always finite
        axes = [((point_priors.inv_sigma > 0) | point_priors.held[point_priors.point])[observed]]
        if exposure_priors is not None:
            positions.append(state.rig_from_world[exposure_priors.frame].target_origin_in_source())
            axes.append(exposure_priors.inv_sigma > 0)
        positions, axes = np.concatenate(positions), np.concatenate(axes)
        ok, what = _control_defines_datum(positions, axes[:, :2].all(axis=1), axes[:, 2])
        if not ok:
            raise InputError(None, f"control points and exposure priors give {what}: the datum needs at least "
                                   f"2 planimetric and 3 height positions, not all on one line (observed "
                                   f"control points and posed exposures count)")
        datum_defect = 0

    # -- gauge (COLMAP's TWO_CAMS_FROM_WORLD, minimal)
    gauge: list[str] = []
    if fix_gauge and datum_defect:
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
    num_gauge = 6 * (len(gauge) > 0) + (len(gauge) > 1) if datum_defect else 0

    # -- columns: frames (frame-major, 6 each), then sensors
    n_frame = int(frame_mask.sum())
    frame_columns = np.full((F, 6), -1, dtype=np.int64)
    frame_columns[frame_mask] = np.arange(n_frame)
    sensor_columns = np.full((S, 6), -1, dtype=np.int64)
    sensor_columns[sensor_mask] = n_frame + np.arange(int(sensor_mask.sum()))

    # -- intrinsics: calibration groups and their free parameters, after the sensors' columns
    n_pose = n_frame + int(sensor_mask.sum())
    intrinsics = build_intrinsics(scene, options.cameras, obs_image, n_pose)
    obs_sigma = sigma_scene_sensor[lay.image_sensor[obs_image]]
    if observation_sigma_px is not None:
        given = kept(observation_sigma_px, np.float64)
        obs_sigma = np.where(np.isfinite(given), given, obs_sigma)
    state = State(sensor_from_rig=state.sensor_from_rig, rig_from_world=state.rig_from_world, points=state.points,
                  intrinsics=intrinsics.values, intrinsics_delta=intrinsics.deltas)

    M = len(keep)
    Q = priors.num_rows + intrinsics.priors.num_rows
    num_prior_obs = Q + (exposure_priors.num_observations if exposure_priors is not None else 0) \
        + point_priors.num_observations
    num_params = int(frame_free.sum()) * 6 + int(sensor_mask.sum()) + intrinsics.num_columns \
        + 3 * int(point_free.sum()) - int(np.count_nonzero(point_priors.held[point_free]))
    counts = dict(observations=2 * M + num_prior_obs, parameters=num_params, datum_defect=datum_defect,
                  redundancy=2 * M + num_prior_obs - num_params + datum_defect, gauge=gauge,
                  image_observations=2 * M, prior_observations=num_prior_obs,
                  intrinsics_parameters=intrinsics.num_columns)
    logger.info("problem (%s): %d observations, %d image points, %d prior rows, %d unknowns, datum defect %d, "
                "redundancy %d; gauge: %s", mode, counts["observations"], M, num_prior_obs, num_params, datum_defect,
                counts["redundancy"], "; ".join(gauge) or "none")
    return Problem(
        mode=mode, scene_shape=(scene.num_images, lay.num_frames, S_scene), initial_state=state,
        sensor_is_ref=sensor_is_ref, image_sensor=image_sensor, image_frame=image_frame, obs_index=keep,
        obs_image=obs_image, obs_point=obs_point, obs_xy=kept(scene.obs_xy, np.float64),
        obs_sigma_px=obs_sigma, intrinsics=intrinsics, frame_columns=frame_columns,
        sensor_columns=sensor_columns, point_free=point_free, priors=priors, exposure_priors=exposure_priors,
        point_priors=point_priors, counts=counts,
        expected_rank_deficiency=datum_defect - num_gauge,
        column_names=_column_names(frame_columns, sensor_columns, frame_name,
                                   lay.sensor_name if mode != Mode.UNCONSTRAINED else tuple(
                                       f"camera {i}" for i in scene.cameras.camera_id),
                                   "image" if mode == Mode.UNCONSTRAINED else "exposure")
        + intrinsics.column_names)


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
