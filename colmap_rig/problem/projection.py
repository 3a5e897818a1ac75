"""Projection of camera-frame points through COLMAP camera models, with ∂uv/∂p_cam.

The pinhole family (SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL) with held intrinsics has a
fused kernel here, a compiled loop over the observations that also whitens;
``tests/test_problem_projection.py`` holds it equal to the generic chain of ``colmap_rig.camera.models``. Every other camera goes through its calibration's chain
(``problem.intrinsics``).
"""

from __future__ import annotations

import numpy as np
from numba import prange

from colmap_rig.compiled import jit, threads_for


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


@jit(parallel=True)
def _pinhole_family(points_in_cam, table, camera, rows, observed, inv_sigma, residual, J, with_jacobian):
    for i in prange(camera.size):
        c, m = camera[i], rows[i]
        fx, fy, cx, cy, k1, k2 = table[c, 0], table[c, 1], table[c, 2], table[c, 3], table[c, 4], table[c, 5]
        inv_z = 1.0 / points_in_cam[m, 2]
        u, v = points_in_cam[m, 0] * inv_z, points_in_cam[m, 1] * inv_z
        r2 = u * u + v * v
        scale = 1.0 + r2 * (k1 + k2 * r2)
        w = inv_sigma[m]
        residual[m, 0] = (fx * scale * u + cx - observed[i, 0]) * w
        residual[m, 1] = (fy * scale * v + cy - observed[i, 1]) * w
        if with_jacobian:
            g2 = 2.0 * (k1 + 2.0 * k2 * r2)            # 2·∂radial/∂r²
            # D = ∂(distorted normalised)/∂(u, v) = scale·I + g2·(u,v)(u,v)ᵀ, rows scaled by f
            d00, d01 = fx * (scale + g2 * u * u) * w, fx * (g2 * u * v) * w
            d10, d11 = fy * (g2 * u * v) * w, fy * (scale + g2 * v * v) * w
            # ∂(u, v)/∂p = [[1/z, 0, −u/z], [0, 1/z, −v/z]]
            J[m, 0, 0], J[m, 0, 1], J[m, 0, 2] = d00 * inv_z, d01 * inv_z, -(d00 * u + d01 * v) * inv_z
            J[m, 1, 0], J[m, 1, 1], J[m, 1, 2] = d10 * inv_z, d11 * inv_z, -(d10 * u + d11 * v) * inv_z


def fused_residuals(model: str, points_in_cam: np.ndarray, params: np.ndarray, camera: np.ndarray,
                    rows: np.ndarray, observed: np.ndarray, inv_sigma: np.ndarray, residual: np.ndarray,
                    J: np.ndarray | None) -> None:
    """Whitened residuals (predicted − observed)·inv_sigma and ∂/∂p_cam of observations ``rows`` (N,)
    written into residual (M,2) and J (M,2,3) (None: residuals only).

    points_in_cam (M,3), inv_sigma (M,) indexed by ``rows``; params (C,P) COLMAP parameter rows,
    camera (N,) the row of each observation; observed (N,2) px. COLMAP's formulas: u = x/z, v = y/z,
    radial = k1·r² + k2·r⁴, uv = f·(1 + radial)·(u, v) + c.
    """
    fx, fy, cx, cy, k1, k2 = _pinhole_family_params(model, np.atleast_2d(params))
    table = np.ascontiguousarray(np.column_stack([fx, fy, cx, cy, k1, k2]))
    with threads_for(len(rows)):
        _pinhole_family(np.ascontiguousarray(points_in_cam), table, np.ascontiguousarray(camera, dtype=np.int64),
                        np.ascontiguousarray(rows, dtype=np.int64), np.ascontiguousarray(observed),
                        np.ascontiguousarray(inv_sigma, dtype=np.float64), residual,
                        J if J is not None else np.empty((0, 2, 3)), J is not None)


def project_fused(model: str, points_in_cam: np.ndarray, params: np.ndarray,
                  jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """Pinhole-family projection: points_in_cam (N,3), params (N,P) -> uv (N,2), J_point (N,2,3) or None."""
    N = len(points_in_cam)
    uv = np.empty((N, 2))
    J = np.empty((N, 2, 3)) if jacobian else None
    index = np.arange(N)
    fused_residuals(model, points_in_cam, params, index, index, np.zeros((N, 2)), np.ones(N), uv, J)
    return uv, J
