"""Linear ray triangulation: exact on noise-free rays, degenerate tracks flagged."""

import numpy as np
import pytest

from colmap_rig.geometry import so3
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.geometry.triangulation import max_intersection_angle, triangulate_rays


def _cameras_looking_at_origin(rng, n, distance=10.0):
    """n poses cam_from_world whose +z axis points at the origin from random directions (upper hemisphere)."""
    centres = rng.normal(size=(n, 3))
    centres[:, 2] = np.abs(centres[:, 2]) + 0.5
    centres *= distance / np.linalg.norm(centres, axis=1, keepdims=True)
    z = -centres / np.linalg.norm(centres, axis=1, keepdims=True)
    x = np.cross(rng.normal(size=(n, 3)), z)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)                      # rows: camera axes in the world
    return Rigid(R, -np.einsum("nij,nj->ni", R, centres))


def _rays(cam_from_world, image, points, track):
    """Rays (L, 3) with z = 1 from the images to the points."""
    x = cam_from_world[image].apply(points[track])
    return x / x[:, 2:]


def test_recovers_points_exactly_from_noise_free_rays():
    rng = np.random.default_rng(0)
    cams = _cameras_looking_at_origin(rng, 8)
    points = rng.uniform(-2, 2, (50, 3))
    # each point seen by a random subset of 2..8 images
    image, track = [], []
    for p in range(len(points)):
        sel = rng.choice(8, size=rng.integers(2, 9), replace=False)
        image += list(sel)
        track += [p] * len(sel)
    image, track = np.array(image), np.array(track)
    perm = rng.permutation(len(track))                   # rows in any order
    image, track = image[perm], track[perm]
    rays = _rays(cams, image, points, track)
    rays *= rng.uniform(0.1, 5.0, (len(rays), 1))        # any ray length
    xyz, ok = triangulate_rays(cams[image], rays, track, len(points))
    assert ok.all()
    np.testing.assert_allclose(xyz, points, atol=1e-10)


def test_large_coordinates():
    """Points and centres 4e6 from the origin: exact to 1e-6 (UTM-like coordinates)."""
    rng = np.random.default_rng(1)
    cams = _cameras_looking_at_origin(rng, 4)
    shift = np.array([5e5, 4e6, 300.0])
    moved = Rigid(cams.rotation, cams.translation - np.einsum("nij,j->ni", cams.rotation, shift))
    points = rng.uniform(-1, 1, (5, 3)) + shift
    image = np.tile(np.arange(4), 5)
    track = np.repeat(np.arange(5), 4)
    xyz, ok = triangulate_rays(moved[image], _rays(moved, image, points, track), track, 5)
    assert ok.all()
    np.testing.assert_allclose(xyz, points, rtol=0, atol=1e-6)


def test_degenerate_tracks_are_reported():
    rng = np.random.default_rng(2)
    cams = _cameras_looking_at_origin(rng, 3)
    target = np.array([[0.1, 0.2, 0.3]])
    # point 0: good, seen by three images
    rays0 = _rays(cams, np.arange(3), target, np.zeros(3, dtype=int))
    # point 1: one ray only; point 2: two parallel rays from different centres (no intersection angle)
    shifted = Rigid(cams.rotation[:1], cams.translation[:1] + np.array([[1.0, 0.0, 0.0]]))
    ray_par = rays0[:1]
    # point 3: the point lies behind both cameras (rays pointing away)
    pose = Rigid.concatenate([cams, cams[:1], cams[:1], shifted, cams[:2]])
    rays = np.concatenate([rays0, rays0[1:2], ray_par, ray_par, -rays0[:2]])
    track = np.array([0, 0, 0, 1, 2, 2, 3, 3])
    xyz, ok = triangulate_rays(pose, rays, track, 5)     # point 4 has no rays at all
    np.testing.assert_array_equal(ok, [True, False, False, False, False])
    np.testing.assert_allclose(xyz[0], target[0], atol=1e-10)
    assert np.isnan(xyz[1:]).all()


def test_angle_threshold():
    """Two rays 0.3° apart pass at min_angle 0.2° and fail at the default 0.5°."""
    centres = np.array([[0.0, 0.0, 0.0], [np.tan(np.deg2rad(0.3)) * 100.0, 0.0, 0.0]])
    cams = Rigid(np.broadcast_to(np.eye(3), (2, 3, 3)).copy(), -centres)
    point = np.array([[0.0, 0.0, 100.0]])
    rays = point - centres
    track = np.zeros(2, dtype=int)
    assert not triangulate_rays(cams, rays, track, 1)[1][0]
    xyz, ok = triangulate_rays(cams, rays, track, 1, min_angle_deg=0.2)
    assert ok[0]
    np.testing.assert_allclose(xyz[0], point[0], atol=1e-9)


