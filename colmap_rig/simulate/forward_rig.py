"""A forward-moving ground rig (car or backpack) along a nearly straight street.

Heads look front, left, right, back and (with six heads) front-left / front-right, lever arms of
0.3–0.6 m; the rig frame is the front camera frame (reference sensor ``front/``). The path is
almost straight (a gentle lateral weave): the ill-conditioned case for the relative orientations.
Points lie on building facades on both sides of the street (with small setbacks and relief) and
on the ground; a point is seen within ``max_range_m`` and not at grazing incidence.

World frame: x along the street, y to the left, z up. Vehicle frame: x forward, y left, z up.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from colmap_rig.geometry.se3 import Rigid
from colmap_rig.scene.types import CameraTable
from colmap_rig.simulate.block import (Perturbation, SimulatedBlock, Visibility, assemble_block,
                                       full_rig_exposures, pinhole_cameras, random_rotations,
                                       sensor_from_rig_from_lever_arms, write_block)

# name, yaw (deg, left of forward), pitch up (deg), lever arm in the vehicle frame (m)
HEADS = (
    ("front", 0.0, 0.0, (0.55, 0.0, 0.10)),
    ("left", 90.0, 10.0, (0.05, 0.40, 0.15)),
    ("right", -90.0, 10.0, (0.05, -0.40, 0.15)),
    ("back", 180.0, 0.0, (-0.50, 0.0, 0.10)),
    ("front_left", 45.0, 5.0, (0.40, 0.30, 0.20)),
    ("front_right", -45.0, 5.0, (0.40, -0.30, 0.20)),
)


def _cam_from_vehicle(yaw_deg: np.ndarray, pitch_deg: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations: camera x right, y down, z along the viewing direction (yaw, pitch up)."""
    psi, theta = np.deg2rad(yaw_deg), np.deg2rad(pitch_deg)
    z = np.stack([np.cos(theta) * np.cos(psi), np.cos(theta) * np.sin(psi), np.sin(theta)], 1)
    x = np.stack([np.sin(psi), -np.cos(psi), np.zeros_like(psi)], 1)
    y = np.cross(z, x)
    return np.stack([x, y, z], 1)      # rows: camera axes in the vehicle frame


def forward_rig(num_heads: int = 6) -> tuple[tuple[str, ...], Rigid, Rigid]:
    """(sensor names, ``sensor_from_rig`` (S,), ``rig_from_vehicle`` (1,)) of the first num_heads heads."""
    if num_heads not in (4, 5, 6):
        raise ValueError(f"num_heads={num_heads} but expected 4, 5 or 6")
    heads = HEADS[:num_heads]
    R_cv = _cam_from_vehicle(np.array([h[1] for h in heads]), np.array([h[2] for h in heads]))
    lever_v = np.array([h[3] for h in heads])
    cam_from_vehicle = sensor_from_rig_from_lever_arms(np.swapaxes(R_cv, 1, 2), lever_v)
    rig_from_vehicle = cam_from_vehicle[0]
    composed = cam_from_vehicle.compose(rig_from_vehicle.inverse())
    R, t = composed.rotation.copy(), composed.translation.copy()
    R[0], t[0] = np.eye(3), 0.0          # the reference sensor exactly (not to rounding)
    sensor_from_rig = Rigid(R, t)
    return tuple(h[0] for h in heads), sensor_from_rig, rig_from_vehicle


def _street_points(rng: np.random.Generator, x_range: tuple[float, float], half_width: float,
                   n_facade: int, n_ground: int, facade_height: float):
    """Candidate points (N, 3) and unit normals (N, 3): two facades (y = ±half_width with setbacks
    per 8 m segment and ±0.15 m relief) facing the street, and the ground (z = 0 with a gentle camber)."""
    x0, x1 = x_range
    n_seg = int(np.ceil((x1 - x0) / 8.0))
    setback = rng.uniform(-0.8, 0.8, (2, n_seg))
    side = rng.integers(0, 2, n_facade)                   # 0: left (+y), 1: right (−y)
    fx = rng.uniform(x0, x1, n_facade)
    seg = np.minimum(((fx - x0) / 8.0).astype(int), n_seg - 1)
    depth = half_width + setback[side, seg] + rng.uniform(-0.15, 0.15, n_facade)
    fy = np.where(side == 0, depth, -depth)
    fz = rng.uniform(0.3, facade_height, n_facade)
    f_normal = np.zeros((n_facade, 3))
    f_normal[:, 1] = np.where(side == 0, -1.0, 1.0)
    gx = rng.uniform(x0, x1, n_ground)
    gy = rng.uniform(-half_width + 0.5, half_width - 0.5, n_ground)
    gz = -0.01 * gy ** 2 / half_width
    g_normal = np.tile([0.0, 0.0, 1.0], (n_ground, 1))
    points = np.concatenate([np.column_stack([fx, fy, fz]), np.column_stack([gx, gy, gz])])
    return points, np.concatenate([f_normal, g_normal])


