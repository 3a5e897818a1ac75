"""Lens distortion modules on normalised image coordinates, x (N, 2) -> y (N, 2).

Two kinds (shapes as in :mod:`colmap_rig.camera.modules`):

- *terms* return a displacement δ(x), not a point: :class:`RadialTerm` (Brown k1..kn),
  :class:`RationalRadialTerm` (OpenCV k1..k3 over k4..k6), :class:`TangentialTerm` (p1, p2),
  :class:`ThinPrismTerm` (sx…, sy…). :class:`Displace` sums terms evaluated at the *same*
  point, y = x + Σ δ_i(x) (the computer-vision Brown model). Two ``Displace`` steps in a chain
  apply them one after the other instead.
- *maps* return the distorted point: :class:`FieldOfView` (ω, Devernay–Faugeras) and
  :class:`Division` (k, Fitzgibbon).

Radii are r² = x² + y². On fisheye chains the input is the equidistant point, whose norm is
θ, so :class:`RadialTerm` there is the Kannala–Brandt θ polynomial.
"""

from __future__ import annotations

import logging

import numpy as np

from colmap_rig.camera.modules import Module

logger = logging.getLogger(__name__)


def _outer_radial(x: np.ndarray, scalar: np.ndarray, d_scalar_dr2: np.ndarray) -> np.ndarray:
    """Jacobian (N, 2, 2) of x·s(r²): s·I + 2·d s/d(r²)·x xᵀ."""
    J = (2.0 * d_scalar_dr2)[:, None, None] * x[:, :, None] * x[:, None, :]
    J[:, 0, 0] += scalar
    J[:, 1, 1] += scalar
    return J


class RadialTerm(Module):
    """Brown radial displacement δ = x·(k1·r² + … + kn·r²ⁿ), parameters k1..kn."""

    def __init__(self, n: int):
        self.n = n
        self.param_names = tuple(f"k{i + 1}" for i in range(n))

    def __call__(self, x, params):
        r2 = np.sum(x * x, axis=1)
        powers = r2[:, None] ** np.arange(1, self.n + 1)                 # (N, n): r², r⁴, …
        k = np.broadcast_to(params, (len(x), self.n))
        s = np.sum(k * powers, axis=1)
        ds = np.sum(k[:, 1:] * np.arange(2, self.n + 1) * powers[:, :-1], axis=1) + k[:, 0]
        return x * s[:, None], _outer_radial(x, s, ds), x[:, :, None] * powers[:, None, :]


class RationalRadialTerm(Module):
    """OpenCV rational radial displacement δ = x·(N(r²)/D(r²) − 1) with
    N = 1 + k1·r² + k2·r⁴ + k3·r⁶ and D = 1 + k4·r² + k5·r⁴ + k6·r⁶; parameters k1..k6."""

    param_names = ("k1", "k2", "k3", "k4", "k5", "k6")

    def __call__(self, x, params):
        r2 = np.sum(x * x, axis=1)
        pw = np.stack([r2, r2 * r2, r2 * r2 * r2], axis=1)               # (N, 3)
        dpw = np.stack([np.ones_like(r2), 2.0 * r2, 3.0 * r2 * r2], axis=1)
        k = np.broadcast_to(params, (len(x), 6))
        num = 1.0 + np.sum(k[:, :3] * pw, axis=1)
        den = 1.0 + np.sum(k[:, 3:] * pw, axis=1)
        dnum = np.sum(k[:, :3] * dpw, axis=1)
        dden = np.sum(k[:, 3:] * dpw, axis=1)
        ratio = num / den
        dratio = (dnum * den - num * dden) / (den * den)
        dk = np.concatenate([pw / den[:, None], -pw * (ratio / den)[:, None]], axis=1)
        return x * (ratio - 1.0)[:, None], _outer_radial(x, ratio - 1.0, dratio), \
            x[:, :, None] * dk[:, None, :]


class TangentialTerm(Module):
    """Decentring displacement (OpenCV order p1, p2):
    δx = 2·p1·x·y + p2·(r² + 2x²),  δy = p1·(r² + 2y²) + 2·p2·x·y."""

    param_names = ("p1", "p2")

    def __call__(self, x, params):
        p1, p2 = params[..., 0], params[..., 1]
        u, v = x[:, 0], x[:, 1]
        uv, u2, v2 = u * v, u * u, v * v
        r2 = u2 + v2
        delta = np.stack([2.0 * p1 * uv + p2 * (r2 + 2.0 * u2),
                          p1 * (r2 + 2.0 * v2) + 2.0 * p2 * uv], axis=1)
        J = np.empty((len(x), 2, 2))
        J[:, 0, 0] = 2.0 * p1 * v + 6.0 * p2 * u
        J[:, 0, 1] = 2.0 * p1 * u + 2.0 * p2 * v
        J[:, 1, 0] = J[:, 0, 1]
        J[:, 1, 1] = 6.0 * p1 * v + 2.0 * p2 * u
        Jp = np.empty((len(x), 2, 2))
        Jp[:, 0, 0] = 2.0 * uv
        Jp[:, 0, 1] = r2 + 2.0 * u2
        Jp[:, 1, 0] = r2 + 2.0 * v2
        Jp[:, 1, 1] = 2.0 * uv
        return delta, J, Jp


