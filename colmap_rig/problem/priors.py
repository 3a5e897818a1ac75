"""Prior rows: the soft rig constraint on sensor_from_rig, GNSS exposure positions, control points.

Soft rig constraint — whitened prior rows on sensor_from_rig (rotation and translation parts).

Rotation rows: r = Log(R_s · R_priorᵀ) / σ_rad (3,), components about the sensor's axes (the left
error, consistent with the left perturbation); ∂r/∂δθ_s = diag(1/σ) · J_l⁻¹(r·σ).
Translation rows: r = (t_s − t_prior) / σ (3,) in model units; ∂r/∂δt_s = diag(1/σ).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from colmap_rig.geometry import so3
from colmap_rig.geometry.se3 import Rigid

if TYPE_CHECKING:
    import scipy.sparse as sp


def left_jacobian_inverse(phi: np.ndarray) -> np.ndarray:
    """J_l⁻¹(φ) (N,3,3) of SO(3) for rotation vectors φ (N,3): Log(Exp(δ)Exp(φ)) ≈ φ + J_l⁻¹ δ."""
    theta2 = np.sum(phi * phi, axis=-1)
    theta = np.sqrt(theta2)
    small = theta < 1e-4
    safe = np.where(small, 1.0, theta)
    coeff = np.where(small, 1.0 / 12.0 + theta2 / 720.0,
                     1.0 / (safe * safe) - (1.0 + np.cos(safe)) / (2.0 * safe * np.sin(safe)))
    K = so3.hat(phi)
    return np.eye(3) - 0.5 * K + coeff[:, None, None] * (K @ K)


def rotation_prior_rows(R: np.ndarray, R_prior: np.ndarray, inv_sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Whitened rotation prior rows r = Log(R·R_priorᵀ)·(1/σ) (A,3) and ∂r/∂δθ (A,3,3) for the left
    perturbation R ← Exp(δθ)R: diag(1/σ)·J_l⁻¹(Log(R·R_priorᵀ))."""
    if len(R) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3, 3))
    phi = so3.log(R @ np.swapaxes(R_prior, 1, 2))
    return phi * inv_sigma, inv_sigma[:, :, None] * left_jacobian_inverse(phi)


@dataclass(frozen=True, kw_only=True)
class SensorPriors:
    """A rotation prior on sensors ``rot_sensor`` (A,), a translation prior on ``trans_sensor`` (B,).

    Row order: 3 rotation rows per entry of rot_sensor, then 3 translation rows per entry of trans_sensor.
    """

    rot_sensor: np.ndarray         # (A,) int64 sensor index
    rot_value: np.ndarray          # (A,3,3) prior rotation
    rot_inv_sigma: np.ndarray      # (A,3) 1/σ in rad⁻¹
    trans_sensor: np.ndarray       # (B,) int64
    trans_value: np.ndarray        # (B,3)
    trans_inv_sigma: np.ndarray    # (B,3) 1/σ in model units⁻¹

    @property
    def num_rows(self) -> int:
        return 3 * (len(self.rot_sensor) + len(self.trans_sensor))

    def residual(self, sensor_from_rig: Rigid) -> np.ndarray:
        """Whitened prior residuals (Q,)."""
        rot, _ = rotation_prior_rows(sensor_from_rig.rotation[self.rot_sensor], self.rot_value, self.rot_inv_sigma)
        dt = sensor_from_rig.translation[self.trans_sensor] - self.trans_value
        return np.concatenate([rot.ravel(), (dt * self.trans_inv_sigma).ravel()])

    def jacobian(self, sensor_from_rig: Rigid, sensor_columns: np.ndarray, num_columns: int) -> np.ndarray:
        """Dense ∂r/∂x (Q, num_columns); sensor_columns (S,6) with rotation and translation dofs of every
        prior'd part free (build_problem only makes priors on free dofs)."""
        A, B = len(self.rot_sensor), len(self.trans_sensor)
        J = np.zeros((self.num_rows, num_columns))
        if A:
            _, blocks = rotation_prior_rows(sensor_from_rig.rotation[self.rot_sensor], self.rot_value,
                                            self.rot_inv_sigma)                          # (A,3,3)
            rows = 3 * np.arange(A)[:, None, None] + np.arange(3)[None, :, None]     # (A,3,1)
            cols = sensor_columns[self.rot_sensor, :3][:, None, :]                   # (A,1,3)
            J[rows, cols] = blocks
        if B:
            rows = 3 * A + 3 * np.arange(B)[:, None] + np.arange(3)[None, :]         # (B,3)
            J[rows, sensor_columns[self.trans_sensor, 3:]] = self.trans_inv_sigma
        return J


