"""colmap_rig.indexsets against the numpy set routines they stand in for."""

from __future__ import annotations

import numpy as np
import pytest

from colmap_rig.indexsets import distinct, member, stable_order, unique_inverse, without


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


# sizes on both sides of the uint8 / uint16 / int64 and table / sort switches, with many ties
@pytest.mark.parametrize("count, size", [(0, 1), (1, 1), (1000, 200), (1000, 256), (1000, 257), (5000, 40_000),
                                         (5000, 65_536), (5000, 65_537), (3000, 10**9)])
def test_stable_order_equals_stable_argsort(count, size):
    keys = np.random.default_rng(count + size).integers(0, size, size=count)
    got = stable_order(keys, size)
    np.testing.assert_array_equal(got, np.argsort(keys, kind="stable"))
    assert got.dtype == np.intp


@pytest.mark.parametrize("count, size", [(0, 1), (1, 3), (1000, 200), (1000, 6000), (1000, 10**6), (3000, 2**40)])
def test_unique_inverse_equals_np_unique(count, size):
    keys = np.random.default_rng(count).integers(0, size, size=count)
    values, inverse = unique_inverse(keys, size)
    expected_values, expected_inverse = np.unique(keys, return_inverse=True)
    np.testing.assert_array_equal(values, expected_values)
    np.testing.assert_array_equal(inverse, expected_inverse.ravel())
    assert values.dtype == np.int64 and inverse.dtype == np.intp and inverse.shape == (count,)
