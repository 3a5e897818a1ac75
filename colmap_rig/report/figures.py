"""Figures of an adjustment report, each returned as SVG markup (``report.svg``).

Data preparation is vectorised over observations; loops run over sensors (panels) only.

Residuals ``v`` are measured − projected, in pixels (DESIGN.md "Counting"). The camera (correlation,
distortion) and control figures are drawn from report.json's ``cameras[]`` entries and ``control``
alone (the calibration is rebuilt from its ``structure``), so ``colmap-rig report`` can draw them again.
"""

from __future__ import annotations

import math

import numpy as np

from colmap_rig.camera.calibration import Calibration, ColmapCalibration, PhotogrammetricCalibration
from colmap_rig.geometry import so3
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.indexsets import distinct
from colmap_rig.report.svg import BLUE, GREEN, GREY, ORANGE, RED, Figure, colormap, hex_colours
from colmap_rig.scene.types import RigLayout

RAD_TO_ARCSEC = 180.0 / math.pi * 3600.0
_PANEL_W, _PANEL_H = 390, 300     # px per per-sensor panel
_PANEL_BOX = (64, 30, 16, 48)     # left, top, right, bottom margins of an axes in its panel (px)
_MAX_POINT_LABELS = 60            # control / check points labelled by name in the plan view
_COVISIBILITY_PAIRS = 1 << 16     # pairs of (point, bin) entries per chunk of the matches figure (≈ 3 MB)


