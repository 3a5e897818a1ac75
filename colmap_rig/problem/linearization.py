"""What the problem hands the solver at one linearisation point (the solve ← problem contract).

Residuals are whitened (divided by their a-priori σ), ``r = (predicted − observed) / σ``, and every
Jacobian is ∂r/∂x of the *local increment* x of its block (see docs/conventions.md). The solver
minimises ½‖r‖² (with IRLS weights for a robust loss) and never sees the parametrisation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, kw_only=True)
class CameraBlock:
    """Jacobian of the image residuals with respect to one kind of camera-side block.

    B instances of a block of k degrees of freedom (e.g. B frames × 6 for ``rig_from_world``).
    """

    name: str                 # "rig_from_world", "sensor_from_rig", "intrinsics", ...
    obs_block: np.ndarray     # (M,) int64 block instance touched by each observation, -1 for none
    jacobian: np.ndarray      # (M, 2, k) whitened ∂r/∂(block increment); rows with obs_block -1 are ignored
    column: np.ndarray        # (B, k) int64 column of each dof in the reduced system, -1 where held


@dataclass(frozen=True, kw_only=True)
class Linearization:
    """All residuals and Jacobians at the current state.

    M image observations of P points; Q prior rows (priors touch camera-side unknowns only);
    ``num_columns`` unknowns in the reduced (camera-side) system.
    """

    residual: np.ndarray                  # (M, 2) whitened image residuals
    obs_point: np.ndarray                 # (M,) int64 point index
    point_jacobian: np.ndarray            # (M, 2, 3) whitened ∂r/∂(point increment)
    point_free: np.ndarray                # (P,) bool, False for points held constant
    camera_blocks: tuple[CameraBlock, ...]
    prior_residual: np.ndarray            # (Q,) whitened prior residuals
    prior_jacobian: np.ndarray            # (Q, num_columns) dense ∂r_prior/∂x
    num_columns: int

    def __post_init__(self) -> None:
        M = self.residual.shape[0]
        if self.residual.shape != (M, 2):
            raise ValueError(f"{self.residual.shape=} but expected (M,2)")
        if self.point_jacobian.shape != (M, 2, 3):
            raise ValueError(f"{self.point_jacobian.shape=} but expected ({M},2,3)")
        for block in self.camera_blocks:
            if block.jacobian.shape[:2] != (M, 2) or block.obs_block.shape != (M,):
                raise ValueError(f"camera block {block.name}: {block.jacobian.shape=} but expected ({M},2,k)")
        if self.prior_jacobian.shape != (self.prior_residual.shape[0], self.num_columns):
            raise ValueError(f"{self.prior_jacobian.shape=} but expected (Q,{self.num_columns})")
