"""Textured surfaces the renderer casts rays against: a terrain height field plus axis-aligned boxes.

The aerial scene is smooth terrain (a sum of plane waves) with box buildings standing on it; the
street scene is a flat ground with a row of box blocks on either side (their inner faces are the
façades). Albedo comes from procedural textures (multi-octave noise, parcels, lines; façades also
carry windows) held as mip pyramids and sampled (trilinear, by the compiled shading of
:mod:`~colmap_rig.simulate.raycast`) at the level that matches each pixel's footprint, so that the same
surface point looks the same from every distance.

Units are world units (metres); the world frame is the simulated block's (z up).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from colmap_rig.imageio import cv2

SUN = np.array([0.45, 0.35, 0.82]) / np.linalg.norm([0.45, 0.35, 0.82])   # direction towards the sun


# ---------------------------------------------------------------- textures


@dataclass(frozen=True)
class Texture:
    """A mip pyramid of albedo in [0, 1]: ``levels[l]`` (H_l, W_l) uint8 holding albedo·255, texel
    ``texel·2^l``.

    Texel (row i, col j) of level 0 is centred at world (a, b) = origin + texel·(j, i); level l's
    texel (i, j) is centred at level-0 coordinates 2^l·(j, i) (``cv2.pyrDown`` is centred).
    ``wrap``: coordinates outside repeat (façade atlas), else they sample ``border``.
    """

    levels: tuple[np.ndarray, ...]
    origin: np.ndarray               # (2,) world (a, b) of texel (0, 0)
    texel: float
    wrap: bool = False
    border: float = 0.5

    @staticmethod
    def from_image(albedo: np.ndarray, origin, texel: float, *, wrap: bool = False, num_levels: int = 8) -> "Texture":
        """The pyramid of ``albedo`` (H, W): uint8 (albedo·255) as it is, else albedo in [0, 1] rounded to it."""
        albedo = np.asarray(albedo)
        levels = [np.ascontiguousarray(albedo if albedo.dtype == np.uint8 else _to_u8(albedo))]
        while len(levels) < num_levels and min(levels[-1].shape) >= 16:
            levels.append(cv2.pyrDown(levels[-1], borderType=cv2.BORDER_WRAP if wrap else cv2.BORDER_REFLECT))
        return Texture(tuple(levels), np.asarray(origin, dtype=float), float(texel), wrap)


def _octave_noise(rng: np.random.Generator, shape: tuple[int, int], finest: int, num_octaves: int) -> np.ndarray:
    """Sum of value-noise octaves (H, W) float32, cell sizes finest·2^k texels, amplitudes 0.8^k (the fine
    detail SIFT needs stays strong against the broad shading), scaled to unit variance."""
    h, w = shape
    total = np.zeros(shape, np.float32)
    weight = 0.8 ** np.arange(num_octaves)
    for k in range(num_octaves):
        cell = finest * 2 ** k
        small = rng.standard_normal((h // cell + 3, w // cell + 3)).astype(np.float32)
        big = cv2.resize(small, ((w // cell + 3) * cell, (h // cell + 3) * cell), interpolation=cv2.INTER_CUBIC)
        total += np.float32(weight[k]) * big[cell:cell + h, cell:cell + w]
    return total / np.float32(np.sqrt(np.sum(weight ** 2)))


def _parcels(rng: np.random.Generator, shape: tuple[int, int], cell: int) -> np.ndarray:
    """Piecewise-constant patches (H, W) in [−1, 1] on a rotated grid of ``cell`` texels (edges and corners)."""
    h, w = shape
    diag = int(np.hypot(h, w)) + 2 * cell
    small = rng.uniform(-1.0, 1.0, (diag // cell + 1, diag // cell + 1)).astype(np.float32)
    grid = cv2.resize(small, (small.shape[1] * cell, small.shape[0] * cell), interpolation=cv2.INTER_NEAREST)
    angle = rng.uniform(0.0, 90.0)
    M = cv2.getRotationMatrix2D((grid.shape[1] / 2, grid.shape[0] / 2), angle, 1.0)
    M[:, 2] -= [(grid.shape[1] - w) / 2, (grid.shape[0] - h) / 2]
    return cv2.warpAffine(grid, M, (w, h), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_REFLECT)


def ground_albedo(rng: np.random.Generator, shape: tuple[int, int], texel: float) -> np.ndarray:
    """Albedo (H, W) in [0.05, 0.95]: noise octaves from 1 texel up, fields of ~20 m, a few paths."""
    noise = _octave_noise(rng, shape, 1, 7)
    fields = _parcels(rng, shape, max(4, int(round(20.0 / texel))))
    blocks = _parcels(rng, shape, max(3, int(round(4.0 / texel))))
    albedo = 0.5 + 0.11 * noise + 0.12 * fields + 0.06 * blocks
    lines = np.zeros(shape, np.uint8)
    h, w = shape
    for _ in range(max(2, int(h * w * texel ** 2 / 40_000))):
        p0 = rng.uniform([0, 0], [w, h]).astype(int)
        p1 = (p0 + rng.normal(0, 0.3 * max(h, w), 2)).astype(int)
        cv2.line(lines, tuple(int(v) for v in p0), tuple(int(v) for v in p1), 255,
                 max(1, int(round(rng.uniform(1.0, 4.0) / texel))))
    albedo = np.where(lines > 0, 0.25 + 0.08 * noise, albedo)
    return np.clip(albedo, 0.05, 0.95).astype(np.float32)


def facade_albedo(rng: np.random.Generator, shape: tuple[int, int], texel: float, storey_m: float = 3.0,
                  bay_m: float = 2.7) -> np.ndarray:
    """Façade atlas albedo (H, W): noise octaves and plaster patches, darker (still textured) windows of
    jittered size on a storey × bay grid (rows are height, columns run along the walls)."""
    noise = _octave_noise(rng, shape, 1, 6)
    patches = _parcels(rng, shape, max(3, int(round(1.5 / texel))))
    h, w = shape
    fz, storey = np.modf(np.arange(h, dtype=np.float32) * np.float32(texel / storey_m))
    fs, bay = np.modf(np.arange(w, dtype=np.float32) * np.float32(texel / bay_m))
    storey, bay = storey.astype(np.int64), bay.astype(np.int64)
    half = rng.uniform(0.25, 0.45, (storey[-1] + 1, bay[-1] + 1)).astype(np.float32)[storey][:, bay]
    window = (np.abs(fs - 0.5)[None, :] < half) & (np.abs(fz - 0.55)[:, None] < 0.6 * half)
    shade = rng.uniform(0.15, 0.35, (storey[-1] + 1, bay[-1] + 1)).astype(np.float32)[storey][:, bay]
    albedo = np.where(window, shade + 0.08 * noise, 0.55 + 0.16 * noise + 0.08 * patches)
    return np.clip(albedo, 0.05, 0.95)


# ---------------------------------------------------------------- geometry


@dataclass(frozen=True)
class Terrain:
    """z = base + Σ_k amp_k sin(k_k · (x, y) + phase_k): wave vectors (W, 2), phases (W,), amplitudes (W,)."""

    base: float
    wave: np.ndarray
    phase: np.ndarray
    amp: np.ndarray

    @staticmethod
    def random(rng: np.random.Generator, base: float, relief: float, wavelengths=(150.0, 900.0),
               num_waves: int = 6) -> "Terrain":
        """Random terrain with |z − base| ≤ relief/2 (relief 0: the plane z = base)."""
        wavelength = rng.uniform(*wavelengths, num_waves)
        azimuth = rng.uniform(0.0, np.pi, num_waves)
        amp = rng.uniform(0.5, 1.0, num_waves)
        amp *= 0.5 * relief / amp.sum()
        wave = 2 * np.pi / wavelength[:, None] * np.stack([np.cos(azimuth), np.sin(azimuth)], 1)
        return Terrain(float(base), wave, rng.uniform(0.0, 2 * np.pi, num_waves), amp)

    def height(self, xy: np.ndarray) -> np.ndarray:
        """z (N,) at xy (N, 2)."""
        return self.base + np.sin(xy @ self.wave.T + self.phase) @ self.amp

    def gradient(self, xy: np.ndarray) -> np.ndarray:
        """∂z/∂(x, y) (N, 2) at xy (N, 2)."""
        return (np.cos(xy @ self.wave.T + self.phase) * self.amp) @ self.wave

    def on_grid(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Height and gradient (len(y), len(x), 3) at the grid points (x[j], y[i]): each wave's phase
        is a + b with a = k_x·x, b = k_y·y + phase, so sin and cos are taken on the axes only."""
        out = np.zeros((len(y), len(x), 3))
        out[..., 0] = self.base
        for (kx, ky), phase, amp in zip(self.wave, self.phase, self.amp):
            a, b = kx * x, ky * y + phase
            sa, ca, sb, cb = np.sin(a), np.cos(a), amp * np.sin(b), amp * np.cos(b)
            out[..., 0] += np.multiply.outer(sb, ca) + np.multiply.outer(cb, sa)       # amp·sin(a + b)
            cos_amp = np.multiply.outer(cb, ca) - np.multiply.outer(sb, sa)             # amp·cos(a + b)
            out[..., 1] += kx * cos_amp
            out[..., 2] += ky * cos_amp
        return out

    @staticmethod
    def from_json(doc: dict) -> "Terrain":
        return Terrain(float(doc["base"]), np.asarray(doc["wave"], float).reshape(-1, 2),
                       np.asarray(doc["phase"], float), np.asarray(doc["amp"], float))

    def to_json(self) -> dict:
        return {"base": self.base, "wave": self.wave.tolist(), "phase": self.phase.tolist(), "amp": self.amp.tolist()}