def forward_rig_block(*, noise_px: float = 0.5, seed: int = 0, shared_camera: bool = False,
                      num_heads: int = 6, num_exposures: int = 80, spacing_m: float = 1.5,
                      weave_m: float = 0.3, street_half_width_m: float = 8.0, facade_height_m: float = 15.0,
                      camera_height_m: float = 2.2, width: int = 1600, height: int = 1200,
                      focal_px: float = 1000.0, max_range_m: float = 30.0, max_incidence_deg: float = 75.0,
                      points_per_image: float = 100.0, frame_sigma_m: float = 0.10, frame_sigma_deg: float = 0.1,
                      relative_sigma_m: float = 0.02, relative_sigma_deg: float = 0.1,
                      image_jitter_m: float = 0.01, image_jitter_deg: float = 0.01,
                      image_ext: str = ".jpg") -> SimulatedBlock:
    """A street block: ``num_exposures`` exposures every ``spacing_m`` with ``num_heads`` PINHOLE heads.

    Initial values: frame poses perturbed by ``frame_sigma_*``, relative orientations by
    ``relative_sigma_*``, every image by ``image_jitter_*`` on top; observed model unconstrained.
    """
    rng = np.random.default_rng(seed)
    names, sensor_from_rig, rig_from_vehicle = forward_rig(num_heads)
    x = np.arange(num_exposures) * spacing_m
    phase = rng.uniform(0, 2 * np.pi)
    y = weave_m * np.sin(2 * np.pi * x / 60.0 + phase)
    yaw = np.arctan(weave_m * 2 * np.pi / 60.0 * np.cos(2 * np.pi * x / 60.0 + phase)) \
        + rng.normal(0.0, np.deg2rad(0.5), num_exposures)
    z = camera_height_m + rng.normal(0.0, 0.02, num_exposures)
    cy, sy = np.cos(yaw), np.sin(yaw)
    world_from_vehicle_R = np.zeros((num_exposures, 3, 3))
    world_from_vehicle_R[:, 0, 0], world_from_vehicle_R[:, 0, 1] = cy, -sy
    world_from_vehicle_R[:, 1, 0], world_from_vehicle_R[:, 1, 1] = sy, cy
    world_from_vehicle_R[:, 2, 2] = 1.0
    world_from_vehicle_R = world_from_vehicle_R @ random_rotations(rng, num_exposures, 0.3)  # roll/pitch jitter
    world_from_vehicle = Rigid(world_from_vehicle_R, np.column_stack([x, y, z]))
    rig_from_world = Rigid.concatenate([rig_from_vehicle] * num_exposures).compose(world_from_vehicle.inverse())

    n_s = len(names)
    layout, image_name = full_rig_exposures(tuple(names), num_exposures, image_ext)
    image_sensor = layout.image_sensor

    def table(n: int) -> CameraTable:
        return pinhole_cameras(n, focal_px, width, height)

    length = x[-1] - x[0]
    n_facade = int(12 * points_per_image * (length + 2 * max_range_m) / max_range_m)
    candidates, normals = _street_points(rng, (x[0] - max_range_m, x[-1] + max_range_m), street_half_width_m,
                                         n_facade, n_facade // 3, facade_height_m)
    settings = dict(block="forward_rig", seed=seed, shared_camera=shared_camera, num_heads=num_heads,
                    num_exposures_planned=num_exposures, spacing_m=spacing_m, weave_m=weave_m,
                    street_half_width_m=street_half_width_m, facade_height_m=facade_height_m,
                    camera_height_m=camera_height_m, width=width, height=height, focal_px=focal_px,
                    max_range_m=max_range_m, max_incidence_deg=max_incidence_deg,
                    points_per_image_target=points_per_image)
    return assemble_block(
        cameras_truth=table(n_s), cameras_observed=table(1 if shared_camera else n_s),
        image_camera_observed=np.zeros(len(image_sensor), dtype=np.int64) if shared_camera else image_sensor,
        layout=layout, sensor_from_rig=sensor_from_rig, rig_from_world=rig_from_world, image_name=image_name,
        candidates=candidates, normals=normals,
        visibility=Visibility(margin_px=8.0, min_depth=0.5, max_range=max_range_m,
                              max_incidence_deg=max_incidence_deg),
        target_per_image=points_per_image, noise_px=noise_px,
        perturbation=Perturbation(frame_m=frame_sigma_m, frame_deg=frame_sigma_deg, sensor_m=relative_sigma_m,
                                  sensor_deg=relative_sigma_deg, image_m=image_jitter_m, image_deg=image_jitter_deg),
        rng=rng, metadata=settings)


def simulate_forward_rig(out_dir: Path, *, noise_px: float = 0.5, seed: int = 0, shared_camera: bool = False,
                         num_heads: int = 6, num_exposures: int = 80, overwrite: bool = False) -> SimulatedBlock:
    """Build :func:`forward_rig_block` and write it to ``out_dir`` (model/, rig_config.json, truth.json)."""
    block = forward_rig_block(noise_px=noise_px, seed=seed, shared_camera=shared_camera, num_heads=num_heads,
                              num_exposures=num_exposures)
    write_block(block, out_dir, overwrite=overwrite)
    return block
