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
    ``np.median`` per group. The norms and the coordinates are sorted once; each grouping takes them in
    (group, value) order by a stable (radix) sort of its labels, and the medians of the groups of all
    groupings, one after another, are taken at once. (One sort of all groupings' labels together would
    be slower: the radix sort's arrays would leave the cache.)
    """
    v_px = np.asarray(v_px, dtype=np.float64)
    norm, coords = np.sqrt(_squared_norm(v_px)), v_px.ravel()
    by_norm, by_coord = np.argsort(norm), np.argsort(coords)              # NaN last
    coord_obs = by_coord // 2
    counts, norms, x = [], [], []
    for group, num_groups in groupings:
        label = np.asarray(group).astype(np.uint16 if num_groups <= 1 << 16 else np.int64)   # 16 bits: radix
        counts.append(np.bincount(label, minlength=num_groups))
        norms.append(norm[by_norm[np.argsort(label[by_norm], kind="stable")]])             # (group, value) order
        x.append(coords[by_coord[np.argsort(label[coord_obs], kind="stable")]])
    counts, norms, x = np.concatenate(counts), np.concatenate(norms), np.concatenate(x)
    with np.errstate(invalid="ignore"):                                   # ∞ − ∞: that group's figures are NaN
        centre = _median(x, 2 * counts)
        mad = np.where(np.isfinite(centre), _MAD_TO_SIGMA * _median_deviation(x, centre, 2 * counts), np.nan)
    median_norm = _median(norms, counts)
    offset = np.cumsum([0] + [int(num_groups) for _, num_groups in groupings])
    return [(median_norm[lo:hi], mad[lo:hi]) for lo, hi in zip(offset[:-1], offset[1:])]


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


def _median_deviation(x: np.ndarray, centre: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """``np.median(np.abs(x − c))`` per group (G,) of values x (N,) ascending within each group, c its
    ``centre`` (G,); groups of ``counts`` (G,) values, one after another (NaN where empty).

    The k smallest deviations are those of k consecutive values, and the largest deviation of k
    consecutive values x[i] … x[i+k−1] is the larger of a(i) = c − x[i] (falling with i) and
    b(i) = x[i+k−1] − c (rising): the k-th smallest deviation is min(a(i* − 1), b(i*)) at the first i*
    with b(i*) ≥ a(i*), found by bisection in all groups at once (log₂ N steps over groups, no sort)."""
    out = np.full(counts.size, np.nan)
    full = counts > 0
    n, c, start = (np.tile(a[full], 2) for a in (counts, centre, np.cumsum(counts) - counts))
    k = np.concatenate([(counts[full] - 1) // 2 + 1, counts[full] // 2 + 1])     # the two middle ranks (1-based)
    last = x.size - 1
    low, high = start, start + n - k + 1              # i* in [low, high]; high: no run has b ≥ a
    for _ in range(int(np.max(high - low, initial=0)).bit_length()):
        mid = (low + high) // 2
        rising = x[np.minimum(mid + k - 1, last)] - c >= c - x[np.minimum(mid, last)]
        searching = low < high
        high = np.where(searching & rising, mid, high)
        low = np.where(searching & ~rising, mid + 1, low)
    b = np.where(low <= start + n - k, x[np.minimum(low + k - 1, last)] - c, np.inf)
    a = np.where(low > start, c - x[np.maximum(low - 1, 0)], np.inf)
    kth = np.minimum(a, b).reshape(2, -1)
    out[full] = np.where(counts[full] % 2 == 1, kth[0], 0.5 * (kth[0] + kth[1]))
    return out
