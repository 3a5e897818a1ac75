"""Rendered images: geometry against the truth (ArUco corners, ray hits on the surface), the CLI."""

import json

import numpy as np
import pycolmap
import pytest

from colmap_rig.camera.models import get_model
from colmap_rig.cli import main
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.imageio import cv2, read_image
from colmap_rig.simulate.render import simulate_images
from colmap_rig.simulate.scene_surface import GROUND, ROOF, WALL, aerial_surface, distance_to_surface


@pytest.fixture(scope="module")
def aerial(tmp_path_factory):
    out = tmp_path_factory.mktemp("render") / "aerial"
    truth = simulate_images("maltese", out, num_exposures=2, width=320, height=240, num_markers=4, progress=False)
    return out, truth


def test_aruco_corners_detected_where_the_truth_projects_them(aerial):
    out, truth = aerial
    corners_3d = {m["id"]: np.asarray(m["corners"]) for m in truth["markers"]}
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_250), params)
    errors = []
    for name, pose in truth["cam_from_world"].items():
        found, ids, _ = detector.detectMarkers(read_image(out / "images" / name, gray=True))
        if ids is None:
            continue
        cam = truth["cameras"][name.split("/")[0] + "/"]
        cam_from_world = Rigid.from_quat_wxyz(np.array([pose["quat_wxyz"]]), np.array([pose["translation"]]))
        for c, i in zip(found, np.ravel(ids)):
            X = corners_3d[int(i)]
            uv = get_model(cam["model"]).project(X @ cam_from_world.rotation[0].T + cam_from_world.translation[0],
                                                 np.array(cam["params"]))[0]
            errors.append(np.reshape(c, (4, 2)) + 0.5 - uv)       # OpenCV's pixel centres are at integers
    errors = np.concatenate(errors)
    assert len(errors) >= 8
    assert np.median(np.linalg.norm(errors, axis=1)) < 0.5


def test_images_have_texture_for_sift(aerial):
    out, truth = aerial
    sift = cv2.SIFT_create()
    counts = [len(sift.detect(read_image(out / "images" / name, gray=True))) for name in truth["cam_from_world"]]
    assert min(counts) > 300                     # 320×240: thousands at 1024×768


def test_ray_hits_lie_on_the_surface():
    rng = np.random.default_rng(3)
    surface = aerial_surface(rng, np.array([0.0, 0.0]), np.array([300.0, 300.0]), texel=0.5)
    centre = np.array([150.0, 150.0, 200.0])
    direction = np.column_stack([rng.uniform(-0.6, 0.6, (5000, 2)), -np.ones(5000)]).astype(np.float32)
    hits = surface.intersect(centre, direction)
    assert set(np.unique(hits.material)) >= {GROUND, ROOF, WALL}
    d = distance_to_surface(surface.to_json(), hits.point.astype(np.float64))
    assert np.percentile(d, 99) < 0.02 and d.max() < 0.05   # terrain bilinear on a 1 m grid; float32 rays


def test_cli_simulate_images_writes_images_truth_and_colmap_rig_config(tmp_path, capsys):
    out = tmp_path / "street"
    assert main(["simulate", "forward", str(out), "--images", "--exposures", "2", "--heads", "4",
                 "--width", "160", "--height", "120", "--distortion", "-0.03", "--markers", "1"]) == 0
    assert "8 images, 2 exposures × 4 heads" in capsys.readouterr().out
    names = sorted(p.relative_to(out / "images").as_posix() for p in (out / "images").rglob("*.png"))
    assert names == sorted(f"{h}/{f:04d}.png" for h in ("front", "left", "right", "back") for f in (1, 2))
    rigs = pycolmap.read_rig_config(str(out / "rig_config.json"))
    assert len(rigs) == 1 and len(rigs[0].cameras) == 4
    truth = json.loads((out / "truth.json").read_text())
    assert truth["cameras"]["front/"]["model"] == "RADIAL" and len(truth["markers"]) == 1
    assert main(["simulate", "forward", str(out), "--images", "--exposures", "2"]) == 2     # exists: refused


