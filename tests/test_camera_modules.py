"""Modules and chains of colmap_rig.camera: Jacobians against central finite differences,
inverses, parameter broadcasting, chain composition."""

import numpy as np
import pytest

from colmap_rig.camera.chain import Chain, Step
from colmap_rig.camera.distortion import (Displace, Division, FieldOfView, RadialTerm,
                                          RationalRadialTerm, TangentialTerm, ThinPrismTerm)
from colmap_rig.camera.modules import (EquidistantProjection, FocalScaling, FocalScaling2,
                                       PinholeProjection, PrincipalPoint, UnifiedProjection)

H = 1e-6


def fd_jacobians(f, x, params):
    """Central differences of f(x, params)[0] wrt x (N, a) and params (N, q)."""
    n, a = x.shape
    q = params.shape[1]
    y0 = f(x, params)[0]
    Jx = np.zeros((n, y0.shape[1], a))
    Jp = np.zeros((n, y0.shape[1], q))
    for j in range(a):
        e = np.zeros(a)
        e[j] = H
        Jx[:, :, j] = (f(x + e, params)[0] - f(x - e, params)[0]) / (2 * H)
    for j in range(q):
        e = np.zeros(q)
        e[j] = H
        Jp[:, :, j] = (f(x, params + e)[0] - f(x, params - e)[0]) / (2 * H)
    return Jx, Jp


def check_fd(f, x, params, rtol=1e-6):
    y, Jx, Jp = f(x, params)
    Jx_fd, Jp_fd = fd_jacobians(f, x, params)
    assert Jx.shape == Jx_fd.shape and Jp.shape == Jp_fd.shape
    scale = 1.0 + np.abs(Jx_fd).max()
    np.testing.assert_allclose(Jx, Jx_fd, rtol=rtol, atol=rtol * scale)
    scale = 1.0 + np.abs(Jp_fd).max() if Jp_fd.size else 1.0
    np.testing.assert_allclose(Jp, Jp_fd, rtol=rtol, atol=rtol * scale)
    return y


def points_3d(rng, n=40, max_angle=1.2):
    ang = rng.uniform(0.0, max_angle, n)
    az = rng.uniform(0.0, 2 * np.pi, n)
    d = np.stack([np.sin(ang) * np.cos(az), np.sin(ang) * np.sin(az), np.cos(ang)], axis=1)
    return d * rng.uniform(0.5, 20.0, (n, 1))


def points_2d(rng, n=40, radius=0.8):
    return rng.uniform(-radius, radius, (n, 2))


CASES = [
    ("pinhole", PinholeProjection(), [], 3),
    ("equidistant", EquidistantProjection(), [], 3),
    ("unified", UnifiedProjection(), [0.6, 1.1], 3),
    ("focal", FocalScaling(), [512.0], 2),
    ("focal2", FocalScaling2(), [512.0, 498.0], 2),
    ("principal_point", PrincipalPoint(), [320.5, 240.25], 2),
    ("radial1", RadialTerm(1), [-0.12], 2),
    ("radial3", RadialTerm(3), [-0.12, 0.03, -0.004], 2),
    ("radial6", RadialTerm(6), [0.02, -0.005, 0.001, -5e-4, 2e-4, -1e-4], 2),
    ("rational", RationalRadialTerm(), [-0.1, 0.03, 0.01, 0.05, 0.01, 0.002], 2),
    ("tangential", TangentialTerm(), [1e-3, -2e-3], 2),
    ("thin_prism1", ThinPrismTerm(1), [7e-4, -4e-4], 2),
    ("thin_prism2", ThinPrismTerm(2), [7e-4, 3e-4, -4e-4, 2e-4], 2),
    ("displace", Displace(RadialTerm(2), TangentialTerm()), [-0.1, 0.03, 1e-3, -2e-3], 2),
    ("fov", FieldOfView(), [0.9], 2),
    ("division", Division(), [-0.15], 2),
]


