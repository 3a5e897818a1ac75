"""Network figures against direct computations."""

import numpy as np

from colmap_rig.geometry.se3 import Rigid
from colmap_rig.stats.network import coverage, max_intersection_angle_deg, network_report, rays_per_point


def test_intersection_angle_is_the_largest_pairwise_angle():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(30, 3))
    centres = rng.normal(size=(12, 3)) * 5
    obs_image, obs_point = [], []
    for p in range(30):
        imgs = rng.choice(12, size=rng.integers(1, 6), replace=False)
        obs_image += list(imgs)
        obs_point += [p] * len(imgs)
    obs_image, obs_point = np.array(obs_image), np.array(obs_point)
    got = max_intersection_angle_deg(points, centres, obs_image, obs_point)
    for p in range(30):
        imgs = obs_image[obs_point == p]
        if len(imgs) < 2:
            assert np.isnan(got[p])
            continue
        rays = centres[imgs] - points[p]
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        expect = np.degrees(np.arccos(np.clip(rays @ rays.T, -1, 1))).max()
        assert abs(got[p] - expect) < 1e-9
    assert np.array_equal(rays_per_point(obs_point, 30), np.bincount(obs_point, minlength=30))


def test_coverage_counts_occupied_cells():
    xy = np.array([[5.0, 5.0], [6.0, 6.0], [95.0, 95.0], [50.0, 5.0]])
    cov = coverage(xy, np.array([0, 0, 0, 1]), np.array([100.0, 100.0]), np.array([100.0, 100.0]), 3, cells=2)
    np.testing.assert_allclose(cov, [0.5, 0.25, 0.0])


def test_network_report_is_json_ready():
    poses = Rigid.identity(2)
    poses = Rigid(poses.rotation, np.array([[0.0, 0, 0], [-1.0, 0, 0]]))
    rep = network_report(np.array([[0.0, 0, 5]]), poses, np.array([0, 1]), np.array([0, 0]),
                         np.array([[10.0, 10], [20, 20]]), np.array([0, 1]), ("a", "b"),
                         np.array([100.0, 100.0]), np.array([100.0, 100.0]))
    assert rep["rays_per_point"]["histogram"] == {"2": 1}
    assert abs(rep["intersection_angle_deg"]["median"] - np.degrees(np.arctan2(1, 5))) < 1e-9


def test_coverage_is_the_fraction_of_distinct_cells_per_image():
    rng = np.random.default_rng(3)
    width, height = np.array([640.0, 1000.0, 80.0, 300.0]), np.array([480.0, 700.0, 60.0, 200.0])
    obs_image = np.sort(rng.choice([0, 1, 3], size=500))             # image 2 has no observations
    xy = rng.uniform(0, 1, size=(500, 2)) * np.c_[width, height][obs_image]
    cov = coverage(xy, obs_image, width, height, 4)
    for i in range(4):
        mine = xy[obs_image == i]
        cells = {(min(int(x / width[i] * 8), 7), min(int(y / height[i] * 8), 7)) for x, y in mine}
        assert cov[i] == len(cells) / 64.0
