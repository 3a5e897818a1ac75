"""COLMAP camera models: parity with pycolmap, Jacobians against finite differences,
unproject/project round trips, unsupported models."""

import numpy as np
import pycolmap
import pytest

from colmap_rig.camera.models import (SUPPORTED_MODELS, UnsupportedCameraModel, get_model)

WIDTH, HEIGHT = 640, 480
H = 1e-6

# realistic non-zero distortion for every model (COLMAP parameter order)
PARAMS = {
    "SIMPLE_PINHOLE": [500, 320, 240],
    "PINHOLE": [500, 520, 321, 239],
    "SIMPLE_RADIAL": [500, 320, 240, -0.12],
    "RADIAL": [500, 320, 240, -0.12, 0.03],
    "OPENCV": [500, 520, 321, 239, -0.12, 0.03, 1e-3, -2e-3],
    "FULL_OPENCV": [500, 520, 321, 239, -0.12, 0.03, 1e-3, -2e-3, 0.01, 0.05, 0.01, 2e-3],
    "FOV": [500, 520, 321, 239, 0.9],
    "SIMPLE_DIVISION": [500, 320, 240, -0.15],
    "DIVISION": [500, 520, 321, 239, -0.15],
    "SIMPLE_FISHEYE": [250, 320, 240],
    "FISHEYE": [250, 255, 321, 239],
    "SIMPLE_RADIAL_FISHEYE": [250, 320, 240, 0.03],
    "RADIAL_FISHEYE": [250, 320, 240, 0.03, -0.006],
    "OPENCV_FISHEYE": [250, 255, 321, 239, 0.03, -0.006, 1e-3, -5e-4],
    "THIN_PRISM_FISHEYE": [250, 255, 321, 239, 0.03, -0.006, 2e-3, -3e-3, 1e-3, -5e-4,
                           1.5e-3, -1e-3],
    "RAD_TAN_THIN_PRISM_FISHEYE": [250, 255, 321, 239, 0.03, -0.006, 1e-3, -1e-4, 1e-5, -1e-6,
                                   2e-3, -3e-3, 1.5e-3, -1e-3, 5e-4, 3e-4],
    "EUCM": [300, 310, 321, 239, 0.6, 1.1],
}
# a second set per family exercising other branches (FOV below ω² = 1e-4)
EXTRA = [("FOV", [500, 520, 321, 239, 0.005]),
         ("OPENCV", [500, 520, 321, 239, 0.2, -0.05, -3e-3, 4e-3]),
         ("EUCM", [300, 310, 321, 239, 0.4, 0.8])]
CASES = [(name, PARAMS[name]) for name in SUPPORTED_MODELS] + EXTRA
IDS = [f"{name}-{i}" for i, (name, _) in enumerate(CASES)]


def directions(rng, n, max_angle):
    """Points (n, 3) in front of the camera up to ``max_angle`` off the axis, plus a few
    within 0.005 rad of it, at random depths."""
    ang = np.concatenate([rng.uniform(0.0, max_angle, n - 5), rng.uniform(0.0, 0.005, 5)])
    az = rng.uniform(0.0, 2 * np.pi, n)
    d = np.stack([np.sin(ang) * np.cos(az), np.sin(ang) * np.sin(az), np.cos(ang)], axis=1)
    return d * rng.uniform(0.5, 30.0, (n, 1))


def max_angle(model):
    return 0.7 if model.perspective else 1.45          # fisheye models: up to 83°


def test_every_pycolmap_model_is_covered():
    names = set(pycolmap.CameraModelId.__members__) - {"INVALID", "EQUIRECTANGULAR"}
    assert names == set(SUPPORTED_MODELS)


@pytest.mark.parametrize("name", SUPPORTED_MODELS)
def test_param_names_match_pycolmap(name):
    cam = pycolmap.Camera(model=name, width=WIDTH, height=HEIGHT)
    model = get_model(name)
    assert model.param_names == tuple(s.strip() for s in cam.params_info.split(","))
    assert model.num_params == len(PARAMS[name])


@pytest.mark.parametrize("name,params", CASES, ids=IDS)
def test_project_matches_pycolmap(name, params):
    model = get_model(name)
    params = np.asarray(params, dtype=float)
    rng = np.random.default_rng(10)
    X = directions(rng, 300, max_angle(model))
    cam = pycolmap.Camera(model=name, width=WIDTH, height=HEIGHT, params=params)
    uv, J_point, J_params = model.project(X, params)
    assert uv.shape == (300, 2) and J_point.shape == (300, 2, 3)
    assert J_params.shape == (300, 2, model.num_params)
    np.testing.assert_allclose(uv, cam.img_from_cam(X), rtol=0, atol=1e-9)


@pytest.mark.parametrize("name,params", CASES, ids=IDS)
def test_project_jacobians_finite_differences(name, params):
    model = get_model(name)
    params = np.asarray(params, dtype=float)
    rng = np.random.default_rng(11)
    X = directions(rng, 40, max_angle(model))
    _, J_point, J_params = model.project(X, params)
    for j in range(3):
        e = np.zeros(3)
        e[j] = H * np.abs(X).max()
        fd = (model.project(X + e, params)[0] - model.project(X - e, params)[0]) / (2 * e[j])
        np.testing.assert_allclose(J_point[:, :, j], fd, rtol=1e-6,
                                   atol=1e-6 * np.abs(fd).max())
    for j in range(model.num_params):
        e = np.zeros(model.num_params)
        e[j] = H * max(1.0, abs(params[j]))
        fd = (model.project(X, params + e)[0] - model.project(X, params - e)[0]) / (2 * e[j])
        np.testing.assert_allclose(J_params[:, :, j], fd, rtol=1e-6,
                                   atol=1e-6 * max(1.0, np.abs(fd).max()))
        assert np.abs(J_params[:, :, j]).max() > 0          # every parameter acts


