"""so3 / se3 helpers near 0 and near π, against scipy's Rotation and against each other."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from colmap_rig.geometry import so3
from colmap_rig.geometry.se3 import Rigid


def rotvecs(rng, n=200):
    """Axis·angle samples at generic angles, tiny angles (0 .. 1e-9) and angles within 1e-12..1e-3 of π."""
    axis = rng.normal(size=(3 * n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = np.concatenate([rng.uniform(0, np.pi, n), 10.0 ** rng.uniform(-16, -6, n),
                            np.pi - 10.0 ** rng.uniform(-12, -3, n)])
    return axis * angle[:, None]


def test_hat_is_cross_product():
    rng = np.random.default_rng(0)
    v, w = rng.normal(size=(2, 50, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", so3.hat(v), w), np.cross(v, w), atol=1e-14)


def test_exp_matches_scipy_and_is_orthonormal():
    rng = np.random.default_rng(1)
    v = rotvecs(rng)
    R = so3.exp(v)
    np.testing.assert_allclose(R, Rotation.from_rotvec(v).as_matrix(), atol=2e-15)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=2e-15)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-14)
    assert np.array_equal(so3.exp(np.zeros((1, 3))), np.eye(3)[None])


def test_exp_derivative_at_zero_is_hat():
    # d/dε exp(ε v) at ε = 0 is hat(v): central differences
    rng = np.random.default_rng(2)
    v = rng.normal(size=(10, 3))
    eps = 1e-6
    fd = (so3.exp(eps * v) - so3.exp(-eps * v)) / (2 * eps)
    np.testing.assert_allclose(fd, so3.hat(v), atol=1e-9)


def test_log_inverts_exp_near_zero_and_pi():
    rng = np.random.default_rng(3)
    v = rotvecs(rng)
    back = so3.log(so3.exp(v))
    n = len(v) // 3
    # generic and tiny angles: the same vector to relative machine precision
    np.testing.assert_allclose(back[: 2 * n], v[: 2 * n], rtol=1e-13, atol=1e-22)
    # near π (angle < π): the same vector; sign-tolerant since exp(v) and exp(-v) differ by < 1e-12 there
    err = np.minimum(np.linalg.norm(back[2 * n:] - v[2 * n:], axis=1), np.linalg.norm(back[2 * n:] + v[2 * n:], axis=1))
    assert err.max() < 1e-13
    ang = np.linalg.norm(back, axis=1)
    assert ang.max() <= np.pi + 1e-15
    # the rotation is always recovered to machine precision
    np.testing.assert_allclose(so3.exp(back), so3.exp(v), atol=1e-14)


def test_log_at_exactly_pi():
    axis = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]])
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    R = so3.exp(np.pi * axis)
    v = so3.log(R)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), np.pi, atol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(v * axis, axis=1)), np.pi, atol=1e-12)   # ± the axis
    np.testing.assert_allclose(so3.exp(v), R, atol=1e-14)


def test_quaternions_match_scipy_and_round_trip():
    rng = np.random.default_rng(4)
    v = rotvecs(rng)
    R = so3.exp(v)
    q = so3.quat_from_matrix(R)
    assert q.shape == (len(v), 4) and np.all(q[:, 0] >= 0)
    ref = Rotation.from_rotvec(v).as_quat()[:, [3, 0, 1, 2]]     # scipy [x,y,z,w] -> [w,x,y,z]
    ref *= np.where(ref[:, :1] < 0, -1.0, 1.0)
    near_pi = np.abs(ref[:, 0]) < 1e-6                          # sign ambiguous when w ≈ 0
    np.testing.assert_allclose(q[~near_pi], ref[~near_pi], atol=1e-15 * 10)
    np.testing.assert_allclose(np.minimum(np.abs(q[near_pi] - ref[near_pi]).max(1),
                                          np.abs(q[near_pi] + ref[near_pi]).max(1)), 0, atol=1e-14)
    np.testing.assert_allclose(so3.matrix_from_quat(q), R, atol=1e-14)
    np.testing.assert_allclose(so3.matrix_from_quat(-3.0 * q), R, atol=1e-14)     # scale and sign free
    with pytest.raises(ValueError):
        so3.matrix_from_quat(np.zeros((1, 4)))


def test_project_to_so3_and_angle_between():
    rng = np.random.default_rng(5)
    v = rotvecs(rng, 30)
    R = so3.exp(v)
    noisy = R + rng.normal(0, 1e-6, R.shape)
    P = so3.project_to_so3(noisy)
    np.testing.assert_allclose(P @ np.swapaxes(P, 1, 2), np.broadcast_to(np.eye(3), P.shape), atol=1e-14)
    assert np.abs(P - R).max() < 1e-5
    np.testing.assert_allclose(so3.project_to_so3(R), R, atol=1e-14)
    # a reflection is projected to a proper rotation
    assert np.linalg.det(so3.project_to_so3(-R[:1]))[0] == pytest.approx(1.0)
    d = rng.normal(size=(len(R), 3))
    d *= (rng.uniform(1e-9, np.pi - 1e-3, len(R)) / np.linalg.norm(d, axis=1))[:, None]
    np.testing.assert_allclose(so3.angle_between(R, R @ so3.exp(d)), np.linalg.norm(d, axis=1), rtol=1e-7, atol=1e-15)


def test_shape_checks():
    with pytest.raises(ValueError, match="expected"):
        so3.exp(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="expected"):
        Rigid(np.zeros((2, 3, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="expected"):
        Rigid.identity(2).apply(np.zeros((3, 3)))


def random_rigid(rng, n, near_pi=False):
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = np.pi - 10.0 ** rng.uniform(-12, -4, n) if near_pi else rng.uniform(0, np.pi, n)
    return Rigid(so3.exp(axis * angle[:, None]), rng.normal(0, 10, (n, 3)))


@pytest.mark.parametrize("near_pi", [False, True])
def test_rigid_compose_inverse_apply(near_pi):
    rng = np.random.default_rng(6)
    a, b = random_rigid(rng, 40, near_pi), random_rigid(rng, 40, near_pi)
    x = rng.normal(size=(40, 3))
    np.testing.assert_allclose(a.compose(b).apply(x), a.apply(b.apply(x)), atol=1e-12)
    ident = a.compose(a.inverse())
    np.testing.assert_allclose(ident.rotation, np.broadcast_to(np.eye(3), (40, 3, 3)), atol=1e-14)
    np.testing.assert_allclose(ident.translation, 0, atol=1e-13)
    np.testing.assert_allclose(a.inverse().apply(a.apply(x)), x, atol=1e-12)
    # projection centre: maps to the origin of frame b
    np.testing.assert_allclose(a.apply(a.target_origin_in_source()), 0, atol=1e-12)
    # broadcast from one
    one = a[0]
    np.testing.assert_allclose(one.compose(b).rotation, a.rotation[0] @ b.rotation, atol=1e-14)


def test_rigid_quaternions_indexing_concatenate():
    rng = np.random.default_rng(7)
    a = random_rigid(rng, 10, near_pi=True)
    b = Rigid.from_quat_wxyz(a.quat_wxyz(), a.translation)
    np.testing.assert_allclose(b.rotation, a.rotation, atol=1e-14)
    sub = a[np.array([3, 1])]
    assert len(sub) == 2 and np.array_equal(sub.translation, a.translation[[3, 1]])
    assert len(a[4]) == 1 and len(a[2:5]) == 3
    mask = np.zeros(10, bool)
    mask[[0, 9]] = True
    assert np.array_equal(a[mask].rotation, a.rotation[[0, 9]])
    both = Rigid.concatenate([a, sub])
    assert len(both) == 12 and np.array_equal(both.rotation[10:], sub.rotation)
    ident = Rigid.identity(3)
    ident.rotation[0, 0, 0] = 2.0            # identity returns writable, independent arrays
    assert Rigid.identity(1).rotation[0, 0, 0] == 1.0
