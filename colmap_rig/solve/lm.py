"""Levenberg–Marquardt on the reduced camera system (points eliminated by the Schur complement).

Marquardt scaling λ·diag(JᵀJ) (floored), gain ratio ρ = actual / predicted decrease, Nielsen's
λ update (×max(1/10, 1 − (2ρ − 1)³) on success, ×ν with ν doubling on failure; Nielsen's floor is
1/3, but with ρ ≈ 1 from the first step on, as in bundle adjustment from SfM values, λ then shrinks
too slowly: the street and Maltese benchmarks took 8 iterations with 1/3, 5 with 1/10). Termination:

- gradient: max_j |J_jᵀ r| / (‖J_j‖ ‖r‖) ≤ gradient_tolerance (MINPACK's cosine, scale free);
- function: the *Gauss–Newton* predicted relative decrease ≤ function_tolerance. When the damped
  step predicts little, the step at λ ≈ 0 is computed: if it also predicts little the solve has
  converged, otherwise it is tried (a large λ on an ill-conditioned block — a forward-moving rig —
  makes damped steps, and actual decreases, small long before the minimum). From λ ≤ 1e-6 on, the
  step at λ = 0 is tried first, until one is rejected or does not factorise;
- parameter: scaled step ‖D^½ δ‖ ≤ parameter_tolerance · ‖r‖ (D = diag JᵀJ: the step in residual units);
- max_iterations (trial steps, accepted or not).

A trial that makes an observation newly fail the cheirality test (point behind its camera) is
rejected like a cost increase. Robust losses enter as IRLS weights recomputed at every
linearisation, with the loss' own curvature for points whose observations are mostly beyond the loss
scale once IRLS proves too cautious (``_robust_model``); the statistics at the solution use the
plain IRLS normal equations.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import time
from dataclasses import dataclass
from typing import Any, Callable, Protocol

import numpy as np

from colmap_rig.compiled import blas_threads
from colmap_rig.config import Loss, SolverOptions
from colmap_rig.problem.linearization import Linearization
from colmap_rig.solve.linear import (Factorization, LinearSolver, SparseAnalysis, choose_solver, factorize,
                                     rank_deficiency)
from colmap_rig.solve.loss import RobustLoss
from colmap_rig.solve.schur import Reduced, ReducedSystem, SchurStructure
from colmap_rig.solve.summary import IterationRecord, SolveSummary, Status, Timings

logger = logging.getLogger(__name__)

_GAUSS_NEWTON_LAMBDA = 1e-9   # damping at which a step counts as Gauss–Newton
# from this damping on the undamped step is tried first (λ·diag(JᵀJ) a millionth of the diagonal: the damped step
# would be Gauss–Newton's in all but round-off), so that at the solution the system the statistics need is the
# one the last step was computed from, not a second reduction (S: 5 reductions instead of 6)
_DIRECT_GAUSS_NEWTON_LAMBDA = 1e-6
_MIN_LAMBDA = 1e-12
_LAMBDA_DECREASE_FLOOR = 0.1   # λ shrinks at most 10× per accepted step
_OUTER_SHARE = 0.5             # points with this share of observations beyond the loss scale: second-order model
# ... once an accepted step's gain ratio exceeds this (the IRLS model too curved: ρ → 2 where Huber is linear);
# from the start, far from the optimum, the second-order model (not a majoriser) took 200 iterations where
# IRLS took a few (the parity block with Huber)
_SECOND_ORDER_RHO = 1.5


class Problem(Protocol):
    """What the solver needs from a problem (colmap_rig.problem.Problem, or a test problem)."""

    obs_sigma_px: np.ndarray   # (M,) a-priori σ of each image observation, px (robust loss scale)
    round_off_cost: float      # the cost at which residuals are at the floating-point resolution of the data

    def linearize(self, state: Any) -> Linearization: ...

    def residuals(self, state: Any) -> tuple[np.ndarray, np.ndarray]:
        """Whitened image residuals (M, 2) and prior residuals (Q,)."""

    def retract(self, state: Any, delta_columns: np.ndarray, delta_points: np.ndarray) -> Any:
        """The state moved by delta_columns (n,) and delta_points (P, 3)."""

    def cheirality(self, state: Any) -> np.ndarray:
        """(M,) bool: point in front of its camera."""

    def evaluate(self, state: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``residuals`` and ``cheirality`` of one state at once (a trial step)."""


