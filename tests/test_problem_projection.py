"""Fused pinhole-family kernel: finite differences, closed form, and equality with the generic chain."""

import numpy as np
import pytest

from colmap_rig.problem.projection import FUSED_MODELS, project_fused

PARAMS = {
    "SIMPLE_PINHOLE": [500.0, 320.0, 240.0],
    "PINHOLE": [500.0, 520.0, 320.0, 240.0],
    "SIMPLE_RADIAL": [500.0, 320.0, 240.0, -0.08],
    "RADIAL": [500.0, 320.0, 240.0, -0.08, 0.02],
}


def _points(rng, n=50):
    return np.column_stack([rng.uniform(-1, 1, (n, 2)), rng.uniform(1.0, 3.0, n)])


@pytest.mark.parametrize("model", FUSED_MODELS)
def test_fused_jacobian_matches_finite_differences(model):
    rng = np.random.default_rng(1)
    p = _points(rng)
    params = np.tile(PARAMS[model], (len(p), 1))
    _, J = project_fused(model, p, params)
    h = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        num = (project_fused(model, p + e, params)[0] - project_fused(model, p - e, params)[0]) / (2 * h)
        np.testing.assert_allclose(J[:, :, k], num, rtol=1e-7, atol=1e-6)


def test_fused_simple_radial_closed_form():
    p = np.array([[0.3, -0.2, 2.0]])
    f, cx, cy, k = PARAMS["SIMPLE_RADIAL"]
    u, v = 0.15, -0.1
    d = 1 + k * (u * u + v * v)
    uv, J = project_fused("SIMPLE_RADIAL", p, np.array([PARAMS["SIMPLE_RADIAL"]]), jacobian=False)
    np.testing.assert_allclose(uv[0], [f * d * u + cx, f * d * v + cy], rtol=1e-14)
    assert J is None


@pytest.mark.parametrize("model", ["PINHOLE", "SIMPLE_RADIAL", "SIMPLE_PINHOLE", "RADIAL"])
def test_fused_equals_generic_chain(model):
    models = pytest.importorskip("colmap_rig.camera.models")
    try:
        generic = models.get_model(model)
    except ValueError:
        pytest.skip(f"{model} not in camera.models yet")
    rng = np.random.default_rng(2)
    p = _points(rng)
    params = np.tile(PARAMS[model], (len(p), 1))
    uv_g, J_g, _ = generic.project(p, params)
    uv_f, J_f = project_fused(model, p, params)
    np.testing.assert_allclose(uv_f, uv_g, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(J_f, J_g, rtol=1e-10, atol=1e-9)
