"""Shared machinery of the synthetic blocks: truth, visibility, point selection, perturbation, writing.

A simulator designs a rig (sensors, ``sensor_from_rig``), a trajectory (``rig_from_world`` per
exposure) and candidate object points; :func:`assemble_block` then projects the candidates into
all images at once (vectorised, in chunks), keeps a subset so that each image sees about a target number of points,
adds Gaussian pixel noise, perturbs the poses and triangulates initial points.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from colmap_rig.camera.models import get_model
from colmap_rig.geometry import so3
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.indexsets import distinct, without
from colmap_rig.io.colmap_model import write_model
from colmap_rig.jsonio import write_json
from colmap_rig.io.output import output_folder
from colmap_rig.io.rig_config import write_rig_config
from colmap_rig.scene.types import CameraTable, RigLayout, Scene

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class SimulatedBlock:
    """A synthetic block: exact truth and the noisy, perturbed model an SfM run would hand over.

    ``truth`` holds exact poses (with the true rig layout), points and noise-free observations;
    ``observed`` holds noisy observations and perturbed initial values, either unconstrained (one
    trivial rig per camera, one frame per image) or with rigs. Observations of both are in the same
    order (``obs_*`` arrays correspond row by row) and images share ids and names.
    """

    truth: Scene
    observed: Scene
    layout_truth: RigLayout
    sensor_from_rig_truth: Rigid     # (S,) identity for the reference sensor
    sensor_from_rig_initial: Rigid   # (S,) the truth perturbed once per sensor: what rig_config.json gives
    metadata: dict = field(default_factory=dict)


@dataclass(frozen=True, kw_only=True)
class Perturbation:
    """Gaussian perturbation of the initial values (σ per axis; rotations as rotation vectors)."""

    frame_m: float                   # rig_from_world: centre in world units
    frame_deg: float                 # rig_from_world: rotation
    sensor_m: float                  # sensor_from_rig of non-reference sensors: lever arm
    sensor_deg: float                # sensor_from_rig: rotation
    image_m: float                   # every image's composed pose on top (SfM gives each its own)
    image_deg: float


def random_rotations(rng: np.random.Generator, n: int, sigma_deg: float) -> np.ndarray:
    """(n, 3, 3) rotations exp(δ) with δ ~ N(0, σ²) per axis (σ in degrees)."""
    return so3.exp(rng.normal(0.0, np.deg2rad(sigma_deg), (n, 3)))


def perturb_pose(b_from_a: Rigid, rng: np.random.Generator, sigma_m: float, sigma_deg: float) -> Rigid:
    """Perturb N poses ``b_from_a``: the origin of b (in frame a) by N(0, σ_m²) per axis and the
    rotation by exp(δ) on the left, δ ~ N(0, σ²) per axis (small angles: as Euler-angle noise)."""
    n = len(b_from_a)
    centre = b_from_a.target_origin_in_source() + rng.normal(0.0, sigma_m, (n, 3))
    R = random_rotations(rng, n, sigma_deg) @ b_from_a.rotation
    return Rigid(R, -np.einsum("nij,nj->ni", R, centre))


def rotation_about_axes(angles_rad: np.ndarray, axis: int) -> np.ndarray:
    """(N, 3, 3) rotations by angles (N,) about coordinate axis 0 (x), 1 (y) or 2 (z)."""
    rotvec = np.zeros((len(angles_rad), 3))
    rotvec[:, axis] = angles_rad
    return so3.exp(rotvec)


def sensor_from_rig_from_lever_arms(rig_from_sensor_rotation: np.ndarray, lever_arm: np.ndarray) -> Rigid:
    """``sensor_from_rig`` (S,) from each sensor's axes in the rig frame (S, 3, 3) and its centre
    in the rig frame (the lever arm, (S, 3))."""
    R = np.swapaxes(rig_from_sensor_rotation, 1, 2)
    return Rigid(R, -np.einsum("nij,nj->ni", R, lever_arm))


# ---------------------------------------------------------------- projection and visibility


def _model_groups(cameras: CameraTable, camera_index: np.ndarray):
    """For each camera model present: (model, rows of camera_index, params (len(rows), P))."""
    models = np.asarray(cameras.model)
    for name in np.unique(models):
        cams = np.flatnonzero(models == name)
        row_of = np.full(len(cameras), -1)
        row_of[cams] = np.arange(len(cams))
        rows = np.flatnonzero(row_of[camera_index] >= 0)
        if rows.size:
            table = np.stack([cameras.params[c] for c in cams])
            yield get_model(str(name)), rows, table[row_of[camera_index[rows]]]


def project(cameras: CameraTable, camera_index: np.ndarray, points_in_cam: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N, 2) of points (N, 3) in the frames of cameras ``camera_index`` (N,)."""
    uv = np.empty((len(points_in_cam), 2))
    for model, rows, params in _model_groups(cameras, camera_index):
        uv[rows] = model.project(points_in_cam[rows], params)[0]
    return uv


