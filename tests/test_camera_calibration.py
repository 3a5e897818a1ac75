"""Calibrations (colmap_rig.camera.calibration) and the sensor modules: Jacobians against central
finite differences, project/residual round trips, closed forms of paper 001 eq. 10, affinity
placement, COLMAP parity, groups and admissible refine sets."""

import itertools

import numpy as np
import pytest

from colmap_rig.camera.calibration import (AFFINITIES, FORMULATIONS, ColmapCalibration,
                                           PhotogrammetricCalibration, admissible)
from colmap_rig.camera.models import get_model
from colmap_rig.camera.sensor_modules import (Affinity, PixelToSensor, SensorToPixel,
                                              SubtractPrincipalPoint)

W, H, S = 6000, 4000, 0.004          # 24 x 16 mm sensor, 4 µm pixels


def central_differences(f, x, steps):
    """∂f/∂x by central differences: f (N, a) -> (N, b), x (N, a), steps (a,) -> (N, b, a)."""
    cols = []
    for j, h in enumerate(steps):
        e = np.zeros(x.shape[1])
        e[j] = h
        cols.append((f(x + e) - f(x - e)) / (2 * h))
    return np.stack(cols, axis=2)


def assert_jacobian(J, J_fd, rtol=1e-6):
    """Columns agree to rtol of the column's largest entry."""
    assert J.shape == J_fd.shape
    scale = np.maximum(np.abs(J_fd).max(axis=(0, 1)), 1e-300)
    np.testing.assert_allclose(J / scale, J_fd / scale, rtol=0, atol=rtol)


def check_module(module, x, params):
    y, Jx, Jp = module(x, params)
    P = np.tile(params, (len(x), 1)).reshape(len(x), len(params))
    Jx_fd = central_differences(lambda z: module(z, params)[0], x, np.full(x.shape[1], 1e-6))
    assert_jacobian(Jx, Jx_fd)
    if len(params):
        Jp_fd = central_differences(lambda q: module(x, q)[0], P, np.full(len(params), 1e-6))
        assert_jacobian(Jp, Jp_fd)
    assert Jp.shape == (len(x), 2, len(params))
    y2, Jx2, Jp2 = module(x, P)                           # (N, q) params as (q,)
    np.testing.assert_array_equal(y, y2)
    np.testing.assert_array_equal(Jx, Jx2)
    np.testing.assert_array_equal(Jp, Jp2)
    np.testing.assert_allclose(module.inverse(y, params), x, rtol=0, atol=1e-12)
    return y


MODULES = [
    ("affinity", Affinity(), [0.012, -0.003]),
    ("pixel_to_sensor", PixelToSensor(S, W, H), []),
    ("sensor_to_pixel", SensorToPixel(S, W, H), []),
    ("subtract_principal_point", SubtractPrincipalPoint(), [0.11, -0.07]),
]


@pytest.mark.parametrize("name,module,params", MODULES, ids=[m[0] for m in MODULES])
def test_sensor_modules_finite_differences_and_inverses(name, module, params):
    rng = np.random.default_rng(10)
    x = rng.uniform(-12.0, 12.0, (30, 2)) if "pixel" not in name else rng.uniform(0, W, (30, 2))
    check_module(module, x, np.asarray(params, dtype=float))


def test_sensor_module_values():
    u = np.array([[0.5, 0.5], [3000.0, 2000.0], [5999.5, 3999.5]])
    xs = PixelToSensor(S, W, H)(u, np.zeros(0))[0]
    np.testing.assert_allclose(xs, [[-11.998, -7.998], [0.0, 0.0], [11.998, 7.998]], atol=1e-12)
    np.testing.assert_allclose(SensorToPixel(S, W, H)(xs, np.zeros(0))[0], u, atol=1e-9)
    a = Affinity()(np.array([[2.0, 3.0]]), np.array([0.1, 0.2]))[0]
    np.testing.assert_allclose(a, [[1.1 * 2 + 0.2 * 3, 3.0]])
    with pytest.raises(ValueError, match="pixel_size_mm"):
        PixelToSensor(0.0, W, H)


