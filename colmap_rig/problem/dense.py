"""Dense assembly of a Linearization, for small problems (tests, covariance of small blocks)."""

from __future__ import annotations

import numpy as np

from colmap_rig.problem.linearization import Linearization


def dense_system(lin: Linearization) -> tuple[np.ndarray, np.ndarray]:
    """Stacked residual r (2M+Q,) and Jacobian J (2M+Q, n + 3·P_free) of a Linearization.

    Columns: the n reduced (camera-side) columns, then 3 per free point in point order (held axes
    of control points are zero columns). Rows: image residuals observation-major (u, v), then the
    prior rows, then 3 rows per control point.
    """
    M = lin.residual.shape[0]
    n = lin.num_columns
    point_col = np.full(lin.point_free.shape[0], -1, dtype=np.int64)
    point_col[lin.point_free] = n + 3 * np.arange(int(lin.point_free.sum()))
    Q, K = lin.prior_residual.shape[0], lin.point_prior_point.shape[0]
    J = np.zeros((2 * M + Q + 3 * K, n + 3 * int(lin.point_free.sum())))
    rows = np.arange(2 * M).reshape(M, 2)
    for block in lin.camera_blocks:
        use = block.obs_block >= 0
        cols = np.where(use[:, None], block.column[np.maximum(block.obs_block, 0)], -1)    # (M,k)
        m, i, k = np.nonzero(np.broadcast_to((cols >= 0)[:, None, :], block.jacobian.shape))
        np.add.at(J, (rows[m, i], cols[m, k]), block.jacobian[m, i, k])
    free = lin.point_free[lin.obs_point]
    m, i, k = np.nonzero(np.broadcast_to(free[:, None, None], lin.point_jacobian.shape))
    J[rows[m, i], point_col[lin.obs_point[m]] + k] = lin.point_jacobian[m, i, k]
    if lin.prior_jacobian is not None:
        J[2 * M:2 * M + Q, :n] = lin.prior_jacobian.toarray()
    for axis in range(3):
        rows_k = 2 * M + Q + 3 * np.arange(K) + axis
        ok = lin.point_free[lin.point_prior_point]
        J[rows_k[ok], point_col[lin.point_prior_point[ok]] + axis] = lin.point_prior_inv_sigma[ok, axis]
    return np.concatenate([lin.residual.ravel(), lin.all_prior_residual]), J


def points_step(lin: Linearization, step: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a step over dense_system's columns (n + 3·P_free,) into (delta_columns (n,), delta_points (P,3))."""
    n = lin.num_columns
    delta_points = np.zeros((lin.point_free.shape[0], 3))
    delta_points[lin.point_free] = step[n:].reshape(-1, 3)
    return step[:n], delta_points
