"""Grouped residual statistics against numpy's per-group medians."""

import numpy as np

from colmap_rig.stats.residuals import grouped_rms, grouped_robust


def test_grouped_medians_and_mad_match_numpy_per_group():
    rng = np.random.default_rng(0)
    v = rng.standard_t(3, size=(1001, 2))
    group = rng.integers(0, 7, 1001)
    group[group == 3] = 4                                  # an empty group
    median_norm, mad_sigma = grouped_robust(v, group, 8)
    counts, rms = grouped_rms(v, group, 8)
    for g in range(8):
        sel = group == g
        if not sel.any():
            assert np.isnan(median_norm[g]) and np.isnan(mad_sigma[g]) and counts[g] == 0 and np.isnan(rms[g])
            continue
        c = v[sel].ravel()
        assert median_norm[g] == np.median(np.linalg.norm(v[sel], axis=1))
        assert np.isclose(mad_sigma[g], 1.482602218505602 * np.median(np.abs(c - np.median(c))), rtol=1e-12)
        assert np.isclose(rms[g], np.sqrt(np.mean(c * c)))