def rays_in_cam(cameras: CameraTable, camera_index: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Rays (N, 3) with z = 1 through pixels uv (N, 2) of cameras ``camera_index`` (N,)."""
    rays = np.empty((len(uv), 3))
    for model, rows, params in _model_groups(cameras, camera_index):
        rays[rows] = model.unproject(uv[rows], params)
    return rays


@dataclass(frozen=True, kw_only=True)
class Visibility:
    """When a point counts as seen: in front, inside the image by a margin, within range, and
    (for points with a surface normal) not at grazing incidence."""

    margin_px: float = 16.0
    min_depth: float = 1e-3
    max_range: float = np.inf
    max_incidence_deg: float = 90.0


def _test_pairs(cameras: CameraTable, image_camera: np.ndarray, cam_from_world: Rigid, centres: np.ndarray,
                points: np.ndarray, normals: np.ndarray | None, visibility: Visibility,
                ii: np.ndarray, pp: np.ndarray):
    """The visible ones of the pairs (image ii (K,), point pp (K,)) and their pixels (K', 2)."""
    pc = np.einsum("kab,kb->ka", cam_from_world.rotation[ii], points[pp]) + cam_from_world.translation[ii]
    to_cam = centres[ii] - points[pp]
    dist = np.linalg.norm(to_cam, axis=1)
    ok = (pc[:, 2] > visibility.min_depth) & (dist <= visibility.max_range)
    if normals is not None:
        ok &= np.sum(to_cam * normals[pp], axis=1) >= np.cos(np.deg2rad(visibility.max_incidence_deg)) * dist
    ii, pp, pc = ii[ok], pp[ok], pc[ok]
    uv = project(cameras, image_camera[ii], pc)
    m = visibility.margin_px
    cam = image_camera[ii]
    inside = (uv[:, 0] >= m) & (uv[:, 0] <= cameras.width[cam] - m) \
        & (uv[:, 1] >= m) & (uv[:, 1] <= cameras.height[cam] - m)
    return ii[inside], pp[inside], uv[inside]


def _point_grid(points: np.ndarray, points_per_cell: int, cells_per_block: int = 4):
    """A two-level grid over points (P, 3), all finite: cubes of a side halved from the points'
    extent until the occupied ones hold about ``points_per_cell`` points each (at most 2^20 per
    axis), inside blocks of ``cells_per_block``³ cubes. Returns ``order`` (P,) of the points by
    block then cell, and for the occupied cells and blocks (G and B): ``cell_start`` (G+1,) into
    ``order``, ``block_start`` (B+1,) into the cells, and (centre (n, 3), radius (n,)) of the
    sphere about each one's points' bounding box, cells then blocks."""
    lo = points.min(0)
    extent = points.max(0) - lo
    side = max(float(extent.max()), 1e-300)
    target = max(1, len(points) // points_per_cell)
    for _ in range(20):
        counts = np.floor(extent / side).astype(np.int64) + 1
        cell = np.minimum(np.floor((points - lo) / side).astype(np.int64), counts - 1)
        key = (cell[:, 0] * counts[1] + cell[:, 1]) * counts[2] + cell[:, 2]
        if len(distinct(key)) >= target:
            break
        side /= 2.0
    block = cell // cells_per_block
    block_counts = counts // cells_per_block + 1
    block_key = (block[:, 0] * block_counts[1] + block[:, 1]) * block_counts[2] + block[:, 2]
    order = np.lexsort((key, block_key))

    def runs(sorted_key):
        return np.flatnonzero(np.r_[True, sorted_key[1:] != sorted_key[:-1], True])

    cell_start = runs(key[order])
    block_start = runs(block_key[order][cell_start[:-1]])
    ordered = points[order]
    low = np.minimum.reduceat(ordered, cell_start[:-1])
    high = np.maximum.reduceat(ordered, cell_start[:-1])
    block_low = np.minimum.reduceat(low, block_start[:-1])
    block_high = np.maximum.reduceat(high, block_start[:-1])

    def spheres(lo, hi):
        return 0.5 * (lo + hi), 0.5 * np.linalg.norm(hi - lo, axis=1)

    return order, cell_start, block_start, spheres(low, high), spheres(block_low, block_high)


def _frustum_planes(cameras: CameraTable, image_camera: np.ndarray, cam_from_world: Rigid,
                    visibility: Visibility) -> tuple[np.ndarray, np.ndarray]:
    """Half-spaces n·X + b ≥ 0 (unit n, world frame) that every visible point of each image lies in:
    normals (I, 5, 3) and offsets (I, 5). Plane 0 is z > min_depth (every model); planes 1–4 are
    the image borders (with the margin) of SIMPLE_PINHOLE and PINHOLE cameras, which bound the
    pinhole's pyramid for z > 0 (other models: zero rows, no bound)."""
    border = np.zeros((len(cameras), 5, 3))
    border[:, 0, 2] = 1.0
    if visibility.min_depth >= 1e-12:           # z > 0, and the pinhole kernel's z clamp (1e-12) never applies
        m = visibility.margin_px
        for c, (name, w, h, q) in enumerate(zip(cameras.model, cameras.width, cameras.height, cameras.params)):
            if name in ("SIMPLE_PINHOLE", "PINHOLE"):
                fx, fy, cx, cy = (q[0], q[0], q[1], q[2]) if name == "SIMPLE_PINHOLE" else q[:4]
                # u = fx x/z + cx ≥ m  ⇔  fx x + (cx − m) z ≥ 0 (z > 0); likewise the other three borders
                border[c, 1:] = [[fx, 0.0, cx - m], [-fx, 0.0, w - m - cx], [0.0, fy, cy - m], [0.0, -fy, h - m - cy]]
    length = np.linalg.norm(border, axis=2, keepdims=True)
    border = np.divide(border, length, out=np.zeros_like(border), where=length > 0)
    a = border[image_camera]                                                   # (I, 5, 3) camera frame
    normals = a @ cam_from_world.rotation                                      # a·(R X + t) = (Rᵀa)·X + a·t
    offsets = np.einsum("iab,ib->ia", a, cam_from_world.translation)
    offsets[:, 0] -= visibility.min_depth
    return normals, offsets


def _spheres_meet(normals: np.ndarray, offsets: np.ndarray, centres: np.ndarray, max_range: float,
                  centre: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """(K,) whether spheres (centre (K, 3), radius ``reach`` (K,)) meet every half-space of their
    image (normals (K, 5, 3), offsets (K, 5); :func:`_frustum_planes`) and the ball of ``max_range``
    about its centre (K, 3)."""
    meet = np.all(np.einsum("kab,kb->ka", normals, centre) + offsets >= -reach[:, None], axis=1)
    if np.isfinite(max_range):
        meet &= np.sum((centre - centres) ** 2, axis=1) <= (max_range + reach) ** 2
    return meet


def _expand(first: np.ndarray, count: np.ndarray, owner: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ranges [first, first + count) (K,) concatenated, and the ``owner`` (K,) of each element."""
    offset = np.cumsum(count) - count
    return np.repeat(first - offset, count) + np.arange(count.sum()), np.repeat(owner, count)


def _candidate_pairs(cameras: CameraTable, image_camera: np.ndarray, cam_from_world: Rigid, centres: np.ndarray,
                     points: np.ndarray, visibility: Visibility, chunk_pairs: int, points_per_cell: int = 16):
    """Chunks (image (K,), point (K,)) of the pairs that may be visible: a superset of the visible
    pairs of :func:`_test_pairs`. The blocks of a grid over the points (:func:`_point_grid`) whose
    bounding spheres meet an image's half-spaces (:func:`_frustum_planes`) and range, then their
    cells that do, give the image's candidates (spheres widened by 1e-9 of the coordinates, against
    rounding); points with a non-finite coordinate are candidates in every image."""
    n_img = len(cam_from_world)
    finite = np.flatnonzero(np.all(np.isfinite(points), axis=1))
    if len(finite) < len(points):
        other = without(len(points), finite)
        yield np.repeat(np.arange(n_img), len(other)), np.tile(other, n_img)
    if not len(finite) or not n_img:
        return
    order, cell_start, block_start, (cell_centre, cell_radius), (block_centre, block_radius) = \
        _point_grid(points[finite], points_per_cell)
    order = finite[order]
    normals, offsets = _frustum_planes(cameras, image_camera, cam_from_world, visibility)
    # rounding: pc = R X + t and its pixel are exact to a few ε (|X| + |t|); 1e-9 of that is far more
    image_scale = 1e-9 * (np.linalg.norm(centres, axis=1) + np.linalg.norm(cam_from_world.translation, axis=1) + 1.0)
    cell_reach = cell_radius * (1.0 + 1e-9) + 1e-9 * np.linalg.norm(cell_centre, axis=1)
    block_reach = block_radius * (1.0 + 1e-9) + 1e-9 * np.linalg.norm(block_centre, axis=1)
    n_blocks = len(block_centre)
    step = max(1, chunk_pairs // n_blocks)
    for s in range(0, n_img, step):
        img = np.repeat(np.arange(s, min(s + step, n_img)), n_blocks)
        blk = np.tile(np.arange(n_blocks), len(img) // n_blocks)
        meet = _spheres_meet(normals[img], offsets[img], centres[img], visibility.max_range,
                             block_centre[blk], block_reach[blk] + image_scale[img])
        cell, img = _expand(block_start[blk[meet]], np.diff(block_start)[blk[meet]], img[meet])
        meet = _spheres_meet(normals[img], offsets[img], centres[img], visibility.max_range,
                             cell_centre[cell], cell_reach[cell] + image_scale[img])
        at, ii = _expand(cell_start[cell[meet]], np.diff(cell_start)[cell[meet]], img[meet])
        pp = order[at]
        for c in range(0, len(ii), chunk_pairs):
            yield ii[c:c + chunk_pairs], pp[c:c + chunk_pairs]


def visible_pairs(cameras: CameraTable, image_camera: np.ndarray, cam_from_world: Rigid,
                  points_in_world: np.ndarray, visibility: Visibility, normals: np.ndarray | None = None,
                  pairs: tuple[np.ndarray, np.ndarray] | None = None, chunk_pairs: int = 1_000_000):
    """Project points (P, 3) into images (I) and return the visible image-point pairs.

    ``pairs`` (image (K,), point (K,)) to test; None: every point in every image, of which only
    the candidates of a spatial pre-filter (:func:`_candidate_pairs`: a grid over the points against
    each image's frustum and range, conservative) are tested; the result is the same as testing
    all. ``normals`` (P, 3) unit surface normals (None: no incidence test). Returns ``(pair_image
    (K',), pair_point (K',), uv (K', 2))`` sorted by image then point; vectorised over chunks of
    ``chunk_pairs`` pairs (memory).
    """
    points_in_world = np.asarray(points_in_world, dtype=np.float64)
    if points_in_world.ndim != 2 or points_in_world.shape[1] != 3:
        raise ValueError(f"{points_in_world.shape=} but expected (N,3)")
    centres = cam_from_world.target_origin_in_source()
    if pairs is None:
        chunks = _candidate_pairs(cameras, image_camera, cam_from_world, centres, points_in_world, visibility,
                                  chunk_pairs)
    else:
        chunks = ((pairs[0][s:s + chunk_pairs], pairs[1][s:s + chunk_pairs])
                  for s in range(0, len(pairs[0]), chunk_pairs))
    empty = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros((0, 2)))
    found = [empty] + [_test_pairs(cameras, image_camera, cam_from_world, centres, points_in_world, normals,
                                   visibility, ii, pp) for ii, pp in chunks]
    pair_image, pair_point, uv = (np.concatenate(parts) for parts in zip(*found))
    order = np.lexsort((pair_point, pair_image))
    return pair_image[order], pair_point[order], uv[order]


def select_points(pair_image: np.ndarray, pair_point: np.ndarray, num_images: int, num_points: int,
                  target_per_image: float, rng: np.random.Generator, iterations: int = 40) -> np.ndarray:
    """Keep-mask (P,) of candidate points so that every image sees about ``target_per_image``.

    Keep probabilities π_p are fitted by multiplicative updates (each point's π scaled by the
    geometric mean of target/expected-count over the images that see it), then points are drawn
    by Bernoulli(π_p). Points seen by fewer than two images are never kept.
    """
    degree = np.bincount(pair_point, minlength=num_points).astype(float)
    prob = np.full(num_points, min(1.0, target_per_image * num_images / max(len(pair_point), 1)))
    prob[degree < 2] = 0.0
    for _ in range(iterations):
        expected = np.bincount(pair_image, weights=prob[pair_point], minlength=num_images)
        log_ratio = np.log(target_per_image / np.maximum(expected, 1e-9))
        mean_log = np.bincount(pair_point, weights=log_ratio[pair_image], minlength=num_points) \
            / np.maximum(degree, 1.0)
        prob = np.clip(prob * np.exp(mean_log), 0.0, 1.0)
    return (rng.random(num_points) < prob) & (degree >= 2)


def prune_tracks(pair_image: np.ndarray, pair_point: np.ndarray, num_points: int,
                 track_length: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Keep-mask (K,) of pairs: each point keeps a random subset of ``track_length[p]`` (P,) of the
    images that see it (all of them where fewer)."""
    order = np.argsort(pair_point + rng.random(len(pair_point)))     # by point, random within a point
    starts = np.searchsorted(pair_point[order], np.arange(num_points))
    rank = np.empty(len(pair_point), dtype=np.int64)
    rank[order] = np.arange(len(pair_point)) - starts[pair_point[order]]
    return rank < track_length[pair_point]


def triangulate_linear(cam_from_world: Rigid, obs_image: np.ndarray, obs_point: np.ndarray,
                       rays: np.ndarray, num_points: int) -> np.ndarray:
    """Linear least-squares triangulation: per point the X (P, 3) minimising the summed squared
    distances to its rays, Σ (I − d dᵀ)(X − C) = 0 (one 3×3 system per point, batched).

    ``rays`` (M, 3) directions in the camera frame of ``obs_image`` (M,); ``obs_point`` (M,).
    """
    d = np.einsum("mji,mj->mi", cam_from_world.rotation[obs_image], rays)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    proj = np.eye(3)[None] - d[:, :, None] * d[:, None, :]                     # (M, 3, 3)
    centres = cam_from_world.target_origin_in_source()[obs_image]
    A = np.zeros((num_points, 3, 3))
    b = np.zeros((num_points, 3))
    np.add.at(A, obs_point, proj)
    np.add.at(b, obs_point, np.einsum("mij,mj->mi", proj, centres))
    return np.linalg.solve(A, b[..., None])[..., 0]


# ---------------------------------------------------------------- layouts and scenes


def single_rig_layout(sensor_name: tuple[str, ...], frame_name: tuple[str, ...],
                      image_sensor: np.ndarray, image_frame: np.ndarray) -> RigLayout:
    """One rig whose sensor 0 is the reference; sensor s uses camera s."""
    n_s, n_f = len(sensor_name), len(frame_name)
    return RigLayout(
        rig_id=np.array([1]), rig_ref_sensor=np.array([0]), sensor_rig=np.zeros(n_s, dtype=np.int64),
        sensor_camera=np.arange(n_s), sensor_name=sensor_name, frame_id=np.arange(1, n_f + 1),
        frame_rig=np.zeros(n_f, dtype=np.int64), frame_name=frame_name,
        image_sensor=np.asarray(image_sensor, dtype=np.int64), image_frame=np.asarray(image_frame, dtype=np.int64))


def full_rig_exposures(heads: tuple[str, ...], num_frames: int, ext: str = ".jpg") -> tuple[RigLayout, tuple[str, ...]]:
    """Every head in every exposure: the layout (sensor ``head/``, frame ``0001.jpg`` …, images
    exposure-major) and the image names ``head/0001.jpg`` (suffix ``ext``)."""
    n_s = len(heads)
    image_frame = np.repeat(np.arange(num_frames), n_s)
    image_sensor = np.tile(np.arange(n_s), num_frames)
    frame_name = tuple(f"{f + 1:04d}{ext}" for f in range(num_frames))
    image_name = tuple(f"{heads[s]}/{frame_name[f]}" for f, s in zip(image_frame, image_sensor))
    return single_rig_layout(tuple(f"{h}/" for h in heads), frame_name, image_sensor, image_frame), image_name


def pinhole_cameras(n: int, focal_px: float, width: int, height: int) -> CameraTable:
    """n identical PINHOLE cameras (ids 1..n), principal point at the image centre."""
    params = np.array([focal_px, focal_px, width / 2, height / 2])
    return CameraTable(camera_id=np.arange(1, n + 1), model=("PINHOLE",) * n, width=np.full(n, width),
                       height=np.full(n, height), params=(params,) * n)


def unconstrained_layout(cameras: CameraTable, image_camera: np.ndarray, image_name: tuple[str, ...]) -> RigLayout:
    """One trivial rig per camera (its only sensor), one frame per image (as a model without rigs)."""
    n_c, n_i = len(cameras), len(image_camera)
    return RigLayout(
        rig_id=np.asarray(cameras.camera_id, dtype=np.int64), rig_ref_sensor=np.arange(n_c),
        sensor_rig=np.arange(n_c), sensor_camera=np.arange(n_c),
        sensor_name=tuple(f"camera {int(c)}" for c in cameras.camera_id), frame_id=np.arange(1, n_i + 1),
        frame_rig=np.asarray(image_camera, dtype=np.int64), frame_name=tuple(image_name),
        image_sensor=np.asarray(image_camera, dtype=np.int64), image_frame=np.arange(n_i))


def _keypoints(obs_image: np.ndarray, obs_xy: np.ndarray, num_images: int) -> tuple[np.ndarray, ...]:
    counts = np.bincount(obs_image, minlength=num_images)
    return tuple(np.split(obs_xy, np.cumsum(counts)[:-1]))


def make_scene(*, cameras: CameraTable, image_id: np.ndarray, image_name: tuple[str, ...],
               image_camera: np.ndarray, layout: RigLayout, sensor_from_rig: Rigid, rig_from_world: Rigid,
               point_id: np.ndarray, points_in_world: np.ndarray, point_color: np.ndarray,
               obs_image: np.ndarray, obs_point: np.ndarray, obs_xy: np.ndarray) -> Scene:
    """A Scene whose keypoints are exactly the observations (sorted by image: point2D_idx = rank)."""
    n_i = len(image_id)
    starts = np.searchsorted(obs_image, np.arange(n_i))
    return Scene(
        cameras=cameras, image_id=image_id, image_name=image_name, image_camera=image_camera,
        keypoints=_keypoints(obs_image, obs_xy, n_i), layout=layout, sensor_from_rig=sensor_from_rig,
        rig_from_world=rig_from_world, frame_posed=np.ones(len(rig_from_world), dtype=bool),
        point_id=point_id, points_in_world=points_in_world, point_color=point_color,
        obs_image=obs_image, obs_point=obs_point, obs_keypoint=np.arange(len(obs_image)) - starts[obs_image],
        obs_xy=obs_xy)


def assemble_block(*, cameras_truth: CameraTable, cameras_observed: CameraTable, image_camera_observed: np.ndarray,
                   layout: RigLayout, sensor_from_rig: Rigid, rig_from_world: Rigid, image_name: tuple[str, ...],
                   candidates: np.ndarray, normals: np.ndarray | None, visibility: Visibility,
                   target_per_image: float | None, noise_px: float, perturbation: Perturbation,
                   rng: np.random.Generator, metadata: dict, with_rigs: bool = False,
                   track_length: tuple[int, int] | None = None,
                   images_per_point: int | None = None) -> SimulatedBlock:
    """Truth and observed scenes from a designed rig, trajectory and candidate points.

    ``layout`` (true rig layout); ``candidates`` (N, 3), ``normals`` (N, 3) or None;
    ``target_per_image`` points per image (:func:`select_points`; None: every candidate).
    ``track_length`` (min, max): each kept point then keeps a random subset of its visible images
    of a length drawn uniformly in [min, max] (None: all of them). ``images_per_point``: test
    each candidate only in that many randomly drawn images (with replacement; None: in all).
    Observations sorted by image then point; the observed model's points are triangulated
    linearly from the perturbed poses and the noisy observations.
    """
    n_i = len(layout.image_sensor)
    cam_from_world = sensor_from_rig[layout.image_sensor].compose(rig_from_world[layout.image_frame])
    image_camera_truth = layout.sensor_camera[layout.image_sensor]
    pairs = None
    if images_per_point is not None:
        draw = rng.integers(0, n_i, (len(candidates), images_per_point))
        key = distinct(np.arange(len(candidates))[:, None] * n_i + draw)
        pairs = (key % n_i, key // n_i)
    pair_image, pair_point, uv = visible_pairs(cameras_truth, image_camera_truth, cam_from_world,
                                               candidates, visibility, normals, pairs)
    if target_per_image is not None:
        keep = select_points(pair_image, pair_point, n_i, len(candidates), target_per_image, rng)
        use = keep[pair_point]
        pair_image, pair_point, uv = pair_image[use], pair_point[use], uv[use]
    if track_length is not None:
        lengths = rng.integers(track_length[0], track_length[1] + 1, len(candidates))
        use = prune_tracks(pair_image, pair_point, len(candidates), lengths, rng)
        pair_image, pair_point, uv = pair_image[use], pair_point[use], uv[use]
    # drop points seen from fewer than two exposures (no baseline), renumber densely
    exposures = distinct(pair_point * len(rig_from_world) + layout.image_frame[pair_image]) // len(rig_from_world)
    seen = np.bincount(exposures, minlength=len(candidates))
    use = seen[pair_point] >= 2
    pair_image, pair_point, uv = pair_image[use], pair_point[use], uv[use]
    kept = np.flatnonzero(seen >= 2)
    new_index = np.full(len(candidates), -1)
    new_index[kept] = np.arange(len(kept))
    obs_point = new_index[pair_point]
    points = candidates[kept]
    n_p = len(points)
    point_id = np.arange(1, n_p + 1)
    color = rng.integers(0, 256, (n_p, 3)).astype(np.uint8)
    image_id = np.arange(1, n_i + 1)

    truth = make_scene(cameras=cameras_truth, image_id=image_id, image_name=image_name,
                       image_camera=image_camera_truth, layout=layout, sensor_from_rig=sensor_from_rig,
                       rig_from_world=rig_from_world, point_id=point_id, points_in_world=points,
                       point_color=color, obs_image=pair_image, obs_point=obs_point, obs_xy=uv)

    noisy = uv + rng.normal(0.0, noise_px, uv.shape)
    p = perturbation
    frames0 = perturb_pose(rig_from_world, rng, p.frame_m, p.frame_deg)
    sensors0 = perturb_pose(sensor_from_rig, rng, p.sensor_m, p.sensor_deg)
    is_ref = layout.sensor_is_ref
    sensors0 = Rigid(np.where(is_ref[:, None, None], sensor_from_rig.rotation, sensors0.rotation),
                     np.where(is_ref[:, None], sensor_from_rig.translation, sensors0.translation))
    init_from_world = sensors0[layout.image_sensor].compose(frames0[layout.image_frame])
    if with_rigs:
        obs_layout, obs_sensors, obs_frames, obs_cameras = layout, sensors0, frames0, cameras_truth
        image_camera_observed = image_camera_truth
    else:
        images0 = perturb_pose(init_from_world, rng, p.image_m, p.image_deg)
        obs_cameras = cameras_observed
        obs_layout = unconstrained_layout(cameras_observed, image_camera_observed, image_name)
        obs_sensors, obs_frames = Rigid.identity(len(cameras_observed)), images0
        init_from_world = images0
    rays = rays_in_cam(obs_cameras, np.asarray(image_camera_observed)[pair_image], noisy)
    points0 = triangulate_linear(init_from_world, pair_image, obs_point, rays, n_p)
    observed = make_scene(cameras=obs_cameras, image_id=image_id, image_name=image_name,
                          image_camera=np.asarray(image_camera_observed, dtype=np.int64), layout=obs_layout,
                          sensor_from_rig=obs_sensors, rig_from_world=obs_frames, point_id=point_id,
                          points_in_world=points0, point_color=color, obs_image=pair_image,
                          obs_point=obs_point, obs_xy=noisy)
    per_image = np.bincount(pair_image, minlength=n_i)
    metadata = dict(metadata, noise_px=noise_px, num_images=n_i, num_points3D=n_p,
                    num_observations=len(pair_image), num_exposures=len(rig_from_world),
                    num_sensors=len(sensor_from_rig), with_rigs=with_rigs,
                    points_per_image_mean=float(per_image.mean()), points_per_image_min=int(per_image.min()),
                    points_per_image_max=int(per_image.max()), perturbation=vars(perturbation).copy(),
                    initial_points="linear least-squares triangulation from the perturbed poses and noisy observations")
    logger.info("simulated %d images, %d points, %d observations (%.1f ± %.1f points per image)",
                n_i, n_p, len(pair_image), per_image.mean(), per_image.std())
    return SimulatedBlock(truth=truth, observed=observed, layout_truth=layout,
                          sensor_from_rig_truth=sensor_from_rig, sensor_from_rig_initial=sensors0,
                          metadata=metadata)


# ---------------------------------------------------------------- writing


def _pose_json(b_from_a: Rigid) -> list[dict]:
    q = b_from_a.quat_wxyz()
    return [{"quat_wxyz": q[k].tolist(), "translation": b_from_a.translation[k].tolist()} for k in range(len(q))]


def _to_world(b_from_local: Rigid, origin: np.ndarray) -> Rigid:
    """``b_from_world`` from ``b_from_local`` where world = local + origin."""
    return Rigid(b_from_local.rotation, b_from_local.translation - b_from_local.rotation @ origin)


def truth_dict(block: SimulatedBlock) -> dict:
    """The content of truth.json: poses (quaternions [w, x, y, z]) and points in world coordinates."""
    t = block.truth
    lay = block.layout_truth
    origin = np.asarray(t.origin, dtype=float)
    sensors = _pose_json(block.sensor_from_rig_truth)
    lever = block.sensor_from_rig_truth.target_origin_in_source()
    for k, entry in enumerate(sensors):
        entry["lever_arm"] = lever[k].tolist()
        entry["ref_sensor"] = bool(lay.sensor_is_ref[k])
    points = t.points_in_world + origin
    return {
        "description": "colmap-rig synthetic block ground truth; quaternions [w, x, y, z]; world coordinates",
        "settings": block.metadata,
        "rig_from_world": dict(zip(lay.frame_name, _pose_json(_to_world(t.rig_from_world, origin)))),
        "sensor_from_rig": dict(zip(lay.sensor_name, sensors)),
        "cam_from_world": dict(zip(t.image_name, _pose_json(_to_world(t.cam_from_world(), origin)))),
        "points3D": {str(int(i)): points[k].tolist() for k, i in enumerate(t.point_id)},
    }


def _write_into(block: SimulatedBlock, folder: Path) -> None:
    write_model(block.observed, folder / "model")
    write_rig_config(folder / "rig_config.json", block.layout_truth, block.truth.cameras,
                     block.sensor_from_rig_initial, with_poses=True)
    write_json(folder / "truth.json", truth_dict(block), indent=1)


def write_block(block: SimulatedBlock, out_dir: Path, *, overwrite: bool = False) -> Path:
    """Write OUT/model/ (observed, via write_model), OUT/rig_config.json and OUT/truth.json
    atomically (``io.output.output_folder``). Returns out_dir.

    rig_config.json holds the *initial* relative orientations (metric): the truth perturbed once per
    sensor, as paper 000 §5.1 starts CRO-BBA from perturbed relative orientations; the same
    perturbed rig underlies the observed model's per-image poses, so the two agree up to the
    per-image jitter. The truth is in truth.json only.
    """
    with output_folder(Path(out_dir), overwrite=overwrite) as tmp:
        _write_into(block, tmp)
    return Path(out_dir)