def _span(origin: np.ndarray, direction: np.ndarray, z: float) -> tuple[np.ndarray, np.ndarray]:
    """Rectangle lo (2,), hi (2,) (plus 100 m) where the downward rays meet the plane ``z``."""
    down = direction[:, 2] < -1e-6
    xy = origin[:2] + ((z - origin[2]) / direction[down, 2])[:, None] * direction[down, :2]
    return xy.min(0) - 100.0, xy.max(0) + 100.0


@dataclass(frozen=True)
class TerrainGrid:
    """A terrain sampled on a grid (spacing ``step``) over lo (2,) … hi (2,), interpolated bilinearly by the
    ray casting (``raycast.trace_scene``): ~1000× cheaper than the sums of sines per ray."""

    lo: np.ndarray
    step: float
    field: np.ndarray                # (H, W, 3) float32: height, ∂z/∂x, ∂z/∂y

    @staticmethod
    def of(terrain: Terrain, lo: np.ndarray, hi: np.ndarray, step: float = 1.0) -> "TerrainGrid":
        nx, ny = (np.ceil((np.asarray(hi) - lo) / step)).astype(int) + 1
        field = terrain.on_grid(lo[0] + step * np.arange(nx), lo[1] + step * np.arange(ny))
        return TerrainGrid(np.asarray(lo, float), float(step), np.ascontiguousarray(field, np.float32))