@dataclass(frozen=True)
class SolveResult:
    """The solution, its summary, the Linearization and weighted normal blocks at it, and the
    undamped reduced system there (factorised when positive definite, else None: gauge freedom).

    ``linearization`` is computed at the solution when first used (``linearize(state)``: the same,
    bit for bit, as the solver's last one): the solver frees the Jacobians once the normal blocks are
    built, and only the statistics need them again (they were 37 MiB of the L benchmark's peak)."""

    state: Any
    summary: SolveSummary
    system: ReducedSystem
    reduced: Reduced
    factorization: Factorization | None
    linearize: Callable[[Any], Linearization] = dataclasses.field(repr=False, compare=False)

    @functools.cached_property
    def linearization(self) -> Linearization:
        return self.linearize(self.state)


@dataclass(frozen=True)
class _Step:
    delta_columns: np.ndarray
    delta_points: np.ndarray
    predicted: float
    lam: float
    reduced: Reduced | None = None            # kept for an undamped (λ = 0) step: reusable at the solution
    factorization: Factorization | None = None


class _Clock:
    def __init__(self) -> None:
        self.totals = dict(linearize=0.0, schur=0.0, factorize=0.0, evaluate=0.0)

    def __call__(self, stage: str, fn: Callable, *args, **kwargs):
        t = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            self.totals[stage] += time.perf_counter() - t


def _robust_model(lin: Linearization, weights: np.ndarray, loss: RobustLoss) -> Linearization:
    """``lin`` with the loss' own curvature for the observations of points whose observations are mostly
    beyond the loss scale: their residual and Jacobians transformed, J ← (I − γ r̂r̂ᵀ)J, r ← r / (1 − γ),
    (1 − γ)² = 1 − β (β = ``loss.radial_curvature``), so that JᵀwJ = Jᵀw(I − β r̂r̂ᵀ)J while the gradient
    Jᵀw r is unchanged. Such a point's IRLS model is far too curved along its residuals (Huber is linear
    in ‖r‖ there) and IRLS moves it by a fixed fraction per iteration (measured: gain ratio 2.000, the
    cost lowered by ~5e-7 relative per iteration, 100 iterations without converging); points with
    mostly inlying observations keep the IRLS model, which majorises the loss and steps safely."""
    beta = loss.radial_curvature(lin.residual)
    outer = beta > 0
    if not outer.any():
        return lin
    P = len(lin.point_free)
    share = np.bincount(lin.obs_point, weights=outer, minlength=P) / np.maximum(
        np.bincount(lin.obs_point, minlength=P), 1)
    beta = np.where(share[lin.obs_point] >= _OUTER_SHARE, beta, 0.0)
    if not np.any(beta > 0):
        return lin
    gamma = 1.0 - np.sqrt(1.0 - beta)
    norm = np.linalg.norm(lin.residual, axis=1)
    r_hat = lin.residual / np.where(norm > 0, norm, 1.0)[:, None]

    def project(J: np.ndarray) -> np.ndarray:
        return J - (gamma[:, None] * r_hat)[:, :, None] * np.einsum("mi,mik->mk", r_hat, J)[:, None, :]

    blocks = tuple(dataclasses.replace(b, jacobian=project(b.jacobian)) for b in lin.camera_blocks)
    return dataclasses.replace(lin, residual=lin.residual / (1.0 - gamma)[:, None],
                               point_jacobian=project(lin.point_jacobian), camera_blocks=blocks)


def _step(system: ReducedSystem, lam: float, analysis: SparseAnalysis | None, clock: _Clock) -> _Step | None:
    """The damped step at λ, or None when the reduced system is not positive definite.

    At λ = 0 the reduced system and its factorisation are kept (in one n × n array when dense:
    ``factorize(share=True)``): when the solver stops there they are the undamped system at the solution.
    """
    reduced = clock("schur", system.reduce, lam, analysis is not None)
    keep = lam == 0.0
    factor = clock("factorize", factorize, reduced.matrix, overwrite=not keep, share=keep, analysis=analysis)
    if factor is None:
        return None
    if factor.diagonal is not None:
        reduced = dataclasses.replace(reduced, stored=factor.matrix)
    dc = clock("factorize", factor.solve, reduced.rhs)
    dp = clock("schur", system.back_substitute, dc, reduced)
    if not (np.all(np.isfinite(dc)) and np.all(np.isfinite(dp))):
        return None
    return _Step(dc, dp, system.predicted_decrease(lam, dc, dp), lam,
                 reduced if keep else None, factor if keep else None)


