"""Levenberg–Marquardt with Schur complement on a small test-only rig problem, against scipy."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from scipy.optimize import least_squares

from colmap_rig.config import Loss, SolverOptions
from colmap_rig.problem.linearization import CameraBlock, Linearization
from colmap_rig.solve.linear import LinearSolver
from colmap_rig.solve.lm import solve
from colmap_rig.solve.loss import RobustLoss
from colmap_rig.solve.summary import Status

FOCAL = 500.0


def skew(v: np.ndarray) -> np.ndarray:
    """(N,3) -> (N,3,3) with skew(v) @ x = v × x."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return out


class ToyRig:
    """A nonlinear least-squares problem with the block structure of a rig bundle adjustment.

    Frames and non-reference sensors carry 6 parameters [ω, t]; an observation of point X by
    sensor s in frame f is y = X + (ω_f + ω_s) × X + t_f + t_s projected as FOCAL·(y_x, y_y)/y_z.
    The state is the flat vector θ = [frames (F,6), sensors (S,6), points (P,3)]; increments are
    additive, so the local Jacobians are the global ones and scipy sees the same problem.
    """

    def __init__(self, seed: int = 0, num_frames: int = 6, num_sensors: int = 3, num_points: int = 60,
                 hold_frame0: bool = True, num_held_points: int = 2, priors: bool = True,
                 sigma_px: float = 0.5, outlier_px: float = 0.0):
        rng = np.random.default_rng(seed)
        F, S, P = num_frames, num_sensors, num_points
        frames = np.concatenate([rng.normal(0, 0.05, (F, 3)), rng.normal(0, 0.3, (F, 3))], axis=1)
        frames[0, 3:] = [0.5, 0.2, 0.1]
        sensors = np.concatenate([rng.normal(0, 0.05, (S, 3)), rng.normal(0, 0.2, (S, 3))], axis=1)
        sensors[0] = 0.0
        points = np.column_stack([rng.uniform(-3, 3, P), rng.uniform(-3, 3, P), rng.uniform(8, 12, P)])
        self.F, self.S, self.P = F, S, P
        self.truth = np.concatenate([frames.ravel(), sensors.ravel(), points.ravel()])
        f, s, p = np.meshgrid(np.arange(F), np.arange(S), np.arange(P), indexing="ij")
        seen = rng.random(f.shape) < 0.4
        seen[np.arange(P) % F, 0, np.arange(P)] = True
        seen[(np.arange(P) + 1) % F, 1 % S, np.arange(P)] = True
        self.obs_frame, self.obs_sensor, self.obs_point = f[seen], s[seen], p[seen]
        M = self.obs_frame.size
        self.obs_sigma_px = np.full(M, sigma_px)
        self.obs_xy = np.zeros((M, 2))
        self.obs_xy = self._project(self.truth)[0] * sigma_px + rng.normal(0, sigma_px, (M, 2))
        # the outlier: an observation of a free point (index ≥ num_held_points) in a free frame
        self.outlier = int(np.flatnonzero((self.obs_point >= num_held_points) & (self.obs_frame > 0))[0])
        self.obs_xy[self.outlier] += outlier_px

        theta_index = np.arange(self.truth.size)
        frame_idx = theta_index[:6 * F].reshape(F, 6)
        sensor_idx = theta_index[6 * F:6 * (F + S)].reshape(S, 6)
        frame_free = np.ones((F, 6), bool)
        frame_free[0] = not hold_frame0
        sensor_free = np.ones((S, 6), bool)
        sensor_free[0] = False
        if S >= 3:
            sensor_free[2, 3:] = False
        self.column_theta = np.concatenate([frame_idx[frame_free], sensor_idx[sensor_free]])
        n = self.column_theta.size
        self.frame_columns = np.full((F, 6), -1)
        self.frame_columns[frame_free] = np.arange(frame_free.sum())
        self.sensor_columns = np.full((S - 1, 6), -1)
        self.sensor_columns[sensor_free[1:]] = frame_free.sum() + np.arange(sensor_free.sum())
        self.num_columns = n
        self.point_free = np.ones(P, bool)
        self.point_free[:num_held_points] = False
        # prior on sensor 1's translation (whitened, σ = 0.05)
        self.prior_theta = sensor_idx[1, 3:] if priors else np.zeros(0, np.int64)
        self.prior_value = self.truth[self.prior_theta] + 0.01
        self.prior_sigma = 0.05
        self.prior_jacobian = np.zeros((self.prior_theta.size, n))
        for q, th in enumerate(self.prior_theta):
            self.prior_jacobian[q, np.flatnonzero(self.column_theta == th)] = 1.0 / self.prior_sigma

    def initial_state(self, seed: int = 1, scale: float = 1.0) -> np.ndarray:
        rng = np.random.default_rng(seed)
        x = self.truth.copy()
        F, S = self.F, self.S
        x[:6 * F].reshape(F, 6)[1:, :3] += scale * rng.normal(0, 0.01, (F - 1, 3))
        x[:6 * F].reshape(F, 6)[1:, 3:] += scale * rng.normal(0, 0.05, (F - 1, 3))
        x[6 * F:6 * (F + S)].reshape(S, 6)[1:] += scale * rng.normal(0, 0.01, (S - 1, 6))
        pts = x[6 * (F + S):].reshape(-1, 3)
        pts[self.point_free] += scale * rng.normal(0, 0.1, (int(self.point_free.sum()), 3))
        return x

    def _split(self, x):
        F, S = self.F, self.S
        return x[:6 * F].reshape(F, 6), x[6 * F:6 * (F + S)].reshape(S, 6), x[6 * (F + S):].reshape(-1, 3)

    def _camera_point(self, x):
        frames, sensors, points = self._split(x)
        fr, se, X = frames[self.obs_frame], sensors[self.obs_sensor], points[self.obs_point]
        omega = fr[:, :3] + se[:, :3]
        return X + np.cross(omega, X) + fr[:, 3:] + se[:, 3:], X, omega

    def _project(self, x):
        y, X, omega = self._camera_point(x)
        uv = FOCAL * y[:, :2] / y[:, 2:3]
        return (uv - self.obs_xy) / self.obs_sigma_px[:, None], y, X, omega

    # --- the solver's Problem protocol
    def residuals(self, x):
        return self._project(x)[0], (x[self.prior_theta] - self.prior_value) / self.prior_sigma

    def linearize(self, x) -> Linearization:
        r, y, X, omega = self._project(x)
        z = y[:, 2]
        dr_dy = np.zeros((len(z), 2, 3))
        dr_dy[:, 0, 0] = dr_dy[:, 1, 1] = 1.0 / z
        dr_dy[:, 0, 2], dr_dy[:, 1, 2] = -y[:, 0] / z ** 2, -y[:, 1] / z ** 2
        dr_dy *= (FOCAL / self.obs_sigma_px)[:, None, None]
        dy_dpose = np.concatenate([-skew(X), np.broadcast_to(np.eye(3), X.shape + (3,))], axis=2)
        J_pose = dr_dy @ dy_dpose
        J_point = dr_dy @ (np.eye(3) + skew(omega))
        return Linearization(
            residual=r, obs_point=self.obs_point, point_jacobian=J_point, point_free=self.point_free,
            camera_blocks=(
                CameraBlock(name="rig_from_world", obs_block=self.obs_frame, jacobian=J_pose,
                            column=self.frame_columns),
                CameraBlock(name="sensor_from_rig", obs_block=self.obs_sensor - 1, jacobian=J_pose,
                            column=self.sensor_columns)),
            prior_residual=self.residuals(x)[1], prior_jacobian=self.prior_jacobian, num_columns=self.num_columns)

    def retract(self, x, delta_columns, delta_points):
        out = x.copy()
        out[self.column_theta] += delta_columns
        pts = out[6 * (self.F + self.S):].reshape(-1, 3)
        pts += np.where(self.point_free[:, None], delta_points, 0.0)
        return out

    def cheirality(self, x):
        return self._camera_point(x)[0][:, 2] > 0

    round_off_cost = 0.0

    def evaluate(self, x):
        image, prior = self.residuals(x)
        return image, prior, self.cheirality(x)

    # --- the same problem for scipy, over the free parameters
    def free_theta(self):
        pts = 6 * (self.F + self.S) + 3 * np.flatnonzero(self.point_free)[:, None] + np.arange(3)
        return np.concatenate([self.column_theta, pts.ravel()])

    def dense_jacobian(self, x):
        lin = self.linearize(x)
        M, n = lin.residual.shape[0], self.num_columns
        free_p = np.flatnonzero(self.point_free)
        J = np.zeros((2 * M + self.prior_theta.size, n + 3 * free_p.size))
        rows = np.arange(M)
        for block in lin.camera_blocks:
            ok = block.obs_block >= 0
            for j in range(6):
                col = np.where(ok, block.column[np.maximum(block.obs_block, 0), j], -1)
                sel = col >= 0
                for i in range(2):
                    np.add.at(J, (2 * rows[sel] + i, col[sel]), block.jacobian[sel, i, j])
        pcol = np.full(self.P, -1)
        pcol[free_p] = np.arange(free_p.size)
        sel = pcol[lin.obs_point] >= 0
        for i in range(2):
            for a in range(3):
                J[2 * rows[sel] + i, n + 3 * pcol[lin.obs_point[sel]] + a] = lin.point_jacobian[sel, i, a]
        J[2 * M:, :n] = self.prior_jacobian
        return J

    def scipy_solve(self, x0):
        """scipy.optimize.least_squares on the full problem (all residuals, dense Jacobian)."""
        idx = self.free_theta()

        def full(v):
            x = x0.copy()
            x[idx] = v
            return x

        res = least_squares(lambda v: np.concatenate([a.ravel() for a in self.residuals(full(v))]), x0[idx],
                            jac=lambda v: self.dense_jacobian(full(v)), method="lm",
                            xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=200)
        return full(res.x), res