@dataclass(frozen=True)
class Boxes:
    """B axis-aligned solid boxes lo (B, 3) … hi (B, 3); albedo gain per box (B,) for roofs."""

    lo: np.ndarray
    hi: np.ndarray
    gain: np.ndarray

    def __len__(self) -> int:
        return len(self.lo)

    def perimeter_start(self) -> np.ndarray:
        """Start (B,) of each box's walls along the façade atlas's s axis (walls laid end to end)."""
        size = self.hi[:, :2] - self.lo[:, :2]
        per = 2 * size.sum(1) + 4.0            # 1 m gap either side of each corner seam
        return np.concatenate([[0.0], np.cumsum(per)[:-1]])

    def to_json(self) -> dict:
        return {"lo": self.lo.tolist(), "hi": self.hi.tolist(), "gain": self.gain.tolist()}


@dataclass(frozen=True)
class Hits:
    """Per ray origin (3,) + t·rotation (3, 3)·rays (N, 3) float32: parameter t (N,) float32 (inf: sky), unit
    normal (N, 3) float32, material (N,) int8 0 sky / 1 ground / 2 roof / 3 wall, box index (N,) (−1: none)."""

    t: np.ndarray
    normal: np.ndarray
    material: np.ndarray
    box: np.ndarray
    origin: np.ndarray
    rotation: np.ndarray
    rays: np.ndarray

    @property
    def point(self) -> np.ndarray:
        """The hit points (N, 3) float64 (sky: the origin)."""
        return self.origin + np.where(np.isfinite(self.t), self.t, 0.0)[:, None] * (self.rays @ self.rotation.T)


