"""Pose-composition step of the image residual: p_cam = R_s (R_f X + t_f) + t_s, and its Jacobians.

With the left perturbation of docs/conventions.md (a = R_f X, q = a + t_f, p = R_s q + t_s):
  ∂p/∂[δθ_f, δt_f] = [−R_s [a]×,  R_s]      (frame rig_from_world; paper 000 J_C / J_A before Df_p)
  ∂p/∂[δθ_s, δt_s] = [−[R_s q]×,  I]        (sensor_from_rig; paper 000 J_D before Df_p)
  ∂p/∂X            = R_s R_f                (paper 000 J_E / J_B before Df_p)

Chained with the projection's ∂r/∂p = J (2×3) and B = J R_s, the rows b of ∂r/∂frame are
[a × B_b, B_b], of ∂r/∂sensor [R_s q × J_b, J_b], of ∂r/∂X B_b R_f. Both steps are compiled
loops over the observations (numba).
"""

from __future__ import annotations

import numpy as np
from numba import prange

from colmap_rig.compiled import jit, threads_for
from colmap_rig.problem.state import State


@jit(parallel=True)
def _points_in_cam(R_f, t_f, R_s, t_s, X, obs_frame, obs_sensor, obs_point, out):
    for m in prange(obs_point.size):
        f, s, p = obs_frame[m], obs_sensor[m], obs_point[m]
        q0 = R_f[f, 0, 0] * X[p, 0] + R_f[f, 0, 1] * X[p, 1] + R_f[f, 0, 2] * X[p, 2] + t_f[f, 0]
        q1 = R_f[f, 1, 0] * X[p, 0] + R_f[f, 1, 1] * X[p, 1] + R_f[f, 1, 2] * X[p, 2] + t_f[f, 1]
        q2 = R_f[f, 2, 0] * X[p, 0] + R_f[f, 2, 1] * X[p, 1] + R_f[f, 2, 2] * X[p, 2] + t_f[f, 2]
        for i in range(3):
            out[m, i] = R_s[s, i, 0] * q0 + R_s[s, i, 1] * q1 + R_s[s, i, 2] * q2 + t_s[s, i]


def points_in_cam(state: State, obs_sensor: np.ndarray, obs_frame: np.ndarray,
                  obs_point: np.ndarray) -> np.ndarray:
    """Camera-frame coordinates (M,3) of every observation's point (indices (M,) each)."""
    s, f = state.sensor_from_rig, state.rig_from_world
    out = np.empty((len(obs_point), 3))
    with threads_for(len(obs_point)):
        _points_in_cam(*_contiguous(f.rotation, f.translation, s.rotation, s.translation, state.points),
                       *_indices(obs_frame, obs_sensor, obs_point), out)
    return out


@jit(parallel=True)
def _chain_jacobians(R_f, t_f, R_s, X, obs_frame, obs_sensor, obs_point, J, J_frame, J_sensor, J_point):
    for m in prange(obs_point.size):
        f, s, p = obs_frame[m], obs_sensor[m], obs_point[m]
        a0 = R_f[f, 0, 0] * X[p, 0] + R_f[f, 0, 1] * X[p, 1] + R_f[f, 0, 2] * X[p, 2]
        a1 = R_f[f, 1, 0] * X[p, 0] + R_f[f, 1, 1] * X[p, 1] + R_f[f, 1, 2] * X[p, 2]
        a2 = R_f[f, 2, 0] * X[p, 0] + R_f[f, 2, 1] * X[p, 1] + R_f[f, 2, 2] * X[p, 2]
        q0, q1, q2 = a0 + t_f[f, 0], a1 + t_f[f, 1], a2 + t_f[f, 2]
        c0 = R_s[s, 0, 0] * q0 + R_s[s, 0, 1] * q1 + R_s[s, 0, 2] * q2      # R_s q
        c1 = R_s[s, 1, 0] * q0 + R_s[s, 1, 1] * q1 + R_s[s, 1, 2] * q2
        c2 = R_s[s, 2, 0] * q0 + R_s[s, 2, 1] * q1 + R_s[s, 2, 2] * q2
        for b in range(2):
            j0, j1, j2 = J[m, b, 0], J[m, b, 1], J[m, b, 2]
            b0 = j0 * R_s[s, 0, 0] + j1 * R_s[s, 1, 0] + j2 * R_s[s, 2, 0]    # B_b = J_b R_s
            b1 = j0 * R_s[s, 0, 1] + j1 * R_s[s, 1, 1] + j2 * R_s[s, 2, 1]
            b2 = j0 * R_s[s, 0, 2] + j1 * R_s[s, 1, 2] + j2 * R_s[s, 2, 2]
            J_frame[m, b, 0] = a1 * b2 - a2 * b1
            J_frame[m, b, 1] = a2 * b0 - a0 * b2
            J_frame[m, b, 2] = a0 * b1 - a1 * b0
            J_frame[m, b, 3], J_frame[m, b, 4], J_frame[m, b, 5] = b0, b1, b2
            J_sensor[m, b, 0] = c1 * j2 - c2 * j1
            J_sensor[m, b, 1] = c2 * j0 - c0 * j2
            J_sensor[m, b, 2] = c0 * j1 - c1 * j0
            J_sensor[m, b, 3], J_sensor[m, b, 4], J_sensor[m, b, 5] = j0, j1, j2
            for k in range(3):
                J_point[m, b, k] = b0 * R_f[f, 0, k] + b1 * R_f[f, 1, k] + b2 * R_f[f, 2, k]


def chain_jacobians(state: State, obs_sensor: np.ndarray, obs_frame: np.ndarray, obs_point: np.ndarray,
                    J: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """∂r/∂frame (M,2,6), ∂r/∂sensor (M,2,6), ∂r/∂X (M,2,3) from the projection's ∂r/∂p_cam J (M,2,3)."""
    s, f = state.sensor_from_rig, state.rig_from_world
    M = len(obs_point)
    J_frame, J_sensor, J_point = np.empty((M, 2, 6)), np.empty((M, 2, 6)), np.empty((M, 2, 3))
    with threads_for(M):
        _chain_jacobians(*_contiguous(f.rotation, f.translation, s.rotation, state.points),
                         *_indices(obs_frame, obs_sensor, obs_point), *_contiguous(J), J_frame, J_sensor, J_point)
    return J_frame, J_sensor, J_point


def _contiguous(*arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    return tuple(np.ascontiguousarray(a, dtype=np.float64) for a in arrays)


def _indices(*arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    return tuple(np.ascontiguousarray(a, dtype=np.int64) for a in arrays)
