"""Real images of a simulated block: inverse mapping of every pixel onto a textured surface.

For each image every pixel centre is unprojected through the true camera (any COLMAP model of
``camera.models``, distortion inverted there), turned into a world ray with the image's true
``cam_from_world``, intersected with the scene (terrain by Newton's method, boxes by slabs, only
the boxes whose projection overlaps the image and only over the pixels of that projection), and
its albedo is looked up in the mip-mapped textures (``cv2.remap``) at the level of the pixel's
footprint. Lambertian shading under a fixed sun, optional vignetting and Gaussian noise; 8-bit
grey PNGs ``OUT/images/<sensor>/<frame>.png`` (the sensor name is the rig config's image prefix).

:func:`simulate_images` builds the aerial (Maltese cross) or street (forward rig) block at image
size, a scene its cameras see, renders it and writes the truth and COLMAP's rig config beside.
"""

from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from colmap_rig.camera.models import get_model
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.imageio import write_image
from colmap_rig.io.output import output_folder
from colmap_rig.io.rig_config import write_rig_config
from colmap_rig.jsonio import write_json
from colmap_rig.scene.types import CameraTable
from colmap_rig.simulate.block import SimulatedBlock, rays_in_cam, truth_dict
from colmap_rig.simulate.raycast import shade_pixels
from colmap_rig.simulate.scene_surface import GROUND, SUN, Hits, SceneSurface, aerial_surface, street_surface

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class RenderOptions:
    """Photometry of the rendered images."""

    noise_dn: float = 2.0            # Gaussian noise σ in 8-bit grey levels
    vignetting: float = 0.0          # relative fall-off at the image corners (0: none)
    ambient: float = 0.35            # share of the light that does not depend on the surface normal
    gain: float = 1.0                # exposure: grey level = 255 · gain · albedo · shading
    marker_supersampling: int = 3    # rays per pixel side on and about the markers (1: point samples)
    seed: int = 0


def pixel_grid(width: int, height: int) -> np.ndarray:
    """Pixel centres (H·W, 2) row-major, in COLMAP's convention (the first pixel's centre is (0.5, 0.5))."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    return np.column_stack([u.ravel(), v.ravel()])


def _frustum_slopes(cameras: CameraTable, camera: int, width: int, height: int) -> np.ndarray:
    """(4,) the largest x/z, −x/z, y/z, −y/z of the rays through the image border (9 per side), 5 % wider:
    the camera's view is within the four planes x ≤ a₀z, −x ≤ a₁z, y ≤ a₂z, −y ≤ a₃z."""
    s = np.linspace(0.0, 1.0, 9)
    border = np.concatenate([np.column_stack([s * width, np.zeros(9)]), np.column_stack([s * width, np.full(9, height)]),
                             np.column_stack([np.zeros(9), s * height]), np.column_stack([np.full(9, width), s * height])])
    rays = rays_in_cam(cameras, np.full(len(border), camera), border)
    x, y = rays[:, 0] / rays[:, 2], rays[:, 1] / rays[:, 2]
    return 1.05 * np.array([x.max(), -x.min(), y.max(), -y.min()])


def _box_rects(surface: SceneSurface, cameras: CameraTable, camera: int, cam_from_world: Rigid,
               width: int, height: int, margin_px: float = 8.0) -> np.ndarray:
    """(K, 5) box index and pixel rectangle (c0, c1, r0, r1) of the boxes in view: not wholly outside one
    of the view's side planes, and, when in front of the camera, with the projected corners' bounding
    rectangle (plus a margin) overlapping the image; a box in view reaching behind the camera gets the
    whole image."""
    boxes = surface.boxes
    if len(boxes) == 0:
        return np.zeros((0, 5), np.int64)
    corner = np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"), -1).reshape(-1, 3)
    corners = boxes.lo[:, None, :] + corner[None] * (boxes.hi - boxes.lo)[:, None, :]           # (B, 8, 3)
    in_cam = corners.reshape(-1, 3) @ cam_from_world.rotation[0].T + cam_from_world.translation[0]
    a = _frustum_slopes(cameras, camera, width, height)
    x, y, z = (in_cam[:, k].reshape(-1, 8) for k in range(3))
    outside = (x > a[0] * z).all(1) | (-x > a[1] * z).all(1) | (y > a[2] * z).all(1) | (-y > a[3] * z).all(1)
    front = in_cam[:, 2] > 1e-3
    uv = np.full((len(in_cam), 2), np.nan)
    uv[front] = get_model(cameras.model[camera]).project(in_cam[front], cameras.params[camera])[0]
    front, uv = front.reshape(-1, 8), uv.reshape(-1, 8, 2)
    lo = np.floor(np.where(front[..., None], uv, np.inf).min(1) - margin_px)
    hi = np.ceil(np.where(front[..., None], uv, -np.inf).max(1) + margin_px)
    partly = front.any(1) & ~front.all(1)
    lo[partly], hi[partly] = 0, [width, height]
    c0, r0 = np.maximum(lo, 0).T
    c1, r1 = np.minimum(hi, [width, height]).T
    keep = front.any(1) & ~outside & (c0 < c1) & (r0 < r1)
    return np.column_stack([np.flatnonzero(keep), c0[keep], c1[keep], r0[keep], r1[keep]]).astype(np.int64)


