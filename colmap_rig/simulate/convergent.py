"""A strong convergent self-calibration network (paper 001 §4.2, Fig. 6), observed through a
photogrammetric calibration.

About 100 targets on a 1.0 × 0.8 m base plate, a third of them raised on posts 0.1–0.4 m high
(largest dimension 1 m, depth relief 0.4 m; world z up, the plate at z = 0), and 24 camera
stations on a hemisphere about the object, 1.5–2.5 m from it, all looking at its centre, at
three elevations (30°, 45°, 60°) and rolls cycling through 0°, 90°, 180°, 270° and the four
angles halfway between (so that principal point, affinity and distortion are separable).

The image points are ``calibration.project`` of the true points (any
:class:`~colmap_rig.camera.calibration.Calibration`, e.g. DBAT's backward model 3 or 4), kept
where the point is in front of the camera and inside the image; Gaussian noise optional. The
observed model has ONE camera — the COLMAP model closest to the truth
(``camera.fitting.colmap_from_calibration``), slightly perturbed — and one image per station
(no rig: trivial rigs, one frame per image); its poses are perturbed and its points
triangulated linearly from them. The exact calibration is in ``metadata["calibration"]`` (and
truth.json's ``settings``); ``truth.cameras`` holds its closest FULL_OPENCV model.

:func:`dslr_camera` gives the camera used by ``scripts/reproduce_borlin.py``.
"""

from __future__ import annotations

import logging

import numpy as np

from colmap_rig.camera.calibration import Calibration, PhotogrammetricCalibration
from colmap_rig.camera.fitting import colmap_from_calibration
from colmap_rig.camera.models import get_model
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.scene.types import CameraTable
from colmap_rig.simulate.block import (SimulatedBlock, make_scene, perturb_pose, rays_in_cam,
                                       rotation_about_axes, triangulate_linear, unconstrained_layout)

logger = logging.getLogger(__name__)

# full-frame DSLR (Nikon D750-like body, 35 mm lens): 36 × 24 mm sensor
WIDTH, HEIGHT = 6000, 4000
PIXEL_SIZE_MM = 0.006
# c, xp, yp (mm), K1..K3 (mm^-2, mm^-4, mm^-6), P1, P2 (mm^-1) of the backward (correction)
# formulation: barrel distortion, corrected outwards by 1.6 % at the image corner (r = 21.6 mm:
# 0.34 mm = 57 px), ≈ 1.5 px decentring there
DSLR = {"c_mm": 35.0, "xp_mm": 0.12, "yp_mm": -0.08, "K1": 6.0e-5, "K2": -8.0e-8, "K3": 5.0e-11,
        "P1": 5.0e-6, "P2": -8.0e-6}
B1_PAPER = 0.01218

OBJECT_SIZE_M = (1.0, 0.8)           # base plate x, y
POST_HEIGHT_M = (0.1, 0.4)           # raised targets
ELEVATIONS_DEG = (30.0, 45.0, 60.0)
DISTANCE_M = (1.5, 2.5)


def dslr_camera(affinity: str = "before_distortion", *, b1: float = B1_PAPER, b2: float = 0.0,
                formulation: str = "photogrammetric") -> tuple[PhotogrammetricCalibration, np.ndarray]:
    """The simulated camera: 6000 × 4000 px, 6 µm pixels, c = 35 mm, distortion ``DSLR``, with
    DBAT model 2 (``affinity="none"``), 3 (``before_distortion``) or 4 (``after_distortion``)
    and (b1, b2). Returns the calibration and its parameters (P,)."""
    calibration = PhotogrammetricCalibration(formulation=formulation, pixel_size_mm=PIXEL_SIZE_MM, width=WIDTH,
                                             height=HEIGHT, radial=3, tangential=2, affinity=affinity)
    values = dict(DSLR, b1=b1, b2=b2)
    return calibration, np.array([values[n] for n in calibration.param_names])


def targets(rng: np.random.Generator, num_targets: int) -> np.ndarray:
    """(num_targets, 3) targets: a jittered grid over the base plate, every third one raised on a post."""
    if num_targets < 4:
        raise ValueError(f"num_targets={num_targets} but expected at least 4")
    sx, sy = OBJECT_SIZE_M
    nx = int(np.ceil(np.sqrt(num_targets * sx / sy)))
    ny = int(np.ceil(num_targets / nx))
    gx, gy = np.meshgrid(np.linspace(-sx / 2, sx / 2, nx), np.linspace(-sy / 2, sy / 2, ny))
    xy = np.column_stack([gx.ravel(), gy.ravel()])[:num_targets]
    inner = (np.abs(xy[:, 0]) < sx / 2) & (np.abs(xy[:, 1]) < sy / 2)   # the border keeps the 1 m extent
    xy[inner] += rng.uniform(-0.3, 0.3, (int(inner.sum()), 2)) * [sx / nx, sy / ny]
    z = np.zeros(num_targets)
    raised = np.arange(num_targets) % 3 == 1
    z[raised] = rng.uniform(*POST_HEIGHT_M, int(raised.sum()))
    return np.column_stack([xy, z])