def test_compiled_box_slab_test_matches_a_numpy_reference():
    """trace_scene's boxes (C) against the slab test written out in numpy, over random rays (rotated by a
    random rotation) and boxes, above a plane far below."""
    from scipy.spatial.transform import Rotation

    from colmap_rig.simulate.raycast import trace_scene

    rng = np.random.default_rng(3)
    width, rows = 40, 30
    rays = rng.normal(size=(width * rows, 3)).astype(np.float32)
    rotation = Rotation.random(random_state=4).as_matrix()
    origin = np.array([0.5, -0.2, 0.1])
    lo = rng.uniform(-6, 2, size=(5, 3))
    hi = lo + rng.uniform(0.5, 4, size=(5, 3))
    rect = np.array([[0, width, 0, rows], [3, 20, 5, 25], [10, 40, 0, 12], [0, 15, 10, 30], [5, 35, 2, 28]])
    base = -1e4
    t, material, box, normal = trace_scene(origin, rotation, rays, width, None, (0.0, 0.0, 1.0, base), 4, lo, hi,
                                           np.arange(5), rect)

    d = rays.astype(np.float64) @ rotation.T
    with np.errstate(divide="ignore"):
        t_ref = np.where(d[:, 2] < 0, ((base - origin[2]) / d[:, 2]).astype(np.float32), np.inf)
    box_ref = np.full(len(d), -1)
    for b, (c0, c1, r0, r1) in enumerate(rect):
        k = (np.arange(r0, r1)[:, None] * width + np.arange(c0, c1)[None, :]).ravel()
        with np.errstate(divide="ignore", invalid="ignore"):
            t0 = (lo[b] - origin) / d[k]
            t1 = (hi[b] - origin) / d[k]
        near = np.minimum(t0, t1).max(axis=1)
        far = np.maximum(t0, t1).min(axis=1)
        hit = (near <= far) & (near > 0) & (near < t_ref[k])
        t_ref[k[hit]] = near[hit].astype(np.float32)
        box_ref[k[hit]] = b
    assert np.array_equal(box, box_ref)
    assert np.allclose(t[np.isfinite(t_ref)], t_ref[np.isfinite(t_ref)], rtol=1e-6)
    assert (box >= 0).sum() > 50
    in_box = box >= 0
    expected = np.where(in_box, np.where(np.abs(normal[:, 2]) == 1, 2, 3), np.where(np.isfinite(t_ref), 1, 0))
    assert np.array_equal(material, expected)
    assert np.allclose(np.linalg.norm(normal[material > 0], axis=1), 1.0)
    # the entry face's normal faces the ray
    assert np.all(np.sum(normal[in_box] * d[in_box], axis=1) < 0)


def test_compiled_shading_samples_the_ground_texture_bilinearly():
    """shade_pixels (C) on flat ground seen from above at footprints below one texel (level 0), shading
    1: the grey levels are the ground texture's level 0 sampled bilinearly (numpy reference), with the
    border value outside it."""
    from scipy.ndimage import map_coordinates

    from colmap_rig.simulate.raycast import shade_pixels
    from colmap_rig.simulate.scene_surface import street_surface

    rng = np.random.default_rng(5)
    surface = street_surface(rng, (0.0, 40.0), 4.0, texel=0.05)
    texture = surface.ground
    size = np.array(texture.levels[0].shape[::-1]) * texture.texel
    n = 2000
    ab = rng.uniform(texture.origin - 0.3, texture.origin + size + 0.3, (n, 2))
    origin = np.array([0.0, 0.0, 10.0])
    rays = np.column_stack([ab, np.full(n, -10.0)]).astype(np.float32)
    hits = surface.intersect(origin, rays, np.zeros((0, 5), np.int64), n)
    assert np.all(hits.material == GROUND)
    image = shade_pixels(hits, surface, (1e6, 1.0, 255.0, 0.0, 0.0, 1.0), np.ones(n, np.float32), None)
    coords = (hits.point[:, :2] - texture.origin) / texture.texel
    ref = map_coordinates(texture.levels[0].astype(np.float64), [coords[:, 1], coords[:, 0]], order=1,
                          mode="grid-constant", cval=255.0 * texture.border)
    outside = (coords < 0).any(1) | (coords > np.array(texture.levels[0].shape[::-1]) - 1).any(1)
    assert 10 < outside.sum() < n // 5
    assert np.max(np.abs(image - ref)) <= 0.5 + 1e-3
