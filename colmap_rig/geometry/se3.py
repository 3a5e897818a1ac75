"""Rigid transforms as batches: ``b_from_a`` maps points in frame a to frame b, x_b = R x_a + t."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from colmap_rig.geometry import so3


@dataclass(frozen=True)
class Rigid:
    """A batch of N rigid transforms ``b_from_a``: rotation (N, 3, 3), translation (N, 3)."""

    rotation: np.ndarray
    translation: np.ndarray

    def __post_init__(self) -> None:
        R = np.asarray(self.rotation, dtype=np.float64)
        t = np.asarray(self.translation, dtype=np.float64)
        if R.ndim != 3 or R.shape[1:] != (3, 3):
            raise ValueError(f"rotation.shape={R.shape} but expected (N,3,3)")
        if t.shape != (R.shape[0], 3):
            raise ValueError(f"translation.shape={t.shape} but expected ({R.shape[0]},3)")
        object.__setattr__(self, "rotation", R)
        object.__setattr__(self, "translation", t)

    def __len__(self) -> int:
        return self.rotation.shape[0]

    @staticmethod
    def identity(n: int) -> "Rigid":
        return Rigid(np.broadcast_to(np.eye(3), (n, 3, 3)).copy(), np.zeros((n, 3)))

    @staticmethod
    def from_quat_wxyz(q: np.ndarray, t: np.ndarray) -> "Rigid":
        """From quaternions [w, x, y, z] (N, 4) and translations (N, 3)."""
        return Rigid(so3.matrix_from_quat(q), t)

    def quat_wxyz(self) -> np.ndarray:
        """Quaternions [w, x, y, z] (N, 4), w >= 0."""
        return so3.quat_from_matrix(self.rotation)

    def __getitem__(self, idx) -> "Rigid":
        idx = np.atleast_1d(np.arange(len(self))[idx])
        return Rigid(self.rotation[idx], self.translation[idx])

    def compose(self, other: "Rigid") -> "Rigid":
        """``c_from_a = self (c_from_b) ∘ other (b_from_a)``, elementwise (or broadcast from 1)."""
        R = self.rotation @ other.rotation
        t = np.einsum("nij,nj->ni", self.rotation, np.broadcast_to(other.translation, (R.shape[0], 3))) \
            + self.translation
        return Rigid(R, t)

    def inverse(self) -> "Rigid":
        """``a_from_b`` for each ``b_from_a``."""
        Rt = np.swapaxes(self.rotation, 1, 2)
        return Rigid(Rt, -np.einsum("nij,nj->ni", Rt, self.translation))

    def apply(self, points: np.ndarray) -> np.ndarray:
        """x_b = R x_a + t, one transform per point: points (N, 3) -> (N, 3)."""
        points = np.asarray(points, dtype=np.float64)
        if points.shape != (len(self), 3):
            raise ValueError(f"points.shape={points.shape} but expected ({len(self)},3)")
        return np.einsum("nij,nj->ni", self.rotation, points) + self.translation

    def target_origin_in_source(self) -> np.ndarray:
        """Origin of frame b expressed in frame a, −Rᵀt (N, 3): the projection centre for cam_from_world."""
        return -np.einsum("nji,nj->ni", self.rotation, self.translation)

    @staticmethod
    def concatenate(items: "list[Rigid]") -> "Rigid":
        return Rigid(np.concatenate([r.rotation for r in items]), np.concatenate([r.translation for r in items]))
