"""The Maltese-cross aerial block of Maset, Magri, Fusiello (2023) §5.1.

Five Phase One iXA 180 (10328 × 7760 px, 50 mm, 5.2 µm pixels): a nadir camera and four obliques
tilted 30° forward / backward / left / right, their centres 0.20 m from the nadir centre. The rig
frame is the nadir camera frame (reference sensor ``nadir/``). Nadir GSD 6 cm (flying height
f·GSD ≈ 577 m over the mean terrain), 60 % forward and 30 % side overlap of the nadir images,
serpentine strips. Tie points lie on smooth terrain with relief and cover the oblique footprints;
each image sees about 30 of them (every image that sees a kept point observes it).

World frame: x along the strips, y across, z up. Nadir camera (heading +x): image x points to −y
(long side across the track), image y to −x, optical axis down.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from colmap_rig.geometry.se3 import Rigid
from colmap_rig.scene.types import CameraTable
from colmap_rig.simulate.block import (Perturbation, SimulatedBlock, Visibility, assemble_block,
                                       full_rig_exposures, pinhole_cameras, random_rotations, rotation_about_axes,
                                       sensor_from_rig_from_lever_arms, write_block)

SENSORS = ("nadir", "forward", "backward", "left", "right")
WIDTH, HEIGHT = 10328, 7760
FOCAL_PX = 50.0 / 5.2e-3             # 50 mm / 5.2 µm = 9615.38 px


def maltese_rig(tilt_deg: float = 30.0, offset_m: float = 0.20) -> Rigid:
    """``sensor_from_rig`` (5,) of nadir, forward, backward, left, right (rig = nadir camera)."""
    tilt = np.deg2rad(tilt_deg)
    # sensor axes in the rig frame: forward / backward tilt about the rig x axis (towards −y / +y),
    # right / left about the rig y axis (towards +x / −x)
    rig_from_sensor = np.concatenate([
        np.eye(3)[None],
        rotation_about_axes(np.array([tilt, -tilt]), 0),
        rotation_about_axes(np.array([-tilt, tilt]), 1),
    ])
    direction = np.array([[0, 0, 0], [0, -1, 0], [0, 1, 0], [-1, 0, 0], [1, 0, 0]], dtype=float)
    return sensor_from_rig_from_lever_arms(rig_from_sensor, offset_m * direction)


def _terrain(rng: np.random.Generator, relief_m: float, n_waves: int = 6):
    """A smooth random height field h(x, y) (a sum of plane waves, wavelengths 0.6–3 km), |h| ≤ relief/2."""
    wavelength = rng.uniform(600.0, 3000.0, n_waves)
    azimuth = rng.uniform(0.0, np.pi, n_waves)
    phase = rng.uniform(0.0, 2 * np.pi, n_waves)
    amp = rng.uniform(0.5, 1.0, n_waves)
    amp *= 0.5 * relief_m / amp.sum()
    k = 2 * np.pi / wavelength[:, None] * np.stack([np.cos(azimuth), np.sin(azimuth)], 1)

    def height(xy: np.ndarray) -> np.ndarray:
        return np.sin(xy @ k.T + phase) @ amp

    return height


def maltese_block(*, noise_px: float = 0.5, seed: int = 0, shared_camera: bool = False,
                  num_strips: int = 4, exposures_per_strip: int = 20, gsd_m: float = 0.06,
                  forward_overlap: float = 0.60, side_overlap: float = 0.30, tilt_deg: float = 30.0,
                  offset_m: float = 0.20, relief_m: float = 40.0, attitude_sigma_deg: float = 1.0,
                  points_per_image: float = 30.0, nadir_sigma_m: float = 0.20, nadir_sigma_deg: float = 0.2,
                  relative_sigma_m: float = 0.05, relative_sigma_deg: float = 0.05,
                  image_jitter_m: float = 0.005, image_jitter_deg: float = 0.005, width: int = WIDTH,
                  height: int = HEIGHT, focal_px: float = FOCAL_PX, image_ext: str = ".jpg") -> SimulatedBlock:
    """The paper's Maltese-cross block (defaults: 4 strips × 20 exposures = 400 images).

    ``width``, ``height``, ``focal_px``: another sensor (the renderer's smaller images); the flight
    plan follows from them and ``gsd_m`` as for the paper's camera.

    The true attitude varies by ``attitude_sigma_deg`` per axis about the ideal flight plan.
    Initial values: nadir (frame) poses perturbed by ``nadir_sigma_*``, the relative orientations
    by ``relative_sigma_*`` (once per oblique sensor), every image by ``image_jitter_*`` on top;
    the observed model is unconstrained (one camera per head, or one for all with
    ``shared_camera``) and its points are triangulated from the perturbed poses.
    """
    rng = np.random.default_rng(seed)
    flying_height = focal_px * gsd_m
    base = (1 - forward_overlap) * height * gsd_m
    spacing = (1 - side_overlap) * width * gsd_m
    strip = np.repeat(np.arange(num_strips), exposures_per_strip)
    step = np.tile(np.arange(exposures_per_strip), num_strips)
    reverse = strip % 2 == 1
    step = np.where(reverse, exposures_per_strip - 1 - step, step)
    centres = np.stack([step * base, strip * spacing, np.full(len(strip), flying_height)], 1)
    heading = np.where(reverse, np.pi, 0.0)
    nadir_from_world0 = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    R = random_rotations(rng, len(strip), attitude_sigma_deg) @ nadir_from_world0 \
        @ np.swapaxes(rotation_about_axes(heading, 2), 1, 2)
    rig_from_world = Rigid(R, -np.einsum("nij,nj->ni", R, centres))
    sensor_from_rig = maltese_rig(tilt_deg, offset_m)

    n_s = len(SENSORS)
    layout, image_name = full_rig_exposures(tuple(SENSORS), len(strip), image_ext)
    image_sensor = layout.image_sensor

    def table(n: int) -> CameraTable:
        return pinhole_cameras(n, focal_px, width, height)

    # candidate tie points over the union of all footprints (obliques reach ≈ H·tan(52°) out)
    reach = flying_height * np.tan(np.deg2rad(tilt_deg) + np.arctan(0.5 * width / focal_px)) + 100.0
    lo = centres[:, :2].min(0) - reach
    hi = centres[:, :2].max(0) + reach
    # candidate density: about 4× the target in a nadir footprint
    n_cand = int(np.prod(hi - lo) / (width * gsd_m * height * gsd_m) * 4 * points_per_image)
    xy = rng.uniform(lo, hi, (n_cand, 2))
    terrain_height = _terrain(rng, relief_m)
    candidates = np.column_stack([xy, terrain_height(xy)])

    settings = dict(block="maltese", seed=seed, shared_camera=shared_camera, num_strips=num_strips,
                    exposures_per_strip=exposures_per_strip, gsd_m=gsd_m, flying_height_m=flying_height,
                    base_m=base, strip_spacing_m=spacing, forward_overlap=forward_overlap,
                    side_overlap=side_overlap, tilt_deg=tilt_deg, offset_m=offset_m, relief_m=relief_m,
                    attitude_sigma_deg=attitude_sigma_deg, points_per_image_target=points_per_image,
                    focal_px=focal_px, width=width, height=height)
    return assemble_block(
        cameras_truth=table(n_s), cameras_observed=table(1 if shared_camera else n_s),
        image_camera_observed=np.zeros(len(image_sensor), dtype=np.int64) if shared_camera else image_sensor,
        layout=layout, sensor_from_rig=sensor_from_rig, rig_from_world=rig_from_world, image_name=image_name,
        candidates=candidates, normals=None, visibility=Visibility(margin_px=16.0),
        target_per_image=points_per_image, noise_px=noise_px,
        perturbation=Perturbation(frame_m=nadir_sigma_m, frame_deg=nadir_sigma_deg, sensor_m=relative_sigma_m,
                                  sensor_deg=relative_sigma_deg, image_m=image_jitter_m, image_deg=image_jitter_deg),
        rng=rng, metadata=settings)


def simulate_maltese(out_dir: Path, *, noise_px: float = 0.5, seed: int = 0, shared_camera: bool = False,
                     overwrite: bool = False) -> SimulatedBlock:
    """Build :func:`maltese_block` and write it to ``out_dir`` (model/, rig_config.json, truth.json)."""
    block = maltese_block(noise_px=noise_px, seed=seed, shared_camera=shared_camera)
    write_block(block, out_dir, overwrite=overwrite)
    return block
