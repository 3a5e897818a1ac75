"""Projection modules that return their value and Jacobians (DBAT, Börlin et al.).

Every module is called as ``y, J_x, J_params = module(x, params)`` with, for N points,
``x (N, a)``, ``params (N, q)`` or ``(q,)`` (broadcast over the points), ``y (N, b)``,
``J_x (N, b, a)`` and ``J_params (N, b, q)``. Modules are vectorised over the points.

This file holds the base class, the 3-D → 2-D projections (pinhole, equidistant fisheye,
enhanced unified) and the affine modules (focal scaling, principal point). The 2-D → 2-D
distortion modules are in :mod:`colmap_rig.camera.distortion`.

Behind the camera (z ≤ 0) every projection returns finite values: the pinhole one projects
through a depth clamped to ±1e-12 (so mirrored points behind the camera), the equidistant one
continues to angles θ up to π, the unified one clamps its denominator. Callers check
cheirality themselves.
"""

from __future__ import annotations

import abc
import logging

import numpy as np

logger = logging.getLogger(__name__)

_TINY = 1e-12


def check_points(x: np.ndarray, dim: int, name: str = "x") -> np.ndarray:
    """``x`` as float64 (N, dim), or ValueError naming its shape."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != dim:
        raise ValueError(f"{name}.shape={x.shape} but expected (N,{dim})")
    return x


def check_params(params: np.ndarray, n: int, q: int, name: str = "params") -> np.ndarray:
    """``params`` as float64 (q,) or (n, q), or ValueError naming its shape."""
    params = np.asarray(params, dtype=np.float64)
    if params.shape != (q,) and params.shape != (n, q):
        raise ValueError(f"{name}.shape={params.shape} but expected ({q},) or ({n},{q})")
    return params


def newton_inverse_2d(module: "Module", y: np.ndarray, params: np.ndarray,
                      max_iterations: int = 100, rtol: float = 1e-14) -> np.ndarray:
    """Solve ``module(x, params)[0] = y`` for x by Newton's method, vectorised.

    y (N, 2), params (N, q) or (q,) -> x (N, 2). Starts at x = y (distortions are near the
    identity) and stops when every step is below ``rtol·(1 + |x|)``.
    """
    x = y.copy()
    for _ in range(max_iterations):
        f, J, _ = module(x, params)
        res = f - y
        a, b, c, d = J[:, 0, 0], J[:, 0, 1], J[:, 1, 0], J[:, 1, 1]
        det = a * d - b * c
        det = np.where(np.abs(det) < 1e-300, 1e-300, det)
        step = np.stack([(d * res[:, 0] - b * res[:, 1]) / det,
                         (a * res[:, 1] - c * res[:, 0]) / det], axis=1)
        x = x - step
        size = np.abs(step).max(axis=1) / (1.0 + np.abs(x).max(axis=1))
        if not np.any(size > rtol):  # also stops on NaN (diverged points)
            break
    else:
        logger.warning("%s: Newton inverse did not converge for %d of %d points",
                       type(module).__name__, int(np.sum(size > rtol)), len(y))
    return x


class Module(abc.ABC):
    """A differentiable map x (N, in_dim) -> y (N, out_dim) with parameters ``param_names``."""

    in_dim: int = 2
    out_dim: int = 2
    param_names: tuple[str, ...] = ()

    @property
    def num_params(self) -> int:
        return len(self.param_names)

    @abc.abstractmethod
    def __call__(self, x: np.ndarray, params: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x (N, a), params (N, q) or (q,) -> y (N, b), J_x (N, b, a), J_params (N, b, q)."""

    def inverse(self, y: np.ndarray, params: np.ndarray) -> np.ndarray:
        """y (N, 2) -> x (N, 2) with ``self(x)[0] = y``; Newton's method unless overridden."""
        return newton_inverse_2d(self, y, params)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({', '.join(self.param_names)})"


class PinholeProjection(Module):
    """Central projection onto the plane z = 1: (X, Y, Z) -> (X/Z, Y/Z).

    ``inverse`` maps (N, 2) to rays (N, 3) with z = 1.
    """

    in_dim = 3

    def __call__(self, x, params):
        X, Y, Z = x[:, 0], x[:, 1], x[:, 2]
        Z = np.where(Z >= 0.0, np.maximum(Z, _TINY), np.minimum(Z, -_TINY))
        iz = 1.0 / Z
        u, v = X * iz, Y * iz
        J = np.zeros((len(x), 2, 3))
        J[:, 0, 0] = iz
        J[:, 1, 1] = iz
        J[:, 0, 2] = -u * iz
        J[:, 1, 2] = -v * iz
        return np.stack([u, v], axis=1), J, np.zeros((len(x), 2, 0))

    def inverse(self, y, params):
        return np.concatenate([y, np.ones((len(y), 1))], axis=1)


