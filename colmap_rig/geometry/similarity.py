"""7-parameter similarity (Helmert) alignment, for object-space errors against control or truth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Similarity:
    """dst ≈ scale · R · src + t: scale (), rotation (3, 3), translation (3,)."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) -> (N, 3)."""
        return self.scale * np.asarray(points) @ self.rotation.T + self.translation


def fit_similarity(src: np.ndarray, dst: np.ndarray) -> Similarity:
    """Least-squares similarity mapping src (N, 3) onto dst (N, 3), N ≥ 3 (Umeyama 1991)."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape or len(src) < 3:
        raise ValueError(f"{src.shape=} and {dst.shape=} but expected equal (N,3) with N >= 3")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_s, dst - mu_d
    U, D, Vt = np.linalg.svd(b.T @ a / len(src))
    E = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ E @ Vt
    var_s = np.mean(np.sum(a * a, axis=1))
    scale = float(np.trace(np.diag(D) @ E) / var_s)
    return Similarity(scale=scale, rotation=R, translation=mu_d - scale * R @ mu_s)


def helmert_rms(src: np.ndarray, dst: np.ndarray) -> tuple[float, Similarity]:
    """RMS of the 3-D residual distances after the best similarity src → dst, and that similarity."""
    sim = fit_similarity(src, dst)
    d = sim.apply(src) - dst
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1)))), sim
