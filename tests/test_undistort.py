"""Exact undistortion (colmap_rig.imagetools.undistort): map round trips for every camera model, and the
workspace — read by pycolmap, PINHOLE cameras, refined points re-projected into the undistorted images
where the original camera then the undistortion puts them, images in their format and bit depth."""

import csv

import numpy as np
import pycolmap
import pytest
import yaml

from colmap_rig import imageio
from colmap_rig.cli import main
from colmap_rig.camera.calibration import AFFINITIES, FORMULATIONS, ColmapCalibration, PhotogrammetricCalibration
from colmap_rig.camera.fitting import colmap_from_calibration
from colmap_rig.camera.models import SUPPORTED_MODELS
from colmap_rig.geometry import so3
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.imagetools.cameras import ImageCamera
from colmap_rig.imagetools.undistort import (Interpolation, Scale, Undistorted, undistort_image, undistort_points,
                                             undistorted_camera, undistortion_maps)
from colmap_rig.io.colmap_model import write_model_files
from colmap_rig.scene.types import CameraTable, RigLayout, Scene
from tests.test_camera_calibration import params_for
from tests.test_camera_models import HEIGHT, PARAMS, WIDTH

SHRINK = 4                       # the 640 × 480 test cameras at 160 × 120 (same distortion, fewer pixels)
PW, PH, PS = 240, 160, 0.1       # photogrammetric: the 24 × 16 mm frame at 0.1 mm pixels


