"""The probability distributions of the package's statistical tests: χ² (integer degrees of freedom), Fisher's F,
Student's t and the normal upper tail, without scipy.

scipy 1.17's ``import scipy.special`` (as any scipy submodule) clones numpy's namespace and costs
23–30 MiB, all of the peak-memory gap to pycolmap on small blocks; these functions are the few the
package needs. χ² tails are the closed forms of integer degrees of freedom (erfc and finite sums)
and, for the lower tail where 1 − upper would cancel, the series of the lower incomplete gamma; F
and t tails the regularised incomplete beta I_x(a, b) by its continued fraction, the prefactor
xᵃ(1 − x)ᵇ/B(a, b) in logarithms with Stirling's series for large a or b (lgamma(10⁶) ≈ 1.3·10⁷
would leave 10⁻⁹ of it); quantiles by safeguarded Newton steps in log x on the log of the smaller
tail. The normal tail's logarithm is a compiled loop over arrays (``_kernels.c``: C99 erfc, an
asymptotic series where erfc underflows). Scalars are Python floats; accuracy against scipy.special
is in tests/test_distributions.py.
"""

from __future__ import annotations

import decimal
import math
import sys
from functools import lru_cache

import numpy as np

_EPS = 2.220446049250313e-16
_LOG_MAX = math.log(sys.float_info.max)
_DECIMALS = decimal.Context(prec=40)
_CF_TOLERANCE = decimal.Decimal("1e-20")
_MAX_TERMS = 100_000           # the continued fraction needs O(√max(a, b)) terms at worst
_MAX_CHI2_DOF = 100            # the closed forms sum dof/2 terms; the package needs 3 and 5
_STIRLING_MIN = 10.0           # Stirling's series (7 terms) below 10⁻¹⁶ from here on
# Stirling's series lgamma(z) − [(z − ½) ln z − z + ½ ln 2π] = Σ B₂ₖ / (2k(2k − 1) z²ᵏ⁻¹), k = 1…7
_STIRLING = (1 / 12, -1 / 360, 1 / 1260, -1 / 1680, 1 / 1188, -691 / 360360, 1 / 156)
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def _stirling_remainder(z: float) -> float:
    """lgamma(z) − [(z − ½) ln z − z + ½ ln 2π] for z ≥ 10."""
    w = 1.0 / (z * z)
    total = 0.0
    for c in reversed(_STIRLING):
        total = total * w + c
    return total / z


def _log_beta(a: float, b: float) -> float:
    """ln B(a, b) = lgamma(a) + lgamma(b) − lgamma(a + b), without the cancellation of large lgammas."""
    small, large = min(a, b), max(a, b)
    if large < _STIRLING_MIN:
        return math.lgamma(small) + math.lgamma(large) - math.lgamma(small + large)
    total = small + large
    # lgamma(large) − lgamma(total) by Stirling: −(large − ½) ln(1 + small/large) − small ln total + small
    common = -(large - 0.5) * math.log1p(small / large) + _stirling_remainder(large) - _stirling_remainder(total)
    if small < _STIRLING_MIN:
        return math.lgamma(small) + common - small * math.log(total) + small
    return (_HALF_LOG_2PI + (small - 0.5) * math.log(small / total) - 0.5 * math.log(total) + common
            + _stirling_remainder(small))


def _log_of(x: float, y: float) -> float:
    """ln x for x + y = 1, from the smaller of the two (ln(1 − y) loses y's digits in x)."""
    return math.log(x) if x <= 0.5 else math.log1p(-y)


def _beta_continued_fraction(a: float, b: float, x: float, y: float) -> float:
    """The continued fraction of I_x(a, b) = xᵃyᵇ / (a B(a, b)) · CF, y = 1 − x, for x < (a + 1)/(a + b + 2)
    where it converges fast: CF = 1/(1 + d₁/(1 + d₂/(1 + …))), d₂ₘ₊₁ = −(a + m)(a + b + m) x /
    ((a + 2m)(a + 2m + 1)), d₂ₘ = m(b − m) x / ((a + 2m − 1)(a + 2m)); by modified Lentz.

    In 40-digit decimals: for a large and x near 1 (Student's t and F with many degrees of freedom,
    near their bulk) the levels cancel (the first, 1 − (a + b)x/(a + 1), is ((a + 1)y + (1 − b)x)/(a + 1)),
    and in doubles the rounding of x cost up to 10⁻¹¹ of the value at a = 5·10⁵; x is 1 − y there, exactly.
    """
    with decimal.localcontext(_DECIMALS):
        X = decimal.Decimal(x) if x <= 0.5 else 1 - decimal.Decimal(y)
        A, B = decimal.Decimal(a), decimal.Decimal(b)
        tiny = decimal.Decimal("1e-300")

        def nonzero(v: decimal.Decimal) -> decimal.Decimal:
            return v if abs(v) > tiny else tiny

        d = 1 / nonzero(1 - (A + B) * X / (A + 1))           # the level of d₁ (Lentz's C = 1 before it)
        c, value = decimal.Decimal(1), d
        for m in range(1, _MAX_TERMS):
            for coefficient in (m * (B - m) * X / ((A + 2 * m - 1) * (A + 2 * m)),
                                -(A + m) * (A + B + m) * X / ((A + 2 * m) * (A + 2 * m + 1))):
                d = 1 / nonzero(1 + coefficient * d)
                c = nonzero(1 + coefficient / c)
                factor = d * c
                value *= factor
            if abs(factor - 1) <= _CF_TOLERANCE:
                return float(value)
    raise ArithmeticError(f"incomplete beta I_{x}({a}, {b}): the continued fraction did not converge")


