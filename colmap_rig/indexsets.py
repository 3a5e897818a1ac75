"""Sets of integer indices (observations, points, images, columns): distinct values by sorting,
membership and complements by a lookup table, groupings of bounded keys by radix sort or a table.

numpy 2.3+ finds the distinct values of a plain ``np.unique(a)`` through a hash table, which is slow
when most values differ, as keys of observations do: 0.72 s against 0.016 s by sorting for 750 000
int64 keys (numpy 2.4.6; 1.2 ms against 0.09 ms for 10 000), and ``np.isin``, ``np.setdiff1d``,
``np.intersect1d`` and ``np.union1d`` take that path on their inputs. The package uses these instead.
"""

from __future__ import annotations

import numpy as np


def distinct(values: np.ndarray) -> np.ndarray:
    """The distinct values of ``values`` (any shape, flattened), ascending: ``np.unique(values)``."""
    ordered = np.sort(np.asarray(values).ravel())
    first = np.ones(ordered.size, dtype=bool)
    np.not_equal(ordered[1:], ordered[:-1], out=first[1:])
    return ordered[first]


def member(values: np.ndarray, of: np.ndarray) -> np.ndarray:
    """``values ∈ of`` elementwise (bool, the shape of ``values``) for non-negative integer indices,
    through a table as long as the largest of them: ``np.isin(values, of)``."""
    values, of = np.asarray(values), np.asarray(of)
    table = np.zeros(int(max(values.max(initial=-1), of.max(initial=-1))) + 1, dtype=bool)
    table[of] = True
    return table[values]


def without(size: int, excluded: np.ndarray) -> np.ndarray:
    """The indices 0 … size − 1 not in ``excluded`` (each < size), ascending:
    ``np.setdiff1d(np.arange(size), excluded)``."""
    keep = np.ones(size, dtype=bool)
    keep[np.asarray(excluded, dtype=np.int64)] = False
    return np.flatnonzero(keep)


def stable_order(keys: np.ndarray, size: int) -> np.ndarray:
    """The stable sorting permutation of non-negative integer ``keys`` (K,) below ``size``:
    ``np.argsort(keys, kind="stable")``, which is numpy's radix sort for keys of at most 16 bits (10 000
    keys: 0.06 ms against 0.6 ms for int64), so keys below 2¹⁶ are sorted as such."""
    keys = np.asarray(keys)
    if size <= 1 << 8:
        keys = keys.astype(np.uint8)
    elif size <= 1 << 16:
        keys = keys.astype(np.uint16)
    return np.argsort(keys, kind="stable")


def unique_inverse(keys: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """The distinct values (U,) of non-negative integer ``keys`` (K,) below ``size``, ascending, and the place
    of each key among them (K,): ``np.unique(keys, return_inverse=True)``, through a table of ``size``
    flags when that is not much longer than ``keys`` (10 000 keys below 10 000: 0.06 ms against 0.3 ms)."""
    keys = np.asarray(keys).ravel()
    if size > 4 * keys.size + 1024:
        values, inverse = np.unique(keys, return_inverse=True)
        return values, inverse.ravel()
    present = np.zeros(size, dtype=bool)
    present[keys] = True
    return np.flatnonzero(present), (np.cumsum(present) - 1)[keys]