@dataclass(frozen=True, kw_only=True)
class ExposurePriors:
    """GNSS/INS observations of frames: N antenna positions, then A attitudes.

    Position rows r = (R_fᵀ(a − t_f) − value) / σ (3 per row): a (N,3) is the antenna in the frame's rig
    coordinates (in unconstrained mode, where a frame is an image, in that camera's frame); with the
    left perturbation of rig_from_world ∂C/∂δθ = R_fᵀ [a − t_f]×, ∂C/∂δt = −R_fᵀ. Attitude rows
    r = Log(R_f·R_priorᵀ)/σ (3 per row, about the rig axes; see :func:`rotation_prior_rows`).
    Axes without an observation have inv_sigma 0 (rows kept, all zero; not counted in ℓ).
    """

    frame: np.ndarray        # (N,) int64 frame index
    antenna: np.ndarray      # (N,3)
    value: np.ndarray        # (N,3) local coordinates of the control frame
    inv_sigma: np.ndarray    # (N,3) 1/σ, 0 where the axis is not observed
    rot_frame: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))   # (A,)
    rot_value: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))     # (A,3,3) rig_from_world
    rot_inv_sigma: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))    # (A,3) rad⁻¹

    @property
    def num_rows(self) -> int:
        return 3 * (len(self.frame) + len(self.rot_frame))

    @property
    def num_observations(self) -> int:
        return int(np.count_nonzero(self.inv_sigma) + np.count_nonzero(self.rot_inv_sigma))

    def antenna_in_world(self, rig_from_world: Rigid) -> np.ndarray:
        """(N,3) the antenna positions at the current poses."""
        pose = rig_from_world[self.frame]
        return np.einsum("nji,nj->ni", pose.rotation, self.antenna - pose.translation)

    def residual(self, rig_from_world: Rigid) -> np.ndarray:
        rot, _ = rotation_prior_rows(rig_from_world.rotation[self.rot_frame], self.rot_value, self.rot_inv_sigma)
        return np.concatenate([((self.antenna_in_world(rig_from_world) - self.value) * self.inv_sigma).ravel(),
                               rot.ravel()])

    def jacobian(self, rig_from_world: Rigid, frame_columns: np.ndarray, num_columns: int) -> sp.csr_matrix:
        """Sparse (num_rows, num_columns) ∂r/∂x over the frames' free columns."""
        import scipy.sparse as sp

        N, A = len(self.frame), len(self.rot_frame)
        pose = rig_from_world[self.frame]
        Rt = np.swapaxes(pose.rotation, 1, 2)
        blocks = np.zeros((N + A, 3, 6))
        blocks[:N, :, :3] = Rt @ so3.hat(self.antenna - pose.translation)
        blocks[:N, :, 3:] = -Rt
        blocks[:N] *= self.inv_sigma[:, :, None]
        _, blocks[N:, :, :3] = rotation_prior_rows(rig_from_world.rotation[self.rot_frame], self.rot_value,
                                                   self.rot_inv_sigma)
        frames = np.concatenate([self.frame, self.rot_frame])
        cols = np.broadcast_to(frame_columns[frames][:, None, :], (N + A, 3, 6))
        rows = np.broadcast_to(3 * np.arange(N + A)[:, None, None] + np.arange(3)[None, :, None], (N + A, 3, 6))
        keep = (cols >= 0) & (blocks != 0)
        return sp.csr_matrix((blocks[keep], (rows[keep], cols[keep])), shape=(3 * (N + A), num_columns))


@dataclass(frozen=True, kw_only=True)
class PointPriors:
    """Control points: weighted coordinates r = (X − value)·(1/σ) per axis and held (σ = 0) axes.

    Weighted rows are (K,3) with inv_sigma 0 on free or held axes (not counted in ℓ); ``held`` (P,3)
    marks the axes held at their control value (not unknowns).
    """

    point: np.ndarray        # (K,) int64 point index
    value: np.ndarray        # (K,3) local coordinates
    inv_sigma: np.ndarray    # (K,3)
    held: np.ndarray         # (P,3) bool

    @staticmethod
    def none(num_points: int) -> "PointPriors":
        return PointPriors(point=np.zeros(0, np.int64), value=np.zeros((0, 3)), inv_sigma=np.zeros((0, 3)),
                           held=np.zeros((num_points, 3), dtype=bool))

    @property
    def num_observations(self) -> int:
        return int(np.count_nonzero(self.inv_sigma))

    def residual(self, points: np.ndarray) -> np.ndarray:
        """(K,3) whitened."""
        return (points[self.point] - self.value) * self.inv_sigma
