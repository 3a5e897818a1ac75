"""Figures of an adjustment report, each returned as PNG bytes.

matplotlib is imported inside the drawing functions (object API, Agg canvas, no pyplot state),
so that importing this module — and the CLI — does not pay for it. Data preparation is
vectorised over observations; loops run over sensors (panels) only.

Residuals ``v`` are measured − projected, in pixels (DESIGN.md "Counting"). The camera (correlation,
distortion) and control figures are drawn from report.json's ``cameras[]`` entries and ``control``
alone (the calibration is rebuilt from its ``structure``), so ``colmap-rig report`` can draw them again.
"""

from __future__ import annotations

import io
import math

import numpy as np
import scipy.sparse as sp

from colmap_rig.camera.calibration import Calibration, ColmapCalibration, PhotogrammetricCalibration
from colmap_rig.geometry import so3
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.scene.types import RigLayout

RAD_TO_ARCSEC = 180.0 / math.pi * 3600.0
_PANEL_W, _PANEL_H = 3.9, 3.0     # inches per per-sensor panel
_DPI = 100
_MAX_POINT_LABELS = 60            # control / check points labelled by name in the plan view


def _figure(width_in: float, height_in: float, *, top_in: float = 0.45, bottom_in: float = 0.6,
            left_in: float = 0.8, right_in: float = 0.25, wspace: float = 0.35, hspace: float = 0.6):
    """A figure whose axes leave fixed margins (inches; ``wspace``/``hspace`` between axes, as
    fractions of an axes). matplotlib's constrained layout, which measured every label instead,
    took a third of the report's drawing time."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=_DPI)
    fig.subplots_adjust(left=left_in / width_in, right=1.0 - right_in / width_in, bottom=bottom_in / height_in,
                        top=1.0 - top_in / height_in, wspace=wspace, hspace=hspace)
    return fig


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=_DPI)
    return buf.getvalue()


def _panels(num: int, max_cols: int = 3, *, top_in: float = 0.45):
    """A figure with one axes per sensor (at least one panel): (fig, axes list of length max(num, 1))."""
    n = max(num, 1)
    cols = min(n, max_cols)
    rows = math.ceil(n / cols)
    fig = _figure(_PANEL_W * cols, _PANEL_H * rows + top_in - 0.45, top_in=top_in)
    grid = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax in grid[n:]:
        ax.set_axis_off()
    return fig, list(grid[:n])


def _empty(ax, text: str = "no observations") -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.4")
    ax.set_xticks([])
    ax.set_yticks([])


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


# ---------------------------------------------------------------- residual histograms


def residual_histograms(v_px: np.ndarray, obs_sensor: np.ndarray, sensor_names: list[str],
                        sigma0_px: float | None) -> bytes:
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
    edges = np.linspace(-span, span, 41)
    width = edges[1] - edges[0]
    fig, axes = _panels(S)
    if not S:
        _empty(axes[0], "no sensors")
    for s, ax in enumerate(axes[:S]):
        v = v_px[(obs_sensor == s) & finite]
        ax.set_title(f"{sensor_names[s]} — {len(v)} obs", fontsize=10)
        if len(v) == 0:
            _empty(ax)
            continue
        clipped = np.clip(v, edges[0], edges[-1])
        ax.hist(clipped[:, 0], bins=edges, histtype="step", lw=1.4, color="tab:blue", label="x")
        ax.hist(clipped[:, 1], bins=edges, histtype="step", lw=1.4, color="tab:orange", label="y")
        if sigma0_px:
            xs = np.linspace(edges[0], edges[-1], 200)
            pdf = np.exp(-0.5 * (xs / sigma0_px) ** 2) / (sigma0_px * math.sqrt(2 * math.pi))
            ax.plot(xs, pdf * len(v) * width, "k--", lw=1.0, label=f"N(0, {sigma0_px:.3g})")
        ax.set_xlabel("residual [px]")
        ax.set_ylabel("count")
        ax.legend(fontsize=8, loc="upper right")
    return _png(fig)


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
                     image_size: np.ndarray, *, max_arrows: int = 1500, grid_cells: int = 16) -> bytes:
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

    fig, axes = _panels(S, top_in=0.75)
    fig.suptitle(f"residual vectors × {gain:g} (a 1 px residual is drawn {gain:g} px long)", fontsize=10)
    if not S:
        _empty(axes[0], "no sensors")
    for s, (ax, (p, v, n, binned)) in enumerate(zip(axes, drawn)):
        w, h = size[s]
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
        ax.set_title(f"{sensor_names[s]} — {n} obs" + (", mean per cell" if binned else ""), fontsize=10)
        if n == 0:
            _empty(ax)
            continue
        ax.plot(p[:, 0], p[:, 1], ".", ms=1.5, color="0.5")
        ax.quiver(p[:, 0], p[:, 1], v[:, 0] * gain, v[:, 1] * gain, angles="xy", scale_units="xy", scale=1.0,
                  width=0.004, color="tab:red")
    return _png(fig)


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


def orientation_offsets(sensor: np.ndarray, rotation_arcsec: np.ndarray, centre_offset: np.ndarray,
                        sensor_names: list[str], sensor_is_ref: np.ndarray, *, units: str = "model") -> bytes:
    """Box plots per non-reference sensor of the per-exposure offsets (from :func:`exposure_offsets`):
    rotation (arcsec) and projection centre (``units``), each as norm and x, y, z components."""
    sensor = np.asarray(sensor, dtype=np.int64)
    rot = _check_rows("rotation_arcsec", rotation_arcsec, 3)
    ctr = _check_rows("centre_offset", centre_offset, 3)
    from matplotlib.patches import Patch

    others = np.flatnonzero(~np.asarray(sensor_is_ref, dtype=bool))
    fig = _figure(max(7.0, 1.6 * len(others) + 2.0), 6.8, top_in=0.95, bottom_in=0.7, hspace=0.45)
    axes = fig.subplots(2, 1)
    parts = (("norm", "k"), ("x", "tab:red"), ("y", "tab:green"), ("z", "tab:blue"))
    for ax, values, label in ((axes[0], rot, "rotation offset [arcsec]"),
                              (axes[1], ctr, f"projection-centre offset [{units} units]")):
        ax.set_ylabel(label, fontsize=9)
        ax.axhline(0.0, color="0.7", lw=0.8)
        if not others.size:
            _empty(ax, "no non-reference sensors")
            continue
        stack = np.concatenate([np.linalg.norm(values, axis=1)[:, None], values], axis=1)   # (N, 4)
        for c, (name, colour) in enumerate(parts):
            pos = np.arange(len(others)) * 5.0 + c
            data = [stack[sensor == s, c] for s in others]
            filled = [k for k, d in enumerate(data) if d.size]
            if filled:
                bp = ax.boxplot([data[k] for k in filled], positions=pos[filled], widths=0.8, patch_artist=True,
                                manage_ticks=False, flierprops={"markersize": 3})
                for box in bp["boxes"]:
                    box.set(facecolor=colour, alpha=0.35, edgecolor=colour)
                for med in bp["medians"]:
                    med.set(color=colour)
        counts = np.bincount(sensor, minlength=len(sensor_names))
        ax.set_xticks(np.arange(len(others)) * 5.0 + 1.5,
                      [f"{sensor_names[s]}\n({counts[s]} exp.)" for s in others], fontsize=8)
        ax.set_xlim(-1.0, len(others) * 5.0 - 1.0)
    handles = [Patch(facecolor=colour, alpha=0.35, edgecolor=colour, label=name) for name, colour in parts]
    fig.legend(handles=handles, loc="upper center", ncol=4, fontsize=8,
               title="per-exposure relative orientation (initial images) − adjusted", title_fontsize=10)
    return _png(fig)


# ---------------------------------------------------------------- matches distribution


def covisibility(obs_image: np.ndarray, obs_point: np.ndarray, num_images: int, num_points: int) -> sp.csr_matrix:
    """(I, I) sparse matrix: cell (i, j) = number of points observed in both images i and j
    (diagonal: points of image i); from observations obs_image (M,), obs_point (M,)."""
    obs_image = np.asarray(obs_image, dtype=np.int64)
    obs_point = np.asarray(obs_point, dtype=np.int64)
    A = sp.csr_matrix((np.ones(len(obs_image)), (obs_image, obs_point)), shape=(num_images, num_points))
    A.data[:] = 1.0                                   # a point seen twice in one image counts once
    return (A @ A.T).tocsr()


def matches_matrix(obs_image: np.ndarray, obs_point: np.ndarray, image_sensor: np.ndarray,
                   image_frame: np.ndarray, sensor_names: list[str], num_points: int, *,
                   max_cells: int = 800) -> bytes:
    """Matches distribution (paper 000 Figs. 4, 11): images sorted by sensor then exposure, cell
    (i, j) = points shared by images i and j (log colour), sensor boundaries drawn. Above
    ``max_cells`` images, consecutive images are pooled (sums) into ``max_cells`` bins."""
    image_sensor = np.asarray(image_sensor, dtype=np.int64)
    image_frame = np.asarray(image_frame, dtype=np.int64)
    from matplotlib.colors import LogNorm

    I = len(image_sensor)
    fig = _figure(7.6, 6.4, bottom_in=0.9, left_in=1.0)
    ax = fig.subplots()
    if I == 0 or len(obs_image) == 0:
        _empty(ax)
        return _png(fig)
    order = np.lexsort((image_frame, image_sensor))
    rank = np.empty(I, dtype=np.int64)
    rank[order] = np.arange(I)
    C = covisibility(rank[np.asarray(obs_image, dtype=np.int64)], obs_point, I, num_points).tocoo()
    bins = min(I, max_cells)
    b_row, b_col = C.row * bins // I, C.col * bins // I
    dense = sp.coo_matrix((C.data, (b_row, b_col)), shape=(bins, bins)).toarray()
    masked = np.ma.masked_less_equal(dense, 0.0)
    im = ax.imshow(masked, norm=LogNorm(vmin=max(masked.min(), 1.0), vmax=max(masked.max(), 2.0)),
                   cmap="viridis", interpolation="nearest", extent=(0, I, I, 0))
    fig.colorbar(im, ax=ax, label="points shared" + (" (pooled)" if bins < I else ""))
    counts = np.bincount(image_sensor, minlength=len(sensor_names))
    bounds = np.cumsum(counts)
    for b in bounds[:-1]:
        ax.axhline(b, color="red", lw=0.8)
        ax.axvline(b, color="red", lw=0.8)
    mids = bounds - counts / 2.0
    shown = counts > 0
    ax.set_xticks(mids[shown], [n for n, k in zip(sensor_names, shown) if k], rotation=45, ha="right", fontsize=8)
    ax.set_yticks(mids[shown], [n for n, k in zip(sensor_names, shown) if k], fontsize=8)
    ax.set_title(f"{I} images, sorted by sensor then exposure", fontsize=10)
    return _png(fig)


# ---------------------------------------------------------------- cost history


def cost_history(costs) -> bytes:
    """The LM cost (½ Σ ρ of whitened residuals + priors) at the start and after every accepted step, log y."""
    c = np.asarray(costs, dtype=np.float64)
    fig = _figure(6.4, 3.4)
    ax = fig.subplots()
    if c.size == 0:
        _empty(ax, "no cost history")
        return _png(fig)
    k = np.arange(c.size)
    pos = c > 0
    ax.semilogy(k[pos], c[pos], "o-", ms=4)
    ax.set_xlabel("accepted LM step (0 = initial)")
    ax.set_ylabel("cost")
    ax.grid(True, which="both", alpha=0.3)
    ax.xaxis.get_major_locator().set_params(integer=True)
    return _png(fig)


def network_geometry(network: dict) -> bytes:
    """Three panels from report.json's ``network``: rays per point, largest intersection angle per
    point, and the image coverage per sensor (mean and minimum)."""
    fig = _figure(11.0, 3.6, bottom_in=0.85)
    ax_rays, ax_angle, ax_cover = fig.subplots(1, 3)
    hist = network.get("rays_per_point", {}).get("histogram", {})
    if hist:
        k = np.array([int(x) for x in hist])
        n = np.array(list(hist.values()))
        ax_rays.bar(k, n, width=0.8)
        ax_rays.set_xlabel("rays per point")
        ax_rays.set_ylabel("points")
    else:
        _empty(ax_rays, "no points")
    angle = network.get("intersection_angle_deg", {})
    counts, edges = angle.get("counts", []), angle.get("bin_edges", [])
    if counts and sum(counts):
        labels = [f"{edges[i]:g}–{edges[i + 1]:g}" for i in range(len(counts))]
        ax_angle.bar(np.arange(len(counts)), counts, width=0.8)
        ax_angle.set_xticks(np.arange(len(counts)), labels, rotation=45, ha="right", fontsize=7)
        ax_angle.set_xlabel("largest intersection angle [°]")
        ax_angle.set_ylabel("points")
    else:
        _empty(ax_angle, "no point with two rays")
    sensors = network.get("coverage", {}).get("sensors", [])
    sensors = [s for s in sensors if s.get("coverage_mean") is not None]
    if sensors:
        x = np.arange(len(sensors))
        ax_cover.bar(x - 0.2, [s["coverage_mean"] for s in sensors], width=0.4, label="mean")
        ax_cover.bar(x + 0.2, [s["coverage_min"] for s in sensors], width=0.4, label="minimum")
        ax_cover.set_xticks(x, [s["sensor"] for s in sensors], rotation=45, ha="right", fontsize=7)
        ax_cover.set_ylim(0, 1)
        ax_cover.set_ylabel("image coverage (8 × 8 grid)")
        ax_cover.legend(fontsize=7)
    else:
        _empty(ax_cover, "no images")
    return _png(fig)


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


def intrinsics_correlation(entry: dict, *, threshold: float = 0.95) -> bytes:
    """The correlation matrix of a camera's refined intrinsics (report.json ``cameras[]`` entry) as an
    image (paper 000 Fig. 9 style): signed ρ in colour, values in the cells, |ρ| > ``threshold`` boxed;
    held parameters (no correlation) are left out."""
    from matplotlib.patches import Rectangle

    names = list(entry["param_names"])
    keep = [j for j, n in enumerate(names) if n in set(entry["refined"])]
    P = len(keep)
    side = min(7.0, 1.4 + 0.3 * max(P, 1))
    fig = _figure(side + 0.9, side)
    ax = fig.subplots()
    ax.set_title(f"camera {entry['camera_id']}: correlation of the refined intrinsics", fontsize=9)
    if P == 0:
        _empty(ax, "no refined intrinsics")
        return _png(fig)
    rho = np.array([[entry["correlation"][i][k] for k in keep] for i in keep], dtype=np.float64)  # None → NaN
    im = ax.imshow(np.ma.masked_invalid(rho), cmap="RdBu_r", vmin=-1.0, vmax=1.0, interpolation="nearest")
    fig.colorbar(im, ax=ax, label="correlation ρ", shrink=0.8)
    labels = [names[j] for j in keep]
    ax.set_xticks(np.arange(P), labels, rotation=45, ha="right", fontsize=8)
    ax.set_yticks(np.arange(P), labels, fontsize=8)
    if P <= 16:
        for i, k in np.ndindex(P, P):
            if np.isfinite(rho[i, k]):
                ax.text(k, i, f"{rho[i, k]:.2f}", ha="center", va="center", fontsize=6.5 if P <= 10 else 5,
                        color="white" if abs(rho[i, k]) > 0.6 else "black")
    for i, k in zip(*np.nonzero(np.triu(np.abs(np.nan_to_num(rho)) > threshold, 1))):
        for a, b in ((i, k), (k, i)):
            ax.add_patch(Rectangle((b - 0.5, a - 0.5), 1, 1, fill=False, edgecolor="gold", lw=2.2))
    return _png(fig)


def distortion(entry: dict, *, cells: int = 16) -> bytes:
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

    fig = _figure(11.5, 4.3, top_in=0.7, wspace=0.3)
    ax_field, ax_prof = fig.subplots(1, 2, width_ratios=[1.35, 1.0])
    fig.suptitle(f"camera {entry['camera_id']} against its ideal pinhole "
                 f"(max |d| {peak:.3g} px over the image)", fontsize=10)
    mesh = ax_field.pcolormesh(fine_x, fine_y, np.ma.masked_invalid(mag), cmap="viridis", shading="nearest",
                               vmin=0.0, vmax=max(peak, 1e-6))
    fig.colorbar(mesh, ax=ax_field, label="|d| [px]")
    spacing = w / len(x)
    arrow_peak = float(np.nanmax(np.linalg.norm(d, axis=2))) if np.isfinite(d).any() else 0.0
    gain = _nice(1.2 * spacing / arrow_peak) if arrow_peak > 1e-9 else 0.0
    if gain > 0:
        gx, gy = np.meshgrid(x, y)
        ax_field.quiver(gx, gy, d[..., 0] * gain, d[..., 1] * gain, angles="xy", scale_units="xy", scale=1.0,
                        width=0.004, color="white", edgecolor="black", linewidth=0.5)
        ax_field.set_title(f"displacement, arrows × {gain:g}", fontsize=9)
    else:
        ax_field.set_title("displacement: none (below 1e-9 px)", fontsize=9)
    ax_field.plot(pp[0], pp[1], "+", color="red", ms=10, mew=1.5)
    ax_field.set_xlim(0, w)
    ax_field.set_ylim(h, 0)
    ax_field.set_aspect("equal")
    ax_field.tick_params(labelsize=7)
    ax_field.set_xlabel("x [px]", fontsize=8)
    ax_field.set_ylabel("y [px]", fontsize=8)

    seen = np.isfinite(radial).any(axis=0)           # radii inside the image in some direction
    for comp, colour, label in ((radial, "tab:blue", "radial"), (tangential, "tab:orange", "tangential")):
        c = comp[:, seen]
        lo, hi, mid = np.nanmin(c, 0), np.nanmax(c, 0), np.nanmean(c, 0)
        ax_prof.fill_between(radii[seen], lo, hi, color=colour, alpha=0.25, lw=0)
        ax_prof.plot(radii[seen], mid, color=colour, lw=1.5, label=f"{label} (mean, range)")
    ax_prof.axhline(0.0, color="0.6", lw=0.8)
    for r, what in ((min(w, h) / 2, "short half-side"), (max(w, h) / 2, "long half-side")):
        ax_prof.axvline(r, color="0.75", lw=0.8, ls="--")
        ax_prof.text(r, 1.0, what, transform=ax_prof.get_xaxis_transform(), rotation=90, va="top", ha="right",
                     fontsize=7, color="0.45")
    ax_prof.set_xlabel("distance from the principal point [px]", fontsize=8)
    ax_prof.set_ylabel("displacement component [px]", fontsize=8)
    ax_prof.tick_params(labelsize=7)
    ax_prof.legend(fontsize=7, loc="best")
    ax_prof.set_title("radial profile over all directions", fontsize=9)
    return _png(fig)


# ---------------------------------------------------------------- control and check points


def _control_rows(table: dict | None) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Adjusted positions (n, 3), residuals (n, 3) (None → NaN) and labels (n) of a control report table."""
    points = (table or {}).get("points", [])
    if not points:
        return np.zeros((0, 3)), np.zeros((0, 3)), []
    xyz = np.array([p["adjusted"] for p in points], dtype=np.float64)
    res = np.array([[np.nan if v is None else v for v in p["residual"]] for p in points], dtype=np.float64)
    return xyz, res, [str(p["label"]) for p in points]


