"""Exact undistortion for dense matching: the pinhole image of every adjusted camera.

For each image, the maps of ``cv2.remap`` are computed by our own camera chain: every pixel of
the pinhole image is a ray ``K⁻¹ (x, y, 1)`` that the image's calibration (any COLMAP model, the
photogrammetric Brown model with its affinity, image-variant values) projects into the source
image — no approximating OpenCV model. The workspace is COLMAP's undistorted layout
(``images/``, ``sparse/`` with PINHOLE cameras, ``stereo/`` with ``patch-match.cfg`` and
``fusion.cfg``), the input of ``colmap patch_match_stereo`` (and of OpenMVS' COLMAP import).

Pixel coordinates are COLMAP's (the top-left pixel's centre at (0.5, 0.5)); OpenCV's maps hold
coordinates with pixel centres at integers, hence the ½-pixel shifts.
"""

from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from colmap_rig import imageio
from colmap_rig.camera.calibration import ColmapCalibration
from colmap_rig.config import Interpolation, UndistortScale as Scale
from colmap_rig.errors import InputError
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.imagetools.cameras import ImageCamera, image_cameras, nominal_pinhole
from colmap_rig.io import colmap_model
from colmap_rig.io.output import output_folder
from colmap_rig.scene.types import CameraTable, RigLayout, Scene

logger = logging.getLogger(__name__)

MAX_SCALE = 2.0            # ``max`` keeps at most twice the nominal extent on each side (COLMAP's max_scale)
PATCH_MATCH_SOURCES = 20   # COLMAP's default number of source images per reference image (``__auto__, 20``)
_CHUNK = 1 << 16           # pixels per map chunk (bounds the Jacobian arrays of the chain)
_COARSE = 8                # grid step [px] of the exact projections the maps interpolate
_CHECK_PX = 1e-3           # largest interpolation error accepted at the grid cells' centres [px]


@dataclass(frozen=True)
class Undistorted:
    """The pinhole camera of one source camera: PINHOLE ``params`` (fx, fy, cx, cy) at ``width`` × ``height``."""

    params: np.ndarray
    width: int
    height: int

    @property
    def calibration(self) -> ColmapCalibration:
        return ColmapCalibration("PINHOLE", self.width, self.height)


def _border(width: int, height: int) -> dict[str, np.ndarray]:
    """Pixel centres along the four edges of a width × height image: {left, right, top, bottom} (K, 2)."""
    u = np.linspace(0.5, width - 0.5, max(width, 2))
    v = np.linspace(0.5, height - 0.5, max(height, 2))
    return {"left": np.column_stack([np.full_like(v, 0.5), v]),
            "right": np.column_stack([np.full_like(v, width - 0.5), v]),
            "top": np.column_stack([u, np.full_like(u, 0.5)]),
            "bottom": np.column_stack([u, np.full_like(u, height - 0.5)])}


def pinhole_points(rays: np.ndarray, pinhole: np.ndarray) -> np.ndarray:
    """rays (N, 3), PINHOLE params (4,) -> (N, 2) pixels; NaN for rays not in front (z ≤ 1e-9 |ray|)."""
    fx, fy, cx, cy = pinhole
    with np.errstate(all="ignore"):
        front = rays[:, 2] > 1e-9 * np.linalg.norm(rays, axis=1)
        out = np.column_stack([fx * rays[:, 0] / rays[:, 2] + cx, fy * rays[:, 1] / rays[:, 2] + cy])
    out[~front] = np.nan
    return out


