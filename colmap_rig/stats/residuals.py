"""Image-space figures (DESIGN.md "Counting"): RMSRE, σ0, per-group residual RMS, raw and robust.

v = measured − projected, in pixels, (M, 2). Whitened residuals r = −v / σ.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_MAD_TO_SIGMA = 1.482602218505602  # 1 / Φ⁻¹(3/4)
_FEW = 4                           # size classes of at most this many groups: np.median per group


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


@dataclass(frozen=True)
class _Groups:
    """Items (N,) in groups (G,), laid out for medians: groups of similar size (within a factor 2)
    share one (groups × width) index table, padded and sorted along its rows; a class of a few
    groups takes np.median per group (a selection, cheaper than sorting large groups). A loop over
    at most log₂N size classes and ``_FEW`` groups per class, not over groups.

    ``classes``: per size class (member groups (g,), item index table (g, width), valid (g, width))."""

    counts: np.ndarray
    classes: tuple

    @staticmethod
    def of(group: np.ndarray, num_groups: int) -> "_Groups":
        group = np.asarray(group, dtype=np.int64)
        counts = np.bincount(group, minlength=num_groups)
        narrow = np.int16 if num_groups <= np.iinfo(np.int16).max else np.int64     # int16: a radix sort
        order = np.argsort(group.astype(narrow), kind="stable")
        starts = np.cumsum(counts) - counts
        size_class = np.floor(np.log2(np.maximum(counts, 1))).astype(np.int64)
        classes = []
        for c in np.unique(size_class[counts > 0]):
            members = np.flatnonzero((size_class == c) & (counts > 0))
            slot = np.arange(int(counts[members].max()))
            valid = slot[None, :] < counts[members, None]
            index = order[np.minimum(starts[members, None] + slot[None, :], max(order.size - 1, 0))]
            classes.append((members, index, valid))
        return _Groups(counts, tuple(classes))

    def pooled(self, width: int) -> "_Groups":
        """The groups of the items' ``width`` components (item i → components i·width … i·width + width − 1)."""
        return _Groups(self.counts * width, tuple(
            (members, (index[:, :, None] * width + np.arange(width)).reshape(len(members), -1),
             np.repeat(valid, width, axis=1)) for members, index, valid in self.classes))

    def median(self, values: np.ndarray) -> np.ndarray:
        """Median of ``values`` (N,) per group (G,), NaN where empty."""
        out = np.full(self.counts.size, np.nan)
        for members, index, valid in self.classes:
            if members.size <= _FEW:
                out[members] = [np.median(values[row[ok]]) for row, ok in zip(index, valid)]
                continue
            table = np.sort(np.where(valid, values[index], np.inf), axis=1)
            n, rows = self.counts[members], np.arange(members.size)
            out[members] = 0.5 * (table[rows, (n - 1) // 2] + table[rows, n // 2])
        return out


def grouped_robust(v_px: np.ndarray, group: np.ndarray, num_groups: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-group median of the 2-D residual norm (G,) and MAD-based σ per coordinate (G,).

    The MAD scale is taken over both coordinates pooled: 1.4826 · median(|v − median(v)|).
    """
    v_px = np.asarray(v_px, dtype=np.float64)
    groups = _Groups.of(group, num_groups)
    coords, pooled = v_px.ravel(), groups.pooled(2)
    centre = pooled.median(coords)
    mad = pooled.median(np.abs(coords - np.repeat(centre[np.asarray(group, dtype=np.int64)], 2)))
    return groups.median(np.linalg.norm(v_px, axis=1)), _MAD_TO_SIGMA * mad