def colmap_camera(name):
    p = np.array(PARAMS[name], dtype=float)
    n = 3 if name.startswith("SIMPLE") or name in ("SIMPLE_RADIAL", "RADIAL", "RADIAL_FISHEYE",
                                                     "SIMPLE_RADIAL_FISHEYE", "SIMPLE_DIVISION") else 4
    p[:n] /= SHRINK
    cal = ColmapCalibration(name, WIDTH // SHRINK, HEIGHT // SHRINK)
    assert cal.param_names[n - 1] == "cy"
    return ImageCamera(cal, p, name)


def photo_camera(formulation, affinity):
    cal = PhotogrammetricCalibration(formulation=formulation, pixel_size_mm=PS, width=PW, height=PH,
                                     radial=3, tangential=2, affinity=affinity)
    return ImageCamera(cal, params_for(cal), f"{formulation}-{affinity}")


CAMERAS = [colmap_camera(n) for n in SUPPORTED_MODELS] + \
    [photo_camera(f, a) for f in FORMULATIONS for a in AFFINITIES]


ROUND_TRIPS = [(c, "max") for c in CAMERAS] + [(c, s) for c in (CAMERAS[4], CAMERAS[13], CAMERAS[-1])
                                                 for s in ("min", "1")]


@pytest.mark.parametrize("camera,scale", ROUND_TRIPS, ids=[f"{c.key}-{s}" for c, s in ROUND_TRIPS])
def test_maps_round_trip(camera, scale):
    """Every pinhole pixel whose map lands in the source image comes back onto itself through the
    calibration's unproject and the pinhole: ≤ 0.01 px."""
    target = undistorted_camera(camera, scale)
    map_x, map_y = undistortion_maps(camera, target)
    assert map_x.shape == (target.height, target.width) and map_x.dtype == np.float32
    src = np.column_stack([map_x.ravel(), map_y.ravel()]).astype(np.float64) + 0.5
    inside = (src[:, 0] >= 0) & (src[:, 0] <= camera.calibration.width) & \
             (src[:, 1] >= 0) & (src[:, 1] <= camera.calibration.height)
    assert inside.mean() > (0.98 if scale == "min" else 0.3)
    j, i = np.meshgrid(np.arange(target.width) + 0.5, np.arange(target.height) + 0.5)
    pixel = np.column_stack([j.ravel(), i.ravel()])
    back = undistort_points(camera, target.params, src[inside])
    assert np.nanmax(np.abs(back - pixel[inside])) <= 0.01
    assert np.isfinite(back).all()


@pytest.mark.parametrize("camera", [CAMERAS[SUPPORTED_MODELS.index("OPENCV")], CAMERAS[-1]], ids=["OPENCV", "photo"])
def test_scales_nest(camera):
    """``max`` holds the whole source image (its corners map inside), ``min`` has no blank pixel."""
    big, small = undistorted_camera(camera, Scale.MAX), undistorted_camera(camera, Scale.MIN)
    cal = camera.calibration
    corners = np.array([[0.5, 0.5], [cal.width - 0.5, 0.5], [0.5, cal.height - 0.5], [cal.width - 0.5, cal.height - 0.5]])
    at = undistort_points(camera, big.params, corners)
    assert np.all(at >= 0) and np.all(at <= [big.width, big.height])
    map_x, map_y = undistortion_maps(camera, small)
    assert map_x.min() >= -0.5 - 1e-3 and map_x.max() <= cal.width - 0.5 + 1e-3
    assert map_y.min() >= -0.5 - 1e-3 and map_y.max() <= cal.height - 0.5 + 1e-3


def test_remap_of_a_smooth_image_samples_it_where_the_maps_say():
    """Bilinear cv2.remap samples f where the maps say: the value error stays within bilinear
    interpolation's own error (h²/8)(|f_xx| + |f_yy|) for h = 1 px (0.35 here; a position error of
    0.01 px alone could add |∇f|·0.01 = 0.52)."""
    camera = CAMERAS[SUPPORTED_MODELS.index("FULL_OPENCV")]
    w, h = camera.calibration.width, camera.calibration.height

    def f(x, y):                  # OpenCV coordinates (pixel centres at integers)
        return np.sin(x / 30.0) * np.cos(y / 25.0) * 1000.0 + 2000.0

    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    target = undistorted_camera(camera, Scale.MIN)
    maps = undistortion_maps(camera, target)
    out = undistort_image(f(x, y).astype(np.float32), maps, Interpolation.LINEAR)
    inner = (maps[0] > 3) & (maps[0] < w - 4) & (maps[1] > 3) & (maps[1] < h - 4)
    expected = f(maps[0].astype(np.float64), maps[1].astype(np.float64))
    bilinear = 1000.0 / 8 * (1 / 30.0 ** 2 + 1 / 25.0 ** 2)
    assert np.abs(out - expected)[inner].max() < 1.05 * bilinear


# ------------------------------------------------------------------------------- the workspace


def make_refined(tmp_path, rng):
    """A refined folder: one image per COLMAP model, one per photogrammetric formulation × affinity
    (FULL_OPENCV in cameras.bin, exact in cameras.yaml) and two images of an image-variant camera."""
    exact, colmap, entries = [], [], []
    for cam in CAMERAS:
        cal = cam.calibration
        cid = len(exact) + 1
        if isinstance(cal, PhotogrammetricCalibration):
            p, _, _ = colmap_from_calibration(cal, cam.params, "FULL_OPENCV")
            colmap.append(("FULL_OPENCV", cal.width, cal.height, np.asarray(p, dtype=float)))
            entry = {"camera_id": cid, "model": cal.formulation, "pixel_size_mm": PS, "radial": 3, "tangential": 2,
                     "affinity": cal.affinity, "values": {n: float(v) for n, v in zip(cal.param_names, cam.params)},
                     "refine": []}
            entries.append(entry)
        else:
            colmap.append((cal.name, cal.width, cal.height, cam.params.copy()))
        exact.append((cid, cam))
    # the image-variant camera: the last photogrammetric one, two images in groups a and b
    variant_cid = len(exact)
    entries[-1]["image_values"] = {"a": {"c_mm": entries[-1]["values"]["c_mm"] + 0.3},
                                   "b": {"c_mm": entries[-1]["values"]["c_mm"] - 0.2, "xp_mm": 0.4}}
    base = exact[-1][1]
    image_exact = [cam for _, cam in exact[:-1]]
    image_cid = [cid for cid, _ in exact[:-1]]
    for group, vals in entries[-1]["image_values"].items():
        p = base.params.copy()
        for n, v in vals.items():
            p[base.calibration.param_names.index(n)] = v
        image_exact.append(ImageCamera(base.calibration, p, group))
        image_cid.append(variant_cid)
    I = len(image_exact)
    names = [f"sub/img_{i:02d}.{('png', 'tif', 'jpg')[i % 3]}" for i in range(I)]
    cam_from_world = Rigid(so3.exp(rng.normal(0, 0.3, (I, 3))), rng.normal(0, 1, (I, 3)))
    keypoints, points, obs_image, obs_point, obs_kp = [], [], [], [], []
    for i, cam in enumerate(image_exact):
        cal = cam.calibration
        pix = rng.uniform([2, 2], [cal.width - 2, cal.height - 2], (30, 2))
        rays = cal.unproject(pix, cam.params)
        in_cam = rays * rng.uniform(2, 10, (30, 1)) / np.linalg.norm(rays, axis=1, keepdims=True)
        in_cam = in_cam[in_cam[:, 2] > 0.2]
        pix = cal.project(in_cam, cam.params)
        keypoints.append(pix)
        first = sum(len(p) for p in points)
        obs_point += list(range(first, first + len(pix)))
        points.append(cam_from_world[np.full(len(in_cam), i)].inverse().apply(in_cam))
        obs_image += [i] * len(pix)
        obs_kp += list(range(len(pix)))
    points_in_world = np.concatenate(points)
    C = len(colmap)
    table = CameraTable(camera_id=np.arange(1, C + 1), model=tuple(m for m, *_ in colmap),
                        width=np.array([w for _, w, _, _ in colmap]), height=np.array([h for _, _, h, _ in colmap]),
                        params=tuple(p for *_, p in colmap))
    image_camera = np.array(image_cid) - 1
    layout = RigLayout(rig_id=np.arange(1, C + 1), rig_ref_sensor=np.arange(C), sensor_rig=np.arange(C),
                       sensor_camera=np.arange(C), sensor_name=tuple(f"camera {c}" for c in range(1, C + 1)),
                       frame_id=np.arange(1, I + 1), frame_rig=image_camera.copy(), frame_name=tuple(names),
                       image_sensor=image_camera.copy(), image_frame=np.arange(I))
    scene = Scene(cameras=table, image_id=np.arange(1, I + 1), image_name=tuple(names), image_camera=image_camera,
                  keypoints=tuple(keypoints), layout=layout, sensor_from_rig=Rigid.identity(C),
                  rig_from_world=cam_from_world, frame_posed=np.ones(I, bool),
                  point_id=np.arange(1, len(points_in_world) + 1), points_in_world=points_in_world,
                  point_color=np.zeros((len(points_in_world), 3), np.uint8), obs_image=np.array(obs_image),
                  obs_point=np.array(obs_point), obs_keypoint=np.array(obs_kp),
                  obs_xy=np.concatenate(keypoints))
    refined = tmp_path / "refined"
    refined.mkdir()
    write_model_files(scene, refined)
    (refined / "cameras.yaml").write_text(yaml.safe_dump({"cameras": entries}, sort_keys=False))
    with (refined / "image_groups.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["image_name", "camera_id", "group"])
        w.writerow([names[-2], variant_cid, "a"])
        w.writerow([names[-1], variant_cid, "b"])
    images = tmp_path / "images"
    for i, cam in enumerate(image_exact):
        shape = (cam.calibration.height, cam.calibration.width)
        dtype = np.uint16 if names[i].endswith(".tif") else np.uint8
        img = rng.integers(0, 200, size=shape + ((3,) if names[i].endswith(".jpg") else ()), dtype=dtype)
        (images / names[i]).parent.mkdir(parents=True, exist_ok=True)
        imageio.write_image(images / names[i], img)
    return refined, images, image_exact, names


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("undistort")
    refined, images, exact, names = make_refined(tmp, np.random.default_rng(3))
    out = tmp / "dense"
    assert main(["-q", "undistort", str(refined), str(images), str(out), "--scale", "max", "--workers", "2"]) == 0
    return out, exact, names


def test_workspace_layout_and_configs(workspace):
    out, exact, names = workspace
    rec = pycolmap.Reconstruction(str(out / "sparse"))
    assert rec.num_reg_images() == len(names)
    assert len(rec.cameras) == len(exact)      # the image-variant camera: one per group
    for sub in ("images", "sparse", "stereo/depth_maps/sub", "stereo/normal_maps/sub", "stereo/consistency_graphs/sub"):
        assert (out / sub).is_dir()
    lines = (out / "stereo" / "patch-match.cfg").read_text().splitlines()
    assert lines[0::2] == names and set(lines[1::2]) == {"__auto__, 20"}
    assert (out / "stereo" / "fusion.cfg").read_text().splitlines() == names
    assert "geom_consistency true" in (out / "run-colmap-geometric.sh").read_text()


def test_images_keep_format_and_depth(workspace):
    out, exact, names = workspace
    rec = pycolmap.Reconstruction(str(out / "sparse"))
    by_name = {im.name: im for im in rec.images.values()}
    for name in names:
        img = imageio.read_image(out / "images" / name, unchanged=True)
        cam = rec.cameras[by_name[name].camera_id]
        assert img.shape[:2] == (cam.height, cam.width)
        assert img.dtype == (np.uint16 if name.endswith(".tif") else np.uint8)
        assert img.ndim == (3 if name.endswith(".jpg") else 2)
    assert (out / "images" / names[2]).read_bytes()[:3] == b"\xff\xd8\xff"      # a JPEG stays a JPEG


def test_points_reproject_into_the_undistorted_images(workspace):
    """pycolmap's PINHOLE projection of the refined points = the original camera's projection carried through
    the undistortion maps (≤ 0.01 px), for every model; the written points2D agree too."""
    out, exact, names = workspace
    rec = pycolmap.Reconstruction(str(out / "sparse"))
    assert {c.model.name for c in rec.cameras.values()} == {"PINHOLE"}
    by_name = {im.name: im for im in rec.images.values()}
    for name, cam in zip(names, exact):
        image = by_name[name]
        pcam = rec.cameras[image.camera_id]
        ids = [p.point3D_id for p in image.points2D if p.has_point3D()]
        xyz = np.array([rec.points3D[i].xyz for i in ids])
        in_cam = np.array([image.cam_from_world() * x for x in xyz])
        new = np.array(pcam.img_from_cam(in_cam))
        original = cam.calibration.project(in_cam, cam.params)
        target = Undistorted(np.asarray(pcam.params), pcam.width, pcam.height)
        map_x, map_y = undistortion_maps(cam, target)
        # bilinear look-up of the maps at the pinhole projection (OpenCV coordinates), inside the pinhole
        # image (a fisheye's pinhole image is clamped to twice its nominal extent: not every point is in it)
        inside = np.all((new >= 1) & (new <= [target.width - 1, target.height - 1]), axis=1)
        assert inside.mean() > 0.5, cam.key
        x, y = new[inside, 0] - 0.5, new[inside, 1] - 0.5
        x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
        ax, ay = x - x0, y - y0

        def at(m):
            m = m.astype(np.float64)
            return ((1 - ax) * (1 - ay) * m[y0, x0] + ax * (1 - ay) * m[y0, x0 + 1]
                    + (1 - ax) * ay * m[y0 + 1, x0] + ax * ay * m[y0 + 1, x0 + 1])

        carried = np.column_stack([at(map_x), at(map_y)]) + 0.5
        assert np.abs(carried - original[inside]).max() <= 0.01, cam.key
        assert np.abs(undistort_points(cam, target.params, original) - new).max() <= 0.01, cam.key
        written = np.array([p.xy for p in image.points2D if p.has_point3D()])
        assert np.abs(written - new).max() <= 0.01, cam.key
