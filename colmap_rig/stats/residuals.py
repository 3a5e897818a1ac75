"""Image-space figures (DESIGN.md "Counting"): RMSRE, σ0, per-group residual RMS, raw and robust.

v = measured − projected, in pixels, (M, 2). Whitened residuals r = −v / σ.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from colmap_rig.indexsets import stable_order

_MAD_TO_SIGMA = 1.482602218505602  # 1 / Φ⁻¹(3/4)
_BATCH_VALUES = 1 << 19            # ordered coordinates of the groupings whose medians are taken at once (4 MiB)


def rmsre(v_px: np.ndarray) -> float:
    """Paper 000 eq. 19, per scalar coordinate: sqrt(vᵀv / ℓ_image) for v (M, 2)."""
    v_px = np.asarray(v_px, dtype=np.float64)
    if v_px.ndim != 2 or v_px.shape[1] != 2:
        raise ValueError(f"{v_px.shape=} but expected (M,2)")
    return float(np.sqrt(np.mean(v_px * v_px))) if v_px.size else float("nan")


def sigma0(weighted_square_sum: float, redundancy: int) -> float:
    """Unit-weight σ0 = sqrt(vᵀPv / r); NaN when r ≤ 0."""
    return float(np.sqrt(weighted_square_sum / redundancy)) if redundancy > 0 else float("nan")


def grouped_rms(v_px: np.ndarray, groupings: Sequence[tuple[np.ndarray, int]]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per grouping (group (M,), number of groups G) of the observations of v (M, 2): the observation
    counts (G,) and the residual RMS per coordinate (G,); NaN where empty."""
    squares = _squared_norm(np.asarray(v_px, dtype=np.float64))
    out = []
    for group, num_groups in groupings:
        group = np.asarray(group, dtype=np.int64)
        counts = np.bincount(group, minlength=num_groups)
        with np.errstate(invalid="ignore", divide="ignore"):
            rms = np.sqrt(np.bincount(group, weights=squares, minlength=num_groups) / (2.0 * counts))
        out.append((counts, np.where(counts > 0, rms, np.nan)))
    return out


def grouped_robust(v_px: np.ndarray, groupings: Sequence[tuple[np.ndarray, int]]
                   ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per grouping (group (M,), number of groups G) of the observations of v (M, 2): the median of the
    2-D residual norm (G,) and the MAD-based σ per coordinate (G,); NaN where a group is empty or holds a NaN.

    The MAD scale is taken over both coordinates pooled: 1.4826 · median(|v − median(v)|), the values of
    ``np.median`` per group. The norms and the coordinates are sorted once; each grouping takes them in
    (group, value) order by a stable (radix) sort of its labels (one sort of all groupings' labels
    together would be slower: the radix sort's arrays would leave the cache), and the medians of the
    groups of several groupings, one after another, are taken at once (as many as ``_BATCH_VALUES``
    ordered values hold).
    """
    v_px = np.asarray(v_px, dtype=np.float64)
    norm, coords = np.sqrt(_squared_norm(v_px)), v_px.ravel()
    by_norm, by_coord = np.argsort(norm), np.argsort(coords)              # NaN last
    norm_sorted, coords_sorted, coord_obs = norm[by_norm], coords[by_coord], by_coord // 2
    batch = max(_BATCH_VALUES // max(coords.size, 1), 1)
    out = []
    for first in range(0, len(groupings), batch):
        some = groupings[first:first + batch]
        counts = np.concatenate([np.bincount(np.asarray(group, dtype=np.int64), minlength=num_groups)
                                 for group, num_groups in some])
        norms, x = np.empty((len(some), norm.size)), np.empty((len(some), coords.size))   # (group, value) order
        for (group, num_groups), norms_g, x_g in zip(some, norms, x):
            if num_groups == 1:                                           # one group: the values' order
                norms_g[:], x_g[:] = norm_sorted, coords_sorted
                continue
            group = np.asarray(group)
            np.take(norm_sorted, stable_order(group[by_norm], num_groups), out=norms_g)
            np.take(coords_sorted, stable_order(group[coord_obs], num_groups), out=x_g)
        norms, x = norms.ravel(), x.ravel()
        with np.errstate(invalid="ignore"):                               # ∞ − ∞: that group's figures are NaN
            centre = _median(x, 2 * counts)
            mad = np.where(np.isfinite(centre), _MAD_TO_SIGMA * _median_deviation(x, centre, 2 * counts), np.nan)
        median_norm = _median(norms, counts)
        offset = np.cumsum([0] + [int(num_groups) for _, num_groups in some])
        out += [(median_norm[lo:hi], mad[lo:hi]) for lo, hi in zip(offset[:-1], offset[1:])]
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


def _median_deviation(x: np.ndarray, centre: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """``np.median(np.abs(x − c))`` per group (G,) of values x (N,) ascending within each group, c its
    ``centre`` (G,); groups of ``counts`` (G,) values, one after another (NaN where empty).

    The k smallest deviations are those of k consecutive values, and the largest deviation of k
    consecutive values x[i] … x[i+k−1] is the larger of a(i) = c − x[i] (falling with i) and
    b(i) = x[i+k−1] − c (rising): the k-th smallest deviation is min(a(p), b(p + 1)) at the last p with
    b(p) < a(p), found by bisection in all groups at once (log₂ N steps over groups, no sort)."""
    out = np.full(counts.size, np.nan)
    full = counts > 0
    n, c, start = (np.tile(per_group[full], 2) for per_group in (counts, centre, np.cumsum(counts) - counts))
    k = np.concatenate([(counts[full] - 1) // 2 + 1, counts[full] // 2 + 1])     # the two middle ranks (1-based)
    last_run, reach = start + n - k, k - 1                # runs start at start … last_run and end reach later
    p = start - 1                                          # b(p) < a(p) (start − 1: none yet)
    for step in 1 << np.arange(int(np.max(n - k + 1, initial=0)).bit_length())[::-1]:
        q = p + step
        at = np.minimum(q, last_run)                       # q itself when it is a run
        p = np.where((x[at + reach] - c < c - x[at]) & (q <= last_run), q, p)
    a = np.where(p >= start, c - x[np.maximum(p, 0)], np.inf)
    b = np.where(p < last_run, x[np.minimum(p + 1 + reach, x.size - 1)] - c, np.inf)
    kth = np.minimum(a, b).reshape(2, -1)
    out[full] = np.where(counts[full] % 2 == 1, kth[0], 0.5 * (kth[0] + kth[1]))
    return out
