"""colmap_rig.indexsets against the numpy set routines they stand in for."""

from __future__ import annotations

import numpy as np
import pytest

from colmap_rig.indexsets import distinct, member, without


@pytest.mark.parametrize("size, high", [(0, 5), (1, 5), (1000, 10), (5000, 10**6), (300, 2**40)])
def test_distinct_equals_np_unique(size, high):
    values = np.random.default_rng(size).integers(0, high, size=size)
    got = distinct(values)
    np.testing.assert_array_equal(got, np.unique(values))
    assert got.dtype == values.dtype
    np.testing.assert_array_equal(distinct(values.reshape(-1, 1) if size else values), np.unique(values))


@pytest.mark.parametrize("size, of_size, high", [(0, 0, 3), (10, 0, 30), (0, 4, 30), (2000, 50, 500), (500, 400, 20)])
def test_member_equals_np_isin(size, of_size, high):
    rng = np.random.default_rng(size + of_size)
    values, of = rng.integers(0, high, size=size), rng.integers(0, high, size=of_size)
    np.testing.assert_array_equal(member(values, of), np.isin(values, of))
    np.testing.assert_array_equal(member(values.reshape(-1, 2) if size else values, of),
                                  np.isin(values, of).reshape(-1, 2) if size else np.isin(values, of))


@pytest.mark.parametrize("size, count", [(0, 0), (7, 0), (7, 7), (100, 30)])
def test_without_equals_np_setdiff1d(size, count):
    excluded = np.random.default_rng(count).integers(0, max(size, 1), size=count)
    np.testing.assert_array_equal(without(size, excluded), np.setdiff1d(np.arange(size), excluded))
    np.testing.assert_array_equal(without(size, list(excluded)), np.setdiff1d(np.arange(size), excluded))
