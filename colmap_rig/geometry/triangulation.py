"""Linear multi-view triangulation of rays (midpoint least squares), vectorised over points."""

from __future__ import annotations

import numpy as np

from colmap_rig.geometry.se3 import Rigid


def _pair_rows(track_sorted: np.ndarray, num_points: int) -> tuple[np.ndarray, np.ndarray]:
    """All pairs (a, b), a < b, of rows of ``track_sorted`` (L,) (sorted) within the same point."""
    counts = np.bincount(track_sorted, minlength=num_points)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(len(track_sorted)) - starts[track_sorted]
    after = counts[track_sorted] - rank - 1                   # rows after each row in its point
    first = np.repeat(np.arange(len(track_sorted)), after)
    offsets = np.arange(len(first)) - np.repeat(np.cumsum(after) - after, after) + 1
    return first, first + offsets


def max_intersection_angle(directions: np.ndarray, track: np.ndarray, num_points: int) -> np.ndarray:
    """Largest angle (radians) between any two unit ``directions`` (L, 3) of each point -> (num_points,)
    (0 for points with fewer than two rays)."""
    order = np.argsort(track, kind="stable")
    a, b = _pair_rows(track[order], num_points)
    cos = np.clip(np.einsum("ij,ij->i", directions[order[a]], directions[order[b]]), -1.0, 1.0)
    min_cos = np.ones(num_points)
    np.minimum.at(min_cos, track[order[a]], cos)
    return np.arccos(min_cos)


def triangulate_rays(cam_from_world: Rigid, rays: np.ndarray, track: np.ndarray, num_points: int, *,
                     min_angle_deg: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Midpoint least-squares triangulation: per point the X minimising the summed squared distances
    to its rays, Σ (I − d dᵀ)(X − C) = 0 (one 3×3 system per point, batched).

    cam_from_world (L,) pose of each ray's image, rays (L, 3) directions in the camera frames (any
    length), track (L,) point index in [0, num_points) -> points (num_points, 3) in world
    coordinates (NaN where not ok) and ok (num_points,) bool: ≥ 2 rays, largest intersection
    angle > ``min_angle_deg`` and the point in front of every ray.
    """
    rays = np.asarray(rays, dtype=np.float64)
    track = np.asarray(track)
    if rays.ndim != 2 or rays.shape[1] != 3:
        raise ValueError(f"{rays.shape=} but expected (L,3)")
    if track.shape != (len(rays),) or len(cam_from_world) != len(rays):
        raise ValueError(f"{track.shape=} and len(cam_from_world)={len(cam_from_world)} "
                         f"but expected ({len(rays)},) and {len(rays)}")
    if track.size and (track.min() < 0 or track.max() >= num_points):
        raise ValueError(f"track values in [{track.min()}, {track.max()}] but expected [0, {num_points})")
    track = track.astype(np.int64)
    d = np.einsum("lji,lj->li", cam_from_world.rotation, rays)           # world directions
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    centres = cam_from_world.target_origin_in_source()
    ok = (np.bincount(track, minlength=num_points) >= 2) & \
        (max_intersection_angle(d, track, num_points) > np.deg2rad(min_angle_deg))
    proj = np.eye(3)[None] - d[:, :, None] * d[:, None, :]              # (L, 3, 3)
    A = np.zeros((num_points, 3, 3))
    b = np.zeros((num_points, 3))
    np.add.at(A, track, proj)
    np.add.at(b, track, np.einsum("lij,lj->li", proj, centres))
    points = np.full((num_points, 3), np.nan)
    points[ok] = np.linalg.solve(A[ok], b[ok][..., None])[..., 0]
    depth = np.einsum("li,li->l", points[track] - centres, d)
    behind = np.zeros(num_points, dtype=bool)
    np.logical_or.at(behind, track, ~(depth > 0))
    ok &= ~behind
    points[~ok] = np.nan
    return points, ok
