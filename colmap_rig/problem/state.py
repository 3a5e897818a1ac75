"""The adjusted quantities, and the local increments (left perturbation) that move them.

Increment of a pose block ``b_from_a`` (6,) = [δθ (3), δt (3)]:
``R ← Exp(δθ)·R``, ``t ← t + δt`` (docs/conventions.md). Points: ``X ← X + δX``; intrinsics and
their deltas: additive, in the parameters' own units.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from colmap_rig.geometry import so3
from colmap_rig.geometry.se3 import Rigid


@dataclass(frozen=True)
class State:
    """sensor_from_rig (S,), rig_from_world (F,), points (P,3) in the problem's own indexing;
    intrinsics per calibration group (C_g, P_g) and their image-variant deltas (G_g, P_g)."""

    sensor_from_rig: Rigid
    rig_from_world: Rigid
    points: np.ndarray
    intrinsics: tuple[np.ndarray, ...] = field(default=())
    intrinsics_delta: tuple[np.ndarray, ...] = field(default=())

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"{pts.shape=} but expected (P,3)")
        object.__setattr__(self, "points", pts)


def perturb_rigid(pose: Rigid, delta: np.ndarray) -> Rigid:
    """Left perturbation: pose (N,), delta (N,6) = [δθ, δt] -> Rigid (N,) with Exp(δθ)·R, t + δt."""
    delta = np.asarray(delta, dtype=np.float64)
    if delta.shape != (len(pose), 6):
        raise ValueError(f"{delta.shape=} but expected ({len(pose)},6)")
    return Rigid(so3.exp(delta[:, :3]) @ pose.rotation, pose.translation + delta[:, 3:])


def gather_increments(columns: np.ndarray, delta_columns: np.ndarray) -> np.ndarray:
    """Per-dof increments (B,k) from the reduced-system step (n,); held dofs (column −1) get 0."""
    out = np.zeros(columns.shape)
    free = columns >= 0
    out[free] = delta_columns[columns[free]]
    return out
