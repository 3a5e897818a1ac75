"""What a solve reports: status, costs, iterations, timings, rejections, inliers, rank."""

from __future__ import annotations

import enum
from dataclasses import dataclass

from colmap_rig.config import Loss
from colmap_rig.solve.linear import LinearSolver


class Status(enum.StrEnum):
    CONVERGENCE_FUNCTION = "convergence_function"    # Gauss–Newton predicted relative decrease ≤ function_tolerance
    CONVERGENCE_GRADIENT = "convergence_gradient"    # scaled gradient (max cosine) ≤ gradient_tolerance
    CONVERGENCE_PARAMETER = "convergence_parameter"  # scaled step ≤ parameter_tolerance · ‖r‖
    MAX_ITERATIONS = "max_iterations"
    FAILURE = "failure"                              # no decrease found (λ beyond max_lambda) or non-finite cost

    @property
    def converged(self) -> bool:
        return self in (Status.CONVERGENCE_FUNCTION, Status.CONVERGENCE_GRADIENT, Status.CONVERGENCE_PARAMETER)


@dataclass(frozen=True, kw_only=True)
class Timings:
    """Wall-clock seconds per stage: problem.linearize; Schur (normal blocks, reduction, back-substitution);
    factorisation; evaluation of trial steps (retract, cheirality, residuals); and the whole solve."""

    linearize: float
    schur: float
    factorize: float
    evaluate: float
    total: float


@dataclass(frozen=True, kw_only=True)
class IterationRecord:
    """One LM iteration (one trial step), as logged and passed to the progress callback.

    ``cost`` is the cost after the iteration (unchanged when rejected); ``cost_change`` the actual
    decrease of the trial (NaN when it was not evaluated); ``step_norm`` ‖δ‖ of all increments.
    """

    iteration: int
    cost: float
    cost_change: float
    step_norm: float
    lam: float
    accepted: bool
    note: str


@dataclass(frozen=True, kw_only=True)
class SolveSummary:
    """Outcome of :func:`colmap_rig.solve.lm.solve`. Costs are ½Σρ(‖r‖²) + ½‖r_prior‖² of whitened residuals."""

    status: Status
    message: str
    iterations: int
    initial_cost: float
    final_cost: float
    cost_history: tuple[float, ...]          # initial cost, then after every accepted step
    timings: Timings
    num_rejected_steps: int                  # all rejected trials (cost increase, not PD, cheirality, non-finite)
    num_cheirality_rejections: int           # trials rejected for carrying points behind a camera
    num_observations: int
    num_inliers_initial: int                 # observations with ‖r‖ ≤ loss scale
    num_inliers_final: int
    loss: Loss
    loss_scale_px: float
    linear_solver: LinearSolver
    num_columns: int                         # unknowns of the reduced (camera-side) system
    num_eliminated_points: int
    num_degenerate_points: int               # point blocks not invertible at the solution (not eliminated)
    final_lambda: float
    final_gradient_cosine: float
    rank_deficiency: int | None              # of the undamped reduced system at the solution (small systems only)
    smallest_eigenvalues: tuple[float, ...]  # of the Jacobi-scaled reduced system, when rank_deficiency is known

    @property
    def converged(self) -> bool:
        return self.status.converged

    def report(self) -> str:
        """A few human-readable lines."""
        rank = "not checked" if self.rank_deficiency is None else str(self.rank_deficiency)
        return (f"{self.status.value}: {self.message}\n"
                f"iterations {self.iterations}, cost {self.initial_cost:.6e} -> {self.final_cost:.6e}, "
                f"rejected steps {self.num_rejected_steps} (cheirality {self.num_cheirality_rejections})\n"
                f"{self.linear_solver.value} reduced system of {self.num_columns} unknowns, "
                f"{self.num_eliminated_points} points eliminated, rank deficiency {rank}\n"
                f"loss {self.loss.value} ({self.loss_scale_px:g} px): inliers {self.num_inliers_initial} -> "
                f"{self.num_inliers_final} of {self.num_observations}\n"
                f"time {self.timings.total:.2f} s (linearize {self.timings.linearize:.2f}, schur "
                f"{self.timings.schur:.2f}, factorize {self.timings.factorize:.2f}, evaluate {self.timings.evaluate:.2f})")
