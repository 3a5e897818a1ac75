"""colmap_rig.distributions against scipy.special on grids that reach the extremes the package meets
(degrees of freedom 1 to 10⁶, probabilities 10⁻¹² to 1 − 10⁻¹², far normal tails).

Tolerance 10⁻¹² relative (10⁻¹⁴ for ln Φ(−x), x ≥ 0). Largest differences measured on these grids:
quantiles 1.9·10⁻¹⁴ (χ²), 1.1·10⁻¹⁴ (F(3, ν), the package's), 3.3·10⁻¹⁴ (F, dfn 1 and 5.5); F cdf
2.3·10⁻¹⁴; Student's p 7·10⁻¹⁴ (a p-value of 10⁻¹⁵⁵); χ² tails 1.1·10⁻¹³ at values near 10⁻²⁸⁰,
where scipy's chdtr/chdtrc are themselves 10⁻¹³ from 40-digit values and ours 5·10⁻¹⁵; ln Φ(−x)
6.4·10⁻¹⁶. Where scipy is further off the reference is a closed form: Student's t with 1 dof and
|t| < 10⁻³, where 2·stdtr(1, −t) is 3·10⁻¹¹ from 1 − 2 atan(t)/π (checked against mpmath).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import special

from colmap_rig import distributions as dist
from colmap_rig.geometry import averaging

PROBABILITIES = np.concatenate([np.geomspace(1e-12, 0.5, 25), 1.0 - np.geomspace(1e-12, 0.5, 25)[::-1]])


def assert_close(a, b, rtol: float) -> None:
    """Relative agreement; values below 10⁻³⁰⁰ (subnormal: scipy gives 0 for some) compare absolutely."""
    np.testing.assert_allclose(np.asarray(a, dtype=float), np.asarray(b, dtype=float), rtol=rtol, atol=1e-300)


def test_log_normal_sf_matches_log_ndtr_into_the_underflow_of_erfc():
    x = np.concatenate([np.linspace(0.0, 40.0, 40_001), np.geomspace(1e-10, 1e150, 2_000)])
    assert_close(dist.log_normal_sf(x), special.log_ndtr(-x), rtol=1e-14)
    # x < 0: ln(1 − Φ(x)) ≈ −Φ(x), whose relative error is that of erfc at the rounded x/√2, x²ε in
    # both (6·10⁻¹⁴ apart at x = −35); the package needs x ≥ 0
    negative = np.linspace(-38.0, 0.0, 3_801)
    assert_close(dist.log_normal_sf(negative), special.log_ndtr(-negative), rtol=1e-12)
    assert dist.log_normal_sf(np.array([1e4]))[0] == pytest.approx(-5e7 - math.log(1e4) - 0.5 * math.log(2 * math.pi),
                                                                    rel=1e-15)
    special_values = dist.log_normal_sf(np.array([np.inf, -np.inf, np.nan, 0.0, 1e200]))
    np.testing.assert_array_equal(special_values[[0, 1, 4]], [-np.inf, 0.0, -np.inf])
    assert np.isnan(special_values[2]) and special_values[3] == math.log(0.5)
    grid = np.geomspace(1e-3, 1e3, 12).reshape(3, 4)
    assert dist.log_normal_sf(grid).shape == (3, 4) and dist.log_normal_sf(np.empty(0)).shape == (0,)


@pytest.mark.parametrize("dof", [1, 2, 3, 4, 5, 7, 10, 31, 64, 100])
def test_chi2_tails_match_scipy(dof):
    x = np.concatenate([np.geomspace(1e-8, 1400.0, 300), [float(dof)]])
    assert_close([dist.chi2_cdf(dof, v) for v in x], special.chdtr(dof, x), rtol=1e-12)
    assert_close([dist.chi2_sf(dof, v) for v in x], special.chdtrc(dof, x), rtol=1e-12)
    assert dist.chi2_cdf(dof, 0.0) == 0.0 and dist.chi2_sf(dof, np.inf) == 0.0


@pytest.mark.parametrize("dof", [1, 2, 3, 5, 10, 100])
def test_chi2_quantile_inverts_each_tail(dof):
    # the reference inverts the smaller tail, as the quantile does (1 − p is exact for p ≥ ½)
    reference = [2.0 * (special.gammaincinv(dof / 2, p) if p <= 0.5 else special.gammainccinv(dof / 2, 1.0 - p))
                 for p in PROBABILITIES]
    assert_close([dist.chi2_quantile(dof, p) for p in PROBABILITIES], reference, rtol=1e-12)
    assert dist.chi2_quantile(dof, 0.0) == 0.0 and dist.chi2_quantile(dof, 1.0) == np.inf


def test_chi2_rejects_degrees_of_freedom_without_a_closed_form():
    for dof in (0, 2.5, 101):
        with pytest.raises(ValueError, match="degrees of freedom"):
            dist.chi2_cdf(dof, 1.0)


DOFS = [1, 1.5, 2, 3, 4.7, 10, 37, 100, 1e3, 1e4, 1e5, 1e6]


@pytest.mark.parametrize("dof", DOFS)
def test_student_t_two_sided_p_matches_scipy(dof):
    t = np.concatenate([np.geomspace(1e-3, 1e6, 40), [1.5, 1.7, 2.0, 3.0, 1e100, 1e200]])
    mine = [dist.student_t_two_sided_p(dof, v) for v in t]
    assert_close(mine, 2.0 * special.stdtr(dof, -t), rtol=1e-12)
    assert [dist.student_t_two_sided_p(dof, -v) for v in t] == mine
    assert dist.student_t_two_sided_p(dof, 0.0) == 1.0 and dist.student_t_two_sided_p(dof, np.inf) == 0.0


def test_student_t_two_sided_p_for_tiny_t_against_closed_forms():
    t = np.geomspace(1e-12, 1e-3, 20)
    assert_close([dist.student_t_two_sided_p(1, v) for v in t], 1.0 - 2.0 / np.pi * np.arctan(t), rtol=1e-15)
    assert_close([dist.student_t_two_sided_p(2, v) for v in t], 1.0 - t / np.sqrt(2.0 + t * t), rtol=1e-15)


@pytest.mark.parametrize("dfn", [1, 3, 5.5])
def test_f_cdf_and_quantile_match_scipy(dfn):
    x = np.geomspace(1e-6, 1e6, 25)
    for dfd in [0.37, 1.0, 2.6, 10.0, 100.0, 1e3, 1e4, 1e5, 1e6]:
        assert_close([dist.f_cdf(dfn, dfd, v) for v in x], special.fdtr(dfn, dfd, x), rtol=1e-12)
    for dfd in [0.37, 1.0, 1.85, 3.7, 37.0, 370.0, 3.7e3, 3.7e4, 3.7e5, 1e6]:
        assert_close([dist.f_quantile(dfn, dfd, p) for p in PROBABILITIES], special.fdtri(dfn, dfd, PROBABILITIES),
                     rtol=1e-12)
    assert dist.f_quantile(dfn, 0.01, 1.0 - 1e-12) == np.inf        # about 10²⁴⁰⁰: beyond the doubles


def test_averaging_bounds_equal_scipys():
    assert averaging._CHI2_3_MEDIAN == pytest.approx(special.chdtri(3, 0.5), rel=1e-15)
    assert averaging._TRIM_Q == pytest.approx(special.chdtri(3, 0.025), rel=1e-15)
    assert averaging._TRIM_CORRECTION == pytest.approx(special.chdtr(5, special.chdtri(3, 0.025)) / 0.975, rel=1e-15)
    for n in (3, 10, 50, 1_000, 100_000):
        for probability in (1e-6, 5e-4, 0.05):
            nu = max(0.37 * n, 1.0)
            reference = 3.0 * special.fdtri(3, nu, 1.0 - probability)
            assert averaging.outlier_bound2(n, probability) == pytest.approx(reference, rel=1e-13)
