"""Pose-composition step of the image residual: p_cam = R_s (R_f X + t_f) + t_s, and its Jacobians.

With the left perturbation of docs/conventions.md (a = R_f X, q = a + t_f, p = R_s q + t_s):
  ∂p/∂[δθ_f, δt_f] = [−R_s [a]×,  R_s]      (frame rig_from_world; paper 000 J_C / J_A before Df_p)
  ∂p/∂[δθ_s, δt_s] = [−[R_s q]×,  I]        (sensor_from_rig; paper 000 J_D before Df_p)
  ∂p/∂X            = R_s R_f                (paper 000 J_E / J_B before Df_p)

Chained with the projection's ∂r/∂p = J (2×3) and B = J R_s, the rows b of ∂r/∂frame are
[a × B_b, B_b], of ∂r/∂sensor [R_s q × J_b, J_b], of ∂r/∂X B_b R_f. Both steps are compiled
loops over the observations (``colmap_rig/_kernels.c``).
"""

from __future__ import annotations

import numpy as np
from colmap_rig.compiled import LIBRARY, pointer, threads_for
from colmap_rig.problem.state import State


def points_in_cam(state: State, obs_sensor: np.ndarray, obs_frame: np.ndarray,
                  obs_point: np.ndarray) -> np.ndarray:
    """Camera-frame coordinates (M,3) of every observation's point (indices (M,) each)."""
    s, f = state.sensor_from_rig, state.rig_from_world
    M = len(obs_point)
    out = np.empty((M, 3))
    poses = _contiguous(f.rotation, f.translation, s.rotation, s.translation, state.points)
    indices = _indices(obs_frame, obs_sensor, obs_point)
    LIBRARY.points_in_cam(*(pointer(a) for a in poses), *(pointer(a, np.int64) for a in indices), M, pointer(out),
                          threads_for(M))
    return out


def chain_jacobians(state: State, obs_sensor: np.ndarray, obs_frame: np.ndarray, obs_point: np.ndarray,
                    J: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """∂r/∂frame (M,2,6), ∂r/∂sensor (M,2,6), ∂r/∂X (M,2,3) from the projection's ∂r/∂p_cam J (M,2,3)."""
    s, f = state.sensor_from_rig, state.rig_from_world
    M = len(obs_point)
    J_frame, J_sensor, J_point = np.empty((M, 2, 6)), np.empty((M, 2, 6)), np.empty((M, 2, 3))
    poses = _contiguous(f.rotation, f.translation, s.rotation, state.points)
    indices = _indices(obs_frame, obs_sensor, obs_point)
    J = np.ascontiguousarray(J, dtype=np.float64)
    LIBRARY.chain_jacobians(*(pointer(a) for a in poses), *(pointer(a, np.int64) for a in indices), M, pointer(J),
                            pointer(J_frame), pointer(J_sensor), pointer(J_point), threads_for(M))
    return J_frame, J_sensor, J_point


def _contiguous(*arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    return tuple(np.ascontiguousarray(a, dtype=np.float64) for a in arrays)


def _indices(*arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    return tuple(np.ascontiguousarray(a, dtype=np.int64) for a in arrays)