TIGHT = SolverOptions(function_tolerance=1e-16, gradient_tolerance=1e-14, parameter_tolerance=1e-14,
                      max_iterations=200)


def test_matches_scipy_least_squares():
    toy = ToyRig()
    x0 = toy.initial_state()
    records = []
    result = solve(toy, x0, TIGHT, progress=records.append)
    s = result.summary
    assert s.converged, s.message
    ref, res = toy.scipy_solve(x0)
    np.testing.assert_allclose(result.state, ref, rtol=0, atol=1e-8)
    assert s.final_cost == pytest.approx(res.cost, rel=1e-10)
    assert s.initial_cost > 10 * s.final_cost
    assert np.all(np.diff(s.cost_history) < 0)                   # accepted steps decrease the cost
    assert len(records) == s.iterations and sum(r.accepted for r in records) == len(s.cost_history) - 1
    assert s.linear_solver is LinearSolver.DENSE
    assert s.rank_deficiency == 0 and s.num_degenerate_points == 0
    assert result.factorization is not None
    assert s.num_observations == toy.obs_point.size and s.num_eliminated_points == toy.P - 2
    # the returned linearization is at the solution
    np.testing.assert_allclose(result.linearization.residual, toy.residuals(result.state)[0])


def test_dense_and_sparse_paths_agree():
    toy = ToyRig(seed=3)
    x0 = toy.initial_state(seed=4)
    dense = solve(toy, x0, TIGHT)
    sparse = solve(toy, x0, dataclasses.replace(TIGHT, dense_max_unknowns=10))
    assert sparse.summary.linear_solver is LinearSolver.SPARSE
    assert sparse.summary.rank_deficiency == dense.summary.rank_deficiency == 0   # checked by size on either path
    assert dense.summary.converged and sparse.summary.converged
    # the last steps are at the cost's round-off (ρ from cost changes of ~1e-13 relative), where either
    # path may take or refuse a step of ~1e-9 along the flattest direction
    np.testing.assert_allclose(sparse.state, dense.state, rtol=0, atol=2e-8)
    assert sparse.summary.final_cost == pytest.approx(dense.summary.final_cost, rel=1e-12)


