"""Levenberg–Marquardt with the points eliminated by the Schur complement."""

from colmap_rig.solve.linear import Factorization, LinearSolver
from colmap_rig.solve.lm import Problem, SolveResult, solve
from colmap_rig.solve.summary import IterationRecord, SolveSummary, Status, Timings

__all__ = ["Factorization", "IterationRecord", "LinearSolver", "Problem", "SolveResult", "SolveSummary",
           "Status", "Timings", "solve"]