def _panels(num: int, max_cols: int = 3, *, top: float = 0.0) -> tuple[Figure, list[tuple[float, float, float, float]]]:
    """A figure with one panel box (left, top, width, height) px per sensor (at least one), ``top`` px
    above them for a heading."""
    n = max(num, 1)
    cols = min(n, max_cols)
    rows = math.ceil(n / cols)
    fig = Figure(_PANEL_W * cols, _PANEL_H * rows + top)
    ml, mt, mr, mb = _PANEL_BOX
    boxes = [((k % cols) * _PANEL_W + ml, top + (k // cols) * _PANEL_H + mt, _PANEL_W - ml - mr,
              _PANEL_H - mt - mb) for k in range(n)]
    return fig, boxes


def _check_rows(name: str, x: np.ndarray, width: int) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != width:
        raise ValueError(f"{name}.shape={x.shape} but expected (M,{width})")
    return x


def _nice(x: float) -> float:
    """The largest of 1, 2, 5 × 10ⁿ not above x (x > 0)."""
    e = math.floor(math.log10(x))
    m = x / 10 ** e
    return (5 if m >= 5 else 2 if m >= 2 else 1) * 10.0 ** e


def _span(lo: float, hi: float, pad: float = 0.05) -> tuple[float, float]:
    """[lo, hi] widened by ``pad`` of its span on each side (a unit span when empty or flat)."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return 0.0, 1.0
    if hi <= lo:
        w = max(abs(lo), 1.0) * 0.5
        return lo - w, hi + w
    d = (hi - lo) * pad
    return lo - d, hi + d


# ---------------------------------------------------------------- residual histograms


def residual_histograms(v_px: np.ndarray, obs_sensor: np.ndarray, sensor_names: list[str],
                        sigma0_px: float | None) -> str:
    """Per sensor, histograms of the x and y residuals v (M, 2) px with the N(0, σ0_px) density
    scaled to the counts (no curve when ``sigma0_px`` is None); ``obs_sensor`` (M,) sensor index."""
    v_px = _check_rows("v_px", v_px, 2)
    obs_sensor = np.asarray(obs_sensor, dtype=np.int64)
    S = len(sensor_names)
    finite = np.isfinite(v_px).all(axis=1)
    span = np.abs(v_px[finite]).max() if finite.any() else 1.0
    if sigma0_px:
        span = min(span, 6.0 * sigma0_px) if span > 0 else 4.0 * sigma0_px
    span = max(float(span), 1e-6)
    bins = 40
    edges = np.linspace(-span, span, bins + 1)
    width = edges[1] - edges[0]
    # counts (S, 2, bins) in one pass: values beyond the range in the end bins
    k = np.clip(((v_px[finite] + span) / width).astype(np.int64), 0, bins - 1)
    s_of = obs_sensor[finite]
    keep = (s_of >= 0) & (s_of < S)
    flat = (s_of[keep, None] * 2 + np.arange(2)) * bins + k[keep]
    counts = np.bincount(flat.ravel(), minlength=max(S, 1) * 2 * bins).reshape(-1, 2, bins)
    fig, boxes = _panels(S)
    if not S:
        fig.empty(*boxes[0], "no sensors")
    xs = np.linspace(edges[0], edges[-1], 200)
    for s, box in enumerate(boxes[:S]):
        n = int(counts[s, 0].sum())
        pdf = (np.exp(-0.5 * (xs / sigma0_px) ** 2) / (sigma0_px * math.sqrt(2 * math.pi)) * n * width
               if sigma0_px and n else np.zeros(0))
        title = f"{sensor_names[s]} — {n} obs"
        if n == 0:
            fig.empty(*box)
            fig.text(box[0] + box[2] / 2, box[1] - 8, title)
            continue
        top = max(float(counts[s].max()), float(pdf.max()) if pdf.size else 0.0) * 1.08
        ax = fig.axes(*box, (edges[0], edges[-1]), (0.0, top))
        ax.step(edges, counts[s, 0], BLUE)
        ax.step(edges, counts[s, 1], ORANGE)
        legend = [("x", "line", BLUE), ("y", "line", ORANGE)]
        if pdf.size:
            ax.line(xs, pdf, "#000", width=1.0, dash="5,3")
            legend.append((f"N(0, {sigma0_px:.3g})", "dash", "#000"))
        ax.xticks()
        ax.yticks()
        ax.labels("residual [px]", "count", title)
        fig.legend(box[0] + box[2] - 4, box[1] + 4, legend, anchor="end", size=10)
    return fig.svg()


# ---------------------------------------------------------------- residual vectors


def _cell_means(p: np.ndarray, v: np.ndarray, w: float, h: float, grid_cells: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean residual (K, 2) at the centres (K, 2) of the grid cells holding ≥ 3 of the points p (n, 2)."""
    cell = max(w, h) / grid_cells
    nx, ny = max(1, math.ceil(w / cell)), max(1, math.ceil(h / cell))
    ix = np.clip((p[:, 0] / w * nx).astype(np.int64), 0, nx - 1)
    iy = np.clip((p[:, 1] / h * ny).astype(np.int64), 0, ny - 1)
    k = iy * nx + ix
    cnt = np.bincount(k, minlength=nx * ny)
    total = np.stack([np.bincount(k, weights=v[:, c], minlength=nx * ny) for c in (0, 1)], 1)
    cells = np.flatnonzero(cnt >= 3)
    centres = np.stack([(cells % nx + 0.5) * w / nx, (cells // nx + 0.5) * h / ny], 1)
    return centres, total[cells] / cnt[cells, None]


def residual_vectors(xy_px: np.ndarray, v_px: np.ndarray, obs_sensor: np.ndarray, sensor_names: list[str],
                     image_size: np.ndarray, *, max_arrows: int = 1500, grid_cells: int = 16) -> str:
    """Residual vectors v (M, 2) px at the measured points xy (M, 2) over each sensor's image
    plane (``image_size`` (S, 2) width, height), exaggerated by one stated factor for all panels
    (chosen from the 95th percentile of the drawn vectors' lengths).

    A sensor with more than ``max_arrows`` observations is drawn as mean vectors on a grid of
    ``grid_cells`` cells along the long side (cells with ≥ 3 observations).
    """
    xy_px = _check_rows("xy_px", xy_px, 2)
    v_px = _check_rows("v_px", v_px, 2)
    obs_sensor = np.asarray(obs_sensor, dtype=np.int64)
    size = np.asarray(image_size, dtype=np.float64).reshape(-1, 2)
    S = len(sensor_names)
    finite = np.isfinite(v_px).all(axis=1) & np.isfinite(xy_px).all(axis=1)
    drawn = []                                        # per sensor: (points, vectors, n obs, binned)
    for s in range(S):
        mine = (obs_sensor == s) & finite
        p, v, n = xy_px[mine], v_px[mine], int(mine.sum())
        if n > max_arrows:
            p, v = _cell_means(p, v, size[s, 0], size[s, 1], grid_cells)
        drawn.append((p, v, n, n > max_arrows))
    lengths = np.concatenate([np.linalg.norm(v, axis=1) for _, v, _, _ in drawn]) if drawn else np.zeros(0)
    p95 = float(np.percentile(lengths, 95)) if lengths.size else 0.0
    long_side = float(size.max()) if size.size else 1.0
    gain = _nice(0.05 * long_side / p95) if p95 > 0 else 1.0

    fig, boxes = _panels(S, top=30)
    fig.text(fig.width / 2, 20, f"residual vectors × {gain:g} (a 1 px residual is drawn {gain:g} px long)")
    if not S:
        fig.empty(*boxes[0], "no sensors")
    for s, (box, (p, v, n, binned)) in enumerate(zip(boxes, drawn)):
        w, h = size[s]
        title = f"{sensor_names[s]} — {n} obs" + (", mean per cell" if binned else "")
        ax = fig.axes(*box, (0.0, w), (0.0, h), y_down=True, equal=True)
        ax.xticks(size=9)
        ax.yticks(size=9)
        ax.labels(title=title)
        if n == 0:
            ax.text(w / 2, h / 2, "no observations", colour="#666", size=12)
            continue
        ax.dots(p[:, 0], p[:, 1], GREY, size=1.8)
        ax.arrows(p[:, 0], p[:, 1], v[:, 0] * gain, v[:, 1] * gain, RED)
    return fig.svg()


# ---------------------------------------------------------------- relative-orientation offsets


def exposure_offsets(cam_from_world: Rigid, image_posed: np.ndarray, layout: RigLayout, sensor_from_rig: Rigid,
                     *, scale: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per exposure and non-reference sensor, the implied ``sensor_from_rig`` of an unconstrained model
    (cam_from_world(sensor) ∘ cam_from_world(ref)⁻¹, images (I,) grouped by ``layout``, translations
    × ``scale``) minus ``sensor_from_rig`` (S,).

    Returns sensor (N,) int64, frame (N,) int64, rotation offset (N, 3) arcsec — rotation vector of
    R_implied · R_refᵀ, sensor frame — and centre offset (N, 3): implied − given lever arm, rig frame.
    """
    image_posed = np.asarray(image_posed, dtype=bool)
    S, F = layout.num_sensors, layout.num_frames
    if image_posed.shape != (len(cam_from_world),) or layout.image_sensor.shape != image_posed.shape:
        raise ValueError(f"{image_posed.shape=} but expected ({len(layout.image_sensor)},)")
    table = np.full((F, S), -1, dtype=np.int64)
    posed = np.flatnonzero(image_posed)
    table[layout.image_frame[posed], layout.image_sensor[posed]] = posed
    ref_img = table[np.arange(F), layout.rig_ref_sensor[layout.frame_rig]]          # (F,)
    frame, sensor = np.nonzero((table >= 0) & (ref_img >= 0)[:, None] & ~layout.sensor_is_ref[None, :])
    factor = 1.0 if scale is None else float(scale)
    cfw = Rigid(cam_from_world.rotation, cam_from_world.translation * factor)
    implied = cfw[table[frame, sensor]].compose(cfw[ref_img[frame]].inverse())
    given = sensor_from_rig[sensor]
    rot = so3.log(implied.rotation @ np.swapaxes(given.rotation, 1, 2)) * RAD_TO_ARCSEC
    ctr = implied.target_origin_in_source() - given.target_origin_in_source()
    return sensor.astype(np.int64), frame.astype(np.int64), rot, ctr


def _box_stats(values: np.ndarray) -> tuple[float, float, float, float, float, np.ndarray]:
    """Box-plot figures of values (n ≥ 1,): quartiles q1, median, q3, the whiskers (the farthest values
    within 1.5 IQR of the box) and the values beyond them."""
    q1, med, q3 = np.percentile(values, [25, 50, 75])
    iqr = q3 - q1
    inside = values[(values >= q1 - 1.5 * iqr) & (values <= q3 + 1.5 * iqr)]
    lo, hi = (float(inside.min()), float(inside.max())) if inside.size else (q1, q3)
    return float(q1), float(med), float(q3), lo, hi, values[(values < lo) | (values > hi)]


def orientation_offsets(sensor: np.ndarray, rotation_arcsec: np.ndarray, centre_offset: np.ndarray,
                        sensor_names: list[str], sensor_is_ref: np.ndarray, *, units: str = "model") -> str:
    """Box plots per non-reference sensor of the per-exposure offsets (from :func:`exposure_offsets`):
    rotation (arcsec) and projection centre (``units``), each as norm and x, y, z components."""
    sensor = np.asarray(sensor, dtype=np.int64)
    rot = _check_rows("rotation_arcsec", rotation_arcsec, 3)
    ctr = _check_rows("centre_offset", centre_offset, 3)
    others = np.flatnonzero(~np.asarray(sensor_is_ref, dtype=bool))
    width = max(700.0, 160.0 * len(others) + 200.0)
    fig = Figure(width, 700)
    parts = (("norm", "#000000"), ("x", RED), ("y", GREEN), ("z", BLUE))
    fig.text(width / 2, 20, "per-exposure relative orientation (initial images) − adjusted")
    fig.legend(width / 2, 30, [(name, "box", colour) for name, colour in parts], anchor="middle", columns=4,
               size=10)
    counts = np.bincount(sensor, minlength=len(sensor_names))
    for row, (values, label) in enumerate(((rot, "rotation offset [arcsec]"),
                                           (ctr, f"projection-centre offset [{units} units]"))):
        box = (80.0, 80.0 + row * 310.0, width - 100.0, 230.0)
        if not others.size:
            fig.empty(*box, "no non-reference sensors")
            fig.text(box[0] - 50, box[1] + box[3] / 2, label, size=11, rotate=-90)
            continue
        stack = np.concatenate([np.linalg.norm(values, axis=1)[:, None], values], axis=1)   # (N, 4)
        groups = [(k * 5.0 + c, colour, stack[sensor == s, c])
                  for k, s in enumerate(others) for c, (_, colour) in enumerate(parts)]
        filled = [g for g in groups if g[2].size]
        lo = min([0.0] + [float(g[2].min()) for g in filled])
        hi = max([0.0] + [float(g[2].max()) for g in filled])
        ax = fig.axes(*box, (-1.0, len(others) * 5.0 - 1.0), _span(lo, hi))
        ax.hline(0.0)
        for pos, colour, data in filled:
            q1, med, q3, w_lo, w_hi, fliers = _box_stats(data)
            ax.fill_between([pos - 0.4, pos + 0.4], [q1, q1], [q3, q3], colour, opacity=0.35)
            ax.line([pos - 0.4, pos + 0.4, pos + 0.4, pos - 0.4, pos - 0.4], [q1, q1, q3, q3, q1], colour, width=1.0)
            ax.line([pos - 0.4, pos + 0.4], [med, med], colour, width=1.8)
            ax.line([pos, pos, np.nan, pos, pos], [q1, w_lo, np.nan, q3, w_hi], colour, width=1.0)
            ax.line([pos - 0.2, pos + 0.2, np.nan, pos - 0.2, pos + 0.2], [w_lo, w_lo, np.nan, w_hi, w_hi], colour,
                    width=1.0)
            if fliers.size:
                ax.dots(np.full(fliers.size, pos), fliers, colour, size=4.0)
        ax.xticks(np.arange(len(others)) * 5.0 + 1.5, [f"{sensor_names[s]} ({counts[s]} exp.)" for s in others])
        ax.yticks()
        ax.labels(ylabel=label, ylabel_offset=62)
    return fig.svg()


# ---------------------------------------------------------------- matches distribution


def covisibility(obs_image: np.ndarray, obs_point: np.ndarray, num_images: int, bins: int | None = None) -> np.ndarray:
    """(bins, bins) int64 points shared, from observations obs_image (M,), obs_point (M,): cell (a, b) =
    Σ over the images i of bin a and j of bin b of the points observed in both i and j (i = j: the points
    of image i); image i falls in bin i·bins // num_images (``bins`` None: num_images, one image per bin).

    Exact counts, accumulated densely over each point's pairs of bins, the points taken in chunks of
    one number of bins (no sparse I × I product: the figure needs only the pooled matrix)."""
    bins = num_images if bins is None else int(bins)
    out = np.zeros(bins * bins, dtype=np.int64)
    if len(obs_image) == 0:
        return out.reshape(bins, bins)
    seen = distinct(np.asarray(obs_point, dtype=np.int64) * num_images + np.asarray(obs_image, dtype=np.int64))
    key = seen // num_images * bins + seen % num_images * bins // num_images    # (point, bin), ascending
    first = _run_starts(key)
    weight = np.diff(np.append(first, key.size))    # the point's images in the bin (one per image seeing it)
    entry_bin, entry_point = key[first] % bins, key[first] // bins
    point_start = _run_starts(entry_point)
    size = np.diff(np.append(point_start, entry_point.size))      # (P,) bins of each point
    for k in distinct(size):                         # a loop over the points' numbers of bins (a few dozen)
        starts = point_start[size == k]
        step = max(_COVISIBILITY_PAIRS // (k * k), 1)
        for c in range(0, starts.size, step):        # and over chunks of their points
            entry = starts[c:c + step, None] + np.arange(k)                 # (n, k)
            b, w = entry_bin[entry], weight[entry]
            np.add.at(out, (b[:, :, None] * bins + b[:, None, :]).ravel(), (w[:, :, None] * w[:, None, :]).ravel())
    return out.reshape(bins, bins)


def _run_starts(sorted_values: np.ndarray) -> np.ndarray:
    """Indices where a run of equal values starts in a sorted, non-empty array."""
    return np.flatnonzero(np.concatenate([[True], sorted_values[1:] != sorted_values[:-1]]))


def matches_matrix(obs_image: np.ndarray, obs_point: np.ndarray, image_sensor: np.ndarray,
                   image_frame: np.ndarray, sensor_names: list[str], *, max_cells: int = 800) -> str:
    """Matches distribution (paper 000 Figs. 4, 11): images sorted by sensor then exposure, cell
    (i, j) = points shared by images i and j (log colour), sensor boundaries drawn. Above
    ``max_cells`` images, consecutive images are pooled (sums) into ``max_cells`` bins."""
    image_sensor = np.asarray(image_sensor, dtype=np.int64)
    image_frame = np.asarray(image_frame, dtype=np.int64)
    I = len(image_sensor)
    fig = Figure(720, 640)
    box = (100.0, 40.0, 520.0, 520.0)
    if I == 0 or len(obs_image) == 0:
        fig.empty(*box)
        return fig.svg()
    order = np.lexsort((image_frame, image_sensor))
    rank = np.empty(I, dtype=np.int64)
    rank[order] = np.arange(I)
    bins = min(I, max_cells)
    dense = covisibility(rank[np.asarray(obs_image, dtype=np.int64)], obs_point, I, bins)
    seen = dense > 0
    lo = max(float(dense[seen].min()) if seen.any() else 1.0, 1.0)
    hi = max(float(dense.max()), lo * 2.0, 2.0)
    rgb = np.empty((bins, bins, 3), dtype=np.uint8)
    for r in range(0, bins, _ROWS_AT_ONCE):          # a loop over bands of rows: no (bins, bins) float arrays
        band = dense[r:r + _ROWS_AT_ONCE]
        t = (np.log10(np.maximum(band, lo)) - math.log10(lo)) / (math.log10(hi) - math.log10(lo))
        rgb[r:r + _ROWS_AT_ONCE] = colormap("viridis", np.where(band > 0, t, np.nan))
    ax = fig.axes(*box, (0.0, float(I)), (0.0, float(I)), y_down=True)
    ax.raster(rgb, (0.0, float(I), 0.0, float(I)))
    counts = np.bincount(image_sensor, minlength=len(sensor_names))
    bounds = np.cumsum(counts)
    for b in bounds[:-1]:
        ax.hline(float(b), RED, width=1.0)
        ax.vline(float(b), RED, width=1.0)
    mids = bounds - counts / 2.0
    shown = counts > 0
    names = [n for n, k in zip(sensor_names, shown) if k]
    ax.xticks(mids[shown], names, rotate=45)
    ax.yticks(mids[shown], names)
    ax.labels(title=f"{I} images, sorted by sensor then exposure")
    fig.colourbar(box[0] + box[2] + 16, box[1], box[3], "viridis", lo, hi,
                  "points shared" + (" (pooled)" if bins < I else ""), log=True)
    return fig.svg()


_ROWS_AT_ONCE = 64       # rows of the matches matrix coloured at once (800 × 800 at once: 5 MiB of floats)


# ---------------------------------------------------------------- cost history


def cost_history(costs) -> str:
    """The LM cost (½ Σ ρ of whitened residuals + priors) at the start and after every accepted step, log y."""
    c = np.asarray(costs, dtype=np.float64)
    fig = Figure(640, 340)
    box = (90.0, 20.0, 530.0, 260.0)
    k = np.arange(c.size)
    pos = c > 0
    if not pos.any():
        fig.empty(*box, "no cost history")
        return fig.svg()
    lo, hi = float(c[pos].min()), float(c[pos].max())
    ax = fig.axes(*box, _span(0.0, float(max(c.size - 1, 1))), (lo / 1.5, hi * 1.5), ylog=True)
    ax.line(k[pos], c[pos], BLUE)
    ax.dots(k[pos], c[pos], BLUE, size=7.0)
    step = max(1, math.ceil(c.size / 10))
    ticks = np.arange(0, c.size, step)
    ax.xticks(ticks, [str(t) for t in ticks], grid=True)
    ax.yticks(grid=True)
    ax.labels("accepted LM step (0 = initial)", "cost", ylabel_offset=70)
    return fig.svg()


def network_geometry(network: dict) -> str:
    """Three panels from report.json's ``network``: rays per point, largest intersection angle per
    point, and the image coverage per sensor (mean and minimum)."""
    fig = Figure(1100, 370)
    boxes = [(70.0 + k * 365.0, 20.0, 280.0, 250.0) for k in range(3)]
    hist = network.get("rays_per_point", {}).get("histogram", {})
    if hist:
        k = np.array([int(x) for x in hist], dtype=np.float64)
        n = np.array(list(hist.values()), dtype=np.float64)
        ax = fig.axes(*boxes[0], (k.min() - 0.6, k.max() + 0.6), (0.0, n.max() * 1.08))
        ax.bars(k, n)
        ax.xticks(*(None, None) if len(k) > 12 else (k, [str(int(v)) for v in k]))
        ax.yticks()
        ax.labels("rays per point", "points", ylabel_offset=56)
    else:
        fig.empty(*boxes[0], "no points")
    angle = network.get("intersection_angle_deg", {})
    counts, edges = angle.get("counts", []), angle.get("bin_edges", [])
    if counts and sum(counts):
        labels = [f"{edges[i]:g}–{edges[i + 1]:g}" for i in range(len(counts))]
        x = np.arange(len(counts), dtype=np.float64)
        ax = fig.axes(*boxes[1], (-0.6, len(counts) - 0.4), (0.0, max(counts) * 1.08))
        ax.bars(x, counts)
        ax.xticks(x, labels, rotate=45, size=9)
        ax.yticks()
        ax.labels("largest intersection angle [°]", "points", xlabel_offset=76, ylabel_offset=56)
    else:
        fig.empty(*boxes[1], "no point with two rays")
    sensors = network.get("coverage", {}).get("sensors", [])
    sensors = [s for s in sensors if s.get("coverage_mean") is not None]
    if sensors:
        x = np.arange(len(sensors), dtype=np.float64)
        ax = fig.axes(*boxes[2], (-0.6, len(sensors) - 0.4), (0.0, 1.0))
        ax.bars(x - 0.2, [s["coverage_mean"] for s in sensors], 0.4, BLUE)
        ax.bars(x + 0.2, [s["coverage_min"] for s in sensors], 0.4, ORANGE)
        ax.xticks(x, [s["sensor"] for s in sensors], rotate=45, size=9)
        ax.yticks()
        ax.labels(ylabel="image coverage (8 × 8 grid)", ylabel_offset=46)
        fig.legend(boxes[2][0] + boxes[2][2] - 4, boxes[2][1] + 4, [("mean", "box", BLUE), ("minimum", "box", ORANGE)],
                   anchor="end", size=10)
    else:
        fig.empty(*boxes[2], "no images")
    return fig.svg()


# ---------------------------------------------------------------- cameras (self-calibration)


def camera_from_report(entry: dict) -> tuple[Calibration, np.ndarray]:
    """The calibration and its parameter vector (P,) rebuilt from one report.json ``cameras[]`` entry
    (``structure``, ``width``, ``height``, ``values``)."""
    structure = entry["structure"]
    if "model" in structure:
        calibration: Calibration = ColmapCalibration(structure["model"], entry["width"], entry["height"])
    else:
        calibration = PhotogrammetricCalibration(**structure, width=entry["width"], height=entry["height"])
    params = np.array([entry["values"][n] for n in calibration.param_names], dtype=np.float64)
    return calibration, params


def ideal_pinhole(calibration: Calibration, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Focal lengths (2,) and principal point (2,) [px] of the calibration's own pinhole: c/s and
    (W/2 + xp/s, H/2 + yp/s) for a photogrammetric camera, f or fx, fy and cx, cy for a COLMAP one."""
    if isinstance(calibration, PhotogrammetricCalibration):
        s = calibration.pixel_size_mm
        return (np.full(2, params[0] / s),
                np.array([calibration.width / 2 + params[1] / s, calibration.height / 2 + params[2] / s]))
    v = dict(zip(calibration.param_names, params))
    focal = np.array([v["fx"], v["fy"]]) if "fx" in v else np.full(2, v["f"])
    return focal, np.array([v["cx"], v["cy"]])


def distortion_at(entry: dict, ideal_px: np.ndarray) -> np.ndarray:
    """Displacement (N, 2) px from the ideal pinhole pixels ``ideal_px`` (N, 2) to where the camera of a
    report.json ``cameras[]`` entry images the same rays (distortion and affinity together); NaN where
    the camera does not project the ray (a backward model whose inverse does not converge)."""
    xy = _check_rows("ideal_px", ideal_px, 2)
    calibration, params = camera_from_report(entry)
    focal, pp = ideal_pinhole(calibration, params)
    rays = np.concatenate([(xy - pp) / focal, np.ones((len(xy), 1))], axis=1)
    with np.errstate(all="ignore"):
        projected = calibration.project(rays, params)
        check = calibration.residual(rays, projected, params)[0]
    ok = np.all(np.isfinite(projected), axis=1) & np.all(np.abs(check) < 1e-6, axis=1)
    return np.where(ok[:, None], projected - xy, np.nan)


def distortion_grid(entry: dict, cells: int = 24) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The displacement field of a ``cameras[]`` entry on a grid of ``cells`` cells along the image's long
    side (cell centres): x (nx,), y (ny,) px and the displacement (ny, nx, 2) px (:func:`distortion_at`)."""
    w, h = float(entry["width"]), float(entry["height"])
    step = max(w, h) / cells
    nx, ny = max(2, round(w / step)), max(2, round(h / step))
    x = (np.arange(nx) + 0.5) * w / nx
    y = (np.arange(ny) + 0.5) * h / ny
    gx, gy = np.meshgrid(x, y)
    d = distortion_at(entry, np.stack([gx.ravel(), gy.ravel()], axis=1))
    return x, y, d.reshape(ny, nx, 2)


def radial_profile(entry: dict, *, num_radii: int = 80, num_directions: int = 36
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Radii (R,) px from the principal point up to the farthest image corner, and the radial and
    tangential (u × d, u the unit radius) components (D, R) px of the displacement along
    ``num_directions`` evenly spread directions plus the four corner directions; NaN outside the image."""
    calibration, params = camera_from_report(entry)
    _, pp = ideal_pinhole(calibration, params)
    w, h = float(entry["width"]), float(entry["height"])
    corners = np.array([[0.0, 0.0], [w, 0.0], [0.0, h], [w, h]]) - pp
    angles = np.concatenate([np.arange(num_directions) * 2 * math.pi / num_directions,
                             np.arctan2(corners[:, 1], corners[:, 0])])
    radii = np.linspace(0.0, float(np.linalg.norm(corners, axis=1).max()), num_radii)
    u = np.stack([np.cos(angles), np.sin(angles)], axis=1)                       # (D, 2)
    xy = pp + radii[None, :, None] * u[:, None, :]                                # (D, R, 2)
    inside = (xy[..., 0] >= 0) & (xy[..., 0] <= w) & (xy[..., 1] >= 0) & (xy[..., 1] <= h)
    d = distortion_at(entry, xy.reshape(-1, 2)).reshape(xy.shape)
    radial = np.where(inside, np.einsum("drk,dk->dr", d, u), np.nan)
    tangential = np.where(inside, d[..., 1] * u[:, None, 0] - d[..., 0] * u[:, None, 1], np.nan)
    return radii, radial, tangential


def intrinsics_correlation(entry: dict, *, threshold: float = 0.95) -> str:
    """The correlation matrix of a camera's refined intrinsics (report.json ``cameras[]`` entry) as an
    image (paper 000 Fig. 9 style): signed ρ in colour, values in the cells, |ρ| > ``threshold`` boxed;
    held parameters (no correlation) are left out."""
    names = list(entry["param_names"])
    keep = [j for j, n in enumerate(names) if n in set(entry["refined"])]
    P = len(keep)
    side = float(min(560, 120 + 26 * max(P, 1)))
    fig = Figure(side + 180, side + 110)
    box = (90.0, 34.0, side, side)
    fig.text(box[0] + side / 2, 20, f"camera {entry['camera_id']}: correlation of the refined intrinsics", size=12)
    if P == 0:
        fig.empty(*box, "no refined intrinsics")
        return fig.svg()
    rho = np.array([[entry["correlation"][i][k] for k in keep] for i in keep], dtype=np.float64)  # None → NaN
    ax = fig.axes(*box, (-0.5, P - 0.5), (-0.5, P - 0.5), y_down=True)
    ax.raster(colormap("RdBu_r", (rho + 1.0) / 2.0), (-0.5, P - 0.5, -0.5, P - 0.5))
    labels = [names[j] for j in keep]
    ticks = np.arange(P, dtype=np.float64)
    ax.xticks(ticks, labels, rotate=45, size=10)
    ax.yticks(ticks, labels, size=10)
    if P <= 16:
        size = 9.5 if P <= 10 else 7.5
        for i, k in np.ndindex(P, P):
            if np.isfinite(rho[i, k]):
                ax.text(k, i, f"{rho[i, k]:.2f}", size=size, colour="#fff" if abs(rho[i, k]) > 0.6 else "#000")
    for i, k in zip(*np.nonzero(np.triu(np.abs(np.nan_to_num(rho)) > threshold, 1))):
        for a, b in ((i, k), (k, i)):
            ax.rect(b - 0.5, a - 0.5, b + 0.5, a + 0.5)
    fig.colourbar(box[0] + side + 16, box[1] + side * 0.1, side * 0.8, "RdBu_r", -1.0, 1.0, "correlation ρ")
    return fig.svg()


def distortion(entry: dict, *, cells: int = 16) -> str:
    """Two panels for one camera (report.json ``cameras[]`` entry): the displacement field of the camera
    against its ideal pinhole over the image (magnitude [px] in colour, arrows on a grid exaggerated by a
    stated factor, image y down, principal point marked), and the radial profile (radial and tangential
    components against the distance from the principal point, range over the directions)."""
    x, y, d = distortion_grid(entry, cells)
    fine_x, fine_y, fine = distortion_grid(entry, 5 * cells)
    radii, radial, tangential = radial_profile(entry)
    calibration, params = camera_from_report(entry)
    _, pp = ideal_pinhole(calibration, params)
    w, h = float(entry["width"]), float(entry["height"])
    mag = np.linalg.norm(fine, axis=2)
    peak = float(np.nanmax(mag)) if np.isfinite(mag).any() else 0.0

    fig = Figure(1150, 440)
    fig.text(575, 20, f"camera {entry['camera_id']} against its ideal pinhole (max |d| {peak:.3g} px over the image)")
    ax = fig.axes(70.0, 60.0, 480.0, 320.0, (0.0, w), (0.0, h), y_down=True, equal=True)
    ax.raster(colormap("viridis", mag / max(peak, 1e-6)), (0.0, w, 0.0, h))
    spacing = w / len(x)
    arrow_peak = float(np.nanmax(np.linalg.norm(d, axis=2))) if np.isfinite(d).any() else 0.0
    gain = _nice(1.2 * spacing / arrow_peak) if arrow_peak > 1e-9 else 0.0
    if gain > 0:
        gx, gy = np.meshgrid(x, y)
        ax.arrows(gx.ravel(), gy.ravel(), d[..., 0].ravel() * gain, d[..., 1].ravel() * gain, "#fff",
                  outline="#000")
        title = f"displacement, arrows × {gain:g}"
    else:
        title = "displacement: none (below 1e-9 px)"
    ax.line([pp[0] - 0.02 * w, pp[0] + 0.02 * w, np.nan, pp[0], pp[0]],
            [pp[1], pp[1], np.nan, pp[1] - 0.02 * w, pp[1] + 0.02 * w], RED, width=1.8)
    ax.xticks(size=9)
    ax.yticks(size=9)
    ax.labels("x [px]", "y [px]", title, ylabel_offset=50)
    fig.colourbar(ax.left + ax.width + 14, ax.top, ax.height, "viridis", 0.0, max(peak, 1e-6), "|d| [px]")

    seen = np.isfinite(radial).any(axis=0)           # radii inside the image in some direction
    bands = []
    for comp, colour, label in ((radial, BLUE, "radial"), (tangential, ORANGE, "tangential")):
        c = comp[:, seen]
        with np.errstate(all="ignore"):
            bands.append((np.nanmin(c, 0), np.nanmax(c, 0), np.nanmean(c, 0), colour, label))
    values = np.concatenate([np.concatenate(b[:2]) for b in bands] + [np.zeros(1)])
    values = values[np.isfinite(values)]
    r_max = float(radii[seen].max()) if seen.any() else 1.0
    prof = fig.axes(730.0, 60.0, 390.0, 320.0, (0.0, r_max), _span(float(values.min()), float(values.max())))
    for lo, hi, mid, colour, label in bands:
        prof.fill_between(radii[seen], lo, hi, colour)
        prof.line(radii[seen], mid, colour)
    prof.hline(0.0, "#999")
    for r, what in ((min(w, h) / 2, "short half-side"), (max(w, h) / 2, "long half-side")):
        if r <= r_max:
            prof.vline(r, "#bfbfbf", dash="4,3")
            fig.text(prof.left + float(prof.px(r)) - 4, prof.top + 6, what, size=9, colour="#737373",
                     anchor="end", rotate=-90)
    prof.xticks(size=9)
    prof.yticks(size=9)
    prof.labels("distance from the principal point [px]", "displacement component [px]",
                "radial profile over all directions", ylabel_offset=54)
    fig.legend(prof.left + prof.width - 4, prof.top + prof.height - 50,
               [(f"{b[4]} (mean, range)", "line", b[3]) for b in bands], anchor="end", size=10)
    return fig.svg()


# ---------------------------------------------------------------- control and check points


def _control_rows(table: dict | None) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Adjusted positions (n, 3), residuals (n, 3) (None → NaN) and labels (n) of a control report table."""
    points = (table or {}).get("points", [])
    if not points:
        return np.zeros((0, 3)), np.zeros((0, 3)), []
    xyz = np.array([p["adjusted"] for p in points], dtype=np.float64)
    res = np.array([[np.nan if v is None else v for v in p["residual"]] for p in points], dtype=np.float64)
    return xyz, res, [str(p["label"]) for p in points]


def control_residuals(control: dict) -> str:
    """Plan view of report.json's ``control``, one panel for the control and one for the check points
    (each with its own scales): the points at their adjusted positions, the xy residuals (adjusted −
    given) as arrows exaggerated by a stated factor with a scale bar, the z residual as colour (hollow
    grey where z is not given); exposure positions as grey dots for orientation."""
    exp_xyz = _control_rows(control.get("exposure_priors"))[0]
    kinds = [(label, marker, *_control_rows(control.get(key))) for key, label, marker in
             (("control_points", "control points", "^"), ("check_points", "check points", "o"))]
    kinds = [k for k in kinds if len(k[2])]
    if not kinds:
        fig = Figure(620, 400)
        fig.empty(70.0, 20.0, 520.0, 330.0, "no control or check points")
        return fig.svg()
    xy_all = np.concatenate([exp_xyz[:, :2]] + [k[2][:, :2] for k in kinds])
    lo, hi = xy_all.min(axis=0), xy_all.max(axis=0)
    extent = float((hi - lo).max()) or 1.0
    pad = 0.08 * extent
    aspect = float(np.clip((hi[1] - lo[1] + 2 * pad) / (hi[0] - lo[0] + 2 * pad), 0.4, 1.6))
    panel_w, box_w = 640.0, 440.0
    fig = Figure(panel_w * len(kinds), 420.0 * aspect + 150.0)
    for n, (label, marker, pts, res, names) in enumerate(kinds):
        box = (n * panel_w + 90.0, 50.0, box_w, 420.0 * aspect)
        ax = fig.axes(*box, (lo[0] - pad, hi[0] + pad), (lo[1] - pad, hi[1] + pad), equal=True)
        if len(exp_xyz):
            ax.dots(exp_xyz[:, 0], exp_xyz[:, 1], "#b3b3b3", size=3.0)
        dxy = np.nan_to_num(res[:, :2])
        peak_xy = float(np.linalg.norm(dxy, axis=1).max())
        gain = _nice(0.1 * extent / peak_xy) if peak_xy > 0 else 1.0
        z = res[:, 2]
        has_z = np.isfinite(z)
        z_peak = max(float(np.abs(z[has_z]).max()) if has_z.any() else 0.0, 1e-12)
        fills = [c if g else "none" for c, g in
                 zip(hex_colours(colormap("RdBu_r", (np.nan_to_num(z) / z_peak + 1.0) / 2.0)), has_z)]
        ax.markers(pts[:, 0], pts[:, 1], fills, shape=marker, size=10.0)
        if len(names) <= _MAX_POINT_LABELS:
            for (px, py), name in zip(pts[:, :2], names):
                ax.text(px, py, name, size=9, anchor="start", colour="#404040", dx=6, dy=-6)
        ax.arrows(pts[:, 0], pts[:, 1], dxy[:, 0] * gain, dxy[:, 1] * gain, "#000", width=1.4)
        if peak_xy > 0:               # scale bar: a residual of `bar` control units, drawn × gain
            bar = _nice(peak_xy)
            bar_px = bar * gain * ax.width / (ax.xlim[1] - ax.xlim[0])
            x1, y1 = ax.left + ax.width, ax.top - 26
            fig.items.append(f'<path d="M{x1 - bar_px:.1f},{y1:.1f}H{x1:.1f}" stroke="#000" stroke-width="2"/>')
            fig.text(x1 - bar_px - 6, y1 + 4, f"{bar:g}", size=10, anchor="end")
        ax.xticks(size=9)
        ax.yticks(size=9)
        ax.labels("x (control frame)", "y (control frame)", ylabel_offset=70)
        fig.text(ax.left, 20, f"{len(pts)} {label}: xy residual arrows × {gain:g}", size=12, anchor="start")
        fig.colourbar(ax.left + ax.width + 14, ax.top, ax.height, "RdBu_r", -z_peak, z_peak,
                      "z residual (adjusted − given)")
        legend = [("exposure positions", "dot", "#b3b3b3")] if len(exp_xyz) else []
        legend += [(label, "dot", "#6baed6")] + ([(f"{label}, no z given", "ring", GREY)] if (~has_z).any() else [])
        fig.legend(ax.left + ax.width - 4, ax.top + ax.height - 6 - 16 * len(legend), legend, anchor="end", size=9)
    return fig.svg()