def _gauss_newton_step(system: ReducedSystem, lam: float, analysis: SparseAnalysis | None,
                       clock: _Clock) -> _Step | None:
    """The step at λ ≈ 0: the smallest of 0, 1e-9, 1e-7, … below ``lam`` whose system factorises."""
    trial = 0.0
    while trial < lam:
        step = _step(system, trial, analysis, clock)
        if step is not None:
            return step
        trial = _GAUSS_NEWTON_LAMBDA if trial == 0.0 else trial * 100.0
    return None


def _scaled_step(system: ReducedSystem, step: _Step) -> float:
    dp = step.delta_points[system.structure.eliminated]
    return float(np.sqrt(system.D_columns @ step.delta_columns ** 2 + np.sum(system.D_points * dp * dp)))


def solve(problem: Problem, initial_state: Any, options: SolverOptions, *,
          progress: Callable[[IterationRecord], None] | None = None) -> SolveResult:
    """Minimise ½Σρ(‖r_m‖²) + ½‖r_prior‖² from ``initial_state``; see the module docstring.

    BLAS runs with ``options.blas_threads`` threads meanwhile (threadpoolctl).
    """
    with blas_threads(options.blas_threads):
        return _solve(problem, initial_state, options, progress)


def _solve(problem: Problem, initial_state: Any, options: SolverOptions,
           progress: Callable[[IterationRecord], None] | None) -> SolveResult:
    t_start = time.perf_counter()
    clock = _Clock()
    loss = RobustLoss.from_pixels(options.loss, options.loss_scale_px, problem.obs_sigma_px)

    def cost_of(image: np.ndarray, prior: np.ndarray) -> tuple[float, np.ndarray]:
        c, w = loss.cost_and_weights(image)
        return c + 0.5 * float(prior @ prior), w

    state = initial_state
    lin = clock("linearize", problem.linearize, state)
    if lin.residual.shape[0] != loss.scale.shape[0]:
        raise ValueError(f"{problem.obs_sigma_px.shape=} but the linearization has {lin.residual.shape[0]} observations")
    structure = clock("schur", SchurStructure, lin)
    cost, weights = cost_of(lin.residual, lin.all_prior_residual)
    system = clock("schur", ReducedSystem, structure, lin, weights, options.min_diagonal)
    residual, prior_residual, num_columns = lin.residual, lin.all_prior_residual, lin.num_columns
    lin = None                  # the Jacobians: in the normal blocks now (SolveResult.linearization)
    system_is_robust_model = False
    second_order = False      # once IRLS proves too cautious (gain ratio > _SECOND_ORDER_RHO): _robust_model
    front = clock("evaluate", problem.cheirality, state)
    kind = choose_solver(num_columns, options.dense_max_unknowns)
    sparse = kind is LinearSolver.SPARSE
    analysis = SparseAnalysis() if sparse else None    # the sparse pattern's ordering, found once
    inliers_initial = int(np.count_nonzero(loss.inliers(residual)))
    initial_cost = cost
    round_off_cost = problem.round_off_cost    # a sum over every observation: once, not per iteration
    history = [cost]
    lam, nu = float(options.initial_lambda), 2.0
    rejected = cheirality_rejected = iteration = 0
    gauss_newton_rejected = False   # at the current linearisation: then the damped prediction decides
    # undamped steps first at small λ until one fails to factorise (a gauge freedom) or is rejected (an
    # ill-conditioned block, where the damping keeps steps in weak directions short: tried at every
    # linearisation, the 250-exposure aerial scale block took 60 iterations, half of them rejected, against 23)
    undamped_first = True
    logger.info("LM: %d observations, %d points eliminated, %d reduced unknowns (%s), loss %s, cost %.6e",
                residual.shape[0], structure.num_eliminated, num_columns, kind.value,
                loss.kind.value, cost)

    def record(accepted: bool, cost_change: float, step_norm: float, note: str) -> None:
        logger.info("iter %4d  cost %.6e  dcost %+.3e  |step| %.3e  lambda %.2e  %s",
                    iteration, cost, cost_change, step_norm, lam, note)
        if progress is not None:
            progress(IterationRecord(iteration=iteration, cost=cost, cost_change=cost_change,
                                     step_norm=step_norm, lam=lam, accepted=accepted, note=note))

    status, message = None, ""
    final_step: _Step | None = None     # an undamped step at the final linearisation, if one was computed
    if not np.isfinite(cost):
        status, message = Status.FAILURE, "initial cost is not finite"
    while status is None:
        cosine = system.gradient_cosine()
        if cosine <= options.gradient_tolerance:
            status, message = Status.CONVERGENCE_GRADIENT, \
                f"scaled gradient {cosine:.3e} <= gradient_tolerance {options.gradient_tolerance:g}"
            break
        if cost <= round_off_cost:              # error-free data: nothing left that arithmetic can resolve
            status, message = Status.CONVERGENCE_FUNCTION, \
                f"cost {cost:.3e} at the floating-point resolution of the observations ({round_off_cost:.3e})"
            break
        if iteration >= options.max_iterations:
            status, message = Status.MAX_ITERATIONS, f"{options.max_iterations} iterations"
            break
        if lam > options.max_lambda:
            status, message = Status.FAILURE, f"no decrease found: lambda {lam:.1e} > max_lambda {options.max_lambda:g}"
            break
        step = None
        if undamped_first and lam <= _DIRECT_GAUSS_NEWTON_LAMBDA:
            step = _step(system, 0.0, analysis, clock)
            undamped_first = step is not None          # not positive definite at λ = 0: a gauge freedom
        direct = step is not None
        step = step or _step(system, lam, analysis, clock)
        if step is None:
            iteration += 1
            rejected += 1
            lam, nu = lam * nu, nu * 2.0
            record(False, float("nan"), float("nan"), "reduced system not positive definite")
            continue
        note = "Gauss-Newton step " if direct else ""
        if cost > 0 and step.predicted / cost <= options.function_tolerance:
            gn = step if step.lam <= _GAUSS_NEWTON_LAMBDA else \
                None if gauss_newton_rejected else _gauss_newton_step(system, lam, analysis, clock)
            if gn is None or gn.predicted / cost <= options.function_tolerance:
                final_step = gn
                kind_of = "damped (Gauss-Newton step rejected)" if gauss_newton_rejected else "Gauss-Newton"
                status, message = Status.CONVERGENCE_FUNCTION, \
                    f"{kind_of} predicted relative decrease {(gn or step).predicted / cost:.3e} <= " \
                    f"function_tolerance {options.function_tolerance:g}"
                break
            step, note = gn, "Gauss-Newton step "
        scaled = _scaled_step(system, step)
        if scaled <= options.parameter_tolerance * system.residual_norm:
            status, message = Status.CONVERGENCE_PARAMETER, \
                f"scaled step {scaled:.3e} <= parameter_tolerance {options.parameter_tolerance:g} x |r| " \
                f"{system.residual_norm:.3e}"
            break
        iteration += 1
        step_norm = float(np.sqrt(step.delta_columns @ step.delta_columns + np.sum(step.delta_points ** 2)))
        new_state = clock("evaluate", problem.retract, state, step.delta_columns, step.delta_points)
        image, prior, new_front = clock("evaluate", problem.evaluate, new_state)
        if np.any(front & ~new_front):
            rejected += 1
            cheirality_rejected += 1
            gauss_newton_rejected |= bool(note)
            undamped_first &= not direct
            lam, nu = lam * nu, nu * 2.0
            record(False, float("nan"), step_norm,
                   note + f"rejected: {int(np.count_nonzero(front & ~new_front))} observations behind the camera")
            continue
        new_cost = clock("evaluate", lambda: cost_of(image, prior)[0])
        change = cost - new_cost
        rho = change / step.predicted if (np.isfinite(new_cost) and step.predicted > 0) else -np.inf
        if rho > 0:
            state, front, cost = new_state, new_front, new_cost
            lam = max((lam if direct else step.lam) * max(_LAMBDA_DECREASE_FLOOR, 1.0 - (2.0 * rho - 1.0) ** 3),
                      _MIN_LAMBDA)
            nu = 2.0
            gauss_newton_rejected = False
            history.append(cost)
            # not needed any more: freed before their successors are built (the trial's residuals too:
            # the new linearisation has its own)
            lin = system = step = image = prior = weights = residual = prior_residual = None
            lin = clock("linearize", problem.linearize, state)
            _, weights = cost_of(lin.residual, lin.all_prior_residual)
            second_order |= rho > _SECOND_ORDER_RHO and loss.kind is not Loss.TRIVIAL
            model = _robust_model(lin, weights, loss) if second_order else lin
            system_is_robust_model = model is not lin
            system = clock("schur", ReducedSystem, structure, model, weights, options.min_diagonal)
            residual, prior_residual = lin.residual, lin.all_prior_residual
            model = lin = None
            record(True, change, step_norm, note + f"rho {rho:.3f}")
        else:
            rejected += 1
            gauss_newton_rejected |= bool(note)
            undamped_first &= not direct
            lam, nu = lam * nu, nu * 2.0
            record(False, change, step_norm, note + ("rejected: cost not finite" if not np.isfinite(new_cost)
                                                     else f"rejected: rho {rho:.3f}"))

    if system is not None and system_is_robust_model:     # statistics use the IRLS normal equations
        final_step = system = None
        lin = clock("linearize", problem.linearize, state)
        system = clock("schur", ReducedSystem, structure, lin, cost_of(residual, prior_residual)[1],
                       options.min_diagonal)
        lin = None
    if final_step is not None and final_step.reduced is not None:       # the undamped system is at hand
        reduced, factorization = final_step.reduced, final_step.factorization
    else:
        reduced, factorization = clock("schur", system.reduce, 0.0, sparse), None
    deficiency, smallest = None, ()
    finite = bool(np.isfinite(cost)) and bool(np.all(np.isfinite(reduced.rhs)))
    if finite and factorization is None:      # in S's own memory, as _step keeps it (no second n × n array)
        factorization = clock("factorize", factorize, reduced.matrix, share=True, analysis=analysis)
        if factorization is None and not sparse:      # not positive definite: potrf left S half-factorised
            reduced = clock("schur", system.reduce, 0.0, sparse)
        elif factorization is not None and factorization.diagonal is not None:
            reduced = dataclasses.replace(reduced, stored=factorization.matrix)
    if finite and num_columns <= options.rank_check_max_unknowns:      # by size, whichever the solver
        matrix = reduced.matrix.toarray() if sparse else reduced.stored      # (S rebuilt only if needed)
        deficiency, eig = clock("factorize", rank_deficiency, matrix, options.rank_tolerance,
                                None if sparse else factorization)
        smallest = tuple(float(e) for e in eig)
    summary = SolveSummary(
        status=status, message=message, iterations=iteration, initial_cost=initial_cost, final_cost=cost,
        cost_history=tuple(history),
        timings=Timings(total=time.perf_counter() - t_start, **clock.totals),
        num_rejected_steps=rejected, num_cheirality_rejections=cheirality_rejected,
        num_observations=int(residual.shape[0]), num_inliers_initial=inliers_initial,
        num_inliers_final=int(np.count_nonzero(loss.inliers(residual))),
        loss=loss.kind, loss_scale_px=float(options.loss_scale_px), linear_solver=kind,
        num_columns=int(num_columns), num_eliminated_points=int(structure.num_eliminated),
        num_degenerate_points=reduced.num_degenerate_points, final_lambda=lam,
        final_gradient_cosine=system.gradient_cosine(), rank_deficiency=deficiency, smallest_eigenvalues=smallest)
    logger.info("LM %s after %d iterations: %s; cost %.6e -> %.6e", status.value, iteration, message,
                initial_cost, cost)
    return SolveResult(state=state, summary=summary, system=system, reduced=reduced, factorization=factorization,
                       linearize=problem.linearize)
