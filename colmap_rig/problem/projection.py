"""Projection of camera-frame points through COLMAP camera models, with ∂uv/∂p_cam.

The pinhole family (SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL) with held intrinsics has a
fused kernel here; ``tests/test_problem_projection.py`` holds it equal to the generic chain of
``colmap_rig.camera.models``. Every other camera goes through its calibration's chain
(``problem.intrinsics``).
"""

from __future__ import annotations

import numpy as np


FUSED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL")


def _pinhole_family_params(model: str, params: np.ndarray) -> tuple[np.ndarray, ...]:
    """(N,P) COLMAP params -> fx, fy, cx, cy, k1, k2, each (N,)."""
    zero = np.zeros(params.shape[0])
    if model == "SIMPLE_PINHOLE":
        return params[:, 0], params[:, 0], params[:, 1], params[:, 2], zero, zero
    if model == "PINHOLE":
        return params[:, 0], params[:, 1], params[:, 2], params[:, 3], zero, zero
    if model == "SIMPLE_RADIAL":
        return params[:, 0], params[:, 0], params[:, 1], params[:, 2], params[:, 3], zero
    if model == "RADIAL":
        return params[:, 0], params[:, 0], params[:, 1], params[:, 2], params[:, 3], params[:, 4]
    raise ValueError(f"{model=} is not in the fused pinhole family {FUSED_MODELS}")


def project_fused(model: str, points_in_cam: np.ndarray, params: np.ndarray,
                  jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """Pinhole-family projection: points_in_cam (N,3), params (N,P) -> uv (N,2), J_point (N,2,3) or None.

    COLMAP's formulas: u = x/z, v = y/z, radial = k1·r² + k2·r⁴, uv = f·(1 + radial)·(u, v) + c.
    """
    fx, fy, cx, cy, k1, k2 = _pinhole_family_params(model, params)
    inv_z = 1.0 / points_in_cam[:, 2]
    u = points_in_cam[:, 0] * inv_z
    v = points_in_cam[:, 1] * inv_z
    r2 = u * u + v * v
    scale = 1.0 + r2 * (k1 + k2 * r2)
    uv = np.stack([fx * scale * u + cx, fy * scale * v + cy], axis=-1)
    if not jacobian:
        return uv, None
    g2 = 2.0 * (k1 + 2.0 * k2 * r2)            # 2·∂radial/∂r²
    # D = ∂(distorted normalised)/∂(u, v) = scale·I + g2·(u,v)(u,v)ᵀ, rows scaled by f
    d00 = fx * (scale + g2 * u * u)
    d01 = fx * (g2 * u * v)
    d10 = fy * (g2 * u * v)
    d11 = fy * (scale + g2 * v * v)
    J = np.empty(points_in_cam.shape[:1] + (2, 3))
    # ∂(u, v)/∂p = [[1/z, 0, −u/z], [0, 1/z, −v/z]]
    J[:, 0, 0] = d00 * inv_z
    J[:, 0, 1] = d01 * inv_z
    J[:, 0, 2] = -(d00 * u + d01 * v) * inv_z
    J[:, 1, 0] = d10 * inv_z
    J[:, 1, 1] = d11 * inv_z
    J[:, 1, 2] = -(d10 * u + d11 * v) * inv_z
    return uv, J
