"""Multi-view triangulation of rays (midpoint least squares; robust to outlier rays by MSAC over ray
pairs), vectorised over points."""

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
    _check_rays(cam_from_world, rays, track, num_points)
    track = track.astype(np.int64)
    d, centres = _world_rays(cam_from_world, rays)
    ok = (np.bincount(track, minlength=num_points) >= 2) & \
        (max_intersection_angle(d, track, num_points) > np.deg2rad(min_angle_deg))
    points = _least_squares_points(d, centres, track, num_points, ok)
    ok &= ~_behind_any(points, d, centres, track, num_points)
    points[~ok] = np.nan
    return points, ok


def _check_rays(cam_from_world: Rigid, rays: np.ndarray, track: np.ndarray, num_points: int) -> None:
    if rays.ndim != 2 or rays.shape[1] != 3:
        raise ValueError(f"{rays.shape=} but expected (L,3)")
    if track.shape != (len(rays),) or len(cam_from_world) != len(rays):
        raise ValueError(f"{track.shape=} and len(cam_from_world)={len(cam_from_world)} "
                         f"but expected ({len(rays)},) and {len(rays)}")
    if track.size and (track.min() < 0 or track.max() >= num_points):
        raise ValueError(f"track values in [{track.min()}, {track.max()}] but expected [0, {num_points})")


