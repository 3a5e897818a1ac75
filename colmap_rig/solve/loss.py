"""Robust losses on the 2-D whitened residual of each observation, applied by IRLS weights.

With s = ‖r_m‖² (whitened) and a the loss scale in whitened units (``loss_scale_px / σ_m``),
the robust cost of an observation is ½ρ(s), with ρ(s) = s for the trivial loss and, like Ceres:

- Huber:   ρ = s                  (s ≤ a²),   2a√s − a²  (s > a²)
- Cauchy:  ρ = a² log(1 + s/a²)
- soft-L1: ρ = 2a² (√(1 + s/a²) − 1)

Each ρ is concave in s with ρ'(0) = 1, so the IRLS quadratic ½Σ ρ'(s₀)‖r‖² majorises the
robust cost about s₀ and LM's gain ratio stays meaningful.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from colmap_rig.config import Loss

# the largest fraction of the IRLS curvature along r̂ that the second-order model removes (< 1: positive
# definite; the transformed residual grows as 1/√(1 − β), 10× at 0.99)
MAX_RADIAL_CORRECTION = 0.99


@dataclass(frozen=True)
class RobustLoss:
    """A loss kind with its per-observation scale ``scale (M,)`` in whitened units."""

    kind: Loss
    scale: np.ndarray

    def __post_init__(self) -> None:
        scale = np.asarray(self.scale, dtype=np.float64)
        if scale.ndim != 1:
            raise ValueError(f"{scale.shape=} but expected (M,)")
        if not np.all(scale > 0):
            raise ValueError("loss scale must be positive")
        object.__setattr__(self, "scale", scale)

    @staticmethod
    def from_pixels(kind: Loss, scale_px: float, sigma_px: np.ndarray) -> "RobustLoss":
        """Scale given in pixels, whitened by each observation's σ ``sigma_px (M,)``."""
        sigma_px = np.asarray(sigma_px, dtype=np.float64)
        return RobustLoss(Loss(kind), scale_px / sigma_px)

    def rho(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """ρ(s) and ρ'(s) for squared norms ``s (M,)``."""
        s = np.asarray(s, dtype=np.float64)
        if s.shape != self.scale.shape:
            raise ValueError(f"{s.shape=} but expected {self.scale.shape}")
        a2 = self.scale * self.scale
        if self.kind is Loss.TRIVIAL:
            return s.copy(), np.ones_like(s)
        if self.kind is Loss.HUBER:
            outer = s > a2
            root = np.sqrt(np.where(outer, s, 1.0))
            value = np.where(outer, 2.0 * self.scale * root - a2, s)
            return value, np.where(outer, self.scale / root, 1.0)
        if self.kind is Loss.CAUCHY:
            return a2 * np.log1p(s / a2), 1.0 / (1.0 + s / a2)
        if self.kind is Loss.SOFT_L1:
            root = np.sqrt(1.0 + s / a2)
            return 2.0 * s / (root + 1.0), 1.0 / root         # 2a²(root − 1) without cancellation
        raise ValueError(f"unknown loss {self.kind!r}")

    def radial_curvature(self, residual: np.ndarray) -> np.ndarray:
        """(M,) β = clip(−2sρ''(s)/ρ'(s), 0, ``MAX_RADIAL_CORRECTION``) of whitened residuals (M, 2): the
        fraction of the IRLS curvature ρ'·JᵀJ that the loss does not have along the residual's direction
        (the Gauss–Newton Hessian of ½ρ(‖r‖²) is Jᵀρ'(I − β r̂r̂ᵀ)J, Triggs et al. 2000 §4.3; Huber
        beyond its scale: β = 1, linear in ‖r‖), clipped below 1 to keep the model positive definite."""
        residual = np.asarray(residual, dtype=np.float64)
        u = np.einsum("mi,mi->m", residual, residual) / (self.scale * self.scale)
        if self.kind is Loss.HUBER:
            beta = np.where(u > 1.0, 1.0, 0.0)
        elif self.kind is Loss.CAUCHY:
            beta = 2.0 * u / (1.0 + u)
        elif self.kind is Loss.SOFT_L1:
            beta = u / (1.0 + u)
        else:
            beta = np.zeros_like(u)
        return np.minimum(beta, MAX_RADIAL_CORRECTION)

    def cost_and_weights(self, residual: np.ndarray) -> tuple[float, np.ndarray]:
        """½Σρ(‖r_m‖²) and the IRLS weights ρ'(‖r_m‖²) ``(M,)`` of whitened residuals ``(M, 2)``."""
        residual = np.asarray(residual, dtype=np.float64)
        if residual.ndim != 2 or residual.shape[1] != 2:
            raise ValueError(f"{residual.shape=} but expected (M,2)")
        value, weight = self.rho(np.einsum("mi,mi->m", residual, residual))
        return 0.5 * float(np.sum(value)), weight

    def inliers(self, residual: np.ndarray) -> np.ndarray:
        """(M,) bool: ‖r_m‖ ≤ scale (whitened residuals ``(M, 2)``)."""
        return np.einsum("mi,mi->m", residual, residual) <= self.scale * self.scale
