"""The Schur complement of points seen by runs of consecutive frames (a forward-moving rig) and by
scattered frames, several observations per (point, frame), against the explicitly formed one."""

from __future__ import annotations

import numpy as np
import pytest


def _banded_linearization(seed: int, num_frames: int, num_points: int, window: int, banded: bool = True):
    """Frames (6 dofs, frame 0 held) seen in runs of ``window`` consecutive frames per point (a
    forward-moving rig; random frames when not ``banded``), 3 sensors (the reference held),
    2 observations per (point, frame) from random sensors."""
    from colmap_rig.problem.linearization import CameraBlock, Linearization

    rng = np.random.default_rng(seed)
    start = rng.integers(0, num_frames - window + 1, size=num_points)
    frames = start[:, None] + np.arange(window) if banded else \
        np.argsort(rng.random((num_points, num_frames)), axis=1)[:, :window]
    obs_point = np.repeat(np.arange(num_points), 2 * window)
    obs_frame = np.repeat(frames, 2, axis=1).ravel()
    obs_sensor = rng.integers(0, 3, size=obs_point.size)
    M = obs_point.size
    frame_cols = np.arange(num_frames * 6).reshape(num_frames, 6) - 6
    frame_cols[0] = -1
    n = (num_frames - 1) * 6
    sensor_cols = np.full((3, 6), -1)
    sensor_cols[1:] = n + np.arange(12).reshape(2, 6)
    n += 12
    return Linearization(
        residual=rng.normal(size=(M, 2)), obs_point=obs_point, point_jacobian=rng.normal(size=(M, 2, 3)),
        point_free=np.ones(num_points, bool),
        camera_blocks=(CameraBlock(name="rig_from_world", obs_block=obs_frame, jacobian=rng.normal(size=(M, 2, 6)),
                                   column=frame_cols),
                       CameraBlock(name="sensor_from_rig", obs_block=obs_sensor,
                                   jacobian=rng.normal(size=(M, 2, 6)), column=sensor_cols)),
        prior_residual=np.zeros(0), prior_jacobian=np.zeros((0, n)), num_columns=n)


@pytest.mark.parametrize("parallel", [False, True])
@pytest.mark.parametrize("banded", [True, False])
def test_reduced_system_is_the_explicit_schur_complement(monkeypatch, banded, parallel):
    """On one thread and with every compiled loop on all threads."""
    from colmap_rig import compiled
    from colmap_rig.solve import schur

    if parallel:
        monkeypatch.setattr(compiled, "PARALLEL_MIN_WORK", 0)
    lin = _banded_linearization(1, num_frames=14, num_points=150, window=5, banded=banded)
    structure = schur.SchurStructure(lin)
    w = np.random.default_rng(2).uniform(0.2, 1.0, size=lin.residual.shape[0])
    system = schur.ReducedSystem(structure, lin, w, min_diagonal=1e-6)
    # explicit J: camera columns, then 3 per point
    M, n, P = lin.residual.shape[0], lin.num_columns, lin.point_free.size
    J = np.zeros((2 * M, n + 3 * P))
    rows = np.arange(2 * M).reshape(M, 2)
    for block in lin.camera_blocks:
        cols = block.column[block.obs_block]                                   # (M, k)
        for j in range(cols.shape[1]):
            ok = cols[:, j] >= 0
            J[rows[ok], cols[ok, j][:, None]] += block.jacobian[ok, :, j]
    for a in range(3):
        J[rows, (n + 3 * lin.obs_point + a)[:, None]] = lin.point_jacobian[:, :, a]
    sw = np.repeat(w, 2)
    H = J.T @ (sw[:, None] * J)
    g = J.T @ (sw * lin.residual.ravel())
    for lam in (0.0, 0.3):
        Hd = H + lam * np.diag(np.clip(np.diag(H), 1e-6, 1e32))
        S_ref = Hd[:n, :n] - Hd[:n, n:] @ np.linalg.solve(Hd[n:, n:], Hd[n:, :n])
        rhs_ref = -g[:n] + Hd[:n, n:] @ np.linalg.solve(Hd[n:, n:], g[n:])
        scale = np.abs(S_ref).max()
        dense, sparse = system.reduce(lam, sparse=False), system.reduce(lam, sparse=True)
        np.testing.assert_allclose(dense.matrix, S_ref, rtol=0, atol=1e-10 * scale)
        np.testing.assert_allclose(sparse.matrix.toarray(), S_ref, rtol=0, atol=1e-10 * scale)
        np.testing.assert_allclose(dense.rhs, rhs_ref, rtol=0, atol=1e-10 * np.abs(rhs_ref).max())
