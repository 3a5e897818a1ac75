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


def grouped_robust(v_px: np.ndarray, group: np.ndarray, num_groups: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-group median of the 2-D residual norm (G,) and MAD-based σ per coordinate (G,).

    The MAD scale is taken over both coordinates pooled: 1.4826 · median(|v − median(v)|).
    """
    group = np.asarray(group, dtype=np.int64)
    order = np.argsort(group, kind="stable")
    g_sorted = group[order]
    starts = np.searchsorted(g_sorted, np.arange(num_groups), side="left")
    ends = np.searchsorted(g_sorted, np.arange(num_groups), side="right")
    norm = np.linalg.norm(v_px, axis=1)[order]
    coords = v_px[order]
    median_norm = np.full(num_groups, np.nan)
    mad_sigma = np.full(num_groups, np.nan)
    # segments are contiguous after sorting; a loop over groups (sensors, images), not observations
    for g in np.flatnonzero(ends > starts):
        seg = slice(starts[g], ends[g])
        median_norm[g] = np.median(norm[seg])
        c = coords[seg].ravel()
        mad_sigma[g] = _MAD_TO_SIGMA * np.median(np.abs(c - np.median(c)))
    return median_norm, mad_sigma
