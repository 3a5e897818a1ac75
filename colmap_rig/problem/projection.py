"""Projection of camera-frame points through COLMAP camera models, with ∂uv/∂p_cam.

The pinhole family (SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL) with held intrinsics has a
fused kernel here, a compiled loop over the observations (``colmap_rig/_kernels.c``) that also whitens;
``tests/test_problem_projection.py`` holds it equal to the generic chain of ``colmap_rig.camera.models``. Every other camera goes through its calibration's chain
(``problem.intrinsics``).
"""

from __future__ import annotations

import numpy as np
from colmap_rig.compiled import LIBRARY, pointer, threads_for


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
    points_in_cam, observed = np.ascontiguousarray(points_in_cam, dtype=np.float64), np.ascontiguousarray(observed, dtype=np.float64)
    camera, rows = np.ascontiguousarray(camera, dtype=np.int64), np.ascontiguousarray(rows, dtype=np.int64)
    inv_sigma = np.ascontiguousarray(inv_sigma, dtype=np.float64)
    if len(rows) and (len(camera) != len(rows) or len(observed) != len(rows)
                      or residual.shape[0] <= rows.max() or (J is not None and J.shape[0] <= rows.max())):
        raise ValueError(f"{camera.shape=}, {observed.shape=}, {residual.shape=} do not fit {rows.shape=}")
    jacobian = J if J is not None else np.empty((0, 2, 3))
    LIBRARY.pinhole_family(pointer(points_in_cam), pointer(table), pointer(camera, np.int64), pointer(rows, np.int64),
                           len(rows), pointer(observed), pointer(inv_sigma), pointer(residual), pointer(jacobian),
                           int(J is not None), threads_for(len(rows)))


def project_fused(model: str, points_in_cam: np.ndarray, params: np.ndarray,
                  jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """Pinhole-family projection: points_in_cam (N,3), params (N,P) -> uv (N,2), J_point (N,2,3) or None."""
    N = len(points_in_cam)
    uv = np.empty((N, 2))
    J = np.empty((N, 2, 3)) if jacobian else None
    index = np.arange(N)
    fused_residuals(model, points_in_cam, params, index, index, np.zeros((N, 2)), np.ones(N), uv, J)
    return uv, J