def _focal_px(cameras: CameraTable, camera: int) -> float:
    """Mean focal length in pixels of any model: the derivative of its projection on the optical axis."""
    J = get_model(cameras.model[camera]).project(np.array([[0.0, 0.0, 1.0]]), cameras.params[camera])[1]
    return float(0.5 * (J[0, 0, 0] + J[0, 1, 1]))


def _on_markers(surface: SceneSurface, hits: Hits, margin_m: float) -> np.ndarray:
    """Rows (K,) of the ground hits within ``margin_m`` of a marker plate's rectangle."""
    if not surface.markers:
        return np.zeros(0, np.int64)
    corners = np.array([m["corners"] for m in surface.markers])[..., :2]          # (M, 4, 2)
    lo, hi = corners.min(axis=1) - margin_m, corners.max(axis=1) + margin_m
    ground = np.flatnonzero(hits.material == GROUND)
    xy = hits.point[ground, :2]
    near = np.zeros(len(ground), bool)
    for a, b in zip(lo, hi):                               # a few markers: a loop over them, vectorised over pixels
        near |= np.all((xy >= a) & (xy <= b), axis=1)
    return ground[near]


def render_image(surface: SceneSurface, cameras: CameraTable, camera: int, cam_from_world: Rigid,
                 rays: np.ndarray, vignette: np.ndarray, options: RenderOptions,
                 rng: np.random.Generator) -> np.ndarray:
    """One grey image (H, W) uint8 of camera ``camera`` at ``cam_from_world`` (1,); ``rays`` (H·W, 3)
    the camera's pixel rays (z = 1), ``vignette`` (H·W,) float32 its fall-off factors.

    Pixels are point samples of the scene except on and about the markers, where each pixel is the
    mean of ``options.marker_supersampling``² rays spread over its area, as a sensor integrates the
    light: point samples of an edge lock onto the pixel grid (edges parallel to it move by up to
    a tenth of a pixel), which the coded-target measurements would inherit."""
    width, height = int(cameras.width[camera]), int(cameras.height[camera])
    R, t = cam_from_world.rotation[0], cam_from_world.translation[0]
    centre = -R.T @ t
    hits = surface.intersect(centre, rays, _box_rects(surface, cameras, camera, cam_from_world, width, height),
                             width, rotation=R.T)
    noise = None
    if options.noise_dn > 0:
        noise = rng.standard_normal(len(rays), dtype=np.float32)
        noise *= np.float32(options.noise_dn)
    focal = _focal_px(cameras, camera)
    image = shade_pixels(hits, surface, (focal, options.ambient, 255.0 * options.gain, *SUN), vignette, noise)
    s = options.marker_supersampling
    rows = _on_markers(surface, hits, margin_m=1.0) if s > 1 else np.zeros(0, np.int64)
    if rows.size:
        offsets = (np.arange(s) + 0.5) / s - 0.5
        du, dv = (a.ravel() for a in np.meshgrid(offsets, offsets))
        uv = np.column_stack([rows % width + 0.5, rows // width + 0.5])
        sub = (uv[:, None, :] + np.column_stack([du, dv])[None]).reshape(-1, 2)
        sub_rays = rays_in_cam(cameras, np.full(len(sub), camera), sub).astype(np.float32)
        sub_hits = surface.intersect(centre, sub_rays, None, None, rotation=R.T)
        # each ray a 1/s² of the pixel: its footprint 1/s of the pixel's (the texture level follows)
        sub_grey = shade_pixels(sub_hits, surface, (focal * s, options.ambient, 255.0 * options.gain, *SUN),
                                np.ones(len(sub_rays), np.float32), None)
        value = sub_grey.reshape(len(rows), s * s).mean(axis=1, dtype=np.float32) * vignette[rows]
        if noise is not None:
            value += noise[rows]
        image[rows] = np.clip(np.rint(value), 0, 255).astype(np.uint8)
    return image.reshape(height, width)


def _camera_rays(cameras: CameraTable, camera: int, options: RenderOptions) -> tuple[np.ndarray, np.ndarray]:
    """The pixel rays (H·W, 3) float32 (z = 1) of ``camera`` and its vignetting factors (H·W,) float32."""
    w, h = int(cameras.width[camera]), int(cameras.height[camera])
    uv = pixel_grid(w, h)
    rays = rays_in_cam(cameras, np.full(len(uv), camera), uv).astype(np.float32)
    r2 = np.sum(((uv - [w / 2, h / 2]) / np.hypot(w / 2, h / 2)) ** 2, axis=1)
    return rays, (1.0 - options.vignetting * r2).astype(np.float32)


def render_block(block: SimulatedBlock, surface: SceneSurface, images_dir: Path, *,
                 cameras: CameraTable | None = None, options: RenderOptions = RenderOptions(),
                 progress: bool = True) -> list[Path]:
    """Render every image of ``block`` (true poses, true ``cameras`` (or the block's)) to
    ``images_dir/<image name with .png>``; returns the paths written.

    One process: the per-pixel loops run on the OpenMP threads of the compiled kernels, and the PNGs
    are compressed by one writer thread while the next image renders (forked workers were tried:
    forked after pycolmap/cv2/OpenMP had started their thread pools they hung). Every image has its
    own noise seed, so any subset renders alike."""
    truth = block.truth
    cameras = truth.cameras if cameras is None else cameras
    cam_from_world = truth.cam_from_world()
    origin = np.asarray(truth.origin, dtype=float)
    cam_from_world = Rigid(cam_from_world.rotation, cam_from_world.translation
                           - np.einsum("nij,j->ni", cam_from_world.rotation, origin))
    rays: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    paths, pending = [], []
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="png") as writer:
        for i in tqdm(range(truth.num_images), desc="rendering", unit="image", disable=not progress):
            c = int(truth.image_camera[i])
            if c not in rays:
                rays[c] = _camera_rays(cameras, c, options)
            rng = np.random.default_rng([options.seed, i])
            image = render_image(surface, cameras, c, cam_from_world[i], *rays[c], options, rng)
            paths.append(Path(images_dir) / Path(truth.image_name[i]).with_suffix(".png"))
            pending.append(writer.submit(write_image, paths[-1], image))
            if len(pending) > 2:                       # at most two images wait for the writer
                pending.pop(0).result()
        for job in pending:
            job.result()
    return paths


# ---------------------------------------------------------------- blocks with images


def _ground_footprint(block: SimulatedBlock, cameras: CameraTable, z: float) -> tuple[np.ndarray, np.ndarray]:
    """Bounding rectangle lo (2,), hi (2,) of where the images' border rays meet the plane ``z``."""
    truth = block.truth
    cam_from_world = truth.cam_from_world()
    pts = []
    for c in np.unique(truth.image_camera):
        w, h = int(cameras.width[c]), int(cameras.height[c])
        s = np.linspace(0.0, 1.0, 9)
        border = np.concatenate([np.column_stack([s * w, np.zeros(9)]), np.column_stack([s * w, np.full(9, h)]),
                                 np.column_stack([np.zeros(9), s * h]), np.column_stack([np.full(9, w), s * h])])
        rays = rays_in_cam(cameras, np.full(len(border), c), border)
        for i in np.flatnonzero(truth.image_camera == c):
            R = cam_from_world.rotation[i]
            centre = -R.T @ cam_from_world.translation[i] + truth.origin
            d = rays @ R
            t = (z - centre[2]) / np.where(d[:, 2] < -1e-6, d[:, 2], np.nan)
            pts.append(centre[:2] + t[:, None] * d[:, :2])
    pts = np.concatenate(pts)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    return pts.min(0), pts.max(0)


def _with_distortion(cameras: CameraTable, k1: float) -> CameraTable:
    """The PINHOLE cameras as RADIAL with k1 (k2 = −k1/4: a barrel or pincushion that stays monotone)."""
    params = tuple(np.array([0.5 * (p[0] + p[1]), p[2], p[3], k1, -0.25 * k1]) for p in cameras.params)
    return replace(cameras, model=("RADIAL",) * len(cameras), params=params)


def _split_exposures(num_exposures: int) -> tuple[int, int]:
    """(strips, exposures per strip): the largest divisor of num_exposures not above its square root."""
    strips = max(d for d in range(1, int(np.sqrt(num_exposures)) + 1) if num_exposures % d == 0)
    return strips, num_exposures // strips


def rendered_block(kind: str, *, num_exposures: int = 25, width: int = 1024, height: int = 768,
                   num_heads: int = 5, distortion: float = 0.0, num_markers: int = 0,
                   marker_size_m: float | None = None, gsd_m: float = 0.25, seed: int = 0):
    """The block (true poses and cameras at image size), the true cameras (with ``distortion``) and
    the scene surface its cameras see, for ``kind`` "maltese" (aerial, 5 heads) or "forward" (street,
    ``num_heads`` heads). Returns (block, cameras, surface)."""
    rng = np.random.default_rng(seed + 7919)
    if kind == "maltese":
        from colmap_rig.simulate.maltese import FOCAL_PX, WIDTH, maltese_block

        strips, per_strip = _split_exposures(num_exposures)
        block = maltese_block(seed=seed, num_strips=strips, exposures_per_strip=per_strip, gsd_m=gsd_m,
                              relief_m=20.0, width=width, height=height, focal_px=FOCAL_PX * width / WIDTH,
                              image_ext=".png", points_per_image=10.0)
        cameras = _with_distortion(block.truth.cameras, distortion) if distortion else block.truth.cameras
        lo, hi = _ground_footprint(block, cameras, 0.0)
        lo, hi = lo - 60.0, hi + 60.0
        centres = block.truth.rig_from_world.target_origin_in_source()[:, :2]
        c_lo, c_hi = centres.min(0), centres.max(0)
        side = int(np.ceil(np.sqrt(num_markers)))
        gx, gy = np.meshgrid(np.linspace(0.1, 0.9, side), np.linspace(0.1, 0.9, side))
        marker_xy = (c_lo + np.column_stack([gx.ravel(), gy.ravel()]) * (c_hi - c_lo))[:num_markers]
        surface = aerial_surface(rng, lo, hi, texel=gsd_m, marker_centres=marker_xy,
                                 marker_size_m=marker_size_m or 40 * gsd_m)
    elif kind == "forward":
        from colmap_rig.simulate.forward_rig import forward_rig_block

        block = forward_rig_block(seed=seed, num_heads=num_heads, num_exposures=num_exposures, width=width,
                                  height=height, focal_px=0.625 * width, image_ext=".png", points_per_image=20.0)
        cameras = _with_distortion(block.truth.cameras, distortion) if distortion else block.truth.cameras
        x = block.truth.rig_from_world.target_origin_in_source()[:, 0]
        half_width = float(block.metadata["street_half_width_m"])
        marker_x = np.linspace(x.min(), x.max(), num_markers + 2)[1:-1]
        marker_xy = np.column_stack([marker_x, np.where(np.arange(num_markers) % 2 == 0, 2.0, -2.0)])
        surface = street_surface(rng, (x.min() - 80.0, x.max() + 80.0), half_width,
                                 marker_centres=marker_xy, marker_size_m=marker_size_m or 0.6)
    else:
        raise ValueError(f"kind={kind!r} but expected 'maltese' or 'forward'")
    return block, cameras, surface


def simulate_images(kind: str, out_dir: Path, *, num_exposures: int = 25, width: int = 1024, height: int = 768,
                    num_heads: int = 5, distortion: float = 0.0, num_markers: int = 0,
                    marker_size_m: float | None = None, gsd_m: float = 0.25, options: RenderOptions = RenderOptions(),
                    seed: int = 0, overwrite: bool = False, progress: bool = True) -> dict:
    """Render a block to ``out_dir``: images/<sensor>/<frame>.png, rig_config.json (COLMAP's format:
    the true cameras, the initial relative orientations as the other simulators write them) and
    truth.json (true poses, cameras, the surface and the markers' 3-D corners). Returns the truth."""
    block, cameras, surface = rendered_block(kind, num_exposures=num_exposures, width=width, height=height,
                                             num_heads=num_heads, distortion=distortion, num_markers=num_markers,
                                             marker_size_m=marker_size_m, gsd_m=gsd_m, seed=seed)
    if num_markers and len(surface.markers) < num_markers:
        logger.warning("%d of %d markers fell outside the textured ground and were left out",
                       num_markers - len(surface.markers), num_markers)
    truth = truth_dict(block)
    del truth["points3D"]                  # the tie-point simulation's points; the images show the surface
    truth["description"] = ("colmap-rig rendered block ground truth; quaternions [w, x, y, z]; world coordinates; "
                            "pixel centres at +0.5 (COLMAP)")
    truth["cameras"] = {name: {"model": cameras.model[c], "width": int(cameras.width[c]),
                               "height": int(cameras.height[c]), "params": cameras.params[c].tolist()}
                        for name, c in zip(block.layout_truth.sensor_name, block.layout_truth.sensor_camera)}
    truth["surface"] = surface.to_json()
    truth["markers"] = list(surface.markers)
    truth["render"] = dict(vars(options), kind=kind, num_exposures=num_exposures, width=width, height=height,
                           distortion=distortion, gsd_m=gsd_m)
    with output_folder(Path(out_dir), overwrite=overwrite) as tmp:
        render_block(block, surface, tmp / "images", cameras=cameras, options=options, progress=progress)
        write_rig_config(tmp / "rig_config.json", block.layout_truth, cameras, block.sensor_from_rig_initial,
                         with_poses=True)
        write_json(tmp / "truth.json", truth, indent=1)
    logger.info("rendered %d images of %d exposures × %d heads at %d×%d to %s", block.truth.num_images,
                len(block.truth.rig_from_world), block.layout_truth.num_sensors, width, height, out_dir)
    return truth
