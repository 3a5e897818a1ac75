"""Pose-composition step of the image residual: p_cam = R_s (R_f X + t_f) + t_s, and its Jacobians.

With the left perturbation of docs/conventions.md (a = R_f X, q = a + t_f, p = R_s q + t_s):
  ∂p/∂[δθ_f, δt_f] = [−R_s [a]×,  R_s]      (frame rig_from_world; paper 000 J_C / J_A before Df_p)
  ∂p/∂[δθ_s, δt_s] = [−[R_s q]×,  I]        (sensor_from_rig; paper 000 J_D before Df_p)
  ∂p/∂X            = R_s R_f                (paper 000 J_E / J_B before Df_p)
"""

from __future__ import annotations

import numpy as np

from colmap_rig.geometry import so3
from colmap_rig.problem.state import State


def points_in_cam(state: State, obs_sensor: np.ndarray, obs_frame: np.ndarray,
                  obs_point: np.ndarray) -> np.ndarray:
    """Camera-frame coordinates (M,3) of every observation's point (indices (M,) each)."""
    s, f = state.sensor_from_rig, state.rig_from_world
    X = state.points[obs_point]
    q = np.einsum("mij,mj->mi", f.rotation[obs_frame], X) + f.translation[obs_frame]
    return np.einsum("mij,mj->mi", s.rotation[obs_sensor], q) + s.translation[obs_sensor]


def compose_with_jacobians(state: State, obs_sensor: np.ndarray, obs_frame: np.ndarray,
                           obs_point: np.ndarray) -> tuple[np.ndarray, ...]:
    """p_cam (M,3), ∂p/∂frame (M,3,6), ∂p/∂sensor (M,3,6), ∂p/∂X (M,3,3)."""
    s, f = state.sensor_from_rig, state.rig_from_world
    X = state.points[obs_point]
    R_f = f.rotation[obs_frame]
    R_s = s.rotation[obs_sensor]
    a = np.einsum("mij,mj->mi", R_f, X)
    q = a + f.translation[obs_frame]
    Rs_q = np.einsum("mij,mj->mi", R_s, q)
    p = Rs_q + s.translation[obs_sensor]
    M = len(obs_point)
    d_frame = np.empty((M, 3, 6))
    d_frame[:, :, :3] = -R_s @ so3.hat(a)
    d_frame[:, :, 3:] = R_s
    d_sensor = np.empty((M, 3, 6))
    d_sensor[:, :, :3] = -so3.hat(Rs_q)
    d_sensor[:, :, 3:] = np.eye(3)
    d_point = R_s @ R_f
    return p, d_frame, d_sensor, d_point