@pytest.mark.parametrize("name,params", CASES, ids=IDS)
def test_unproject_project_round_trips(name, params):
    model = get_model(name)
    params = np.asarray(params, dtype=float)
    rng = np.random.default_rng(12)
    X = directions(rng, 200, max_angle(model))
    uv = model.project(X, params)[0]
    ray = model.unproject(uv, params)
    if model.perspective:
        np.testing.assert_allclose(ray, X / X[:, 2:], rtol=0, atol=1e-9)
    else:
        np.testing.assert_allclose(ray, X / np.linalg.norm(X, axis=1, keepdims=True),
                                   rtol=0, atol=1e-9)
    # pixels over the image (inside the image circle for fisheye models)
    uv = np.column_stack([rng.uniform(0, WIDTH, 200), rng.uniform(0, HEIGHT, 200)])
    back = model.project(model.unproject(uv, params), params)[0]
    np.testing.assert_allclose(back, uv, rtol=0, atol=1e-9)


@pytest.mark.parametrize("name", [n for n in SUPPORTED_MODELS if get_model(n).perspective])
def test_unproject_matches_pycolmap(name):
    model = get_model(name)
    params = np.asarray(PARAMS[name], dtype=float)
    cam = pycolmap.Camera(model=name, width=WIDTH, height=HEIGHT, params=params)
    rng = np.random.default_rng(13)
    uv = np.column_stack([rng.uniform(0, WIDTH, 100), rng.uniform(0, HEIGHT, 100)])
    ray = model.unproject(uv, params)
    np.testing.assert_allclose(ray[:, 2], 1.0)
    np.testing.assert_allclose(ray[:, :2], cam.cam_from_img(uv), rtol=0, atol=1e-9)


@pytest.mark.parametrize("name", SUPPORTED_MODELS)
def test_per_point_params_and_behind_camera(name):
    model = get_model(name)
    params = np.asarray(PARAMS[name], dtype=float)
    rng = np.random.default_rng(14)
    X = directions(rng, 30, max_angle(model))
    out_shared = model.project(X, params)
    out_each = model.project(X, np.tile(params, (30, 1)))
    for a, b in zip(out_shared, out_each):
        np.testing.assert_allclose(a, b, rtol=1e-15, atol=0)
    behind = np.column_stack([rng.uniform(-2, 2, (10, 2)), rng.uniform(-5, 0, 10)])
    behind[0] = [0.3, -0.2, 0.0]
    for out in model.project(behind, params):
        assert np.all(np.isfinite(out))


def test_unsupported_models():
    for name in ("EQUIRECTANGULAR", "INVALID", "opencv", "BROWN"):
        with pytest.raises(UnsupportedCameraModel, match=f"'{name}' is not supported.*OPENCV"):
            get_model(name)
    assert issubclass(UnsupportedCameraModel, ValueError)


def test_shape_errors():
    model = get_model("OPENCV")
    params = np.asarray(PARAMS["OPENCV"], dtype=float)
    with pytest.raises(ValueError, match=r"points_in_cam.shape=\(5, 2\) but expected \(N,3\)"):
        model.project(np.zeros((5, 2)), params)
    with pytest.raises(ValueError, match=r"params.shape=\(7,\)"):
        model.project(np.ones((5, 3)), params[:7])
    with pytest.raises(ValueError, match=r"params.shape=\(4, 8\)"):
        model.project(np.ones((5, 3)), np.tile(params, (4, 1)))
    with pytest.raises(ValueError, match=r"uv.shape=\(5, 3\)"):
        model.unproject(np.zeros((5, 3)), params)


@pytest.mark.parametrize("name", ["SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL",
                                  "OPENCV"])
def test_fused_kernels_equal_chains(name):
    model = get_model(name)
    assert model.kernel is not None
    params = np.asarray(PARAMS[name], dtype=float)
    rng = np.random.default_rng(15)
    X = np.concatenate([directions(rng, 100, 0.9),
                        np.column_stack([rng.uniform(-2, 2, (5, 2)), rng.uniform(-5, 0, 5)])])
    for p in (params, params * rng.uniform(0.9, 1.1, (len(X), len(params)))):
        for fused, generic in zip(model.kernel(X, p), model.chain(X, p)):
            assert fused.shape == generic.shape
            np.testing.assert_allclose(fused, generic, rtol=1e-12,
                                       atol=1e-12 * np.abs(generic).max())


@pytest.mark.parametrize("name", [n for n in SUPPORTED_MODELS
                                  if not get_model(n).perspective and n != "EUCM"])
def test_fisheye_beyond_90_degrees(name):
    """Equidistant models continue past the image plane (θ up to 115°): the Jacobians and
    the round trip hold there too."""
    model = get_model(name)
    params = np.asarray(PARAMS[name], dtype=float)
    rng = np.random.default_rng(16)
    ang = rng.uniform(1.6, 2.0, 30)        # where these distortions stay monotonic in θ
    az = rng.uniform(0.0, 2 * np.pi, 30)
    X = np.stack([np.sin(ang) * np.cos(az), np.sin(ang) * np.sin(az), np.cos(ang)], axis=1) * 3.0
    uv, J_point, J_params = model.project(X, params)
    for j in range(3):
        e = np.zeros(3)
        e[j] = H
        fd = (model.project(X + e, params)[0] - model.project(X - e, params)[0]) / (2 * H)
        np.testing.assert_allclose(J_point[:, :, j], fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())
    ray = model.unproject(uv, params)
    np.testing.assert_allclose(ray, X / 3.0, rtol=0, atol=1e-9)
