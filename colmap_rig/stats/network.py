"""Network geometry figures: rays per point, intersection angles, image coverage per sensor."""

from __future__ import annotations

import numpy as np
from colmap_rig.compiled import LIBRARY, pointer, threads_for
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.indexsets import stable_order


def rays_per_point(obs_point: np.ndarray, num_points: int) -> np.ndarray:
    """(P,) number of image observations of each point."""
    return np.bincount(np.asarray(obs_point, dtype=np.int64), minlength=num_points)


def max_intersection_angle_deg(points_in_world: np.ndarray, centres: np.ndarray, obs_image: np.ndarray,
                               obs_point: np.ndarray) -> np.ndarray:
    """(P,) the largest angle (degrees) between two rays of each point (NaN below two rays).

    points_in_world (P, 3); centres (I, 3) projection centres; obs_image, obs_point (M,). Every pair
    of a point's rays is compared (Σ k²/2 pairs for tracks of length k), in a compiled loop.
    """
    P = len(points_in_world)
    order = stable_order(obs_point, P)
    pts, imgs = obs_point[order], obs_image[order]
    rays = np.take(centres, imgs, axis=0) - np.take(points_in_world, pts, axis=0)
    x, y, z = rays.T
    rays /= np.sqrt(x * x + y * y + z * z)[:, None]          # np.linalg.norm's values, in a fifth of its time
    counts = np.bincount(pts, minlength=P).astype(np.int64)
    cosine = np.empty(P)
    rays, starts = np.ascontiguousarray(rays, dtype=np.float64), np.cumsum(counts) - counts
    LIBRARY.min_cosine(pointer(rays), pointer(starts, np.int64), pointer(counts, np.int64), P, pointer(cosine),
                       threads_for(len(pts)))
    return np.where(counts >= 2, np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))), np.nan)


def coverage(obs_xy: np.ndarray, obs_image: np.ndarray, width: np.ndarray, height: np.ndarray,
             num_images: int, cells: int = 8) -> np.ndarray:
    """(I,) fraction of a cells × cells grid over each image that holds at least one observation.

    obs_xy (M, 2) pixels; width, height (I,) of each image's camera.
    """
    col = np.clip((obs_xy[:, 0] / width[obs_image] * cells).astype(np.int64), 0, cells - 1)
    row = np.clip((obs_xy[:, 1] / height[obs_image] * cells).astype(np.int64), 0, cells - 1)
    occupied = np.zeros(num_images * cells * cells, dtype=bool)
    occupied[obs_image * cells * cells + row * cells + col] = True
    return np.count_nonzero(occupied.reshape(num_images, cells * cells), axis=1) / float(cells * cells)


def network_report(points_in_world: np.ndarray, cam_from_world: Rigid, obs_image: np.ndarray,
                   obs_point: np.ndarray, obs_xy: np.ndarray, image_sensor: np.ndarray,
                   sensor_name: tuple[str, ...], width: np.ndarray, height: np.ndarray) -> dict:
    """Distributions of rays per point and intersection angles, and the coverage per sensor (JSON)."""
    P, I = len(points_in_world), len(image_sensor)
    rays = rays_per_point(obs_point, P)
    angle = max_intersection_angle_deg(points_in_world, cam_from_world.target_origin_in_source(), obs_image,
                                       obs_point)
    cover = coverage(obs_xy, obs_image, width, height, I)
    tally = np.bincount(rays).tolist()              # points by their number of rays
    finite = angle[np.isfinite(angle)]
    edges = np.array([0, 1, 2, 5, 10, 20, 45, 90, 180.0])
    per_sensor = []
    for s, name in enumerate(sensor_name):
        mine = cover[image_sensor == s]
        per_sensor.append({"sensor": name, "images": int(mine.size),
                           "coverage_mean": float(mine.mean()) if mine.size else None,
                           "coverage_min": float(mine.min()) if mine.size else None})
    return {
        "rays_per_point": {"histogram": {str(k): n for k, n in enumerate(tally) if n and k > 0},
                           "median": float(np.median(rays[rays > 0])) if np.any(rays > 0) else None},
        "intersection_angle_deg": {
            "definition": "largest angle between two rays of a point",
            "bin_edges": edges.tolist(), "counts": np.histogram(finite, bins=edges)[0].tolist(),
            "median": float(np.median(finite)) if finite.size else None,
            "points_below_2deg": int(np.count_nonzero(finite < 2.0))},
        "coverage": {"definition": "fraction of an 8 × 8 grid over the image holding an observation",
                     "sensors": per_sensor},
    }
