"""Image-space figures (DESIGN.md "Counting"): RMSRE, σ0, per-group residual RMS, raw and robust.

v = measured − projected, in pixels, (M, 2). Whitened residuals r = −v / σ.
"""

from __future__ import annotations

import numpy as np

_MAD_TO_SIGMA = 1.482602218505602  # 1 / Φ⁻¹(3/4)


def rmsre(v_px: np.ndarray) -> float:
    """Paper 000 eq. 19, per scalar coordinate: sqrt(vᵀv / ℓ_image) for v (M, 2)."""
    v_px = np.asarray(v_px, dtype=np.float64)
    if v_px.ndim != 2 or v_px.shape[1] != 2:
        raise ValueError(f"{v_px.shape=} but expected (M,2)")
    return float(np.sqrt(np.mean(v_px * v_px))) if v_px.size else float("nan")


def sigma0(weighted_square_sum: float, redundancy: int) -> float:
    """Unit-weight σ0 = sqrt(vᵀPv / r); NaN when r ≤ 0."""
    return float(np.sqrt(weighted_square_sum / redundancy)) if redundancy > 0 else float("nan")


def grouped_rms(v_px: np.ndarray, group: np.ndarray, num_groups: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-group observation counts (G,) and residual RMS per coordinate (G,) of v (M, 2); NaN where empty."""
    group = np.asarray(group, dtype=np.int64)
    counts = np.bincount(group, minlength=num_groups)
    sq = np.bincount(group, weights=np.sum(v_px * v_px, axis=1), minlength=num_groups)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(sq / (2.0 * counts))
    return counts, np.where(counts > 0, rms, np.nan)


def grouped_median(values: np.ndarray, group: np.ndarray, num_groups: int) -> np.ndarray:
    """Median of ``values (N,)`` per group (G,), NaN where empty: one sort by (group, value)."""
    order = np.lexsort((values, group))
    counts = np.bincount(group, minlength=num_groups)
    starts = np.cumsum(counts) - counts
    sorted_values = values[order]
    has = counts > 0
    lo = sorted_values[np.where(has, starts + (counts - 1) // 2, 0)] if values.size else np.zeros(num_groups)
    hi = sorted_values[np.where(has, starts + counts // 2, 0)] if values.size else np.zeros(num_groups)
    return np.where(has, 0.5 * (lo + hi), np.nan)


def grouped_robust(v_px: np.ndarray, group: np.ndarray, num_groups: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-group median of the 2-D residual norm (G,) and MAD-based σ per coordinate (G,).

    The MAD scale is taken over both coordinates pooled: 1.4826 · median(|v − median(v)|).
    """
    group = np.asarray(group, dtype=np.int64)
    v_px = np.asarray(v_px, dtype=np.float64)
    median_norm = grouped_median(np.linalg.norm(v_px, axis=1), group, num_groups)
    pooled_group = np.repeat(group, 2)
    coords = v_px.ravel()
    centre = grouped_median(coords, pooled_group, num_groups)
    mad = grouped_median(np.abs(coords - centre[pooled_group]), pooled_group, num_groups)
    return median_norm, _MAD_TO_SIGMA * mad