def undistort_points(camera: ImageCamera, pinhole: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """pixels (N, 2) of the source image -> (N, 2) in the pinhole image with ``pinhole`` (4,); NaN where the
    pixel has no ray in front of the camera."""
    with np.errstate(all="ignore"):
        rays = camera.calibration.unproject(np.asarray(pixels, dtype=np.float64), camera.params)
    return pinhole_points(rays, pinhole)


def undistorted_camera(camera: ImageCamera, scale: Scale | str = Scale.MAX) -> Undistorted:
    """The pinhole camera of ``camera``: its nominal focal lengths, the image extent chosen by ``scale``."""
    cal = camera.calibration
    nominal = nominal_pinhole(cal, camera.params)
    if Scale(scale) == Scale.ONE:
        return Undistorted(nominal, cal.width, cal.height)
    edges = {side: undistort_points(camera, nominal, px) for side, px in _border(cal.width, cal.height).items()}
    fx, fy, cx, cy = nominal
    lo = np.array([cx - MAX_SCALE * cx, cy - MAX_SCALE * cy])            # the limits of MAX_SCALE
    hi = np.array([cx + MAX_SCALE * (cal.width - cx), cy + MAX_SCALE * (cal.height - cy)])
    with np.errstate(invalid="ignore"):
        if Scale(scale) == Scale.MAX:
            every = np.concatenate(list(edges.values()))
            first, last = np.nanmin(every, axis=0), np.nanmax(every, axis=0)
        else:                     # COLMAP's rule: the innermost point of each edge
            first = np.array([np.nanmax(edges["left"][:, 0]), np.nanmax(edges["top"][:, 1])])
            last = np.array([np.nanmin(edges["right"][:, 0]), np.nanmin(edges["bottom"][:, 1])])
    first = np.where(np.isfinite(first), np.maximum(first, lo), lo)
    last = np.where(np.isfinite(last), np.minimum(last, hi), hi)
    size = np.maximum(np.ceil(last - first + 1.0 - 1e-9), 1.0).astype(int)      # pixel centres first .. last
    centre = (first + last) / 2.0 - (size - 1) / 2.0                            # centred in the new frame
    principal = np.array([cx, cy]) - (centre - 0.5)
    return Undistorted(np.array([fx, fy, *principal]), int(size[0]), int(size[1]))


def _project_pixels(camera: ImageCamera, target: Undistorted, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(N, 2) source pixels (COLMAP coordinates, NaN where undefined) of the pinhole pixels (x, y) (N,) each."""
    fx, fy, cx, cy = target.params
    out = np.empty((len(x), 2))
    for start in range(0, len(x), _CHUNK):
        sl = slice(start, start + _CHUNK)
        rays = np.column_stack([(x[sl] - cx) / fx, (y[sl] - cy) / fy, np.ones(len(x[sl]))])
        with np.errstate(all="ignore"):
            out[sl] = camera.calibration.project(rays, camera.params)
    out[~np.all(np.isfinite(out), axis=1)] = np.nan
    return out


def _interpolated(grid: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(N, 2) cubic-spline interpolation (float64) at pixels (x, y) of values ``grid`` (h, w, 2) given at the
    nodes (0.5 + _COARSE·i, 0.5 + _COARSE·j); NaN nodes take their nearest defined node's value first (the
    cells about them fail the check of :func:`undistortion_maps`). cv2.remap would quantise the positions to
    1/32 of a grid cell."""
    from scipy.ndimage import distance_transform_edt, map_coordinates

    filled = grid.copy()
    bad = ~np.all(np.isfinite(grid), axis=2)
    if bad.all():
        filled[:] = 0.0
    elif bad.any():
        iy, ix = distance_transform_edt(bad, return_distances=False, return_indices=True)
        filled = grid[iy, ix]
    coords = np.stack([(y - 0.5) / _COARSE, (x - 0.5) / _COARSE])
    return np.column_stack([map_coordinates(filled[..., k], coords, order=3, mode="nearest") for k in range(2)])


def undistortion_maps(camera: ImageCamera, target: Undistorted) -> tuple[np.ndarray, np.ndarray]:
    """``cv2.remap`` maps (H', W') float32 each: for every pixel of the pinhole image ``target``, the source
    pixel (OpenCV coordinates: centres at integers) that the camera's calibration projects its ray to;
    −1 where the ray has no source pixel (the camera's projection undefined there).

    The calibration's ``project`` runs exactly on a grid every _COARSE pixels and at the centre of every
    grid cell; the maps interpolate the grid bicubically where the cell centres agree with it to _CHECK_PX,
    and are the exact projections in the cells (and their cubic neighbours) where they do not."""
    W, H = target.width, target.height
    nx, ny = -(-W // _COARSE) + 1, -(-H // _COARSE) + 1
    node_x, node_y = np.arange(nx) * _COARSE + 0.5, np.arange(ny) * _COARSE + 0.5
    gx, gy = np.meshgrid(node_x, node_y)
    grid = _project_pixels(camera, target, gx.ravel(), gy.ravel()).reshape(ny, nx, 2)
    cx, cy = np.meshgrid(node_x[:-1] + _COARSE / 2, node_y[:-1] + _COARSE / 2)
    exact = _project_pixels(camera, target, cx.ravel(), cy.ravel())
    with np.errstate(invalid="ignore"):
        err = np.max(np.abs(_interpolated(grid, cx.ravel(), cy.ravel()) - exact), axis=1)
    bad = ~(err <= _CHECK_PX).reshape(ny - 1, nx - 1)
    if bad.any():                                         # the cubic support reaches two cells further
        bad = imageio.cv2.dilate(bad.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    idx = np.arange(H * W)
    x, y = idx % W + 0.5, idx // W + 0.5
    src = _interpolated(grid, x, y)
    redo = bad[np.minimum((y // _COARSE).astype(int), ny - 2), np.minimum((x // _COARSE).astype(int), nx - 2)]
    if redo.any():
        logger.debug("%s: exact projection for %d of %d pixels", camera.key, int(redo.sum()), H * W)
        src[redo] = _project_pixels(camera, target, x[redo], y[redo])
    src = src - 0.5
    src[~np.all(np.isfinite(src), axis=1)] = -1.0
    src = src.astype(np.float32)
    return src[:, 0].reshape(H, W), src[:, 1].reshape(H, W)


def _interpolation_flag(interpolation: Interpolation) -> int:
    cv2 = imageio.cv2
    return {Interpolation.LINEAR: cv2.INTER_LINEAR, Interpolation.CUBIC: cv2.INTER_CUBIC,
            Interpolation.LANCZOS: cv2.INTER_LANCZOS4}[Interpolation(interpolation)]


def undistort_image(image: np.ndarray, maps: tuple[np.ndarray, np.ndarray],
                    interpolation: Interpolation = Interpolation.LINEAR) -> np.ndarray:
    """The pinhole image of ``image`` (H, W[, C], any dtype cv2.remap takes) by ``maps``; blank (0) borders."""
    cv2 = imageio.cv2
    return cv2.remap(image, maps[0], maps[1], _interpolation_flag(interpolation), borderMode=cv2.BORDER_CONSTANT,
                     borderValue=0)


# ------------------------------------------------------------------------------------ the workspace


def _undistorted_scene(scene: Scene, cameras: list[ImageCamera], targets: dict[str, Undistorted],
                       keys: list[str]) -> Scene:
    """The scene with PINHOLE cameras (one per key) and undistorted keypoints; the rig layout kept when the
    keys are the cameras, otherwise one rig per new camera and one frame per image (poses cam_from_world)."""
    key_index = {k: j for j, k in enumerate(keys)}
    image_key = np.array([key_index[c.key] for c in cameras], dtype=np.int64)
    table = CameraTable(
        camera_id=np.arange(1, len(keys) + 1, dtype=np.int64), model=("PINHOLE",) * len(keys),
        width=np.array([targets[k].width for k in keys], dtype=np.int64),
        height=np.array([targets[k].height for k in keys], dtype=np.int64),
        params=tuple(targets[k].params.copy() for k in keys))
    keypoints = []
    for i, cam in enumerate(cameras):
        kp = undistort_points(cam, targets[cam.key].params, scene.keypoints[i]) if len(scene.keypoints[i]) \
            else np.zeros((0, 2))
        keypoints.append(kp)
    obs_xy = np.array([keypoints[i][k] for i, k in zip(scene.obs_image, scene.obs_keypoint)]).reshape(-1, 2)
    keep = np.all(np.isfinite(obs_xy), axis=1)
    if not keep.all():
        logger.warning("%d image points have no ray in front of their camera: left out of the tracks",
                       int(np.sum(~keep)))
    keypoints = [np.where(np.isfinite(kp), kp, -1.0) for kp in keypoints]
    changes = dict(cameras=table, image_camera=image_key, keypoints=tuple(keypoints),
                   obs_image=scene.obs_image[keep], obs_point=scene.obs_point[keep],
                   obs_keypoint=scene.obs_keypoint[keep], obs_xy=obs_xy[keep])
    lay = scene.layout
    if len(keys) == len(scene.cameras) and np.array_equal(image_key, scene.image_camera):
        return scene.with_changes(**changes)
    I = scene.num_images
    layout = RigLayout(
        rig_id=table.camera_id.copy(), rig_ref_sensor=np.arange(len(keys)), sensor_rig=np.arange(len(keys)),
        sensor_camera=np.arange(len(keys)), sensor_name=tuple(keys), frame_id=scene.image_id.copy(),
        frame_rig=image_key.copy(), frame_name=tuple(scene.image_name), image_sensor=image_key.copy(),
        image_frame=np.arange(I))
    return scene.with_changes(**changes, layout=layout, sensor_from_rig=Rigid.identity(len(keys)),
                              rig_from_world=scene.cam_from_world(), frame_posed=scene.image_posed.copy())


def _write_stereo(folder: Path, names: list[str]) -> None:
    """``stereo/`` as COLMAP's undistorter leaves it: patch-match.cfg, fusion.cfg, empty map folders;
    and the two scripts that run COLMAP's dense pipeline on the workspace."""
    stereo = folder / "stereo"
    for sub in ("depth_maps", "normal_maps", "consistency_graphs"):
        for name in names:
            (stereo / sub / name).parent.mkdir(parents=True, exist_ok=True)
    (stereo / "patch-match.cfg").write_text("".join(f"{n}\n__auto__, {PATCH_MATCH_SOURCES}\n" for n in names))
    (stereo / "fusion.cfg").write_text("".join(f"{n}\n" for n in names))
    for kind, geometric in (("photometric", "false"), ("geometric", "true")):
        (folder / f"run-colmap-{kind}.sh").write_text(
            "# You must set $COLMAP_EXE_PATH to \n# the directory containing the COLMAP executables.\n"
            "$COLMAP_EXE_PATH/colmap patch_match_stereo \\\n  --workspace_path . \\\n  --workspace_format COLMAP \\\n"
            f"  --PatchMatchStereo.max_image_size 2000 \\\n  --PatchMatchStereo.geom_consistency {geometric}\n"
            "$COLMAP_EXE_PATH/colmap stereo_fusion \\\n  --workspace_path . \\\n  --workspace_format COLMAP \\\n"
            f"  --input_type {kind} \\\n  --output_path ./fused.ply\n")


def undistort_workspace(refined: Path, images: Path, out: Path, *, scale: Scale | str = Scale.MAX,
                        interpolation: Interpolation | str = Interpolation.LINEAR,
                        jpeg_quality: int = imageio.JPEG_QUALITY, workers: int = 2, overwrite: bool = False,
                        progress: bool | None = None) -> dict:
    """``colmap-rig undistort``: the undistorted workspace of a refined output folder (posed images only).

    Images keep their file name, format and dtype (JPEG at ``jpeg_quality``); ``workers`` threads
    remap and write them (cv2 releases the GIL). Returns a summary {images, cameras: [...]}.
    """
    from tqdm import tqdm

    refined, images = Path(refined), Path(images)
    if not images.is_dir():
        raise InputError(images, "image folder not found")
    scene = colmap_model.read_model(refined)
    posed = np.flatnonzero(scene.image_posed)
    cameras = image_cameras(scene, refined)
    keys = list(dict.fromkeys(cameras[i].key for i in range(scene.num_images)))
    first = {c.key: c for c in reversed(cameras)}
    targets = {k: undistorted_camera(first[k], scale) for k in keys}
    missing = [scene.image_name[i] for i in posed if not (images / scene.image_name[i]).is_file()]
    if missing:
        raise InputError(images / missing[0], f"image not found ({len(missing)} of {len(posed)} posed images missing)")
    maps: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    flag = Interpolation(interpolation)

    with output_folder(out, overwrite=overwrite, inputs=[refined, images]) as tmp:
        def one(i: int) -> None:
            name = scene.image_name[i]
            image = imageio.read_image(images / name, unchanged=True)
            target = tmp / "images" / name
            target.parent.mkdir(parents=True, exist_ok=True)
            imageio.write_image(target, undistort_image(image, maps[cameras[i].key], flag), jpeg_quality=jpeg_quality)

        quiet = None if progress is None else not progress
        for k in tqdm(keys, desc="maps", unit="camera", disable=quiet, leave=False):
            maps[k] = undistortion_maps(first[k], targets[k])
        with ThreadPoolExecutor(max(1, int(workers))) as pool:
            for _ in tqdm(pool.map(one, posed.tolist()), total=len(posed), desc="undistorting", unit="image",
                          disable=quiet, leave=False):
                pass
        (tmp / "sparse").mkdir()
        colmap_model.write_model_files(_undistorted_scene(scene, cameras, targets, keys), tmp / "sparse")
        _write_stereo(tmp, [scene.image_name[i] for i in posed])
    summary = {"images": int(len(posed)), "output": str(out), "scale": str(Scale(scale)),
               "cameras": [{"key": k, "model": first[k].calibration.name, "width": targets[k].width,
                            "height": targets[k].height, "pinhole": [float(v) for v in targets[k].params]}
                           for k in keys]}
    logger.info("undistorted %d images of %d cameras into %s", len(posed), len(keys), out)
    return summary