@pytest.mark.parametrize("name,module,params,dim", CASES, ids=[c[0] for c in CASES])
def test_module_jacobians_finite_differences(name, module, params, dim):
    rng = np.random.default_rng(1)
    x = points_3d(rng) if dim == 3 else points_2d(rng)
    p = np.tile(np.asarray(params, dtype=float), (len(x), 1)).reshape(len(x), len(params))
    y = check_fd(module, x, p)
    assert y.shape == (len(x), module.out_dim)
    # (q,) params broadcast like (N, q)
    y1, Jx1, Jp1 = module(x, np.asarray(params, dtype=float))
    y2, Jx2, Jp2 = module(x, p)
    np.testing.assert_array_equal(y1, y2)
    np.testing.assert_array_equal(Jx1, Jx2)
    np.testing.assert_array_equal(Jp1, Jp2)
    assert Jp1.shape == (len(x), module.out_dim, module.num_params)


def test_module_values_against_closed_forms():
    rng = np.random.default_rng(2)
    x = points_2d(rng)
    u, v = x[:, 0], x[:, 1]
    r2 = u * u + v * v
    k1, k2, p1, p2 = -0.1, 0.03, 1e-3, -2e-3
    y = Displace(RadialTerm(2), TangentialTerm())(x, np.array([k1, k2, p1, p2]))[0]
    radial = 1 + k1 * r2 + k2 * r2 * r2
    np.testing.assert_allclose(y[:, 0], u * radial + 2 * p1 * u * v + p2 * (r2 + 2 * u * u))
    np.testing.assert_allclose(y[:, 1], v * radial + p1 * (r2 + 2 * v * v) + 2 * p2 * u * v)
    X = points_3d(rng)
    m = EquidistantProjection()(X, np.zeros(0))[0]
    theta = np.arctan2(np.hypot(X[:, 0], X[:, 1]), X[:, 2])
    np.testing.assert_allclose(np.linalg.norm(m, axis=1), theta, rtol=1e-14)
    np.testing.assert_allclose(m[:, 0] * X[:, 1], m[:, 1] * X[:, 0], atol=1e-13)


def test_fov_branches_jacobians():
    rng = np.random.default_rng(3)
    near = points_2d(rng, radius=0.005)                      # r² < 1e-4 branch
    far = points_2d(rng, radius=0.8)
    fov = FieldOfView()
    for x in (near, far):
        for omega in (0.9, 0.005):                           # ω² ≥ 1e-4 and < 1e-4 branches
            check_fd(fov, x, np.full((len(x), 1), omega))
    # the small-r series stays close to the closed form where it takes over
    x, omega = np.array([[0.0099, 0.0]]), 0.9
    exact = np.arctan(2 * 0.0099 * np.tan(omega / 2)) / (0.0099 * omega)
    np.testing.assert_allclose(fov(x, np.array([omega]))[0], x * exact, rtol=1e-7)
    # the small-ω branch is COLMAP's expression (agreement with pycolmap: test_camera_models)
    x, omega = np.array([[0.5, 0.3]]), 0.0099
    colmap = 1 + omega**2 * 0.34 / 3 - omega**2 / 12
    np.testing.assert_allclose(fov(x, np.array([omega]))[0], x * colmap, rtol=1e-15)


def test_equidistant_small_radius_and_behind_camera():
    rng = np.random.default_rng(4)
    axis = np.column_stack([rng.uniform(-1e-7, 1e-7, (20, 2)), rng.uniform(1, 5, 20)])
    check_fd(EquidistantProjection(), axis, np.zeros((20, 0)))
    behind = np.column_stack([rng.uniform(-1, 1, (20, 2)), rng.uniform(-3, -0.1, 20)])
    m = check_fd(EquidistantProjection(), behind, np.zeros((20, 0)))
    assert np.all(np.linalg.norm(m, axis=1) > np.pi / 2)
    on_axis = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, -2.0], [0.0, 0.0, 0.0]])
    for out in EquidistantProjection()(on_axis, np.zeros(0)):
        assert np.all(np.isfinite(out))


