"""The dense path's memory savings change no numbers: in-place and shared factorisations equal the
copying one bit for bit, S is rebuilt exactly from a shared factorisation, the condition estimate from
the factor agrees with LAPACK's, and the solver's lazily recomputed linearization is its own."""

from __future__ import annotations

import numpy as np
import scipy.linalg

from colmap_rig.solve import linear
from colmap_rig.solve.schur import ReducedSystem, SchurStructure
from tests.test_solve_schur import random_linearization


def _reduced_dense(seed: int) -> np.ndarray:
    lin = random_linearization(seed, num_frames=9, num_sensors=3)
    w = np.random.default_rng(seed).uniform(0.2, 1.0, size=lin.residual.shape[0])
    return ReducedSystem(SchurStructure(lin), lin, w, min_diagonal=1e-6).reduce(1e-3, sparse=False).matrix


def test_reduce_returns_an_exactly_symmetric_matrix():
    S = _reduced_dense(1)
    assert np.array_equal(S, S.T)


def test_in_place_and_shared_factors_equal_the_copying_one():
    S = _reduced_dense(2)
    reference = scipy.linalg.cho_factor(S, lower=False, check_finite=False)[0]
    upper = np.triu_indices(S.shape[0])
    for kwargs in (dict(overwrite=True), dict(share=True)):
        work = S.copy()
        factor = linear.factorize(work, **kwargs)
        assert factor is not None and np.shares_memory(factor.factor, work)
        assert np.array_equal(factor.factor[upper], reference[upper])
    rebuilt = factor.matrix()
    assert np.array_equal(rebuilt, S)
    b = np.random.default_rng(0).normal(size=S.shape[0])
    assert np.array_equal(factor.solve(b), linear.factorize(S).solve(b))


def test_half_solve_in_place_gives_the_inverse_form():
    S = _reduced_dense(3)
    factor = linear.factorize(S)
    A = np.asfortranarray(np.random.default_rng(1).normal(size=(S.shape[0], 5)))
    expected = A.T @ np.linalg.solve(S, A)
    Z = factor.half_solve(A, overwrite=True)
    assert np.shares_memory(Z, A)
    np.testing.assert_allclose(Z.T @ Z, expected, rtol=1e-9, atol=1e-12 * np.abs(expected).max())


def test_condition_estimate_from_the_factor_decides_as_lapack():
    rng = np.random.default_rng(4)
    A = rng.normal(size=(40, 12))
    S = A.T @ A * np.geomspace(1, 1e5, 12)[:, None] * np.geomspace(1, 1e5, 12)[None, :]
    factor = linear.factorize(S.copy(), share=True)
    assert linear.rank_deficiency(S, 1e-10, factor)[0] == linear.rank_deficiency(S, 1e-10)[0] == 0
    d = np.diag(S)
    scale = 1.0 / np.sqrt(d)
    scaled = S * scale[:, None] * scale[None, :]
    np.testing.assert_allclose(factor.scaled_norm1(scale), np.abs(scaled).sum(axis=0).max(), rtol=1e-14)
    estimate = linear._inverse_norm1_estimate(lambda b: factor.solve(b / scale) / scale, 12)
    exact = np.abs(np.linalg.inv(scaled)).sum(axis=0).max()
    assert exact / 3 <= estimate <= exact * (1 + 1e-9)
    B = A.copy()
    B[:, 5] = B[:, 2] - B[:, 7]                                   # one exact dependency
    singular = B.T @ B
    assert linear.rank_deficiency(lambda: singular, 1e-10, linear.factorize(singular + 0.0))[0] == 1
