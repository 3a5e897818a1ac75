"""Sensor-plane modules of the photogrammetric pipelines (DBAT, Börlin et al., paper 001).

Shapes and calling convention as in :mod:`colmap_rig.camera.modules`:
``y, J_x, J_params = module(x (N, 2), params (q,) | (N, q))``.

- :class:`Affinity` — paper 001 eq. (9), ``A(u) = [[1 + b1, b2], [0, 1]]·u`` (b1 aspect, b2 skew).
- :class:`PixelToSensor` / :class:`SensorToPixel` — COLMAP pixels (centre of the top-left pixel
  at (0.5, 0.5)) to millimetres on the sensor about the image centre, ``x_s = s·(u − W/2)``, and
  back; s (mm/px), W, H are constants of the camera, not parameters.
- :class:`SubtractPrincipalPoint` — ``T2(x, −u0)`` of eq. (10): x − (xp, yp).
"""

from __future__ import annotations

import logging

import numpy as np

from colmap_rig.camera.modules import Module

logger = logging.getLogger(__name__)


class Affinity(Module):
    """2-D affinity x (N, 2) -> ((1 + b1)·x + b2·y, y); parameters b1, b2 (dimensionless)."""

    param_names = ("b1", "b2")

    def __call__(self, x, params):
        b1, b2 = params[..., 0], params[..., 1]
        y = np.stack([(1.0 + b1) * x[:, 0] + b2 * x[:, 1], x[:, 1]], axis=1)
        J = np.zeros((len(x), 2, 2))
        J[:, 0, 0] = 1.0 + b1
        J[:, 0, 1] = b2
        J[:, 1, 1] = 1.0
        Jp = np.zeros((len(x), 2, 2))
        Jp[:, 0, 0] = x[:, 0]
        Jp[:, 0, 1] = x[:, 1]
        return y, J, Jp

    def inverse(self, y, params):
        b1, b2 = params[..., 0], params[..., 1]
        return np.stack([(y[:, 0] - b2 * y[:, 1]) / (1.0 + b1), y[:, 1]], axis=1)


class _SensorGeometry(Module):
    """Pixels ↔ sensor millimetres about the image centre, for a pixel size s (mm/px) and W × H px."""

    def __init__(self, pixel_size_mm: float, width: int, height: int):
        if not (np.isfinite(pixel_size_mm) and pixel_size_mm > 0.0):
            raise ValueError(f"pixel_size_mm={pixel_size_mm} but expected a positive number")
        if width <= 0 or height <= 0:
            raise ValueError(f"image size {width}x{height} but expected positive width and height")
        self.pixel_size_mm = float(pixel_size_mm)
        self.centre_px = np.array([width / 2.0, height / 2.0])

    def _to_sensor(self, uv: np.ndarray) -> np.ndarray:
        return self.pixel_size_mm * (uv - self.centre_px)

    def _to_pixels(self, x: np.ndarray) -> np.ndarray:
        return x / self.pixel_size_mm + self.centre_px

    def _jacobian(self, n: int, scale: float) -> np.ndarray:
        return np.broadcast_to(scale * np.eye(2), (n, 2, 2)).copy()

    def __repr__(self) -> str:
        return f"{type(self).__name__}(s={self.pixel_size_mm} mm, centre={self.centre_px.tolist()} px)"


class PixelToSensor(_SensorGeometry):
    """Pixels (N, 2) -> sensor millimetres about the image centre: s·(u − W/2, v − H/2)."""

    def __call__(self, x, params):
        return self._to_sensor(x), self._jacobian(len(x), self.pixel_size_mm), np.zeros((len(x), 2, 0))

    def inverse(self, y, params):
        return self._to_pixels(y)


class SensorToPixel(_SensorGeometry):
    """Sensor millimetres about the image centre (N, 2) -> pixels: x/s + (W/2, H/2)."""

    def __call__(self, x, params):
        return self._to_pixels(x), self._jacobian(len(x), 1.0 / self.pixel_size_mm), np.zeros((len(x), 2, 0))

    def inverse(self, y, params):
        return self._to_sensor(y)


class SubtractPrincipalPoint(Module):
    """x (N, 2) -> x − (xp, yp): the measured point about the principal point."""

    param_names = ("xp", "yp")

    def __call__(self, x, params):
        eye = np.broadcast_to(np.eye(2), (len(x), 2, 2))
        return x - np.reshape(params, (-1, 2)), eye.copy(), -eye

    def inverse(self, y, params):
        return y + np.reshape(params, (-1, 2))