def params_for(cal):
    """Realistic parameters of a PhotogrammetricCalibration (names decide the values)."""
    backward = cal.formulation == "photogrammetric"
    values = {"c_mm": 24.3, "xp_mm": 0.11, "yp_mm": -0.07, "b1": 0.012, "b2": -0.003}
    values.update(dict(zip(("K1", "K2", "K3", "P1", "P2"),
                           (-2.1e-4, 3.3e-7, -1.2e-10, 1.1e-5, -2.3e-5) if backward else
                           (-0.11, 0.025, -0.004, 2.1e-4, -3.2e-4))))
    return np.array([values[n] for n in cal.param_names])


def points_in_cam(rng, n=40):
    """Points in front of the camera covering the 24 x 16 mm frame of a 24 mm lens."""
    xy = rng.uniform([-0.48, -0.32], [0.48, 0.32], (n, 2))
    z = rng.uniform(2.0, 30.0, n)
    return np.column_stack([xy * z[:, None], z])


CALIBRATIONS = list(itertools.product(FORMULATIONS, AFFINITIES, range(4), (0, 2)))


@pytest.mark.parametrize("formulation,affinity,radial,tangential", CALIBRATIONS,
                         ids=["-".join(map(str, c)) for c in CALIBRATIONS])
def test_photogrammetric_jacobians_and_round_trip(formulation, affinity, radial, tangential):
    cal = PhotogrammetricCalibration(formulation=formulation, pixel_size_mm=S, width=W, height=H,
                                     radial=radial, tangential=tangential, affinity=affinity)
    assert cal.num_params == 3 + radial + tangential + 2 * (affinity != "none")
    rng = np.random.default_rng(11)
    X = points_in_cam(rng)
    p = params_for(cal)
    uv = cal.project(X, p)
    r, J_point, J_params = cal.residual(X, uv, p)
    assert np.abs(r).max() < 1e-9
    # residuals away from zero: observations shifted by a few pixels
    observed = uv + rng.normal(0.0, 3.0, uv.shape)
    r, J_point, J_params = cal.residual(X, observed, p)
    assert r.shape == (len(X), 2) and np.abs(r).max() > 0.1
    J_fd = central_differences(lambda x: cal.residual(x, observed, p)[0], X, [1e-6] * 3)
    assert_jacobian(J_point, J_fd)
    P = np.tile(p, (len(X), 1))
    steps = 1e-5 * np.abs(p)                               # every parameter is non-zero
    J_fd = central_differences(lambda q: cal.residual(X, observed, q)[0], P, steps)
    assert_jacobian(J_params, J_fd)
    r2, _, J2 = cal.residual(X, observed, P)               # (N, P) params as (P,)
    np.testing.assert_array_equal(r2, r)
    np.testing.assert_array_equal(J2, J_params)
    rays = cal.unproject(uv, p)
    np.testing.assert_allclose(rays, X / X[:, 2:], rtol=0, atol=1e-12)


def brown(u, K, P):
    """D(u) of paper 001 eq. 8 in the Brown/DBAT convention, written out."""
    x, y = u[:, 0], u[:, 1]
    r2 = x * x + y * y
    radial = sum(k * r2 ** (i + 1) for i, k in enumerate(K))
    return np.column_stack([x + x * radial + P[0] * (r2 + 2 * x * x) + 2 * P[1] * x * y,
                            y + y * radial + 2 * P[0] * x * y + P[1] * (r2 + 2 * y * y)])


def affine(u, b1, b2):
    return np.column_stack([(1 + b1) * u[:, 0] + b2 * u[:, 1], u[:, 1]])