def test_max_intersection_angle_matches_brute_force():
    rng = np.random.default_rng(3)
    d = rng.normal(size=(40, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    track = rng.integers(0, 7, 40)
    got = max_intersection_angle(d, track, 8)
    for p in range(8):
        rows = np.flatnonzero(track == p)
        want = max((np.arccos(np.clip(d[a] @ d[b], -1, 1)) for a in rows for b in rows), default=0.0)
        assert got[p] == pytest.approx(want, abs=1e-12)


def test_rotated_cameras_and_unit_rays():
    """Fisheye-style unit rays, some at more than 90° from the optical axis."""
    rng = np.random.default_rng(4)
    R = so3.exp(rng.normal(size=(6, 3)))
    centres = rng.normal(size=(6, 3)) * 3
    cams = Rigid(R, -np.einsum("nij,nj->ni", R, centres))
    points = rng.normal(size=(10, 3))
    image = np.tile(np.arange(6), 10)
    track = np.repeat(np.arange(10), 6)
    x = cams[image].apply(points[track])
    xyz, ok = triangulate_rays(cams[image], x / np.linalg.norm(x, axis=1, keepdims=True), track, 10)
    assert ok.all()
    np.testing.assert_allclose(xyz, points, atol=1e-10)


def test_shape_errors():
    cams = Rigid.identity(2)
    with pytest.raises(ValueError, match="rays.shape"):
        triangulate_rays(cams, np.zeros((2, 2)), np.zeros(2, dtype=int), 1)
    with pytest.raises(ValueError, match="track"):
        triangulate_rays(cams, np.zeros((2, 3)), np.zeros(3, dtype=int), 1)
    with pytest.raises(ValueError, match="track values"):
        triangulate_rays(cams, np.ones((2, 3)), np.array([0, 1]), 1)


def test_robust_triangulation_ignores_outlier_rays():
    """A third of each track's rays point elsewhere (outliers) and a few points are seen by outliers only
    beside two good rays: the robust triangulation recovers the points exactly and flags the outliers."""
    from colmap_rig.geometry.triangulation import triangulate_robust

    rng = np.random.default_rng(3)
    cams = _cameras_looking_at_origin(rng, 9)
    points = rng.uniform(-2, 2, (40, 3))
    image = np.tile(np.arange(9), 40)
    track = np.repeat(np.arange(40), 9)
    rays = _rays(cams, image, points, track)
    outlier = (np.arange(len(track)) % 9) < 3
    rays[outlier, :2] += rng.uniform(0.05, 0.2, (int(outlier.sum()), 2)) * rng.choice([-1, 1], (int(outlier.sum()), 2))
    linear, _ = triangulate_rays(cams[image], rays, track, 40)
    assert np.abs(linear - points).max() > 1e-2                      # the linear solution is pulled off
    xyz, ok, inlier = triangulate_robust(cams[image], rays, track, 40, np.full(len(track), 1e-4))
    assert ok.all()
    np.testing.assert_allclose(xyz, points, atol=1e-9)
    np.testing.assert_array_equal(inlier, ~outlier)


def test_robust_triangulation_flags_points_without_consistent_pair():
    """Two rays that disagree (no pair within the bound) or all in one direction: not ok, NaN."""
    from colmap_rig.geometry.triangulation import triangulate_robust

    rng = np.random.default_rng(4)
    cams = _cameras_looking_at_origin(rng, 2)
    points = np.array([[0.1, 0.2, 0.3], [-0.2, 0.1, 0.0]])
    image = np.array([0, 1, 0, 1])
    track = np.array([0, 0, 1, 1])
    rays = _rays(cams, image, points, track)
    rays[3, :2] += 0.3                      # point 1: its second ray misses by far more than the bound
    xyz, ok, inlier = triangulate_robust(cams[image], rays, track, 2, np.full(4, 1e-3))
    np.testing.assert_array_equal(ok, [True, False])
    assert np.isnan(xyz[1]).all() and not inlier[2:].any()
    np.testing.assert_allclose(xyz[0], points[0], atol=1e-9)
