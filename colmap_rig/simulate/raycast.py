"""The renderer's per-pixel loops, compiled (``_kernels.c``): ray casting and shading, one camera centre.

:func:`trace_scene` casts the rays of an image against the terrain (Newton's method on the gridded
height field, or a plane) and the boxes in view (slab tests over their pixel rectangles);
:func:`shade_pixels` turns the hits into grey levels (trilinear mip-mapped texture lookups at each
pixel's footprint, the façade atlas on walls, Lambert shading, vignetting, noise). Both run over
pixels on the OpenMP threads, without per-pixel temporaries in numpy.
"""

from __future__ import annotations

import ctypes

import numpy as np

from colmap_rig.compiled import LIBRARY, pointer, threads_for


def trace_scene(origin: np.ndarray, rotation: np.ndarray, rays: np.ndarray, width: int, field: np.ndarray | None,
                terrain: tuple[float, float, float, float], iterations: int, box_lo: np.ndarray, box_hi: np.ndarray,
                box_ids: np.ndarray, rect: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """First hits of the rays origin (3,) + t·rotation (3, 3)·rays (N, 3) float32 (an image ``width`` pixels
    wide, row-major) with the terrain — field (H, W, 3) float32 (height, ∂z/∂x, ∂z/∂y) on the grid
    terrain = (lo x, lo y, step, base), Newton (to 0.1 mm, at most ``iterations`` steps) from the row's
    previous terrain hit or the plane z = base; field None: the plane z = base — and the boxes
    ``box_ids`` (K,) over their pixel rectangles rect (K, 4) = (c0, c1, r0, r1). Returns t (N,) float32
    (inf: sky), material (N,) int8 (0 sky, 1 ground, 2 roof, 3 wall), box (N,) int64 (−1: none) and the
    unit normal (N, 3) float32."""
    origin = np.ascontiguousarray(origin, dtype=np.float64)
    rotation = np.ascontiguousarray(rotation, dtype=np.float64)
    rays = np.ascontiguousarray(rays, dtype=np.float32)
    n = len(rays)
    if rays.shape != (n, 3) or rotation.shape != (3, 3) or width <= 0 or n % width:
        raise ValueError(f"{rays.shape=}, {rotation.shape=} but expected (N,3) with N a multiple of {width=}, (3,3)")
    field = np.zeros((0, 0, 3), np.float32) if field is None else np.ascontiguousarray(field, dtype=np.float32)
    rect = np.ascontiguousarray(rect, dtype=np.int64).reshape(-1, 4)
    box_ids = np.ascontiguousarray(box_ids, dtype=np.int64)
    if len(rect) != len(box_ids) or (len(rect) and (rect[:, [0, 2]].min() < 0 or rect[:, 1].max() > width
                                                     or rect[:, 3].max() * width > n)):
        raise ValueError(f"pixel rectangles reach beyond the {n} rays of an image {width} wide")
    box_lo = np.ascontiguousarray(box_lo, dtype=np.float64).reshape(-1, 3)
    box_hi = np.ascontiguousarray(box_hi, dtype=np.float64).reshape(-1, 3)
    if len(box_ids) and (box_ids.min() < 0 or box_ids.max() >= len(box_lo)):
        raise ValueError(f"box ids beyond the {len(box_lo)} boxes")
    t = np.empty(n, np.float32)
    material = np.empty(n, np.int8)
    box = np.empty(n, np.int64)
    normal = np.empty((n, 3), np.float32)
    terrain = np.asarray(terrain, np.float64)            # bound here: the loop reads its memory
    LIBRARY.trace_scene(pointer(origin), pointer(rotation), pointer(rays, np.float32), n, int(width), pointer(field, np.float32),
                        field.shape[0], field.shape[1], pointer(terrain), int(iterations),
                        pointer(box_lo), pointer(box_hi), pointer(box_ids, np.int64), pointer(rect, np.int64),
                        len(box_ids), pointer(t, np.float32), pointer(material, np.int8), pointer(box, np.int64),
                        pointer(normal, np.float32), threads_for(n * (iterations + 1)))
    return t, material, box, normal


def _texture_arguments(texture) -> tuple:
    """(level pointer array, shapes (L, 2) int64, params) of a ``scene_surface.Texture`` of uint8 levels."""
    if any(level.dtype != np.uint8 or not level.flags.c_contiguous for level in texture.levels):
        raise ValueError("the compiled shading takes textures of C-contiguous uint8 levels (albedo·255)")
    levels = (ctypes.c_void_p * len(texture.levels))(*(level.ctypes.data for level in texture.levels))
    shapes = np.array([level.shape for level in texture.levels], np.int64)
    params = np.array([len(texture.levels), *texture.origin, texture.texel, 255.0 * texture.border,
                       float(texture.wrap)], np.float64)
    return levels, shapes, params


def shade_pixels(hits, surface, photometry: tuple, vignette: np.ndarray, noise: np.ndarray | None) -> np.ndarray:
    """Grey levels (N,) uint8 of the traced rays ``hits`` (``scene_surface.Hits``: origin + t·rotation·rays)
    on ``surface`` (``scene_surface.SceneSurface``): photometry = (focal px,
    ambient, scale, sun (3,)), value = scale·albedo·shading·vignette (N,) + noise (N,) float32 (None: none);
    the sky 0.72 + 0.2·d_z/|d| in place of albedo·shading."""
    origin = np.ascontiguousarray(hits.origin, dtype=np.float64)
    rotation = np.ascontiguousarray(hits.rotation, dtype=np.float64)
    n = len(hits.rays)
    for name, array, dtype, shape in (("rays", hits.rays, np.float32, (n, 3)), ("t", hits.t, np.float32, (n,)),
                                      ("material", hits.material, np.int8, (n,)), ("box", hits.box, np.int64, (n,)),
                                      ("normal", hits.normal, np.float32, (n, 3)),
                                      ("vignette", vignette, np.float32, (n,)), ("noise", noise, np.float32, (n,))):
        if array is not None and (array.dtype != dtype or array.shape != shape or not array.flags.c_contiguous):
            raise ValueError(f"{name}: {array.dtype} {array.shape} but expected C-contiguous {np.dtype(dtype)} {shape}")
    boxes = surface.boxes
    box_lo = np.ascontiguousarray(boxes.lo, dtype=np.float64).reshape(-1, 3)
    box_hi = np.ascontiguousarray(boxes.hi, dtype=np.float64).reshape(-1, 3)
    gain = np.ascontiguousarray(boxes.gain, dtype=np.float64)
    start = np.ascontiguousarray(boxes.perimeter_start() if len(boxes) else np.zeros(0), dtype=np.float64)
    if hits.box.max(initial=-1) >= len(box_lo):
        raise ValueError(f"box ids beyond the {len(box_lo)} boxes")
    ground = _texture_arguments(surface.ground)
    facade = _texture_arguments(surface.facade)
    image = np.empty(n, np.uint8)
    photometry = np.asarray(photometry, np.float64)      # bound here: the loop reads their memory
    wall = np.asarray(surface.wall_atlas(), np.float64)
    LIBRARY.shade_pixels(pointer(origin), pointer(rotation), pointer(hits.rays, np.float32), n, pointer(hits.t, np.float32),
                         pointer(hits.material, np.int8), pointer(hits.box, np.int64), pointer(hits.normal, np.float32),
                         pointer(vignette, np.float32), None if noise is None else pointer(noise, np.float32),
                         pointer(photometry), ground[0], pointer(ground[1], np.int64),
                         pointer(ground[2]), facade[0], pointer(facade[1], np.int64), pointer(facade[2]),
                         pointer(box_lo), pointer(box_hi), pointer(gain), pointer(start),
                         pointer(wall), pointer(image, np.uint8),
                         threads_for(n * 20))
    return image