@pytest.mark.parametrize("formulation", FORMULATIONS)
def test_residual_closed_forms_of_models_2_3_4(formulation):
    """Eq. 10 written out: r2 = D(m), r3 = D(A(m)), r4 = A(D(m)) (and the forward analogues)."""
    rng = np.random.default_rng(12)
    X = points_in_cam(rng)
    observed = rng.uniform([0, 0], [W, H], (len(X), 2))
    for affinity in AFFINITIES:
        cal = PhotogrammetricCalibration(formulation=formulation, pixel_size_mm=S, width=W,
                                         height=H, affinity=affinity)
        p = params_for(cal)
        c, pp, K, P = p[0], p[1:3], p[3:6], p[6:8]
        b = p[8:10] if affinity != "none" else (0.0, 0.0)
        model = {"none": lambda u: brown(u, K, P),
                 "before_distortion": lambda u: brown(affine(u, *b), K, P),
                 "after_distortion": lambda u: affine(brown(u, K, P), *b)}[affinity]
        n = X[:, :2] / X[:, 2:]
        if formulation == "photogrammetric":
            m = S * (observed - [W / 2, H / 2]) - pp
            expected = (c * n - model(m)) / S
        else:
            expected = c / S * model(n) + [W / 2, H / 2] + pp / S - observed
        np.testing.assert_allclose(cal.residual(X, observed, p)[0], expected, rtol=1e-10,
                                   atol=1e-9)


@pytest.mark.parametrize("formulation", FORMULATIONS)
def test_affinity_placement_matters_only_with_nonzero_affinity(formulation):
    rng = np.random.default_rng(13)
    X = points_in_cam(rng)
    observed = rng.uniform([0, 0], [W, H], (len(X), 2))
    cals = {a: PhotogrammetricCalibration(formulation=formulation, pixel_size_mm=S, width=W,
                                          height=H, affinity=a) for a in AFFINITIES}
    p = params_for(cals["before_distortion"])
    r_before = cals["before_distortion"].residual(X, observed, p)[0]
    r_after = cals["after_distortion"].residual(X, observed, p)[0]
    assert np.abs(r_before - r_after).max() > 0.05           # px, with b1 = 0.012
    p0 = p.copy()
    p0[8:] = 0.0
    r_none = cals["none"].residual(X, observed, p0[:8])[0]
    for a in ("before_distortion", "after_distortion"):
        np.testing.assert_allclose(cals[a].residual(X, observed, p0)[0], r_none, rtol=0,
                                   atol=1e-9)


def test_computer_vision_model_2_equals_opencv_with_p1_p2_swapped():
    cal = PhotogrammetricCalibration(formulation="computer_vision", pixel_size_mm=S, width=W,
                                     height=H, radial=2, tangential=2)
    p = params_for(cal)                                      # c, xp, yp, K1, K2, P1, P2
    c, xp, yp, K1, K2, P1, P2 = p
    opencv = np.array([c / S, c / S, W / 2 + xp / S, H / 2 + yp / S, K1, K2, P2, P1])
    rng = np.random.default_rng(14)
    X = points_in_cam(rng)
    np.testing.assert_allclose(cal.project(X, p), get_model("OPENCV").project(X, opencv)[0],
                               rtol=0, atol=1e-9)


def test_colmap_calibration_residual_and_groups():
    cal = ColmapCalibration("OPENCV", 640, 480)
    q = np.array([500.0, 520.0, 321.0, 239.0, -0.12, 0.03, 1e-3, -2e-3])
    rng = np.random.default_rng(15)
    X = np.column_stack([rng.uniform(-0.5, 0.5, (20, 2)), np.ones(20)]) * rng.uniform(1, 9, (20, 1))
    observed = rng.uniform([0, 0], [640, 480], (20, 2))
    r, J_point, J_params = cal.residual(X, observed, q)
    uv, Jx, Jp = get_model("OPENCV").project(X, q)
    np.testing.assert_array_equal(r, uv - observed)
    np.testing.assert_array_equal(J_point, Jx)
    np.testing.assert_array_equal(J_params, Jp)
    np.testing.assert_array_equal(cal.project(X, q), uv)
    assert cal.groups["focal"] == (0, 1) and cal.groups["principal_point"] == (2, 3)
    assert cal.groups["radial"] == (4, 5) and cal.groups["tangential"] == (6, 7)
    assert cal.groups["extra"] == (4, 5, 6, 7) and cal.groups["k2"] == (5,)
    assert cal.param_units == ("px",) * 4 + ("1",) * 4
    full = ColmapCalibration("FULL_OPENCV", 640, 480)
    assert full.groups["radial"] == (4, 5, 8, 9, 10, 11) and full.groups["tangential"] == (6, 7)
    simple = ColmapCalibration("SIMPLE_RADIAL", 640, 480)
    assert simple.groups["focal"] == (0,) and simple.groups["radial"] == (3,)
    assert "tangential" not in simple.groups
    fisheye = ColmapCalibration("RAD_TAN_THIN_PRISM_FISHEYE", 640, 480)
    assert fisheye.groups["radial"] == tuple(range(4, 10))
    assert fisheye.groups["tangential"] == (10, 11)
    assert fisheye.groups["thin_prism"] == (12, 13, 14, 15)
    assert ColmapCalibration("FOV", 640, 480).groups["omega"] == (4,)
    assert ColmapCalibration("EUCM", 640, 480).groups["extra"] == (4, 5)