def test_blas_runs_on_the_configured_threads_during_the_solve(monkeypatch):
    """Inside solve every BLAS library runs on ``blas_threads`` (and on as many as before afterwards),
    in a second solve too (the libraries are found once)."""
    from threadpoolctl import threadpool_info

    from colmap_rig.solve import lm

    def blas_counts():
        return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]

    before, seen = blas_counts(), []
    inner = lm._solve

    def spy(*args, **kwargs):
        seen.append(blas_counts())
        return inner(*args, **kwargs)

    monkeypatch.setattr(lm, "_solve", spy)
    toy = ToyRig()
    for _ in range(2):
        solve(toy, toy.initial_state(), dataclasses.replace(TIGHT, blas_threads=1))
    assert before and seen == [[1] * len(before)] * 2
    assert blas_counts() == before


def test_a_blas_library_loaded_inside_the_context_is_limited_there_and_restored_after():
    """The dense path uses numpy's BLAS only; the sparse path loads scipy's mid-solve (compiled.blas_function),
    which then runs on the active contexts' limit and on its own count after them. In a fresh process:
    scipy is already loaded in this one."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    code = """
import json
import numpy
from threadpoolctl import threadpool_info
import colmap_rig.compiled as compiled
def counts():
    return sorted((lib["filepath"], lib["num_threads"]) for lib in threadpool_info() if lib["user_api"] == "blas")
