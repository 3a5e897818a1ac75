"""Compiled ray casting against the terrain grid and boxes (numba): one camera centre, N rays.

The per-pixel work of the renderer — Newton's method on the terrain height field, slab tests
against the boxes in view — runs here over pixels; everything else (textures, shading) stays
vectorised numpy/cv2 in :mod:`colmap_rig.simulate.scene_surface` and :mod:`~.render`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from colmap_rig import compiled  # noqa: F401  (numba's thread pool, passive wait)


@njit(cache=True, inline="always")
def _bilinear3(grid, gx, gy):
    """Bilinear interpolation of the three channels of grid (H, W, 3) at (gx, gy), clamped to the grid."""
    h, w = grid.shape[0], grid.shape[1]
    gx = min(max(gx, 0.0), w - 1.000001)
    gy = min(max(gy, 0.0), h - 1.000001)
    i, j = int(gy), int(gx)
    fy, fx = gy - i, gx - j
    w00, w01, w10, w11 = (1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx
    return (w00 * grid[i, j, 0] + w01 * grid[i, j + 1, 0] + w10 * grid[i + 1, j, 0] + w11 * grid[i + 1, j + 1, 0],
            w00 * grid[i, j, 1] + w01 * grid[i, j + 1, 1] + w10 * grid[i + 1, j, 1] + w11 * grid[i + 1, j + 1, 1],
            w00 * grid[i, j, 2] + w01 * grid[i, j + 1, 2] + w10 * grid[i + 1, j, 2] + w11 * grid[i + 1, j + 1, 2])


@njit(cache=True)
def cast_terrain(origin, direction, field, lo, step, base, iterations):
    """t (N,) of the rays origin (3,) + t·direction (N, 3) hitting the gridded terrain (field (H, W, 3):
    height, ∂z/∂x, ∂z/∂y; grid origin lo (2,), spacing step): Newton from the plane z = base
    (inf: the ray does not go down or hits behind)."""
    n = direction.shape[0]
    t = np.full(n, np.inf, dtype=np.float32)
    for k in range(n):
        dx, dy, dz = direction[k, 0], direction[k, 1], direction[k, 2]
        if dz >= -1e-9:
            continue
        tt = (base - origin[2]) / dz
        for _ in range(iterations):
            z, zx, zy = _bilinear3(field, (origin[0] + tt * dx - lo[0]) / step, (origin[1] + tt * dy - lo[1]) / step)
            tt -= (origin[2] + tt * dz - z) / (dz - zx * dx - zy * dy)
        if tt > 0:
            t[k] = tt
    return t


@njit(cache=True)
def cast_boxes(origin, direction, width, box_lo, box_hi, box_ids, rect, t, box, axis):
    """Slab tests of the boxes ``box_ids`` (K,) over their pixel rectangles rect (K, 4) = (c0, c1, r0, r1)
    of an image ``width`` pixels wide (rays row-major): where a box is entered before t (N,), t,
    box (N,) and the entry face's axis (N,) are updated in place."""
    for q in range(box_ids.shape[0]):
        b = box_ids[q]
        for r in range(rect[q, 2], rect[q, 3]):
            for c in range(rect[q, 0], rect[q, 1]):
                k = r * width + c
                t_near, t_far, ax = -np.inf, np.inf, 0
                for a in range(3):
                    d = direction[k, a]
                    lo = box_lo[b, a] - origin[a]
                    hi = box_hi[b, a] - origin[a]
                    if d == 0.0:
                        if lo > 0.0 or hi < 0.0:
                            t_near = np.inf
                        continue
                    t0, t1 = lo / d, hi / d
                    if t0 > t1:
                        t0, t1 = t1, t0
                    if t0 > t_near:
                        t_near, ax = t0, a
                    t_far = min(t_far, t1)
                if t_near <= t_far and t_near > 0.0 and t_near < t[k]:
                    t[k], box[k], axis[k] = t_near, b, ax
