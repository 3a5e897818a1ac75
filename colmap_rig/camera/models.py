"""COLMAP camera models as chains of modules.

``get_model(name)`` returns a :class:`CameraModel` for every model of COLMAP 4.2 except
EQUIRECTANGULAR; parameters are in COLMAP's order (``param_names``). Perspective models map
(X, Y, Z) through the plane z = 1; fisheye models (``*_FISHEYE``, ``FISHEYE``,
``SIMPLE_FISHEYE``) through the equidistant angle θ (valid up to θ = π); EUCM through the
unified projection. For z ≤ 0 ``project`` returns finite values (see
:mod:`colmap_rig.camera.modules`); cheirality is the caller's check.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from colmap_rig.camera.chain import Chain, Step
from colmap_rig.camera.distortion import (Displace, Division, FieldOfView, RadialTerm,
                                          RationalRadialTerm, TangentialTerm, ThinPrismTerm)
from colmap_rig.camera.modules import (EquidistantProjection, FocalScaling, FocalScaling2,
                                       PinholeProjection, PrincipalPoint, UnifiedProjection,
                                       check_params, check_points)

logger = logging.getLogger(__name__)


class UnsupportedCameraModel(ValueError):
    """A camera model name colmap-rig does not implement."""


Kernel = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class CameraModel:
    """A camera model: ``project`` (with Jacobians) and ``unproject`` over N points.

    ``perspective`` models unproject to rays with z = 1, the others to unit rays. ``kernel``,
    when set, is a fused equivalent of ``chain`` used by ``project`` (tests hold them equal).
    """

    name: str
    param_names: tuple[str, ...]
    chain: Chain
    perspective: bool
    kernel: Kernel | None = None

    def __post_init__(self):
        if self.chain.num_params != len(self.param_names):
            raise ValueError(f"{self.name}: chain uses {self.chain.num_params} parameters "
                             f"but {len(self.param_names)} are named")

    @property
    def num_params(self) -> int:
        return len(self.param_names)

    def project(self, points_in_cam: np.ndarray, params: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """points_in_cam (N, 3), params (P,) or (N, P) ->
        uv (N, 2) pixels, J_point (N, 2, 3), J_params (N, 2, P)."""
        x = check_points(points_in_cam, 3, "points_in_cam")
        p = check_params(params, len(x), self.num_params)
        return (self.kernel or self.chain)(x, p)

    def unproject(self, uv: np.ndarray, params: np.ndarray) -> np.ndarray:
        """uv (N, 2) pixels, params (P,) or (N, P) -> rays (N, 3) in the camera frame
        (z = 1 if ``perspective``, else unit length); distortions inverted by Newton."""
        y = check_points(uv, 2, "uv")
        p = check_params(params, len(y), self.num_params)
        return self.chain.inverse(y, p)


def _brown_kernel(single_focal: bool, n_radial: int, tangential: bool) -> Kernel:
    """Fused pinhole -> Brown radial (k1..kn) [+ tangential p1, p2] -> focal -> principal
    point, equal to the corresponding chain: (N, 3), (P,) or (N, P) -> uv, J_point, J_params."""
    first_k = 3 if single_focal else 4

    def kernel(x: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = len(x)
        X, Y, Z = x[:, 0], x[:, 1], x[:, 2]
        Z = np.where(Z >= 0.0, np.maximum(Z, 1e-12), np.minimum(Z, -1e-12))
        iz = 1.0 / Z
        u, v = X * iz, Y * iz
        if single_focal:
            fx = fy = p[..., 0]
            cx, cy = p[..., 1], p[..., 2]
        else:
            fx, fy, cx, cy = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
        r2 = u * u + v * v
        uu, vv, uv2 = u * u, v * v, 2.0 * u * v
        s = np.zeros(n)
        ds = np.zeros(n)
        powers = [np.ones(n)]
        for i in range(n_radial):
            k = p[..., first_k + i]
            ds = ds + (i + 1) * k * powers[-1]
            powers.append(powers[-1] * r2)
            s = s + k * powers[-1]
        du = u * (1.0 + s)
        dv = v * (1.0 + s)
        d00 = 1.0 + s + 2.0 * ds * uu
        d11 = 1.0 + s + 2.0 * ds * vv
        d01 = ds * uv2
        d10 = d01
        if tangential:
            p1, p2 = p[..., first_k + n_radial], p[..., first_k + n_radial + 1]
            du = du + p1 * uv2 + p2 * (r2 + 2.0 * uu)
            dv = dv + p1 * (r2 + 2.0 * vv) + p2 * uv2
            d00 = d00 + 2.0 * p1 * v + 6.0 * p2 * u
            d11 = d11 + 6.0 * p1 * v + 2.0 * p2 * u
            d01 = d01 + 2.0 * p1 * u + 2.0 * p2 * v
            d10 = d01
        out = np.stack([fx * du + cx, fy * dv + cy], axis=1)
        J = np.empty((n, 2, 3))
        a, b = fx * iz, fy * iz
        J[:, 0, 0] = a * d00
        J[:, 0, 1] = a * d01
        J[:, 0, 2] = -a * (d00 * u + d01 * v)
        J[:, 1, 0] = b * d10
        J[:, 1, 1] = b * d11
        J[:, 1, 2] = -b * (d10 * u + d11 * v)
        Jp = np.zeros((n, 2, first_k + n_radial + 2 * tangential))
        if single_focal:
            Jp[:, 0, 0], Jp[:, 1, 0] = du, dv
            Jp[:, 0, 1] = Jp[:, 1, 2] = 1.0
        else:
            Jp[:, 0, 0], Jp[:, 1, 1] = du, dv
            Jp[:, 0, 2] = Jp[:, 1, 3] = 1.0
        for i in range(n_radial):
            Jp[:, 0, first_k + i] = fx * u * powers[i + 1]
            Jp[:, 1, first_k + i] = fy * v * powers[i + 1]
        if tangential:
            j = first_k + n_radial
            Jp[:, 0, j], Jp[:, 1, j] = fx * uv2, fy * (r2 + 2.0 * vv)
            Jp[:, 0, j + 1], Jp[:, 1, j + 1] = fx * (r2 + 2.0 * uu), fy * uv2
        return out, J, Jp

    return kernel


_KERNELS = {
    "SIMPLE_PINHOLE": (True, 0, False),
    "PINHOLE": (False, 0, False),
    "SIMPLE_RADIAL": (True, 1, False),
    "RADIAL": (True, 2, False),
    "OPENCV": (False, 2, True),
}


def _affine(single_focal: bool) -> list[Step]:
    """Focal scaling then principal point: parameters f, cx, cy or fx, fy, cx, cy first."""
    if single_focal:
        return [Step(FocalScaling(), (0,)), Step(PrincipalPoint(), (1, 2))]
    return [Step(FocalScaling2(), (0, 1)), Step(PrincipalPoint(), (2, 3))]


def _steps(name: str) -> tuple[tuple[str, ...], list[Step], bool]:
    """(param_names, steps, perspective) of a COLMAP model; KeyError when unknown."""
    pin, equi = PinholeProjection(), EquidistantProjection()
    f1 = ("f", "cx", "cy")
    f2 = ("fx", "fy", "cx", "cy")
    table = {
        "SIMPLE_PINHOLE": (f1, [Step(pin)] + _affine(True), True),
        "PINHOLE": (f2, [Step(pin)] + _affine(False), True),
        "SIMPLE_RADIAL": (f1 + ("k",), [Step(pin), Step(Displace(RadialTerm(1)), (3,))]
                          + _affine(True), True),
        "RADIAL": (f1 + ("k1", "k2"), [Step(pin), Step(Displace(RadialTerm(2)), (3, 4))]
                   + _affine(True), True),
        "OPENCV": (f2 + ("k1", "k2", "p1", "p2"),
                   [Step(pin), Step(Displace(RadialTerm(2), TangentialTerm()), (4, 5, 6, 7))]
                   + _affine(False), True),
        "FULL_OPENCV": (f2 + ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
                        [Step(pin), Step(Displace(RationalRadialTerm(), TangentialTerm()),
                                         (4, 5, 8, 9, 10, 11, 6, 7))]
                        + _affine(False), True),
        "FOV": (f2 + ("omega",), [Step(pin), Step(FieldOfView(), (4,))]
                + _affine(False), True),
        "SIMPLE_DIVISION": (f1 + ("k",), [Step(pin), Step(Division(), (3,))]
                            + _affine(True), True),
        "DIVISION": (f2 + ("k",), [Step(pin), Step(Division(), (4,))]
                     + _affine(False), True),
        "SIMPLE_FISHEYE": (f1, [Step(equi)] + _affine(True), False),
        "FISHEYE": (f2, [Step(equi)] + _affine(False), False),
        "SIMPLE_RADIAL_FISHEYE": (f1 + ("k",), [Step(equi), Step(Displace(RadialTerm(1)), (3,))]
                                  + _affine(True), False),
        "RADIAL_FISHEYE": (f1 + ("k1", "k2"),
                           [Step(equi), Step(Displace(RadialTerm(2)), (3, 4))]
                           + _affine(True), False),
        "OPENCV_FISHEYE": (f2 + ("k1", "k2", "k3", "k4"),
                           [Step(equi), Step(Displace(RadialTerm(4)), (4, 5, 6, 7))]
                           + _affine(False), False),
        # Kannala-Brandt radial in θ, decentring and thin prism, all at the equidistant point
        "THIN_PRISM_FISHEYE": (f2 + ("k1", "k2", "p1", "p2", "k3", "k4", "sx1", "sy1"),
                               [Step(equi),
                                Step(Displace(RadialTerm(4), TangentialTerm(), ThinPrismTerm(1)),
                                     (4, 5, 8, 9, 6, 7, 10, 11))]
                               + _affine(False), False),
        # Project Aria's model: radial in θ first, then decentring and thin prism on the
        # radially distorted point; its (p0, p1) are OpenCV's (p2, p1), s0..s3 = sx1, sx2, sy1, sy2
        "RAD_TAN_THIN_PRISM_FISHEYE": (
            f2 + ("k0", "k1", "k2", "k3", "k4", "k5", "p0", "p1", "s0", "s1", "s2", "s3"),
            [Step(equi), Step(Displace(RadialTerm(6)), (4, 5, 6, 7, 8, 9)),
             Step(Displace(TangentialTerm(), ThinPrismTerm(2)), (11, 10, 12, 13, 14, 15))]
            + _affine(False), False),
        "EUCM": (f2 + ("alpha", "beta"), [Step(UnifiedProjection(), (4, 5))]
                 + _affine(False), False),
    }
    return table[name]


SUPPORTED_MODELS: tuple[str, ...] = (
    "SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV", "FOV",
    "SIMPLE_DIVISION", "DIVISION", "SIMPLE_FISHEYE", "FISHEYE", "SIMPLE_RADIAL_FISHEYE",
    "RADIAL_FISHEYE", "OPENCV_FISHEYE", "THIN_PRISM_FISHEYE", "RAD_TAN_THIN_PRISM_FISHEYE",
    "EUCM")

_CACHE: dict[str, CameraModel] = {}


def get_model(name: str) -> CameraModel:
    """The :class:`CameraModel` of a COLMAP model name (e.g. ``"OPENCV"``).

    Raises :class:`UnsupportedCameraModel` for EQUIRECTANGULAR and unknown names.
    """
    if name not in _CACHE:
        if name not in SUPPORTED_MODELS:
            raise UnsupportedCameraModel(
                f"camera model {name!r} is not supported; supported models: "
                f"{', '.join(SUPPORTED_MODELS)}")
        names, steps, perspective = _steps(name)
        kernel = _brown_kernel(*_KERNELS[name]) if name in _KERNELS else None
        _CACHE[name] = CameraModel(name=name, param_names=names, chain=Chain(steps),
                                   perspective=perspective, kernel=kernel)
    return _CACHE[name]