class ThinPrismTerm(Module):
    """Thin-prism displacement of order n: δx = Σ sx_i·r²ⁱ, δy = Σ sy_i·r²ⁱ;
    parameters sx1..sxn, sy1..syn."""

    def __init__(self, n: int):
        self.n = n
        self.param_names = tuple(f"sx{i + 1}" for i in range(n)) + \
            tuple(f"sy{i + 1}" for i in range(n))

    def __call__(self, x, params):
        n = self.n
        r2 = np.sum(x * x, axis=1)
        powers = r2[:, None] ** np.arange(1, n + 1)                      # (N, n)
        dpowers = np.arange(1, n + 1) * r2[:, None] ** np.arange(n)      # d/d(r²)
        s = np.broadcast_to(params, (len(x), 2 * n)).reshape(len(x), 2, n)
        delta = np.sum(s * powers[:, None, :], axis=2)                   # (N, 2)
        ddr2 = np.sum(s * dpowers[:, None, :], axis=2)                   # (N, 2)
        J = 2.0 * ddr2[:, :, None] * x[:, None, :]
        Jp = np.zeros((len(x), 2, 2 * n))
        Jp[:, 0, :n] = powers
        Jp[:, 1, n:] = powers
        return delta, J, Jp


class Displace(Module):
    """y = x + Σ term_i(x): displacement terms evaluated at the same point; the parameters
    are the terms' parameters, concatenated in order."""

    def __init__(self, *terms: Module):
        self.terms = terms
        self.param_names = tuple(name for t in terms for name in t.param_names)

    def __call__(self, x, params):
        y = x.copy()
        J = np.broadcast_to(np.eye(2), (len(x), 2, 2)).copy()
        Jps = []
        start = 0
        for term in self.terms:
            d, Jx, Jp = term(x, params[..., start:start + term.num_params])
            start += term.num_params
            y += d
            J += Jx
            Jps.append(Jp)
        return y, J, np.concatenate(Jps, axis=2)

    def __repr__(self) -> str:
        return f"Displace({', '.join(map(repr, self.terms))})"


class FieldOfView(Module):
    """FOV distortion (Devernay & Faugeras) with parameter ω: y = x·F(r),
    F = atan(2·r·tan(ω/2)) / (r·ω).

    As COLMAP (so results agree with it to rounding): below r² = 1e-4, F is its first-order
    expansion in r²; below ω² = 1e-4, F = 1 − ω²/12 + ω²·r²/3, COLMAP's expression (the
    Taylor series has the opposite signs).
    """

    param_names = ("omega",)
    _EPS = 1e-4

    def __call__(self, x, params):
        omega = np.broadcast_to(params[..., 0], (len(x),))
        r2 = np.sum(x * x, axis=1)
        w2 = omega * omega
        small_w = w2 < self._EPS
        small_r = ~small_w & (r2 < self._EPS)
        ws = np.where(small_w, 1.0, omega)
        t = np.tan(ws / 2.0)
        dt = (1.0 + t * t) / 2.0                                         # dt/dω
        r = np.sqrt(np.where(small_w | small_r, 1.0, r2))
        a = 2.0 * t
        atn = np.arctan(a * r)
        q = 1.0 + a * a * r2
        F_main = atn / (r * ws)
        dF_dr2_main = (a * r / q - atn) / (2.0 * r2 * r * ws)
        dF_dw_main = -atn / (r * ws * ws) + 2.0 * dt / (q * ws)
        F_r = 2.0 * t / ws - 8.0 * r2 * t**3 / (3.0 * ws)
        dF_dr2_r = -8.0 * t**3 / (3.0 * ws)
        dF_dw_r = (2.0 * dt * ws - 2.0 * t) / (ws * ws) \
            - 8.0 * r2 * (3.0 * t * t * dt * ws - t**3) / (3.0 * ws * ws)
        F_w = w2 * r2 / 3.0 - w2 / 12.0 + 1.0
        dF_dr2_w = w2 / 3.0
        dF_dw_w = 2.0 * omega * r2 / 3.0 - omega / 6.0
        F = np.select([small_w, small_r], [F_w, F_r], F_main)
        dF_dr2 = np.select([small_w, small_r], [dF_dr2_w, dF_dr2_r], dF_dr2_main)
        dF_dw = np.select([small_w, small_r], [dF_dw_w, dF_dw_r], dF_dw_main)
        return x * F[:, None], _outer_radial(x, F, dF_dr2), (x * dF_dw[:, None])[:, :, None]


class Division(Module):
    """Division model (Fitzgibbon) with parameter k: the distorted point y satisfies
    x = y / (1 + k·|y|²), i.e. y = x·2 / (1 + sqrt(1 − 4·k·r²)).

    Where 1 − 4·k·r² < 0 (no real solution) the root is clamped at 1e-12, so values stay finite.
    """

    param_names = ("k",)

    def __call__(self, x, params):
        k = params[..., 0]
        r2 = np.sum(x * x, axis=1)
        q = np.sqrt(np.maximum(1.0 - 4.0 * k * r2, 1e-24))
        G = 2.0 / (1.0 + q)
        c = 4.0 / (q * (1.0 + q) ** 2)
        return x * G[:, None], _outer_radial(x, G, c * k), (x * (c * r2)[:, None])[:, :, None]

    def inverse(self, y, params):
        k = params[..., 0]
        return y / (1.0 + k * np.sum(y * y, axis=1))[:, None]
