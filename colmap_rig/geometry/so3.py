"""Rotations as batches of 3x3 matrices: exp/log maps, quaternions, projection onto SO(3).

Conventions: rotation vectors are axis·angle (N, 3); matrices are (N, 3, 3); quaternions in
this module are **[w, x, y, z]** (the order of every file colmap-rig writes). pycolmap's
[x, y, z, w] is converted in ``colmap_rig.io`` only.
"""

from __future__ import annotations

import numpy as np

_SMALL = 1e-8


def _as_batch(x: np.ndarray, tail: tuple[int, ...], name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.shape[-len(tail):] != tail:
        raise ValueError(f"{name}.shape={x.shape} but expected (N,{','.join(map(str, tail))})")
    return x


def hat(v: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrices [v]x: (N, 3) -> (N, 3, 3), so that hat(v) @ w = v x w."""
    v = _as_batch(v, (3,), "v")
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def exp(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: rotation vectors (N, 3) -> matrices (N, 3, 3); Taylor branch near 0."""
    rotvec = _as_batch(rotvec, (3,), "rotvec")
    theta2 = np.sum(rotvec * rotvec, axis=-1)
    theta = np.sqrt(theta2)
    small = theta < _SMALL
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    K = hat(rotvec)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def log(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`exp`: matrices (N, 3, 3) -> rotation vectors (N, 3), angle in [0, π].

    Uses the quaternion route (robust near 0 and near π, where the antisymmetric part vanishes).
    """
    q = quat_from_matrix(R)
    w = q[..., 0]
    xyz = q[..., 1:]
    # make w >= 0 so that the angle lies in [0, π]
    sign = np.where(w < 0, -1.0, 1.0)
    w = w * sign
    xyz = xyz * sign[..., None]
    s = np.linalg.norm(xyz, axis=-1)
    angle = 2.0 * np.arctan2(s, w)
    small = s < _SMALL
    # angle / s -> 2 / w as s -> 0 (w -> 1)
    scale = np.where(small, 2.0 / np.where(small, w, 1.0), angle / np.where(small, 1.0, s))
    return xyz * scale[..., None]


def _quaternion_outer_map() -> tuple[np.ndarray, np.ndarray]:
    """(A (16, 9), b (16,)) with vec(4 q qᵀ) = A vec(R) + b for a rotation R and its unit quaternion q
    [w, x, y, z]: 4w² = 1 + tr R, 4wx = R₂₁ − R₁₂, 4xy = R₀₁ + R₁₀, …"""
    A, b = np.zeros((4, 4, 9)), np.zeros((4, 4))
    b[:] = np.diag(np.ones(4))
    for k, signs in enumerate(((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1))):    # the diagonal
        A[k, k, [0, 4, 8]] = signs
    for (i, j), (a, c, sign) in {(0, 1): (7, 5, -1), (0, 2): (2, 6, -1), (0, 3): (3, 1, -1),
                                 (1, 2): (1, 3, 1), (1, 3): (2, 6, 1), (2, 3): (5, 7, 1)}.items():
        A[i, j, a] = A[j, i, a] = 1.0
        A[i, j, c] = A[j, i, c] = sign
    return A.reshape(16, 9), b.reshape(16)


_QUAT_OUTER_A, _QUAT_OUTER_B = _quaternion_outer_map()


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternions [w, x, y, z] (N, 4) with w >= 0 from rotation matrices (N, 3, 3).

    Shepperd's method: of 4 q qᵀ (linear in R), the row of its largest diagonal entry (the largest of
    w², x², y², z²), normalised, for full precision everywhere; one product for the whole batch.
    """
    R = _as_batch(R, (3, 3), "R")
    K = (R.reshape(-1, 9) @ _QUAT_OUTER_A.T + _QUAT_OUTER_B).reshape(-1, 4, 4)
    rows = K[np.arange(len(K)), np.argmax(K[:, [0, 1, 2, 3], [0, 1, 2, 3]], axis=1)]
    q = rows / np.linalg.norm(rows, axis=1, keepdims=True)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(R.shape[:-2] + (4,))


def matrix_from_quat(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) from quaternions [w, x, y, z] (N, 4); q is normalised first."""
    q = _as_batch(q, (4,), "q")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise ValueError("quaternion of zero norm")
    w, x, y, z = np.moveaxis(q / n, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Nearest rotation (Frobenius) to each 3x3 matrix (N, 3, 3), via SVD with det = +1."""
    M = _as_batch(M, (3, 3), "M")
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.zeros(M.shape[:-2] + (3, 3))
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    return U @ D @ Vt


def angle_between(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Geodesic angle (rad) between rotation batches (N, 3, 3), (N, 3, 3) -> (N,)."""
    return np.linalg.norm(log(np.swapaxes(R_a, -1, -2) @ R_b), axis=-1)


# photogrammetric camera axes (x right, y up, looking along −z) -> COLMAP's (x right, y down, along +z)
PHOTOGRAMMETRIC_FROM_COLMAP_AXES = np.diag([1.0, -1.0, -1.0])


def world_from_rig_omega_phi_kappa(angles_rad: np.ndarray) -> np.ndarray:
    """Photogrammetric attitude angles (N, 3) = (ω, φ, κ) in rad -> world_from_rig rotations (N, 3, 3).

    Kraus's convention: R = R_x(ω)·R_y(φ)·R_z(κ) (active rotations about the world axes) maps the
    photogrammetric camera axes to world axes; the rig frame has COLMAP's camera axes, so
    world_from_rig = R · diag(1, −1, −1). ω = φ = κ = 0 is a nadir view with image x east, image y south.
    """
    a = _as_batch(angles_rad, (3,), "angles_rad")
    c, s = np.cos(a), np.sin(a)
    n = a.shape[0]
    Rx, Ry, Rz = (np.tile(np.eye(3), (n, 1, 1)) for _ in range(3))
    Rx[:, 1, 1], Rx[:, 1, 2], Rx[:, 2, 1], Rx[:, 2, 2] = c[:, 0], -s[:, 0], s[:, 0], c[:, 0]
    Ry[:, 0, 0], Ry[:, 0, 2], Ry[:, 2, 0], Ry[:, 2, 2] = c[:, 1], s[:, 1], -s[:, 1], c[:, 1]
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1] = c[:, 2], -s[:, 2], s[:, 2], c[:, 2]
    return Rx @ Ry @ Rz @ PHOTOGRAMMETRIC_FROM_COLMAP_AXES


def omega_phi_kappa_from_world_from_rig(world_from_rig: np.ndarray) -> np.ndarray:
    """The inverse of :func:`world_from_rig_omega_phi_kappa`: (N, 3, 3) -> (ω, φ, κ) (N, 3) in rad,
    φ in [−π/2, π/2] (ω and κ are not unique at φ = ±π/2)."""
    R = _as_batch(world_from_rig, (3, 3), "world_from_rig") @ PHOTOGRAMMETRIC_FROM_COLMAP_AXES
    phi = np.arcsin(np.clip(R[:, 0, 2], -1.0, 1.0))
    return np.stack([np.arctan2(-R[:, 1, 2], R[:, 2, 2]), phi, np.arctan2(-R[:, 0, 1], R[:, 0, 0])], axis=1)
