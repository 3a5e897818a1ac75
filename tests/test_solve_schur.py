"""Schur-complement assembly against the explicitly formed dense normal equations."""

from __future__ import annotations

import numpy as np
import pytest

from colmap_rig.problem.linearization import CameraBlock, Linearization
from colmap_rig import compiled
from colmap_rig.solve import linear
from colmap_rig.solve.schur import ReducedSystem, SchurStructure, symmetric_inverse_3x3


def random_linearization(seed: int, num_frames: int = 7, num_sensors: int = 3, num_points: int = 40,
                         num_prior: int = 5) -> Linearization:
    """Frames (6 dofs, frame 0 held), sensors (6 dofs; the reference all held, one with t held), per-sensor
    intrinsics (2 dofs, all observations), points with 2..10 observations, several per frame."""
    rng = np.random.default_rng(seed)
    n_obs = rng.integers(2, 11, size=num_points)
    obs_point = np.repeat(np.arange(num_points), n_obs)
    M = obs_point.size
    # each point sees a few frames; sensors chosen freely, so one frame holds several observations of it
    point_frames = rng.integers(0, num_frames, size=(num_points, 3))
    obs_frame = point_frames[obs_point, rng.integers(0, 3, size=M)]
    obs_sensor = rng.integers(0, num_sensors, size=M)
    next_col = 0

    def columns(B, k, held):
        nonlocal next_col
        cols = np.full((B, k), -1, dtype=np.int64)
        free = ~held
        cols[free] = np.arange(next_col, next_col + free.sum())
        next_col += int(free.sum())
        return cols

    frame_held = np.zeros((num_frames, 6), bool)
    frame_held[0] = True
    frame_cols = columns(num_frames, 6, frame_held)
    sensor_held = np.zeros((num_sensors, 6), bool)
    sensor_held[0] = True                  # the reference sensor: an instance with every dof held
    sensor_held[1, 3:] = True
    sensor_cols = columns(num_sensors, 6, sensor_held)
    intr_cols = columns(num_sensors, 2, np.zeros((num_sensors, 2), bool))
    n = next_col
    prior_jac = np.zeros((num_prior, n))
    for q in range(num_prior):
        cols = rng.choice(n, size=3, replace=False)
        prior_jac[q, cols] = rng.normal(size=3)
    point_free = np.ones(num_points, bool)
    point_free[rng.choice(num_points, size=3, replace=False)] = False
    return Linearization(
        residual=rng.normal(size=(M, 2)),
        obs_point=obs_point,
        point_jacobian=rng.normal(size=(M, 2, 3)),
        point_free=point_free,
        camera_blocks=(
            CameraBlock(name="rig_from_world", obs_block=obs_frame, jacobian=rng.normal(size=(M, 2, 6)),
                        column=frame_cols),
            CameraBlock(name="sensor_from_rig", obs_block=obs_sensor, jacobian=rng.normal(size=(M, 2, 6)),
                        column=sensor_cols),
            CameraBlock(name="intrinsics", obs_block=obs_sensor, jacobian=rng.normal(size=(M, 2, 2)),
                        column=intr_cols),
        ),
        prior_residual=rng.normal(size=num_prior),
        prior_jacobian=prior_jac,
        num_columns=n,
    )


