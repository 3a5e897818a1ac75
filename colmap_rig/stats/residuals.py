"""Image-space figures (DESIGN.md "Counting"): RMSRE, σ0, per-group residual RMS, raw and robust.

v = measured − projected, in pixels, (M, 2). Whitened residuals r = −v / σ.
"""

from __future__ import annotations

from collections.abc import Sequence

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
    sq = np.bincount(group, weights=_squared_norm(v_px), minlength=num_groups)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(sq / (2.0 * counts))
    return counts, np.where(counts > 0, rms, np.nan)


def grouped_robust(v_px: np.ndarray, groupings: Sequence[tuple[np.ndarray, int]]
                   ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per grouping (group (M,), number of groups G) of the observations of v (M, 2): the median of the
    2-D residual norm (G,) and the MAD-based σ per coordinate (G,); NaN where a group is empty or holds a NaN.

    The MAD scale is taken over both coordinates pooled: 1.4826 · median(|v − median(v)|), the values of
    ``np.median`` per group. The norms and the coordinates are sorted once for all groupings; a grouping
    then takes them in (group, value) order by a stable radix sort of its group labels (no sort per group).
    """
    v_px = np.asarray(v_px, dtype=np.float64)
    norm, coords = np.sqrt(_squared_norm(v_px)), v_px.ravel()
    by_norm, by_coord = np.argsort(norm), np.argsort(coords)          # NaN last
    coord_obs = by_coord // 2
    out = []
    for group, num_groups in groupings:
        label = np.asarray(group).astype(np.uint16 if num_groups <= 1 << 16 else np.int64)
        counts = np.bincount(label, minlength=num_groups)
        norm_order = by_norm[np.argsort(label[by_norm], kind="stable")]
        coord_label = label[coord_obs]
        coord_order = np.argsort(coord_label, kind="stable")
        x = coords[by_coord[coord_order]]                              # (group, value) order
        with np.errstate(invalid="ignore"):                           # ∞ − ∞: that group's figures are NaN
            centre = _median(x, 2 * counts)
            mad = _median_deviation(np.abs(x - centre[coord_label[coord_order]]), 2 * counts)
            out.append((_median(norm[norm_order], counts), np.where(np.isfinite(centre), _MAD_TO_SIGMA * mad, np.nan)))
    return out


def _squared_norm(v_px: np.ndarray) -> np.ndarray:
    """(M,) vᵀv per row of v (M, 2), the values of ``np.sum(v * v, axis=1)`` (a tenth of its time)."""
    return v_px[:, 0] * v_px[:, 0] + v_px[:, 1] * v_px[:, 1]


def _median(ordered: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """``np.median`` per group (G,) of values (N,) in (group, value) order, NaN last in a group: NaN where
    empty or where the group holds a NaN; groups of ``counts`` (G,) values, one after another."""
    out = np.full(counts.size, np.nan)
    full = counts > 0
    start, n = (np.cumsum(counts) - counts)[full], counts[full]
    low, high = ordered[start + (n - 1) // 2], ordered[start + n // 2]
    middle = np.where(n % 2 == 1, low, 0.5 * (low + high))
    out[full] = np.where(np.isnan(ordered[start + n - 1]), np.nan, middle)
    return out


def _median_deviation(deviation: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """``np.median`` per group (G,) of the deviations |x − c| (N,) of values x ascending within each
    group from a value c; groups of ``counts`` (G,), one after another (NaN where empty).

    Within a group the deviations fall, then rise: the k smallest are k consecutive ones, and the
    largest deviation of k consecutive values is at one of their ends, so the k-th smallest deviation
    is the least, over the runs of k consecutive values, of the larger of its two ends. No sort."""
    out = np.full(counts.size, np.nan)
    full = counts > 0
    start, n = (np.cumsum(counts) - counts)[full], counts[full]
    position = np.arange(deviation.size)
    room = np.repeat(n, n) - (position - np.repeat(start, n))         # values from here to the group's end
    kth = []
    for rank in ((n - 1) // 2 + 1, n // 2 + 1):                        # the two middle ranks (1-based)
        k = np.repeat(rank, n)
        ends = np.maximum(deviation, deviation[np.minimum(position + k - 1, deviation.size - 1)])
        kth.append(np.minimum.reduceat(np.where(room >= k, ends, np.inf), start))
    out[full] = np.where(n % 2 == 1, kth[0], 0.5 * (kth[0] + kth[1]))
    return out