class EquidistantProjection(Module):
    """Equidistant fisheye projection: (X, Y, Z) -> θ·(X, Y)/r, r = |(X, Y)|, θ = atan2(r, Z).

    The output's norm is the angle θ from the optical axis (radians), valid up to θ = π.
    ``inverse`` maps (N, 2) to unit rays (N, 3).
    """

    in_dim = 3

    def __call__(self, x, params):
        X, Y, Z = x[:, 0], x[:, 1], x[:, 2]
        r2 = X * X + Y * Y
        r = np.sqrt(r2)
        rho2 = np.maximum(r2 + Z * Z, 1e-200)
        theta = np.arctan2(r, Z)
        # near the forward axis: series in t = r/Z (relative error O(t^4) below 1e-16)
        small = (Z > 0.0) & (r2 < 1e-8 * Z * Z)
        Zs = np.where(small, Z, 1.0)
        t2 = r2 / (Zs * Zs)
        rs = np.maximum(r, 1e-100)
        s = np.where(small, (1.0 - t2 / 3.0) / Zs, theta / rs)
        # g = (ds/dr) / r
        g = np.where(small, (-2.0 / 3.0 + 0.8 * t2) / Zs**3,
                     (rs * Z / rho2 - theta) / rs**3)
        J = np.empty((len(x), 2, 3))
        J[:, 0, 0] = s + X * X * g
        J[:, 0, 1] = X * Y * g
        J[:, 1, 0] = J[:, 0, 1]
        J[:, 1, 1] = s + Y * Y * g
        J[:, 0, 2] = -X / rho2
        J[:, 1, 2] = -Y / rho2
        return np.stack([s * X, s * Y], axis=1), J, np.zeros((len(x), 2, 0))

    def inverse(self, y, params):
        theta = np.sqrt(np.sum(y * y, axis=1))
        small = theta < 1e-8
        ts = np.where(small, 1.0, theta)
        sinc = np.where(small, 1.0 - theta * theta / 6.0, np.sin(ts) / ts)
        return np.concatenate([y * sinc[:, None], np.cos(theta)[:, None]], axis=1)


class UnifiedProjection(Module):
    """Enhanced unified camera model (EUCM, Khomutenko et al.) with parameters (alpha, beta):

    (X, Y, Z) -> (X, Y) / (α·d + (1 − α)·Z),  d = sqrt(β·(X² + Y²) + Z²).
    ``inverse`` maps (N, 2) to unit rays (N, 3).
    """

    in_dim = 3
    param_names = ("alpha", "beta")

    def __call__(self, x, params):
        alpha, beta = params[..., 0], params[..., 1]
        X, Y, Z = x[:, 0], x[:, 1], x[:, 2]
        r2 = X * X + Y * Y
        d = np.sqrt(np.maximum(beta * r2 + Z * Z, 1e-200))
        den = alpha * d + (1.0 - alpha) * Z
        den = np.where(np.abs(den) < _TINY, _TINY, den)
        iden = 1.0 / den
        u, v = X * iden, Y * iden
        dden = np.stack([alpha * beta * X / d, alpha * beta * Y / d,
                         alpha * Z / d + (1.0 - alpha)], axis=1)            # (N, 3)
        uv = np.stack([u, v], axis=1)
        J = -uv[:, :, None] * (dden * iden[:, None])[:, None, :]
        J[:, 0, 0] += iden
        J[:, 1, 1] += iden
        dden_dp = np.stack([np.broadcast_to(d - Z, u.shape),
                            np.broadcast_to(alpha * r2 / (2.0 * d), u.shape)], axis=1)
        Jp = -uv[:, :, None] * (dden_dp * iden[:, None])[:, None, :]
        return uv, J, Jp

    def inverse(self, y, params):
        alpha, beta = params[..., 0], params[..., 1]
        r2 = np.sum(y * y, axis=1)
        root = np.sqrt(np.maximum(1.0 - (2.0 * alpha - 1.0) * beta * r2, 0.0))
        mz = (1.0 - beta * alpha * alpha * r2) / (alpha * root + 1.0 - alpha)
        ray = np.concatenate([y, mz[:, None]], axis=1)
        return ray / np.linalg.norm(ray, axis=1, keepdims=True)


class FocalScaling(Module):
    """One focal length for both axes: x (N, 2) -> f·x."""

    param_names = ("f",)

    def __call__(self, x, params):
        f = params[..., 0]
        J = np.zeros((len(x), 2, 2))
        J[:, 0, 0] = f
        J[:, 1, 1] = f
        return x * np.reshape(f, (-1, 1)), J, x[:, :, None].copy()

    def inverse(self, y, params):
        return y / np.reshape(params[..., 0], (-1, 1))


class FocalScaling2(Module):
    """A focal length per axis: x (N, 2) -> (fx·x, fy·y)."""

    param_names = ("fx", "fy")

    def __call__(self, x, params):
        f = np.reshape(params, (-1, 2))
        J = np.zeros((len(x), 2, 2))
        J[:, 0, 0] = f[:, 0]
        J[:, 1, 1] = f[:, 1]
        Jp = np.zeros((len(x), 2, 2))
        Jp[:, 0, 0] = x[:, 0]
        Jp[:, 1, 1] = x[:, 1]
        return x * f, J, Jp

    def inverse(self, y, params):
        return y / np.reshape(params, (-1, 2))


class PrincipalPoint(Module):
    """2-D translation by the principal point: x (N, 2) -> x + (cx, cy)."""

    param_names = ("cx", "cy")

    def __call__(self, x, params):
        eye = np.broadcast_to(np.eye(2), (len(x), 2, 2))
        return x + np.reshape(params, (-1, 2)), eye.copy(), eye.copy()

    def inverse(self, y, params):
        return y - np.reshape(params, (-1, 2))
