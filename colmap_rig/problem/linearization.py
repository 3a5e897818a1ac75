"""What the problem hands the solver at one linearisation point (the solve ← problem contract).

Residuals are whitened (divided by their a-priori σ), ``r = (predicted − observed) / σ``, and every
Jacobian is ∂r/∂x of the *local increment* x of its block (see docs/conventions.md). The solver
minimises ½‖r‖² (with IRLS weights for a robust loss) and never sees the parametrisation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import scipy.sparse as sp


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

    M image observations of P points; Q prior rows on camera-side unknowns; K control-point rows
    on points (3 whitened components each, ∂r/∂X = diag(point_prior_inv_sigma)); point axes held at
    their control value (σ = 0) are not unknowns: their point-Jacobian columns are zero.
    ``num_columns`` unknowns in the reduced (camera-side) system.
    """

    residual: np.ndarray                  # (M, 2) whitened image residuals
    obs_point: np.ndarray                 # (M,) int64 point index
    point_jacobian: np.ndarray            # (M, 2, 3) whitened ∂r/∂(point increment)
    point_free: np.ndarray                # (P,) bool, False for points held constant
    camera_blocks: tuple[CameraBlock, ...]
    prior_residual: np.ndarray            # (Q,) whitened prior residuals
    prior_jacobian: sp.csr_matrix | None  # (Q, num_columns) sparse ∂r_prior/∂x; None when Q = 0
    num_columns: int
    point_prior_point: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))   # (K,)
    point_prior_residual: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))     # (K,3) whitened
    point_prior_inv_sigma: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))    # (K,3)
    point_axis_held: np.ndarray | None = None   # (P,3) bool, None: no held axis

    def __post_init__(self) -> None:
        M = self.residual.shape[0]
        if self.residual.shape != (M, 2):
            raise ValueError(f"{self.residual.shape=} but expected (M,2)")
        if self.point_jacobian.shape != (M, 2, 3):
            raise ValueError(f"{self.point_jacobian.shape=} but expected ({M},2,3)")
        for block in self.camera_blocks:
            if block.jacobian.shape[:2] != (M, 2) or block.obs_block.shape != (M,):
                raise ValueError(f"camera block {block.name}: {block.jacobian.shape=} but expected ({M},2,k)")
        Q = self.prior_residual.shape[0]
        if self.prior_jacobian is not None or Q:   # no prior rows need no scipy.sparse (its import: 20–30 MiB)
            if self.prior_jacobian is None or np.shape(self.prior_jacobian) != (Q, self.num_columns):
                raise ValueError(f"prior_jacobian of shape {np.shape(self.prior_jacobian)} but expected "
                                 f"({Q},{self.num_columns})")
            if Q == 0:
                object.__setattr__(self, "prior_jacobian", None)
            else:
                import scipy.sparse as sp
                if not sp.issparse(self.prior_jacobian):
                    object.__setattr__(self, "prior_jacobian",
                                       sp.csr_matrix(np.asarray(self.prior_jacobian, dtype=np.float64)))
        K = self.point_prior_point.shape[0]
        if self.point_prior_residual.shape != (K, 3) or self.point_prior_inv_sigma.shape != (K, 3):
            raise ValueError("point prior arrays must be (K,), (K,3), (K,3)")

    @property
    def all_prior_residual(self) -> np.ndarray:
        """Every whitened prior row: camera-side (Q,) then control-point (3K,)."""
        return np.concatenate([self.prior_residual, self.point_prior_residual.ravel()])
