"""Grouped residual statistics against numpy's per-group medians, value for value."""

import numpy as np
import pytest

from colmap_rig.stats import residuals as residual_stats
from colmap_rig.stats.residuals import grouped_rms, grouped_robust

_MAD_TO_SIGMA = 1.482602218505602


def per_group_numpy(v, group, num_groups):
    """The straightforward figures: np.median per group (NaN where empty)."""
    median_norm, mad_sigma = np.full(num_groups, np.nan), np.full(num_groups, np.nan)
    with np.errstate(invalid="ignore"):
        for g in range(num_groups):
            sel = group == g
            if sel.any():
                c = v[sel].ravel()
                median_norm[g] = np.median(np.linalg.norm(v[sel], axis=1))
                mad_sigma[g] = _MAD_TO_SIGMA * np.median(np.abs(c - np.median(c)))
    return median_norm, mad_sigma


def residuals(kind, rng, m):
    if kind == "heavy tails":
        return rng.standard_t(3, size=(m, 2))
    if kind == "ties":                   # repeated values: equal middle elements and equal deviations
        return rng.integers(-3, 4, size=(m, 2)).astype(np.float64) * 0.25
    v = rng.normal(size=(m, 2)) * 10.0 ** rng.uniform(-3, 3, size=(m, 1))
    v[rng.random(m) < 0.01, rng.integers(0, 2)] = np.nan     # NaN rows: their groups' figures are NaN
    v[rng.random(m) < 0.01, 0] = np.inf
    v[rng.random(m) < 0.01, 1] = -np.inf
    return v


@pytest.mark.parametrize("batch", ["all groupings at once", "one grouping at a time"])
@pytest.mark.parametrize("kind", ["heavy tails", "ties", "NaN and infinities"])
def test_grouped_robust_equals_numpy_median_per_group(kind, batch, monkeypatch):
    if batch == "one grouping at a time":
        monkeypatch.setattr(residual_stats, "_BATCH_VALUES", 1)
    rng = np.random.default_rng(len(kind))
    sizes = rng.integers(0, 5, 40) ** 3 + 1                   # uneven groups: 1 … 65 observations each
    sizes[[3, 17, 39]] = 0                                     # empty groups, one of them the last
    group = rng.permutation(np.repeat(np.arange(40), sizes))
    m = group.size
    v = residuals(kind, rng, m)
    if kind == "NaN and infinities":
        v[group == 0, 0] = np.inf                              # an infinite median: its MAD is NaN
    groupings = [(group, 40), (group // 7, 6), (np.zeros(m, dtype=np.int64), 1), (group, 45)]   # 45: empty tail
    for (median_norm, mad_sigma), (labels, num_groups) in zip(grouped_robust(v, groupings), groupings):
        want_median, want_mad = per_group_numpy(v, labels, num_groups)
        np.testing.assert_array_equal(median_norm, want_median)      # equal bits, NaN where numpy has NaN
        np.testing.assert_array_equal(mad_sigma, want_mad)


def test_grouped_robust_single_observations_and_no_observations():
    v = np.array([[3.0, -4.0], [1.0, 1.0]])
    ((median_norm, mad_sigma),) = grouped_robust(v, [(np.array([0, 2]), 3)])
    np.testing.assert_array_equal(median_norm, [5.0, np.nan, np.sqrt(2.0)])
    np.testing.assert_array_equal(mad_sigma, [_MAD_TO_SIGMA * 3.5, np.nan, 0.0])
    ((median_norm, mad_sigma),) = grouped_robust(np.zeros((0, 2)), [(np.zeros(0, dtype=np.int64), 2)])
    assert np.isnan(median_norm).all() and np.isnan(mad_sigma).all()


def test_grouped_rms_matches_numpy_per_group():
    rng = np.random.default_rng(0)
    v = rng.standard_t(3, size=(1001, 2))
    group = rng.integers(0, 7, 1001)
    group[group == 3] = 4                                  # an empty group
    ((counts, rms),) = grouped_rms(v, [(group, 8)])
    for g in range(8):
        sel = group == g
        assert counts[g] == sel.sum()
        if not sel.any():
            assert np.isnan(rms[g])
            continue
        c = v[sel].ravel()
        assert np.isclose(rms[g], np.sqrt(np.mean(c * c)))
