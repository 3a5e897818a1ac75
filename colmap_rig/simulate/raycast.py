"""Compiled ray casting against the terrain grid and boxes (``_kernels.c``): one camera centre, N rays.

The per-pixel work of the renderer — Newton's method on the terrain height field, slab tests
against the boxes in view — runs in C over pixels; everything else (textures, shading) stays
vectorised numpy/cv2 in :mod:`colmap_rig.simulate.scene_surface` and :mod:`~.render`.
"""

from __future__ import annotations

import numpy as np

from colmap_rig.compiled import LIBRARY, pointer, threads_for


def cast_terrain(origin: np.ndarray, direction: np.ndarray, field: np.ndarray, lo: np.ndarray, step: float,
                 base: float, iterations: int) -> np.ndarray:
    """t (N,) float32 of the rays origin (3,) + t·direction (N, 3) float32 hitting the gridded terrain
    (field (H, W, 3) float32: height, ∂z/∂x, ∂z/∂y; grid origin lo (2,), spacing step): Newton from the
    plane z = base (inf: the ray does not go down or hits behind)."""
    origin = np.ascontiguousarray(origin, dtype=np.float64)
    lo = np.ascontiguousarray(lo, dtype=np.float64)
    if direction.ndim != 2 or direction.shape[1] != 3:
        raise ValueError(f"{direction.shape=} but expected (N,3)")
    n = len(direction)
    t = np.empty(n, np.float32)
    step_base = np.array([step, base], dtype=np.float64)
    LIBRARY.cast_terrain(pointer(origin), pointer(direction, np.float32), n, pointer(field, np.float32),
                         field.shape[0], field.shape[1], pointer(lo), pointer(step_base), int(iterations),
                         pointer(t, np.float32), threads_for(n * iterations))
    return t


def cast_boxes(origin: np.ndarray, direction: np.ndarray, width: int, box_lo: np.ndarray, box_hi: np.ndarray,
               box_ids: np.ndarray, rect: np.ndarray, t: np.ndarray, box: np.ndarray, axis: np.ndarray) -> None:
    """Slab tests of the boxes ``box_ids`` (K,) over their pixel rectangles rect (K, 4) = (c0, c1, r0, r1)
    of an image ``width`` pixels wide (rays (N, 3) float32, row-major): where a box is entered before
    t (N,) float32, t, box (N,) and the entry face's axis (N,) int64 are updated in place."""
    origin = np.ascontiguousarray(origin, dtype=np.float64)
    box_lo = np.ascontiguousarray(box_lo, dtype=np.float64)
    box_hi = np.ascontiguousarray(box_hi, dtype=np.float64)
    box_ids = np.ascontiguousarray(box_ids, dtype=np.int64)
    rect = np.ascontiguousarray(rect, dtype=np.int64)
    if len(rect) and (rect[:, [0, 2]].min() < 0 or rect[:, 1].max() > width
                      or rect[:, 3].max() * width > len(direction)):
        raise ValueError(f"pixel rectangles reach beyond the {len(direction)} rays of an image {width} wide")
    LIBRARY.cast_boxes(pointer(origin), pointer(direction, np.float32), int(width), pointer(box_lo),
                       pointer(box_hi), pointer(box_ids, np.int64), pointer(rect, np.int64), len(box_ids),
                       pointer(t, np.float32), pointer(box, np.int64), pointer(axis, np.int64))
