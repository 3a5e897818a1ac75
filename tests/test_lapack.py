"""The dense Cholesky routines called through ctypes (colmap_rig/solve/lapack.py) against numpy, from
numpy's own BLAS library (64-bit integers) and from scipy's cython_lapack (32-bit)."""

import ctypes

import numpy as np
import pytest

from colmap_rig.solve import lapack


def spd(n: int, seed: int = 0, condition: float = 1e4) -> np.ndarray:
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return (Q * np.geomspace(1.0, condition, n)) @ Q.T


@pytest.fixture(params=["numpy", "scipy"])
def source(request, monkeypatch):
    routines = lapack.from_numpy_blas() if request.param == "numpy" else lapack.from_scipy()
    if routines is None:
        pytest.skip("numpy's BLAS exports no 64-bit LAPACK here")
    monkeypatch.setattr(lapack, "routines", lambda: routines)
    return routines


def test_numpy_wheels_blas_is_found_with_64_bit_integers():
    """numpy's wheels carry OpenBLAS with LAPACK: the routines come from it, not from scipy."""
    import numpy

    found = lapack.from_numpy_blas()
    if "scipy-openblas" not in str(numpy.show_config(mode="dicts")["Build Dependencies"]["lapack"]):
        pytest.skip("numpy is not built against scipy-openblas here")
    assert found is not None and found[1] is ctypes.c_int64


def test_potrf_potrs_trtrs_potri_equal_numpy(source):
    S = spd(37)
    U = np.array(S, order="F")
    assert lapack.potrf(U) == 0
    upper = np.triu(U)
    np.testing.assert_allclose(upper, np.linalg.cholesky(S).T, rtol=0, atol=1e-12 * np.abs(upper).max())
    np.testing.assert_array_equal(np.tril(U, -1), np.tril(S, -1))          # the other triangle untouched

    b = np.random.default_rng(1).normal(size=(37, 3))
    x = np.array(b, order="F")
    lapack.potrs(U, x)
    np.testing.assert_allclose(x, np.linalg.solve(S, b), rtol=1e-9)
    x1 = np.array(b[:, 0], order="F")
    lapack.potrs(U, x1)
    np.testing.assert_allclose(x1, x[:, 0], rtol=1e-14)

    for trans, T in (("N", upper), ("T", upper.T)):
        z = np.array(b, order="F")
        assert lapack.trtrs(U, z, trans=trans) == 0
        np.testing.assert_allclose(T @ z, b, rtol=0, atol=1e-10 * np.abs(b).max())

    X = np.array(U, order="F")
    assert lapack.potri(X) == 0
    inverse = np.linalg.inv(S)
    np.testing.assert_allclose(np.triu(X), np.triu(inverse), rtol=0, atol=1e-10 * np.abs(inverse).max())


def test_pocon_estimates_the_reciprocal_condition_number(source):
    S = spd(25, condition=1e6)
    U = np.array(S, order="F")
    assert lapack.potrf(U) == 0
    norm1 = float(np.abs(S).sum(axis=0).max())
    exact = 1.0 / (norm1 * np.abs(np.linalg.inv(S)).sum(axis=0).max())
    rcond = lapack.pocon(U, norm1)
    assert exact <= rcond * (1 + 1e-9) and rcond <= 10.0 * exact      # the estimate bounds ‖S⁻¹‖₁ from below


def test_potrf_reports_the_first_minor_that_is_not_positive_definite(source):
    S = spd(10)
    S[4, 4] = -1.0
    assert lapack.potrf(np.array(S, order="F")) == 5


def test_arrays_must_be_fortran_ordered_float64():
    S = spd(4)
    with pytest.raises(ValueError, match="Fortran-ordered"):
        lapack.potrf(np.ascontiguousarray(S[:, :3]))
    with pytest.raises(ValueError, match="Fortran-ordered"):
        lapack.potrf(S.astype(np.float32, order="F"))
    U = np.array(S, order="F")
    lapack.potrf(U)
    with pytest.raises(ValueError, match="Fortran-ordered"):
        lapack.potrs(U, np.zeros((4, 2)))          # C-ordered right-hand sides
