"""The simulators' spatial pre-filter of (image, point) pairs gives exactly the exhaustive test's pairs."""

from __future__ import annotations

import numpy as np
import pytest

import colmap_rig.simulate.block as block
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.scene.types import CameraTable
from colmap_rig.simulate.block import Visibility, random_rotations, visible_pairs
from colmap_rig.simulate.forward_rig import forward_rig_block
from colmap_rig.simulate.maltese import maltese_block


def _exhaustive(cameras, image_camera, cam_from_world, points_in_world, visibility, normals=None, pairs=None,
                chunk_pairs=1_000_000):
    """visible_pairs testing every point in every image (the pairs passed explicitly: no pre-filter)."""
    if pairs is None:
        n_i, n_p = len(cam_from_world), len(points_in_world)
        pairs = (np.repeat(np.arange(n_i), n_p), np.tile(np.arange(n_p), n_i))
    return visible_pairs(cameras, image_camera, cam_from_world, points_in_world, visibility, normals, pairs,
                         chunk_pairs)


def _assert_same(found, expected):
    for a, b in zip(found, expected):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)      # bit for bit: same pairs, same order, same uv


def _assert_same_scene(a, b):
    for name in ("obs_image", "obs_point", "obs_keypoint", "obs_xy", "points_in_world", "point_color", "image_id"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_array_equal(a.rig_from_world.rotation, b.rig_from_world.rotation)
    np.testing.assert_array_equal(a.rig_from_world.translation, b.rig_from_world.translation)
    np.testing.assert_array_equal(a.sensor_from_rig.translation, b.sensor_from_rig.translation)


@pytest.mark.parametrize("make", [
    lambda: maltese_block(seed=4, num_strips=2, exposures_per_strip=8),
    lambda: maltese_block(seed=5, num_strips=3, exposures_per_strip=5, shared_camera=True, tilt_deg=40.0),
    lambda: forward_rig_block(seed=3, num_exposures=25, num_heads=6),
    lambda: forward_rig_block(seed=6, num_exposures=40, num_heads=4, max_range_m=12.0),
], ids=["maltese", "maltese-tilt40", "street6", "street4-range12"])
def test_blocks_equal_to_exhaustive_visibility(make, monkeypatch):
    filtered = make()
    monkeypatch.setattr(block, "visible_pairs", _exhaustive)
    exhaustive = make()
    _assert_same_scene(filtered.truth, exhaustive.truth)
    _assert_same_scene(filtered.observed, exhaustive.observed)
    assert filtered.metadata == exhaustive.metadata


def _cameras() -> CameraTable:
    models = ("PINHOLE", "SIMPLE_PINHOLE", "OPENCV", "PINHOLE")
    params = (np.array([800.0, 760.0, 330.0, 250.0]), np.array([500.0, 320.0, 240.0]),
              np.array([600.0, 610.0, 320.0, 240.0, -0.3, 0.1, 1e-3, -2e-3]),
              np.array([-700.0, 700.0, 300.0, 260.0]))      # a negative focal length mirrors the image
    return CameraTable(camera_id=np.arange(1, 5), model=models, width=np.array([640, 640, 640, 600]),
                       height=np.array([480, 480, 480, 520]), params=params)


def _scene(rng, n_images, n_points):
    """Cameras scattered about a cloud of points, looking roughly at its centre."""
    centres = rng.normal(0.0, 6.0, (n_images, 3))
    z = -centres / np.linalg.norm(centres, axis=1, keepdims=True)            # optical axes at the origin, jittered
    x = np.cross(np.array([0.0, 0.0, 1.0]), z)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    base = np.stack([x, np.cross(z, x), z], axis=1)
    R = random_rotations(rng, n_images, 15.0) @ base
    cam_from_world = Rigid(R, -np.einsum("nij,nj->ni", R, centres))
    points = rng.normal(0.0, 3.0, (n_points, 3))
    return cam_from_world, points


def _points_on_borders(rng, cameras, image_camera, cam_from_world, visibility, n):
    """Points whose pixels lie on the margin lines of random images (and at max_range / min_depth):
    rounding decides their visibility, and both paths must decide alike."""
    img = rng.integers(0, len(cam_from_world), n)
    cam = image_camera[img]
    m = visibility.margin_px
    w, h = cameras.width[cam].astype(float), cameras.height[cam].astype(float)
    u = np.where(rng.random(n) < 0.5, rng.choice([0.0, 1.0], n) * (w - 2 * m) + m, rng.uniform(m, w - m))
    v = np.where(rng.random(n) < 0.5, rng.choice([0.0, 1.0], n) * (h - 2 * m) + m, rng.uniform(m, h - m))
    rays = block.rays_in_cam(cameras, cam, np.column_stack([u, v]))
    depth = rng.choice([visibility.min_depth, 2.0, 5.0], n)[:, None]
    along = depth * rays
    if np.isfinite(visibility.max_range):
        far = rng.random(n) < 0.3
        along[far] = rays[far] / np.linalg.norm(rays[far], axis=1, keepdims=True) * visibility.max_range
    return cam_from_world[img].inverse().apply(along)


@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")      # the exhaustive path on inf points
@pytest.mark.parametrize("visibility", [
    Visibility(margin_px=4.0),
    Visibility(margin_px=0.0, min_depth=0.5, max_range=9.0, max_incidence_deg=80.0),
    Visibility(margin_px=-3.0, min_depth=0.0),               # no pyramid (z ≥ 0 only), the range ball alone
    Visibility(margin_px=2.0, min_depth=1.0, max_range=6.0),
], ids=["default", "range-incidence", "min-depth-0", "short-range"])
def test_visible_pairs_equal_to_exhaustive(visibility):
    rng = np.random.default_rng(11)
    cameras = _cameras()
    n_images = 37
    image_camera = rng.integers(0, len(cameras), n_images)
    cam_from_world, points = _scene(rng, n_images, 3000)
    border = _points_on_borders(rng, cameras, image_camera, cam_from_world, visibility, 2000)
    odd = np.array([[np.nan, 0.0, 0.0], [np.inf, 1.0, 2.0], [1e6, 0.0, 0.0], [0.0, 0.0, -np.inf]])
    points = np.concatenate([points, border, odd, points[:5]])                 # duplicates too
    points = points[rng.permutation(len(points))]
    normals = rng.normal(size=points.shape)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    for n in (None, normals):
        for chunk in (1_000_000, 777):
            found = visible_pairs(cameras, image_camera, cam_from_world, points, visibility, n, chunk_pairs=chunk)
            expected = _exhaustive(cameras, image_camera, cam_from_world, points, visibility, n)
            _assert_same(found, expected)
            assert len(found[0]) > 1000
    # the candidates alone, at one point per cell (spheres of radius ≈ 0: the planes and the ball decide)
    centres = cam_from_world.target_origin_in_source()
    visible = expected[0] * len(points) + expected[1]
    for per_cell in (1, 16):
        chunks = list(block._candidate_pairs(cameras, image_camera, cam_from_world, centres, points, visibility,
                                             1_000_000, per_cell))
        candidate = np.concatenate([ii * len(points) + pp for ii, pp in chunks])
        assert len(np.unique(candidate)) == len(candidate)
        assert np.all(np.isin(visible, candidate))


def test_visible_pairs_degenerate_inputs():
    cameras = _cameras()
    rng = np.random.default_rng(2)
    cam_from_world, points = _scene(rng, 5, 10)
    image_camera = np.zeros(5, dtype=np.int64)
    vis = Visibility()
    for pts in (np.zeros((0, 3)), np.zeros((7, 3)), np.full((3, 3), np.nan), points[:1]):
        _assert_same(visible_pairs(cameras, image_camera, cam_from_world, pts, vis),
                     _exhaustive(cameras, image_camera, cam_from_world, pts, vis))