def _incomplete_beta(a: float, b: float, x: float, y: float) -> tuple[float, float, float]:
    """(I_x(a, b), 1 − I_x(a, b), xᵃyᵇ/B(a, b)) for x + y = 1 (both given: the smaller one carries the
    digits), each without cancellation. The fraction runs on whichever of I_x(a, b) and
    I_y(b, a) = 1 − I_x(a, b) it converges for."""
    if x <= 0.0:
        return 0.0, 1.0, 0.0
    if y <= 0.0:
        return 1.0, 0.0, 0.0
    density = math.exp(a * _log_of(x, y) + b * _log_of(y, x) - _log_beta(a, b))
    if x * (a + b + 2.0) < a + 1.0:
        lower = density / a * _beta_continued_fraction(a, b, x, y)
        return lower, 1.0 - lower, density
    upper = density / b * _beta_continued_fraction(b, a, y, x)
    return 1.0 - upper, upper, density


def _chi2_tails(dof: int, x: float) -> tuple[float, float, float]:
    """(P(χ² ≤ x), P(χ² > x), x·density) of ``dof`` (integer) degrees of freedom.

    The upper tail is the closed form Q(k/2, x/2): e^(−x/2) Σ_{j<k/2} (x/2)ʲ/j! for even k,
    erfc(√(x/2)) + e^(−x/2) Σ_{j<(k−1)/2} (x/2)^(j+½)/Γ(j + 3/2) for odd k. The lower tail below
    x/2 = k/2 + 1, where 1 − Q would cancel, is the series P(a, y) = yᵃe⁻ʸ/Γ(a + 1) Σₙ yⁿ/((a + 1)…(a + n)).
    """
    if not (isinstance(dof, (int, np.integer)) and 1 <= dof <= _MAX_CHI2_DOF):
        raise ValueError(f"chi-square degrees of freedom must be an integer in 1..{_MAX_CHI2_DOF}, got {dof!r}")
    if math.isnan(x):
        return math.nan, math.nan, math.nan
    if x <= 0.0:
        return 0.0, 1.0, 0.0
    if math.isinf(x):
        return 1.0, 0.0, 0.0
    a, y = 0.5 * dof, 0.5 * x
    density = math.exp(a * math.log(y) - y - math.lgamma(a))          # x f(x) = yᵃ e⁻ʸ / Γ(a)
    if dof % 2 == 0:
        term, upper = math.exp(-y), 0.0
        for j in range(1, dof // 2 + 1):
            upper += term
            term *= y / j
    else:
        s = math.sqrt(y)
        term, upper = 2.0 / math.sqrt(math.pi) * s * math.exp(-y), math.erfc(s)
        for j in range(1, (dof - 1) // 2 + 1):
            upper += term
            term *= y / (j + 0.5)
    if y >= a + 1.0:
        return 1.0 - upper, upper, density
    total, term, n = 1.0, 1.0, 1
    while term > _EPS * total:
        term *= y / (a + n)
        total += term
        n += 1
    lower = density / a * total
    return lower, 1.0 - lower, density


def _complements(w: float | None, inverse: float) -> tuple[float, float]:
    """(w/(1 + w), 1/(1 + w)) from w ≤ 1 if given, else from 1/w (which does not overflow)."""
    if w is not None:
        return w / (1.0 + w), 1.0 / (1.0 + w)
    return 1.0 / (1.0 + inverse), inverse / (1.0 + inverse)


def _f_tails(dfn: float, dfd: float, x: float) -> tuple[float, float, float]:
    """(P(F ≤ x), P(F > x), x·density) of F(dfn, dfd): I_z(dfn/2, dfd/2) at z = dfn x/(dfn x + dfd)."""
    if math.isnan(x):
        return math.nan, math.nan, math.nan
    if x <= 0.0:
        return 0.0, 1.0, 0.0
    z, y = _complements(dfn * x / dfd if dfn * x <= dfd else None, dfd / dfn / x)
    return _incomplete_beta(0.5 * dfn, 0.5 * dfd, z, y)      # x f(x) = zᵃ yᵇ / B(a, b)


def _quantile(tails, p: float, start: float) -> float:
    """The x > 0 where the distribution function (``tails(x)`` → (lower, upper, x·density)) is ``p``.

    Newton steps in u = ln x on the log of the smaller tail (lower p, or upper 1 − p, exact for
    p ≥ ½), within a bracket that every step narrows, bisected when a step leaves it or does not
    halve the previous one; ``start`` is the first x.
    """
    if not 0.0 <= p <= 1.0:
        return math.nan
    if p == 0.0:
        return 0.0
    if p == 1.0:
        return math.inf
    use_lower = p <= 0.5
    log_target = math.log(p if use_lower else 1.0 - p)
    lo, hi = -math.inf, math.inf
    u, previous_step, expand = math.log(start), math.inf, 1.0
    for _ in range(400):
        lower, upper, density = tails(_exp(u))
        tail = lower if use_lower else upper
        # g(u) = ±(ln tail − ln target), increasing in u, g' = x f / tail
        g = (math.log(tail) - log_target if tail > 0.0 else -math.inf) * (1.0 if use_lower else -1.0)
        if g == 0.0:
            break
        if g < 0.0:
            lo = u
        else:
            hi = u
        slope = density / tail if tail > 0.0 else 0.0
        new = u - g / slope if slope > 0.0 and math.isfinite(g) else math.nan
        newton = lo < new < hi and not (math.isfinite(hi - lo) and abs(new - u) > 0.5 * abs(previous_step))
        if not newton:
            if math.isfinite(hi - lo):
                new = 0.5 * (lo + hi)
            else:                     # no bracket yet on one side: steps doubling outwards
                new = u + expand if math.isinf(hi) else u - expand
                expand *= 2.0
        previous_step, u = new - u, new
        # a Newton step this small leaves an error of its square; a bisection says nothing
        if (newton and abs(previous_step) <= 1e-10 * max(1.0, abs(u))) or hi - lo <= 4.0 * _EPS * max(1.0, abs(u)):
            break
    if lo >= _LOG_MAX - 1e-9:       # the tail at the largest double is still above the target
        return math.inf
    return _exp(u)


def _exp(u: float) -> float:
    return math.exp(u) if u <= _LOG_MAX else math.inf


def chi2_cdf(dof: int, x: float) -> float:
    """P(χ²_dof ≤ x), integer ``dof`` ≤ 100 (scipy.special.chdtr)."""
    return _chi2_tails(dof, float(x))[0]


def chi2_sf(dof: int, x: float) -> float:
    """P(χ²_dof > x), integer ``dof`` ≤ 100 (scipy.special.chdtrc)."""
    return _chi2_tails(dof, float(x))[1]


def chi2_quantile(dof: int, p: float) -> float:
    """The x with P(χ²_dof ≤ x) = p, integer ``dof`` ≤ 100 (scipy.special.chdtri(dof, 1 − p))."""
    return _quantile(lambda x: _chi2_tails(dof, x), float(p), float(dof))


def f_cdf(dfn: float, dfd: float, x: float) -> float:
    """P(F ≤ x) of Fisher's F(dfn, dfd), real degrees of freedom > 0 (scipy.special.fdtr)."""
    return _f_tails(float(dfn), float(dfd), float(x))[0]


@lru_cache(maxsize=1024)    # the averaging asks for the same few per run; each solve ~1 ms (decimals)
def f_quantile(dfn: float, dfd: float, p: float) -> float:
    """The x with P(F(dfn, dfd) ≤ x) = p (scipy.special.fdtri)."""
    dfn, dfd = float(dfn), float(dfd)
    return _quantile(lambda x: _f_tails(dfn, dfd, x), float(p), 1.0)


def student_t_two_sided_p(dof: float, t: float) -> float:
    """P(|T| ≥ |t|) of Student's t with ``dof`` > 0 degrees of freedom: I_{dof/(dof + t²)}(dof/2, ½)
    (2·scipy.special.stdtr(dof, −|t|))."""
    dof, t = float(dof), float(t)
    if math.isnan(t):
        return math.nan
    if t == 0.0:
        return 1.0
    y, x = _complements(t / dof * t if abs(t) <= math.sqrt(dof) else None, dof / abs(t) / abs(t))
    return _incomplete_beta(0.5 * dof, 0.5, x, y)[0]


def log_normal_sf(x: np.ndarray) -> np.ndarray:
    """ln P(Z > x) of the standard normal, elementwise over float ``x`` (any shape): ln(erfc(x/√2)/2),
    an asymptotic series where that underflows (x > 30), ln(1 − Φ(x)) through log1p for x < 0
    (scipy.special.log_ndtr(−x))."""
    from colmap_rig.compiled import LIBRARY, pointer, threads_for

    values = np.array(x, dtype=np.float64, copy=None, order="C")
    out = np.empty_like(values)
    LIBRARY.log_normal_sf(pointer(values), values.size, pointer(out), threads_for(values.size))
    return out
