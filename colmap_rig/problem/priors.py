"""Soft rig constraint: whitened prior rows on sensor_from_rig (rotation and translation parts).

Rotation rows: r = Log(R_s · R_priorᵀ) / σ_rad (3,), components about the sensor's axes (the left
error, consistent with the left perturbation); ∂r/∂δθ_s = diag(1/σ) · J_l⁻¹(r·σ).
Translation rows: r = (t_s − t_prior) / σ (3,) in model units; ∂r/∂δt_s = diag(1/σ).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from colmap_rig.geometry import so3
from colmap_rig.geometry.se3 import Rigid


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
        R = sensor_from_rig.rotation[self.rot_sensor]
        phi = so3.log(R @ np.swapaxes(self.rot_value, 1, 2)) if len(R) else np.zeros((0, 3))
        dt = sensor_from_rig.translation[self.trans_sensor] - self.trans_value
        return np.concatenate([(phi * self.rot_inv_sigma).ravel(), (dt * self.trans_inv_sigma).ravel()])

    def jacobian(self, sensor_from_rig: Rigid, sensor_columns: np.ndarray, num_columns: int) -> np.ndarray:
        """Dense ∂r/∂x (Q, num_columns); sensor_columns (S,6) with rotation and translation dofs of every
        prior'd part free (build_problem only makes priors on free dofs)."""
        A, B = len(self.rot_sensor), len(self.trans_sensor)
        J = np.zeros((self.num_rows, num_columns))
        if A:
            R = sensor_from_rig.rotation[self.rot_sensor]
            phi = so3.log(R @ np.swapaxes(self.rot_value, 1, 2))
            blocks = self.rot_inv_sigma[:, :, None] * left_jacobian_inverse(phi)      # (A,3,3)
            rows = 3 * np.arange(A)[:, None, None] + np.arange(3)[None, :, None]     # (A,3,1)
            cols = sensor_columns[self.rot_sensor, :3][:, None, :]                   # (A,1,3)
            J[rows, cols] = blocks
        if B:
            rows = 3 * A + 3 * np.arange(B)[:, None] + np.arange(3)[None, :]         # (B,3)
            J[rows, sensor_columns[self.trans_sensor, 3:]] = self.trans_inv_sigma
        return J