def test_pinhole_finite_at_and_behind_plane():
    x = np.array([[1.0, 2.0, 0.0], [1.0, 2.0, -2.0], [0.0, 0.0, 0.0]])
    y, Jx, _ = PinholeProjection()(x, np.zeros(0))
    assert np.all(np.isfinite(y)) and np.all(np.isfinite(Jx))
    np.testing.assert_allclose(y[1], [-0.5, -1.0])


@pytest.mark.parametrize("name,module,params,dim", [c for c in CASES if c[3] == 2],
                         ids=[c[0] for c in CASES if c[3] == 2])
def test_module_inverse(name, module, params, dim):
    if isinstance(module, (RadialTerm, RationalRadialTerm, TangentialTerm, ThinPrismTerm)):
        module = Displace(module)               # terms are displacements; invert the point map
    rng = np.random.default_rng(5)
    x = points_2d(rng, radius=0.6)
    p = np.asarray(params, dtype=float)
    y = module(x, p)[0]
    np.testing.assert_allclose(module.inverse(y, p), x, rtol=0, atol=1e-13)


def test_projection_inverses_give_rays():
    rng = np.random.default_rng(6)
    X = points_3d(rng, max_angle=1.5)
    for module, params in ((PinholeProjection(), np.zeros(0)),
                           (EquidistantProjection(), np.zeros(0)),
                           (UnifiedProjection(), np.array([0.6, 1.1]))):
        ray = module.inverse(module(X, params)[0], params)
        cross = np.cross(ray, X)
        assert np.abs(cross).max() < 1e-12 * np.abs(X).max() * np.abs(ray).max()
        assert np.all(np.sum(ray * X, axis=1) > 0)


def test_chain_rule_against_finite_differences_and_parameter_order():
    chain = Chain([Step(PinholeProjection()),
                   Step(Displace(RadialTerm(2), TangentialTerm()), (5, 4, 6, 7)),
                   Step(FocalScaling2(), (0, 1)), Step(PrincipalPoint(), (2, 3))])
    assert chain.num_params == 8
    rng = np.random.default_rng(7)
    X = points_3d(rng, max_angle=0.6)
    params = np.array([500.0, 520.0, 320.0, 240.0, 0.03, -0.1, 1e-3, -2e-3])
    y = check_fd(chain, X, np.tile(params, (len(X), 1)))
    m = X[:, :2] / X[:, 2:]
    expected = Displace(RadialTerm(2), TangentialTerm())(m, params[[5, 4, 6, 7]])[0]
    np.testing.assert_allclose(y, expected * params[:2] + params[2:4], rtol=1e-14)


def test_chain_order_swap_is_one_line():
    """Radial and tangential at the same point vs one after the other differ, and each
    matches its own composition."""
    rng = np.random.default_rng(8)
    m = points_2d(rng)
    p = np.array([-0.2, 0.05, 5e-3, -4e-3])
    together = Chain([Step(Displace(RadialTerm(2), TangentialTerm()), (0, 1, 2, 3))])
    sequential = Chain([Step(Displace(RadialTerm(2)), (0, 1)),
                        Step(Displace(TangentialTerm()), (2, 3))])
    y_t = check_fd(together, m, np.tile(p, (len(m), 1)))
    y_s = check_fd(sequential, m, np.tile(p, (len(m), 1)))
    radial = Displace(RadialTerm(2))(m, p[:2])[0]
    np.testing.assert_allclose(y_s, Displace(TangentialTerm())(radial, p[2:])[0], rtol=1e-14)
    assert np.abs(y_t - y_s).max() > 1e-5
    np.testing.assert_allclose(sequential.inverse(y_s, p), m, atol=1e-13)


def test_chain_rejects_bad_definitions():
    with pytest.raises(ValueError, match="takes 2 parameters"):
        Step(PrincipalPoint(), (0,))
    with pytest.raises(ValueError, match="each once"):
        Chain([Step(FocalScaling(), (0,)), Step(PrincipalPoint(), (0, 2))])
    with pytest.raises(ValueError, match="takes 3-vectors"):
        Chain([Step(FocalScaling(), (0,)), Step(PinholeProjection())])