SKY, GROUND, ROOF, WALL = 0, 1, 2, 3


@dataclass(frozen=True)
class SceneSurface:
    """Terrain plus boxes, their textures (ground in world (x, y); façade atlas in (s, z − box floor)),
    and ArUco markers painted into the ground texture (a list of dicts with world corners)."""

    kind: str
    terrain: Terrain
    boxes: Boxes
    ground: Texture
    facade: Texture
    facade_rows_m: float             # atlas row height: walls are wrapped into rows of this many metres of s
    markers: tuple[dict, ...] = ()
    grid: TerrainGrid | None = None  # the terrain sampled for fast ray casting (None: exact)

    def intersect(self, origin: np.ndarray, rays: np.ndarray, box_rects: np.ndarray | None = None,
                  width: int | None = None, rotation: np.ndarray | None = None) -> Hits:
        """First hits of the rays origin (3,) + t·rotation (3, 3)·rays (N, 3) float32 (one camera centre;
        rays of an image ``width`` pixels wide, row-major; rotation None: rays in the world frame).
        ``box_rects`` (K, 5): box index and its pixel rectangle (c0, c1, r0, r1) to test (None: every box
        against every ray, as one row of N pixels)."""
        from colmap_rig.simulate import raycast

        n = len(rays)
        origin = np.asarray(origin, dtype=np.float64)
        rays = np.ascontiguousarray(rays, dtype=np.float32)
        rotation = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
        field, lo, step = None, (0.0, 0.0), 1.0
        if self.terrain.amp.size and np.any(self.terrain.amp != 0):
            grid = self.grid or TerrainGrid.of(self.terrain, *_span(origin, rays @ rotation.T, self.terrain.base))
            field, lo, step = grid.field, grid.lo, grid.step
        if box_rects is None:
            box_rects = np.array([[b, 0, n, 0, 1] for b in range(len(self.boxes))], np.int64).reshape(-1, 5)
            width = n
        t, material, box, normal = raycast.trace_scene(origin, rotation, rays, int(width), field,
                                                       (*lo, step, self.terrain.base), 4, self.boxes.lo,
                                                       self.boxes.hi, box_rects[:, 0], box_rects[:, 1:])
        return Hits(t, normal, material, box, origin, rotation, rays)

    def wall_atlas(self) -> tuple[float, float, int]:
        """How walls map into the façade atlas: s runs counter-clockwise round each box from its lo
        corner (walls of all boxes end to end, 1 m gaps at the corners), wrapped into bands of
        (band length ``facade_rows_m``, atlas rows per band in world units = the tallest box + 1 m,
        number of bands the atlas holds); a wall point's atlas coordinates are (s − band·length,
        (band mod bands)·band height + height above the box floor)."""
        hmax = self.box_height_max()
        bands = max(1, int(self.facade.levels[0].shape[0] * self.facade.texel // hmax))
        return self.facade_rows_m, hmax, bands

    def box_height_max(self) -> float:
        return float(np.max(self.boxes.hi[:, 2] - self.boxes.lo[:, 2])) + 1.0 if len(self.boxes) else 1.0

    def to_json(self) -> dict:
        """What the truth needs to rebuild the geometry (textures are not stored)."""
        return {"kind": self.kind, "terrain": self.terrain.to_json(), "boxes": self.boxes.to_json()}


def distance_to_surface(surface_json: dict, points: np.ndarray) -> np.ndarray:
    """Distance (N,) of points (N, 3) to the rendered surface: the least of the vertical distance to the
    terrain and the distance to each box (0 inside) — exact for boxes, vertical for the smooth terrain."""
    terrain = Terrain.from_json(surface_json["terrain"])
    d = np.abs(points[:, 2] - terrain.height(points[:, :2]))
    lo, hi = np.asarray(surface_json["boxes"]["lo"]).reshape(-1, 3), np.asarray(surface_json["boxes"]["hi"]).reshape(-1, 3)
    for b in range(len(lo)):
        outside = np.maximum(np.maximum(lo[b] - points, points - hi[b]), 0.0)
        inside = np.minimum(points - lo[b], hi[b] - points).min(1)
        d = np.minimum(d, np.where(inside > 0, inside, np.linalg.norm(outside, axis=1)))
    return d


# ---------------------------------------------------------------- scenes


def _to_u8(albedo: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(albedo * 255.0), 0, 255).astype(np.uint8)


def paint_markers(albedo: np.ndarray, origin: np.ndarray, texel: float, terrain: Terrain, centres: np.ndarray,
                  size_m: float, dictionary: str, first_id: int = 0) -> tuple[dict, ...]:
    """Paint ArUco markers (white quiet zone of one cell) into the ground albedo (H, W) in place, lying on
    the terrain, centred near centres (M, 2). Returns per marker its id, dictionary, side length and
    3-D corners (4, 3) in ArUco's order (top-left, top-right, bottom-right, bottom-left of the marker
    image seen from above) and centre (3,)."""
    aruco = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    bits = aruco.markerSize + 2                                  # with the one-bit black border
    cell = max(1, int(round(size_m / texel / bits)))
    n = cell * bits
    side = n * texel
    markers = []
    for k, c in enumerate(np.asarray(centres, float)):
        image = cv2.aruco.generateImageMarker(aruco, first_id + k, n, borderBits=1)
        j0 = int(round((c[0] - origin[0]) / texel - n / 2 + 0.5))
        i0 = int(round((c[1] - origin[1]) / texel - n / 2 + 0.5))
        if i0 - cell < 0 or j0 - cell < 0 or i0 + n + cell > albedo.shape[0] or j0 + n + cell > albedo.shape[1]:
            continue
        albedo[i0 - cell:i0 + n + cell, j0 - cell:j0 + n + cell] = 0.95
        # texture rows run with +y, the marker image's rows from its top (seen from above: high y) down
        albedo[i0:i0 + n, j0:j0 + n] = np.where(np.flipud(image) > 127, 0.95, 0.05)
        x0, y0 = origin + texel * (np.array([j0, i0]) - 0.5)
        xy = np.array([[x0, y0 + side], [x0 + side, y0 + side], [x0 + side, y0], [x0, y0]])
        corners = np.column_stack([xy, terrain.height(xy)])
        centre = np.array([x0 + side / 2, y0 + side / 2])
        markers.append({"id": first_id + k, "dictionary": dictionary, "size_m": side,
                        "corners": corners.tolist(),
                        "centre": [*centre.tolist(), float(terrain.height(centre[None])[0])]})
    return tuple(markers)


def _facade_texture(rng: np.random.Generator, boxes: Boxes, texel: float, width: int = 8192):
    """The façade atlas for ``boxes``: walls end to end in bands of ``width`` texels, one band per row
    of the box height; returns (Texture, band length in world units)."""
    band_m = width * texel
    hmax = float(np.max(boxes.hi[:, 2] - boxes.lo[:, 2])) + 1.0 if len(boxes) else 1.0
    total = boxes.perimeter_start()[-1] + 2 * np.sum(boxes.hi[-1, :2] - boxes.lo[-1, :2]) + 4.0 if len(boxes) else 1.0
    num_bands = int(np.ceil(total / band_m)) + 1
    rows = int(np.ceil(num_bands * hmax / texel))
    albedo = facade_albedo(rng, (rows, width), texel)
    return Texture.from_image(_to_u8(albedo), (0.0, 0.0), texel), band_m


def aerial_surface(rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray, *, base: float = 0.0,
                   relief: float = 20.0, texel: float = 0.25, cell_m: float = 60.0, building_fraction: float = 0.45,
                   marker_centres: np.ndarray | None = None, marker_size_m: float = 8.0,
                   marker_dictionary: str = "DICT_4X4_250") -> "SceneSurface":
    """Terrain over the rectangle lo (2,) … hi (2,) with box buildings (one per ``cell_m`` cell with
    probability ``building_fraction``, 12–35 m wide, 6–25 m tall) and ArUco markers at
    ``marker_centres`` (M, 2) on open ground (buildings keep clear of them)."""
    terrain = Terrain.random(rng, base, relief)
    marker_centres = np.zeros((0, 2)) if marker_centres is None else np.asarray(marker_centres, float)
    nx, ny = (np.ceil((hi - lo) / cell_m)).astype(int)
    cx, cy = np.meshgrid(lo[0] + cell_m * (np.arange(nx) + 0.5), lo[1] + cell_m * (np.arange(ny) + 0.5))
    centre = np.column_stack([cx.ravel(), cy.ravel()])
    keep = rng.random(len(centre)) < building_fraction
    half = rng.uniform(6.0, min(17.5, cell_m / 2 - 5.0), (len(centre), 2))
    centre = centre + rng.uniform(-1, 1, (len(centre), 2)) * (cell_m / 2 - 4.0 - half)
    clear = marker_size_m + 6.0
    for m in marker_centres:
        keep &= np.any(np.abs(centre - m) > half + clear, axis=1)
    centre, half = centre[keep], half[keep]
    offsets = np.array([[0, 0], [-1, -1], [-1, 1], [1, -1], [1, 1], [0, 1], [1, 0], [0, -1], [-1, 0]])
    samples = terrain.height((centre[:, None, :] + offsets[None] * half[:, None, :]).reshape(-1, 2)).reshape(len(centre), -1)
    floor = samples.min(1) - 1.0
    top = samples.max(1) + rng.uniform(6.0, 25.0, len(centre))
    boxes = Boxes(np.column_stack([centre - half, floor]), np.column_stack([centre + half, top]),
                  rng.uniform(0.55, 1.35, len(centre)))
    shape = tuple(int(v) for v in np.ceil((hi - lo) / texel)[::-1] + 1)
    albedo = ground_albedo(rng, shape, texel)
    markers = paint_markers(albedo, lo, texel, terrain, marker_centres, marker_size_m, marker_dictionary)
    facade, band = _facade_texture(rng, boxes, texel)
    return SceneSurface("aerial", terrain, boxes, Texture.from_image(_to_u8(albedo), lo, texel), facade, band, markers,
                        TerrainGrid.of(terrain, lo, hi))


def street_surface(rng: np.random.Generator, x_range: tuple[float, float], half_width: float, *,
                   facade_height: tuple[float, float] = (8.0, 18.0), segment_m: float = 8.0, setback_m: float = 0.8,
                   depth_m: float = 4.0, texel: float = 0.02, facade_texel: float = 0.03,
                   marker_centres: np.ndarray | None = None, marker_size_m: float = 0.6,
                   marker_dictionary: str = "DICT_4X4_250") -> "SceneSurface":
    """Flat ground z = 0 and, either side of the street y = ±half_width, a row of blocks ``segment_m``
    long (setbacks ±``setback_m``, heights in ``facade_height``); ArUco markers on the road."""
    terrain = Terrain.random(rng, 0.0, 0.0)
    x0, x1 = x_range
    n_seg = int(np.ceil((x1 - x0) / segment_m))
    xs = x0 + segment_m * np.arange(n_seg)
    lo, hi = [], []
    for side in (1.0, -1.0):
        depth = half_width + rng.uniform(-setback_m, setback_m, n_seg)
        inner, outer = side * depth, side * (depth + depth_m)
        height = rng.uniform(*facade_height, n_seg)
        lo.append(np.column_stack([xs, np.minimum(inner, outer), np.full(n_seg, -0.5)]))
        hi.append(np.column_stack([xs + segment_m, np.maximum(inner, outer), height]))
    boxes = Boxes(np.concatenate(lo), np.concatenate(hi), rng.uniform(0.55, 1.35, 2 * n_seg))
    g_lo = np.array([x0, -half_width - setback_m - 1.0])
    g_hi = np.array([x1, half_width + setback_m + 1.0])
    shape = tuple(int(v) for v in np.ceil((g_hi - g_lo) / texel)[::-1] + 1)
    albedo = ground_albedo(rng, shape, texel)
    marker_centres = np.zeros((0, 2)) if marker_centres is None else np.asarray(marker_centres, float)
    markers = paint_markers(albedo, g_lo, texel, terrain, marker_centres, marker_size_m, marker_dictionary)
    facade, band = _facade_texture(rng, boxes, facade_texel)
    return SceneSurface("street", terrain, boxes, Texture.from_image(_to_u8(albedo), g_lo, texel), facade, band, markers)
