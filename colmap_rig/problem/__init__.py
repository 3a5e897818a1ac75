"""Parameter blocks, residual blocks, losses, priors, gauge/datum."""

from colmap_rig.problem.dense import dense_system, points_step
from colmap_rig.problem.linearization import CameraBlock, Linearization
from colmap_rig.problem.problem import Problem, build_problem
from colmap_rig.problem.state import State

__all__ = ["CameraBlock", "Linearization", "Problem", "State", "build_problem", "dense_system", "points_step"]