def _world_rays(cam_from_world: Rigid, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit world directions (L, 3) of camera-frame ``rays`` (L, 3) and the ray origins (L, 3)."""
    d = np.einsum("lji,lj->li", cam_from_world.rotation, rays)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d, cam_from_world.target_origin_in_source()


def _least_squares_points(d: np.ndarray, centres: np.ndarray, track: np.ndarray, num_points: int,
                          ok: np.ndarray) -> np.ndarray:
    """Per point (where ``ok``) the X minimising Σ‖(I − d dᵀ)(X − C)‖² over its rays -> (num_points, 3), NaN elsewhere."""
    proj = np.eye(3)[None] - d[:, :, None] * d[:, None, :]              # (L, 3, 3)
    A = np.zeros((num_points, 3, 3))
    b = np.zeros((num_points, 3))
    np.add.at(A, track, proj)
    np.add.at(b, track, np.einsum("lij,lj->li", proj, centres))
    points = np.full((num_points, 3), np.nan)
    points[ok] = np.linalg.solve(A[ok], b[ok][..., None])[..., 0]
    return points


def _behind_any(points: np.ndarray, d: np.ndarray, centres: np.ndarray, track: np.ndarray,
                num_points: int) -> np.ndarray:
    """(num_points,) bool: the point is not strictly in front of one of its rays (or NaN)."""
    depth = np.einsum("li,li->l", points[track] - centres, d)
    behind = np.zeros(num_points, dtype=bool)
    np.logical_or.at(behind, track, ~(depth > 0))
    return behind


def _ray_angles(points: np.ndarray, d: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(L,) angle between each ray and the direction to its point (π where behind or NaN)."""
    to_point = points - centres
    cos = np.einsum("li,li->l", to_point, d) / np.maximum(np.linalg.norm(to_point, axis=1), 1e-300)
    return np.where(np.isfinite(cos), np.arccos(np.clip(cos, -1.0, 1.0)), np.pi)


def triangulate_robust(cam_from_world: Rigid, rays: np.ndarray, track: np.ndarray, num_points: int,
                       max_angle: np.ndarray, *, min_angle_deg: float = 0.5, max_pairs: int = 32,
                       seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangulation robust to outlier rays: per point, every pair of its rays (at most ``max_pairs``
    drawn at random, seeded) with an intersection angle > ``min_angle_deg`` proposes the midpoint of
    the two rays, and the least-squares point of all its rays is one more proposal; the proposal with the lowest truncated cost Σ min(e², max_angle²) over the point's
    rays wins (MSAC), and the point is the least-squares intersection of the rays within
    ``max_angle`` of it (twice: inliers re-selected about the refined point).

    cam_from_world (L,), rays (L, 3) camera-frame directions, track (L,) point index, max_angle (L,)
    inlier bound per ray (radians, e.g. a pixel bound × radians per pixel) -> points (num_points, 3)
    (NaN where not ok), ok (num_points,) bool (≥ 2 inlier rays, intersection angle > ``min_angle_deg``,
    in front of every inlier ray), inlier (L,) bool.
    """
    rays = np.asarray(rays, dtype=np.float64)
    track = np.asarray(track)
    max_angle = np.broadcast_to(np.asarray(max_angle, dtype=np.float64), track.shape)
    _check_rays(cam_from_world, rays, track, num_points)
    track = track.astype(np.int64)
    d, centres = _world_rays(cam_from_world, rays)
    order = np.argsort(track, kind="stable")
    a, b = _pair_rows(track[order], num_points)
    a, b = order[a], order[b]
    cos_ab = np.einsum("ij,ij->i", d[a], d[b])
    use = cos_ab < np.cos(np.deg2rad(min_angle_deg))
    a, b, cos_ab = a[use], b[use], cos_ab[use]
    rng = np.random.default_rng(seed)
    pick = np.lexsort((rng.random(len(a)), track[a]))                  # pairs by point, random within
    pair_point = track[a][pick]
    starts = np.searchsorted(pair_point, np.arange(num_points))
    keep = pick[(np.arange(len(pick)) - starts[pair_point]) < max_pairs]
    a, b, cos_ab = a[keep], b[keep], cos_ab[keep]
    # midpoint of the closest points of rays a and b: C_a + s d_a ≈ C_b + t d_b
    w = centres[a] - centres[b]
    wa, wb = np.einsum("ij,ij->i", w, d[a]), np.einsum("ij,ij->i", w, d[b])
    denom = 1.0 - cos_ab ** 2
    s = (cos_ab * wb - wa) / denom
    t = (wb - cos_ab * wa) / denom
    proposal = 0.5 * (centres[a] + s[:, None] * d[a] + centres[b] + t[:, None] * d[b])   # (K, 3)
    # and the least-squares point of all the rays (wins where every ray is an inlier: pairs of rays of one
    # exposure can fit each other better than all of them fit any pair's midpoint)
    has_pair = np.bincount(track[a], minlength=num_points) > 0
    every = np.flatnonzero(has_pair)
    proposal = np.concatenate([proposal, _least_squares_points(d, centres, track, num_points, has_pair)[every]])
    k_point = np.concatenate([track[a], every])                          # (K,) point of each proposal
    # score each proposal on every ray of its point: rows (proposal, ray)
    counts = np.bincount(track, minlength=num_points)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    n_rows = counts[k_point]
    k_of_row = np.repeat(np.arange(len(proposal)), n_rows)
    ray_of_row = order[np.repeat(first[k_point], n_rows) + np.arange(int(n_rows.sum()))
                       - np.repeat(np.cumsum(n_rows) - n_rows, n_rows)]
    e = _ray_angles(proposal[k_of_row], d[ray_of_row], centres[ray_of_row])
    bound = max_angle[ray_of_row]
    score = np.bincount(k_of_row, weights=np.minimum(e, bound) ** 2 / bound ** 2, minlength=len(proposal))
    best = np.full(num_points, -1)
    if len(proposal):
        by_score = np.lexsort((score, k_point))
        is_first = np.r_[True, k_point[by_score][1:] != k_point[by_score][:-1]]
        best[k_point[by_score][is_first]] = by_score[is_first]
    has = best >= 0
    points = np.full((num_points, 3), np.nan)
    points[has] = proposal[best[has]]
    for _ in range(2):
        inlier = _ray_angles(points[track], d, centres) <= max_angle
        ok = has & (np.bincount(track[inlier], minlength=num_points) >= 2)
        ok[ok] &= max_intersection_angle(d[inlier], track[inlier], num_points)[ok] > np.deg2rad(min_angle_deg)
        refined = _least_squares_points(d[inlier], centres[inlier], track[inlier], num_points, ok)
        points = np.where(ok[:, None], refined, np.nan)
    inlier = _ray_angles(points[track], d, centres) <= max_angle
    ok &= ~_behind_any(points, d[inlier], centres[inlier], track[inlier], num_points)
    ok &= np.bincount(track[inlier], minlength=num_points) >= 2
    points[~ok] = np.nan
    return points, ok, inlier & ok[track]