def dense_jacobian(lin: Linearization) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Explicit J (2M+Q, n+3P') over camera columns then free points, r (2M+Q,), point index of each free point."""
    M = lin.residual.shape[0]
    n = lin.num_columns
    free = np.flatnonzero(lin.point_free)
    pcol = np.full(lin.point_free.shape[0], -1)
    pcol[free] = np.arange(free.size)
    J = np.zeros((2 * M + lin.prior_residual.size, n + 3 * free.size))
    for m in range(M):
        for block in lin.camera_blocks:
            b = block.obs_block[m]
            if b < 0:
                continue
            for j, c in enumerate(block.column[b]):
                if c >= 0:
                    J[2 * m:2 * m + 2, c] += block.jacobian[m, :, j]
        p = pcol[lin.obs_point[m]]
        if p >= 0:
            J[2 * m:2 * m + 2, n + 3 * p:n + 3 * p + 3] = lin.point_jacobian[m]
    J[2 * M:, :n] = lin.prior_jacobian.toarray()
    r = np.concatenate([lin.residual.ravel(), lin.prior_residual])
    return J, r, free


@pytest.mark.parametrize("parallel", [False, True])
@pytest.mark.parametrize("lam", [0.0, 1e-3, 0.7])
@pytest.mark.parametrize("num_frames,num_sensors", [(7, 3), (15, 3), (15, 13)])
def test_schur_matches_dense_normal_equations(monkeypatch, lam, num_frames, num_sensors, parallel):
    """Frames, sensors (partly held) and 2-dof intrinsics — the 6×6 and the general loops — give the
    explicit Schur complement, on one thread and with every compiled loop on all threads (these
    blocks are below the size from which loops run in parallel)."""
    if parallel:
        monkeypatch.setattr(compiled, "PARALLEL_MIN_WORK", 0)
    lin = random_linearization(1, num_frames=num_frames, num_sensors=num_sensors)
    rng = np.random.default_rng(5)
    w = rng.uniform(0.2, 1.0, size=lin.residual.shape[0])
    min_diag = 1e-6
    system = ReducedSystem(SchurStructure(lin), lin, w, min_diagonal=min_diag)
    J, r, free = dense_jacobian(lin)
    sw = np.concatenate([np.repeat(w, 2), np.ones(lin.prior_residual.size)])
    H = J.T @ (sw[:, None] * J)
    g = J.T @ (sw * r)
    D = np.clip(np.diag(H), min_diag, 1e32)
    Hd = H + lam * np.diag(D)
    n = lin.num_columns
    Hcc, Hcp, Hpp = Hd[:n, :n], Hd[:n, n:], Hd[n:, n:]
    S_ref = Hcc - Hcp @ np.linalg.solve(Hpp, Hcp.T)
    rhs_ref = -g[:n] + Hcp @ np.linalg.solve(Hpp, g[n:])

    reduced = system.reduce(lam, sparse=False)
    scale = np.abs(S_ref).max()
    np.testing.assert_allclose(reduced.matrix, S_ref, rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(reduced.rhs, rhs_ref, rtol=0, atol=1e-10 * np.abs(rhs_ref).max())
    assert reduced.num_degenerate_points == 0

    sparse = system.reduce(lam, sparse=True)
    np.testing.assert_allclose(sparse.matrix.toarray(), reduced.matrix, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(sparse.rhs, reduced.rhs, rtol=0, atol=1e-12 * np.abs(rhs_ref).max())

    # the step from the reduced system and back-substitution equals the full damped solve
    delta_ref = np.linalg.solve(Hd, -g)
    factor = linear.factorize(reduced.matrix)
    assert factor is not None and factor.kind is linear.LinearSolver.DENSE
    dc = factor.solve(reduced.rhs)
    dp = system.back_substitute(dc, reduced)
    np.testing.assert_allclose(dc, delta_ref[:n], rtol=0, atol=1e-8 * np.abs(delta_ref).max())
    np.testing.assert_allclose(dp[free], delta_ref[n:].reshape(-1, 3), rtol=0, atol=1e-8 * np.abs(delta_ref).max())
    assert np.all(dp[~lin.point_free] == 0)

    sfactor = linear.factorize(sparse.matrix)
    assert sfactor is not None and sfactor.kind is linear.LinearSolver.SPARSE
    np.testing.assert_allclose(sfactor.solve(sparse.rhs), dc, rtol=0, atol=1e-9 * np.abs(dc).max())

    # predicted decrease of the damped model equals the quadratic model evaluated explicitly
    delta = delta_ref
    model = -(g @ delta) - 0.5 * delta @ H @ delta
    pred = system.predicted_decrease(lam, dc, dp)
    assert pred == pytest.approx(model, rel=1e-8)

    # gradient cosine (MINPACK gtol) from the explicit J
    norms = np.linalg.norm(J * np.sqrt(sw)[:, None], axis=0)
    cos = np.abs(g) / np.where(norms > 0, norms, np.inf) / np.linalg.norm(np.sqrt(sw) * r)
    assert system.gradient_cosine() == pytest.approx(cos.max(), rel=1e-12)


def test_symmetric_inverse_3x3_and_degenerate_blocks():
    rng = np.random.default_rng(2)
    A = rng.normal(size=(50, 3, 3))
    V = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(3)
    V[3] = np.outer([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])       # rank 1
    V[7] = 0.0
    inv, ok = symmetric_inverse_3x3(V)
    assert not ok[3] and not ok[7] and ok.sum() == 48
    np.testing.assert_allclose(inv[ok], np.linalg.inv(V[ok]), rtol=1e-10, atol=1e-12)
    assert np.all(inv[~ok] == 0)


def test_not_positive_definite_is_reported_not_raised():
    S = np.diag([1.0, 2.0, -1.0])
    assert linear.factorize(S) is None
    import scipy.sparse as sp
    assert linear.factorize(sp.csr_matrix(S)) is None
    assert linear.factorize(sp.csr_matrix(np.diag([1.0, 0.0, 2.0]))) is None


def test_rank_deficiency_counts_null_space():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(30, 12))
    A[:, 5] = A[:, 2] - A[:, 7]                              # one exact dependency
    S = A.T @ A * np.geomspace(1, 1e6, 12)[:, None] * np.geomspace(1, 1e6, 12)[None, :]
    deficiency, smallest = linear.rank_deficiency(S, rtol=1e-10)
    assert deficiency == 1
    assert smallest[0] < 1e-12
    assert linear.rank_deficiency(A.T @ A + np.eye(12), rtol=1e-10)[0] == 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_target_blocks_are_every_pair_of_instances_sharing_a_point_once(seed):
    """The compiled pattern (a marker per instance, nothing stored per entry pair) against every pair
    (g ≤ g') of the instances of each eliminated point, enumerated and deduplicated in numpy."""
    structure = SchurStructure(random_linearization(seed, num_frames=9, num_sensors=4, num_points=60))
    entries, targets = structure.entries, structure.targets
    pairs, count = set(), 0
    for p in range(entries.point_ptr.size - 1):
        g = entries.point_major_instance[entries.point_ptr[p]:entries.point_ptr[p + 1]]
        assert np.all(np.diff(g) > 0)
        a, b = np.triu_indices(g.size)
        pairs.update(zip(g[a].tolist(), g[b].tolist()))
        count += a.size
    rows = np.repeat(np.arange(targets.ptr.size - 1), np.diff(targets.ptr))
    assert sorted(zip(rows.tolist(), targets.col.tolist())) == sorted(pairs)
    assert len(pairs) == targets.col.size
    for g in range(targets.ptr.size - 1):
        assert np.all(np.diff(targets.col[targets.ptr[g]:targets.ptr[g + 1]]) > 0)
    assert targets.num_pairs == count
