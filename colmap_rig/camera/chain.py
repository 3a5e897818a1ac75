"""Composition of modules by the chain rule (DBAT's modular projection).

A :class:`Chain` is a sequence of :class:`Step`; each step is a module plus the indices of the
camera parameter vector it consumes (any order, so a model's COLMAP parameter order maps onto
the modules' own orders). Reordering modules is reordering the steps.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from colmap_rig.camera.modules import Module

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Step:
    """A module applied with ``params[..., indices]`` of the camera parameter vector."""

    module: Module
    indices: tuple[int, ...] = ()

    def __post_init__(self):
        if len(self.indices) != self.module.num_params:
            raise ValueError(f"{self.module!r} takes {self.module.num_params} parameters "
                             f"but the step gives indices {self.indices}")


class Chain:
    """x (N, a) -> y (N, b) through ``steps``; parameters (P,) or (N, P) with
    P = 1 + the largest index used (every index 0..P-1 must be used exactly once)."""

    def __init__(self, steps: list[Step] | tuple[Step, ...]):
        self.steps = tuple(steps)
        for prev, nxt in zip(self.steps, self.steps[1:]):
            if prev.module.out_dim != nxt.module.in_dim:
                raise ValueError(f"{prev.module!r} gives {prev.module.out_dim}-vectors but "
                                 f"{nxt.module!r} takes {nxt.module.in_dim}-vectors")
        used = sorted(i for s in self.steps for i in s.indices)
        if used != list(range(len(used))):
            raise ValueError(f"parameter indices {used} are not 0..P-1 each once")
        self.num_params = len(used)
        self.in_dim = self.steps[0].module.in_dim
        self.out_dim = self.steps[-1].module.out_dim
        self._index = [np.asarray(s.indices, dtype=np.intp) for s in self.steps]

    def __call__(self, x: np.ndarray, params: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x (N, a), params (P,) or (N, P) -> y (N, b), J_x (N, b, a), J_params (N, b, P)."""
        first, idx = self.steps[0], self._index[0]
        x, J_x, Jp_step = first.module(x, params[..., idx])
        J_params = np.zeros((len(x), first.module.out_dim, self.num_params))
        J_params[:, :, idx] = Jp_step
        for step, idx in zip(self.steps[1:], self._index[1:]):
            x, Jx_step, Jp_step = step.module(x, params[..., idx])
            J_x = Jx_step @ J_x
            J_params = Jx_step @ J_params
            J_params[:, :, idx] += Jp_step
        return x, J_x, J_params

    def inverse(self, y: np.ndarray, params: np.ndarray) -> np.ndarray:
        """The steps' inverses in reverse order: y (N, b) -> x (N, a)."""
        for step, idx in zip(reversed(self.steps), reversed(self._index)):
            y = step.module.inverse(y, params[..., idx])
        return y

    def __repr__(self) -> str:
        return "Chain(" + " -> ".join(f"{s.module!r}{list(s.indices)}" for s in self.steps) + ")"