seen = {"before": counts()}
with compiled.blas_threads(1):
    with compiled.blas_threads(1):
        compiled.blas_function("dgemm")
        seen["inside"] = counts()
    seen["outer"] = counts()
seen["after"] = counts()
with compiled.blas_threads(1):
    seen["again"] = counts()
print(json.dumps(seen))
"""
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    out = subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True, text=True)
    seen = json.loads(out.stdout)
    assert len(seen["before"]) == 1 and len(seen["inside"]) == 2          # numpy's, then scipy's too
    assert [n for _, n in seen["inside"]] == [1, 1] == [n for _, n in seen["outer"]] == [n for _, n in seen["again"]]
    scipy_library = next(path for path, _ in seen["inside"] if path != seen["before"][0][0])
    assert dict(seen["after"])[seen["before"][0][0]] == seen["before"][0][1]
    assert dict(seen["after"])[scipy_library] >= 1


@pytest.mark.parametrize("loss", [Loss.HUBER, Loss.CAUCHY, Loss.SOFT_L1])
def test_robust_loss_is_stationary_and_downweights_outlier(loss):
    sigma = 0.5
    toy = ToyRig(seed=5, priors=False, sigma_px=sigma, outlier_px=40.0)
    x0 = toy.initial_state(seed=6)
    robust = solve(toy, x0, dataclasses.replace(TIGHT, loss=loss, loss_scale_px=2.0))
    assert robust.summary.converged, robust.summary.message
    # stationary point of ½Σρ(‖r_m‖²): gradient Σ ρ'(s_m) J_mᵀ r_m from the explicit Jacobian
    rl = RobustLoss.from_pixels(loss, 2.0, toy.obs_sigma_px)
    r = toy.residuals(robust.state)[0]
    cost, w = rl.cost_and_weights(r)
    assert cost == pytest.approx(robust.summary.final_cost, rel=1e-12)
    J = toy.dense_jacobian(robust.state)
    wr = (w[:, None] * r).ravel()
    g = J.T @ wr
    scale = np.linalg.norm(J * np.sqrt(np.repeat(w, 2))[:, None], axis=0) * np.sqrt(wr @ r.ravel())
    assert np.max(np.abs(g) / scale) < 1e-7      # ~0.1–1 at the start
    # the outlier is downweighted and the only outlier
    assert w[toy.outlier] < 0.2 and np.median(w) > 0.9
    assert robust.summary.num_inliers_final == toy.obs_point.size - 1
    assert robust.summary.num_inliers_initial < robust.summary.num_inliers_final
    # and its point is closer to the truth than by least squares
    plain = solve(toy, x0, TIGHT)
    p = 6 * (toy.F + toy.S) + 3 * toy.obs_point[toy.outlier] + np.arange(3)
    err = lambda x: np.linalg.norm(x[p] - toy.truth[p])  # noqa: E731
    assert err(robust.state) < 0.5 * err(plain.state)


def test_loss_derivatives_match_finite_differences():
    s = np.array([0.01, 0.5, 3.0, 20.0])
    for kind in Loss:
        rl = RobustLoss(kind, np.full(4, 1.5))
        value, d = rl.rho(s)
        h = 1e-6
        fd = (rl.rho(s + h)[0] - rl.rho(s - h)[0]) / (2 * h)
        np.testing.assert_allclose(d, fd, rtol=1e-6)
        np.testing.assert_allclose(rl.rho(np.full(4, 1e-12))[0], 1e-12, rtol=1e-6)   # ρ(s) ≈ s near 0


@pytest.mark.parametrize("name,overrides,status", [
    ("gradient", dict(gradient_tolerance=1e-3, function_tolerance=0, parameter_tolerance=0), Status.CONVERGENCE_GRADIENT),
    ("function", dict(function_tolerance=1e-8, gradient_tolerance=0, parameter_tolerance=0), Status.CONVERGENCE_FUNCTION),
    ("parameter", dict(parameter_tolerance=1e-5, function_tolerance=0, gradient_tolerance=0), Status.CONVERGENCE_PARAMETER),
    ("max_iterations", dict(max_iterations=2, function_tolerance=0, gradient_tolerance=0, parameter_tolerance=0),
     Status.MAX_ITERATIONS),
])
def test_termination_reasons(name, overrides, status):
    toy = ToyRig(seed=7)
    result = solve(toy, toy.initial_state(seed=8), SolverOptions(**overrides))
    s = result.summary
    assert s.status is status, s.message
    if status is Status.MAX_ITERATIONS:
        assert s.iterations == 2 and not s.converged
    if status is Status.CONVERGENCE_GRADIENT:
        assert s.final_gradient_cosine <= 1e-3
    if status.converged:   # close to the optimum, not stopped at the start
        ref, res = toy.scipy_solve(toy.initial_state(seed=8))
        assert s.final_cost == pytest.approx(res.cost, rel=1e-4)
    # however it stopped, the undamped S at the solution shares the factor's memory and is S
    S = result.system.reduce(0.0, False).matrix
    assert result.factorization.diagonal is not None
    np.testing.assert_allclose(result.reduced.matrix, S, rtol=0, atol=1e-12 * np.abs(S).max())
    v = np.linspace(-1.0, 1.0, S.shape[0])
    np.testing.assert_allclose(result.factorization.solve(S @ v), v, rtol=0, atol=1e-8)


def test_large_initial_lambda_does_not_stop_early():
    """With λ = 1e14 damped steps predict a relative decrease far below function_tolerance; the
    Gauss–Newton check must see that the minimum is still far and carry on."""
    toy = ToyRig(seed=9)
    x0 = toy.initial_state(seed=10)
    records = []
    result = solve(toy, x0, SolverOptions(initial_lambda=1e14), progress=records.append)
    ref, res = toy.scipy_solve(x0)
    assert result.summary.converged
    assert any(r.note.startswith("Gauss-Newton") and r.accepted for r in records)
    assert result.summary.final_cost == pytest.approx(res.cost, rel=1e-9)


def test_failure_when_no_step_decreases_the_cost():
    class Broken(ToyRig):
        def residuals(self, x):
            r, q = super().residuals(x)
            return (r if np.array_equal(x, self.start) else r + np.nan), q

    toy = Broken(seed=11)
    toy.start = toy.initial_state(seed=12)
    result = solve(toy, toy.start, SolverOptions(max_lambda=1e6))
    assert result.summary.status is Status.FAILURE and not result.summary.converged
    assert result.summary.num_rejected_steps == result.summary.iterations > 0
    np.testing.assert_array_equal(result.state, toy.start)


def test_cheirality_rejects_steps_behind_the_camera():
    """Point 2's observations count as behind the camera when its depth drops 0.02 below the start;
    the optimum lies 0.1 below, so steps must be rejected and the final depth stays in front."""
    class Plane(ToyRig):
        def cheirality(self, x):
            front = super().cheirality(x)
            return front & ~((self.obs_point == 2) & (self._split(x)[2][2, 2] < self.limit))

    toy = Plane(seed=13)
    x0 = toy.initial_state(seed=14, scale=0.0)
    x0[6 * (toy.F + toy.S) + 3 * 2 + 2] += 0.1            # point 2 pushed back along z
    toy.limit = x0[6 * (toy.F + toy.S) + 3 * 2 + 2] - 0.02
    result = solve(toy, x0, SolverOptions(max_iterations=40))
    s = result.summary
    assert s.num_cheirality_rejections >= 1 and s.num_rejected_steps >= s.num_cheirality_rejections
    assert np.all(toy.cheirality(result.state))
    assert s.final_cost < s.initial_cost
    free = solve(ToyRig(seed=13), x0, SolverOptions(max_iterations=40))
    assert free.summary.num_cheirality_rejections == 0
    assert free.state[6 * (toy.F + toy.S) + 3 * 2 + 2] < toy.limit   # unconstrained, it would cross


def test_rank_deficiency_of_free_network():
    """Nothing held and no priors: translation (3) and scale (1) are exact symmetries of the toy."""
    toy = ToyRig(seed=15, num_sensors=2, hold_frame0=False, num_held_points=0, priors=False)
    result = solve(toy, toy.initial_state(seed=16), SolverOptions())
    assert result.summary.converged
    assert result.summary.rank_deficiency == 4
    assert result.factorization is None or result.summary.smallest_eigenvalues[3] < 1e-10
    held = solve(ToyRig(seed=15), ToyRig(seed=15).initial_state(seed=16), SolverOptions())
    assert held.summary.rank_deficiency == 0


def test_undamped_steps_first_at_small_lambda(monkeypatch):
    """From λ ≤ 1e-6 on the step at λ = 0 is tried first: on a held block the solution's system is the last
    step's (one reduction per linearisation); on a free network (not positive definite at λ = 0) it is tried
    once, not at every iteration."""
    import colmap_rig.solve.lm as lm

    lams = []
    original = lm._step
    monkeypatch.setattr(lm, "_step", lambda system, lam, *args: lams.append(lam) or original(system, lam, *args))
    held = ToyRig(seed=15)
    result = solve(held, held.initial_state(seed=16), SolverOptions())
    assert result.summary.converged and 0.0 in lams
    assert len(lams) == len(result.summary.cost_history)       # a step per linearisation, the last one undamped
    assert lams[-1] == 0.0 and result.reduced.lam == 0.0 and result.factorization is not None
    lams.clear()
    free = ToyRig(seed=15, num_sensors=2, hold_frame0=False, num_held_points=0, priors=False)
    result = solve(free, free.initial_state(seed=16), SolverOptions())
    assert result.summary.converged
    first_direct = next(i for i, lam in enumerate(lams) if lam == 0.0)
    assert 0.0 not in lams[first_direct + 1:-3]      # the end's Gauss–Newton check tries 0, 1e-9, 1e-7 itself


def test_points_only_when_every_camera_dof_is_held():
    toy = ToyRig(seed=17, priors=False)
    toy.frame_columns[:] = -1
    toy.sensor_columns[:] = -1
    toy.column_theta = toy.column_theta[:0]
    toy.num_columns = 0
    toy.prior_jacobian = np.zeros((0, 0))
    x0 = toy.initial_state(seed=18)
    result = solve(toy, x0, TIGHT)
    assert result.summary.converged and result.summary.num_columns == 0
    ref, res = toy.scipy_solve(x0)    # (MINPACK stops a little earlier on the worst-conditioned points here)
    assert result.summary.final_cost <= res.cost * (1 + 1e-14)
    np.testing.assert_allclose(result.state, ref, rtol=0, atol=1e-6)