def control_residuals(control: dict) -> bytes:
    """Plan view of report.json's ``control``, one panel for the control and one for the check points
    (each with its own scales): the points at their adjusted positions, the xy residuals (adjusted −
    given) as arrows exaggerated by a stated factor with a scale bar, the z residual as colour (hollow
    grey where z is not given); exposure positions as grey dots for orientation."""
    from matplotlib.colors import TwoSlopeNorm

    exp_xyz = _control_rows(control.get("exposure_priors"))[0]
    kinds = [(label, marker, *_control_rows(control.get(key))) for key, label, marker in
             (("control_points", "control points", "^"), ("check_points", "check points", "o"))]
    kinds = [k for k in kinds if len(k[2])]
    if not kinds:
        fig = _figure(6.2, 4.0)
        _empty(fig.subplots(), "no control or check points")
        return _png(fig)
    xy_all = np.concatenate([exp_xyz[:, :2]] + [k[2][:, :2] for k in kinds])
    lo, hi = xy_all.min(axis=0), xy_all.max(axis=0)
    extent = float((hi - lo).max()) or 1.0
    pad = 0.08 * extent
    aspect = float(np.clip((hi[1] - lo[1] + 2 * pad) / (hi[0] - lo[0] + 2 * pad), 0.4, 1.6))
    fig = _figure(6.2 * len(kinds), 4.2 * aspect + 1.3)
    axes = fig.subplots(1, len(kinds), squeeze=False)[0]
    for ax, (label, marker, pts, res, names) in zip(axes, kinds):
        if len(exp_xyz):
            ax.plot(exp_xyz[:, 0], exp_xyz[:, 1], ".", ms=2.5, color="0.7", label="exposure positions", zorder=1)
        dxy = np.nan_to_num(res[:, :2])
        peak_xy = float(np.linalg.norm(dxy, axis=1).max())
        gain = _nice(0.1 * extent / peak_xy) if peak_xy > 0 else 1.0
        z = res[:, 2]
        has_z = np.isfinite(z)
        z_peak = max(float(np.abs(z[has_z]).max()) if has_z.any() else 0.0, 1e-12)
        sc = ax.scatter(pts[has_z, 0], pts[has_z, 1], c=z[has_z], cmap="RdBu_r",
                        norm=TwoSlopeNorm(vcenter=0.0, vmin=-z_peak, vmax=z_peak), marker=marker, s=80,
                        edgecolors="black", linewidths=0.7, label=label, zorder=3)
        if (~has_z).any():
            ax.scatter(pts[~has_z, 0], pts[~has_z, 1], marker=marker, s=80, facecolors="none", edgecolors="0.4",
                       label=f"{label}, no z given", zorder=3)
        if len(names) <= _MAX_POINT_LABELS:
            for (px, py), name in zip(pts[:, :2], names):
                ax.annotate(name, (px, py), xytext=(5, 5), textcoords="offset points", fontsize=6.5, color="0.25")
        q = ax.quiver(pts[:, 0], pts[:, 1], dxy[:, 0] * gain, dxy[:, 1] * gain, angles="xy", scale_units="xy",
                      scale=1.0, width=0.005, color="black", zorder=4)
        if peak_xy > 0:
            bar = _nice(peak_xy)
            ax.quiverkey(q, 0.88, 1.035, bar * gain, f"{bar:g}", labelpos="W", coordinates="axes",
                         fontproperties={"size": 8})
        fig.colorbar(sc, ax=ax, label="z residual (adjusted − given)", shrink=0.8)
        ax.set_title(f"{len(pts)} {label}: xy residual arrows × {gain:g}", fontsize=9, loc="left")
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
        ax.set_aspect("equal")
        ax.set_xlabel("x (control frame)", fontsize=8)
        ax.set_ylabel("y (control frame)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.ticklabel_format(useOffset=False, style="plain")
        ax.legend(fontsize=7, loc="lower right", framealpha=0.85)
    return _png(fig)