def test_photogrammetric_names_units_groups():
    cal = PhotogrammetricCalibration(formulation="photogrammetric", pixel_size_mm=S, width=W,
                                     height=H, affinity="before_distortion")
    assert cal.param_names == ("c_mm", "xp_mm", "yp_mm", "K1", "K2", "K3", "P1", "P2", "b1", "b2")
    assert cal.param_units == ("mm",) * 3 + ("mm^-2", "mm^-4", "mm^-6", "mm^-1", "mm^-1", "1", "1")
    assert cal.name == "photogrammetric(radial=3, tangential=2, affinity=before_distortion)"
    assert cal.groups["focal"] == (0,) and cal.groups["principal_point"] == (1, 2)
    assert cal.groups["radial"] == (3, 4, 5) and cal.groups["tangential"] == (6, 7)
    assert cal.groups["b1"] == (8,) and cal.groups["b2"] == (9,)
    cv = PhotogrammetricCalibration(formulation="computer_vision", pixel_size_mm=S, width=W,
                                    height=H, radial=1, tangential=0)
    assert cv.param_names == ("c_mm", "xp_mm", "yp_mm", "K1") and cv.param_units[3] == "1"
    with pytest.raises(ValueError, match="affinity="):
        PhotogrammetricCalibration(formulation="photogrammetric", pixel_size_mm=S, width=W,
                                   height=H, affinity="between")
    with pytest.raises(ValueError, match="formulation="):
        PhotogrammetricCalibration(formulation="forward", pixel_size_mm=S, width=W, height=H)
    with pytest.raises(ValueError, match=r"observed_px.shape"):
        cal.residual(np.ones((3, 3)), np.ones((2, 2)), params_for(cal))
    with pytest.raises(ValueError, match=r"params.shape"):
        cal.project(np.ones((3, 3)), np.ones(4))


def test_admissible():
    none = PhotogrammetricCalibration(formulation="photogrammetric", pixel_size_mm=S, width=W,
                                      height=H)
    assert admissible(none, ["focal", "principal_point", "radial", "P1"]) == []
    with pytest.raises(ValueError, match=r"'b1'.*affinity='none'"):
        admissible(none, ["focal", "b1"])
    with pytest.raises(ValueError, match=r"'k1'.*not a group or parameter.*known names: focal"):
        admissible(none, ["k1"])
    with pytest.raises(ValueError, match="is a string"):
        admissible(none, "focal")
    no_radial = PhotogrammetricCalibration(formulation="computer_vision", pixel_size_mm=S,
                                           width=W, height=H, radial=0)
    with pytest.raises(ValueError, match="radial=0"):
        admissible(no_radial, ["radial"])
    affine_cam = PhotogrammetricCalibration(formulation="photogrammetric", pixel_size_mm=S,
                                            width=W, height=H, affinity="after_distortion")
    assert admissible(affine_cam, ["focal", "b1"]) == []
    warnings = admissible(affine_cam, ["affinity"])
    assert len(warnings) == 1 and "b2 (skew) has no COLMAP counterpart" in warnings[0]
    colmap = ColmapCalibration("SIMPLE_RADIAL", 640, 480)
    assert admissible(colmap, ["focal", "k", "extra"]) == []
    with pytest.raises(ValueError, match="COLMAP models have no affinity"):
        admissible(colmap, ["b1"])
    with pytest.raises(ValueError, match=r"'k2'.*known names: focal, principal_point"):
        admissible(colmap, ["k2"])