def stations(rng: np.random.Generator, num_stations: int, centre: np.ndarray) -> tuple[Rigid, dict]:
    """``cam_from_world`` (num_stations,) on the hemisphere about ``centre`` (3,), looking at it
    (aim jittered by 2 cm), and the design per station (azimuth, elevation, distance, roll)."""
    k = np.arange(num_stations)
    azimuth = 2 * np.pi * k / num_stations
    elevation = np.deg2rad(np.asarray(ELEVATIONS_DEG))[k % len(ELEVATIONS_DEG)]
    distance = rng.uniform(*DISTANCE_M, num_stations)
    roll = np.deg2rad(90.0 * (k % 4) + 45.0 * ((k // 4) % 2) + rng.uniform(-5.0, 5.0, num_stations))
    direction = np.column_stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                                 np.sin(elevation)])
    centres = centre + distance[:, None] * direction
    forward = centre + rng.normal(0.0, 0.02, (num_stations, 3)) - centres
    forward /= np.linalg.norm(forward, axis=1, keepdims=True)
    right = np.cross(forward, [0.0, 0.0, 1.0])           # camera x right, y down (image up = world up)
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    down = np.cross(forward, right)
    R = rotation_about_axes(roll, 2) @ np.stack([right, down, forward], axis=1)
    design = {"azimuth_deg": np.rad2deg(azimuth).tolist(), "elevation_deg": np.rad2deg(elevation).tolist(),
              "distance_m": distance.tolist(), "roll_deg": np.rad2deg(roll).tolist()}
    return Rigid(R, -np.einsum("nij,nj->ni", R, centres)), design


def _visible(calibration: Calibration, params: np.ndarray, cam_from_world: Rigid, points: np.ndarray,
             margin_px: float):
    """(pair_image (K,), pair_point (K,), uv (K, 2)) of the points in front and inside each image,
    sorted by image then point; vectorised over all image-point pairs."""
    n_i, n_p = len(cam_from_world), len(points)
    ii, pp = np.repeat(np.arange(n_i), n_p), np.tile(np.arange(n_p), n_i)
    pc = np.einsum("kab,kb->ka", cam_from_world.rotation[ii], points[pp]) + cam_from_world.translation[ii]
    front = pc[:, 2] > 1e-3
    ii, pp, pc = ii[front], pp[front], pc[front]
    with np.errstate(all="ignore"):
        uv = calibration.project(pc, params)
    inside = (np.all(np.isfinite(uv), axis=1) & (uv[:, 0] >= margin_px) & (uv[:, 0] <= calibration.width - margin_px)
              & (uv[:, 1] >= margin_px) & (uv[:, 1] <= calibration.height - margin_px))
    return ii[inside], pp[inside], uv[inside]


def _starting_camera(calibration: Calibration, params: np.ndarray, model_name: str,
                     rng: np.random.Generator, sigma_focal: float, sigma_pp_px: float,
                     sigma_distortion: float) -> tuple[np.ndarray, float]:
    """COLMAP ``model_name`` parameters fitted to the truth, focal lengths × (1 + N(0, σ²)) (one draw),
    principal point + N(0, σ_px²), other parameters × (1 + N(0, σ²)); and the fit's rms (px)."""
    q, rms, _ = colmap_from_calibration(calibration, params, model_name)
    names = np.array(get_model(model_name).param_names)
    focal = np.isin(names, ("f", "fx", "fy"))
    pp = np.isin(names, ("cx", "cy"))
    q = q.copy()
    q[focal] *= 1.0 + rng.normal(0.0, sigma_focal)
    q[pp] += rng.normal(0.0, sigma_pp_px, int(pp.sum()))
    q[~focal & ~pp] *= 1.0 + rng.normal(0.0, sigma_distortion, int((~focal & ~pp).sum()))
    return q, rms


def convergent_network(*, calibration: Calibration, params: np.ndarray, seed: int = 0, num_targets: int = 100,
                       num_stations: int = 24, noise_px: float = 0.0, start_model: str = "OPENCV",
                       margin_px: float = 10.0, pose_sigma_m: float = 0.02, pose_sigma_deg: float = 0.5,
                       start_focal_sigma: float = 0.003, start_pp_sigma_px: float = 5.0,
                       start_distortion_sigma: float = 0.1) -> SimulatedBlock:
    """The seeded convergent network observed through ``calibration`` with ``params`` (P,).

    Observations: ``calibration.project`` of the true points (kept in front, inside the image by
    ``margin_px``) + N(0, noise_px²) per coordinate; truth and observed share their order (by
    image, then point). Observed model: one ``start_model`` camera (closest to the truth, focal ×
    (1 + N(0, start_focal_sigma²)), principal point + N(0, start_pp_sigma_px²), distortion
    × (1 + N(0, start_distortion_sigma²))), every station's pose perturbed by
    (``pose_sigma_m``, ``pose_sigma_deg``) per axis, points triangulated from those poses.
    World units: metres.
    """
    params = np.asarray(params, dtype=np.float64)
    if params.shape != (calibration.num_params,):
        raise ValueError(f"params.shape={params.shape} but expected ({calibration.num_params},)")
    if num_stations < 3:
        raise ValueError(f"num_stations={num_stations} but expected at least 3")
    rng = np.random.default_rng(seed)
    points = targets(rng, num_targets)
    centre = np.array([0.0, 0.0, 0.5 * POST_HEIGHT_M[1]])
    cam_from_world, design = stations(rng, num_stations, centre)
    pair_image, pair_point, uv = _visible(calibration, params, cam_from_world, points, margin_px)
    seen = np.bincount(pair_point, minlength=num_targets)
    kept = np.flatnonzero(seen >= 2)
    new_index = np.full(num_targets, -1)
    new_index[kept] = np.arange(len(kept))
    use = seen[pair_point] >= 2
    pair_image, obs_point, uv = pair_image[use], new_index[pair_point[use]], uv[use]
    points = points[kept]
    n_i, n_p = num_stations, len(points)

    truth_q, truth_rms, _ = colmap_from_calibration(calibration, params, "FULL_OPENCV")
    start_q, start_rms = _starting_camera(calibration, params, start_model, rng, start_focal_sigma,
                                          start_pp_sigma_px, start_distortion_sigma)

    def table(model: str, q: np.ndarray) -> CameraTable:
        return CameraTable(camera_id=np.array([1]), model=(model,), width=np.array([calibration.width]),
                           height=np.array([calibration.height]), params=(q,))

    image_camera = np.zeros(n_i, dtype=np.int64)
    image_name = tuple(f"station{k + 1:02d}.jpg" for k in range(n_i))
    image_id = np.arange(1, n_i + 1)
    point_id = np.arange(1, n_p + 1)
    color = rng.integers(0, 256, (n_p, 3)).astype(np.uint8)
    cameras_truth, cameras_start = table("FULL_OPENCV", truth_q), table(start_model, start_q)
    layout = unconstrained_layout(cameras_truth, image_camera, image_name)
    truth = make_scene(cameras=cameras_truth, image_id=image_id, image_name=image_name, image_camera=image_camera,
                       layout=layout, sensor_from_rig=Rigid.identity(1), rig_from_world=cam_from_world,
                       point_id=point_id, points_in_world=points, point_color=color, obs_image=pair_image,
                       obs_point=obs_point, obs_xy=uv)

    noisy = uv + rng.normal(0.0, noise_px, uv.shape)
    initial = perturb_pose(cam_from_world, rng, pose_sigma_m, pose_sigma_deg)
    rays = rays_in_cam(cameras_start, image_camera[pair_image], noisy)
    points0 = triangulate_linear(initial, pair_image, obs_point, rays, n_p)
    observed = make_scene(cameras=cameras_start, image_id=image_id, image_name=image_name,
                          image_camera=image_camera, layout=layout, sensor_from_rig=Rigid.identity(1),
                          rig_from_world=initial, point_id=point_id, points_in_world=points0, point_color=color,
                          obs_image=pair_image, obs_point=obs_point, obs_xy=noisy)

    per_image = np.bincount(pair_image, minlength=n_i)
    calib = {"name": calibration.name, "param_names": list(calibration.param_names),
             "param_units": list(calibration.param_units), "params": params.tolist(),
             "width": calibration.width, "height": calibration.height}
    for attr in ("formulation", "affinity", "radial", "tangential", "pixel_size_mm"):
        if hasattr(calibration, attr):
            calib[attr] = getattr(calibration, attr)
    metadata = dict(
        block="convergent", seed=seed, units="m", noise_px=noise_px, num_images=n_i, num_points3D=n_p,
        num_targets_designed=num_targets, num_observations=len(pair_image), num_exposures=n_i, num_sensors=1,
        with_rigs=False, points_per_image_mean=float(per_image.mean()), points_per_image_min=int(per_image.min()),
        points_per_image_max=int(per_image.max()), object_size_m=[*OBJECT_SIZE_M, POST_HEIGHT_M[1]],
        stations=design, calibration=calib,
        truth_camera={"model": "FULL_OPENCV", "params": truth_q.tolist(), "fit_rms_px": truth_rms},
        start_camera={"model": start_model, "params": start_q.tolist(), "fit_rms_px": start_rms,
                      "focal_sigma": start_focal_sigma, "pp_sigma_px": start_pp_sigma_px,
                      "distortion_sigma": start_distortion_sigma},
        perturbation={"image_m": pose_sigma_m, "image_deg": pose_sigma_deg},
        initial_points="linear least-squares triangulation from the perturbed poses and the starting camera")
    logger.info("convergent network: %d stations, %d targets, %d observations (%d–%d per image)",
                n_i, n_p, len(pair_image), per_image.min(), per_image.max())
    return SimulatedBlock(truth=truth, observed=observed, layout_truth=layout,
                          sensor_from_rig_truth=Rigid.identity(1), sensor_from_rig_initial=Rigid.identity(1),
                          metadata=metadata)
