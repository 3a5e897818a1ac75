"""Coded targets → marks: ArUco markers (and ChArUco board corners) detected on the images, written as
the marks CSV that ``refine --marks`` reads (``image_name,point_name,u,v,sigma_px``, COLMAP pixels).

Markers are found by ``cv2.aruco.ArucoDetector`` (corners refined to sub-pixel by OpenCV), then
each marker's four outer edges are measured again: along every side, intensity profiles across the
edge give one sub-pixel edge point per profile (where a step of equal area would be), a straight line is
fitted to them, and the corners are the intersections of adjacent lines — the marker centre the
intersection of the diagonals (the projective centre of the square). The scatter of the edge points
about their lines is the measurement's own noise: propagated through the intersections it gives
each mark its σ. A marker whose edges do not fit lines (too few clear edge points, or scattered
more than ``max_edge_rms_px``) is rejected, which also removes false detections on texture.

ChArUco boards (``--board``): the chessboard corners of ``cv2.aruco.CharucoDetector`` (sub-pixel
by OpenCV); their σ is the RMS residual of a homography fitted to the board's corners in that image
(lens distortion included, so an upper bound on wide-angle images).
"""

from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from colmap_rig import imageio
from colmap_rig.config import MARK_POINTS as POINTS
from colmap_rig.csvtable import CsvTable
from colmap_rig.errors import InputError

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".pgm", ".ppm")
MIN_SIGMA_PX = 0.03            # floor of the σ written: what the edge locator reaches on exact and rendered plates
_PROFILES = 32                 # edge profiles per side
_SAMPLES = 33                  # samples per profile
_PLATEAU = 5                   # samples at each end of a profile that measure its two plateaus
_MIN_VALID = 0.6               # fraction of a side's profiles that must give an edge point


@dataclass(frozen=True)
class Marks:
    """K marks found in one image: ``point_id`` (K,) marker or ChArUco corner id, ``uv`` (K, 2) COLMAP pixels,
    ``sigma_px`` (K,), ``edge_rms_px`` (K,) the edge points' scatter about their lines (NaN for ChArUco)."""

    point_id: np.ndarray
    uv: np.ndarray
    sigma_px: np.ndarray
    edge_rms_px: np.ndarray


def dictionary(name: str):
    """cv2.aruco's predefined dictionary ``name`` (e.g. DICT_4X4_50); InputError listing them otherwise."""
    aruco = imageio.cv2.aruco
    known = sorted(n for n in dir(aruco) if n.startswith("DICT_"))
    if name not in known:
        raise InputError(None, f"--dictionary {name!r} is not an OpenCV ArUco dictionary ({', '.join(known)})")
    return aruco.getPredefinedDictionary(getattr(aruco, name))


def marker_detector(dict_name: str):
    """An ArucoDetector with OpenCV's sub-pixel corner refinement and a strict bit check (few false positives)."""
    aruco = imageio.cv2.aruco
    params = aruco.DetectorParameters()
    params.cornerRefinementMethod = aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize = 4
    params.cornerRefinementMinAccuracy = 0.01
    params.cornerRefinementMaxIterations = 50
    params.errorCorrectionRate = 0.3          # at most 30 % of the dictionary's correctable bits
    params.maxErroneousBitsInBorderRate = 0.2
    return aruco.ArucoDetector(dictionary(dict_name), params)


# ------------------------------------------------------------------------------------------- geometry


def _intersect(p1, d1, p2, d2):
    """Intersection of the lines p1 + a d1 and p2 + b d2, (..., 2) each."""
    cross = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]
    w = p2 - p1
    a = (w[..., 0] * d2[..., 1] - w[..., 1] * d2[..., 0]) / cross
    return p1 + a[..., None] * d1


def _corners_and_centre(base, u, n, alpha, beta):
    """Corners (K, 4, 2) and centre (K, 2) of the quadrilateral of four lines: side k is the line through
    base[:, k] + alpha[:, k] n[:, k] with direction u[:, k] + beta[:, k] n[:, k]; corner k = sides k−1 ∩ k."""
    point = base + alpha[..., None] * n
    direction = u + beta[..., None] * n
    prev = np.roll(np.arange(4), 1)
    corners = _intersect(point[:, prev], direction[:, prev], point, direction)
    centre = _intersect(corners[:, 0], corners[:, 2] - corners[:, 0], corners[:, 1], corners[:, 3] - corners[:, 1])
    return corners, centre


def _edge_offsets(values: np.ndarray, across: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel edge position (K, 4, T) across each profile, and whether it is usable (K, 4, T) bool, from
    the profiles ``values`` (K, 4, T, S) sampled at ``across`` (K, S) (px, equally spaced, centred on the
    side's current line).

    The edge is where a step between the profile's two plateaus would hold the same area: with f the
    profile normalised from its first to its last plateau (0 → 1), the edge lies at s_end − ∫ f ds. The
    integral is invariant to any symmetric blur (optics, pixel area, bilinear magnification) and, unlike
    the peak of the gradient, does not lock onto the pixel grid along edges parallel to it (the peak's
    errors reach 0.5 px on axis-aligned 32 px markers, the integral's stay at a few hundredths).
    """
    first = values[..., :_PLATEAU].mean(axis=3)
    last = values[..., -_PLATEAU:].mean(axis=3)
    contrast = last - first
    step = (across[:, 1] - across[:, 0])[:, None, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        f = (values - first[..., None]) / contrast[..., None]
        area = step * (f.sum(axis=3) - 0.5 * (f[..., 0] + f[..., -1]))
    offset = across[:, -1][:, None, None] - area
    span = step * (_PLATEAU - 1)
    inside = (offset > across[:, 0][:, None, None] + span) & (offset < across[:, -1][:, None, None] - span)
    # the plateaus must be flat: their scatter small against the step between them
    flat = np.maximum(values[..., :_PLATEAU].std(axis=3), values[..., -_PLATEAU:].std(axis=3))
    clear = np.abs(contrast) > 0.25 * np.median(np.abs(contrast), axis=2, keepdims=True)
    return offset, inside & clear & (flat < 0.25 * np.abs(contrast))


def refine_by_edges(gray: np.ndarray, corners: np.ndarray, bits: int, passes: int = 2) -> dict:
    """Edge-line refinement of K quadrilateral markers with corners (K, 4, 2) in OpenCV pixels on a float32
    image; ``bits``: the marker's bits per side (its black border is 1/(bits + 2) of the side). Each pass
    after the first measures again across the lines of the one before (profiles centred on the edges and
    square to them).

    Returns ``corners`` (K, 4, 2), ``centre`` (K, 2) (OpenCV pixels), their covariances ``corner_cov``
    (K, 4, 2, 2) and ``centre_cov`` (K, 2, 2), ``edge_rms`` (K,) and ``ok`` (K,) bool.
    """
    fit = _fit_edges(gray, corners, bits)
    for _ in range(passes - 1):
        fit = _fit_edges(gray, np.where(fit["ok"][:, None, None], fit["corners"], corners), bits)
    return fit


def _fit_edges(gray: np.ndarray, corners: np.ndarray, bits: int) -> dict:
    """One pass of :func:`refine_by_edges` from the corners (K, 4, 2)."""
    cv2 = imageio.cv2
    K = len(corners)
    c0, c1 = corners, np.roll(corners, -1, axis=1)                       # side k from corner k to k + 1
    length = np.linalg.norm(c1 - c0, axis=2)                             # (K, 4)
    u = (c1 - c0) / length[..., None]
    n = np.stack([-u[..., 1], u[..., 0]], axis=-1)
    base = (c0 + c1) / 2.0
    reach = np.clip(0.6 * length.min(axis=1) / (bits + 2), 0.75, 5.0)   # profile half-length, inside the border
    t = np.linspace(-0.4, 0.4, _PROFILES)                                # along the side, × length, avoiding corners
    s = np.linspace(-1.0, 1.0, _SAMPLES)                                 # across, × reach
    along = t[None, None, :] * length[..., None]                         # (K, 4, T)
    across = s[None, :] * reach[:, None]                                 # (K, S)
    pts = (base[:, :, None, None, :] + along[..., None, None] * u[:, :, None, None, :]
           + across[:, None, None, :, None] * n[:, :, None, None, :])   # (K, 4, T, S, 2)
    flat = pts.reshape(-1, _SAMPLES, 2).astype(np.float32)            # one row per profile (cv2: < 32767 rows)
    values = cv2.remap(gray, np.ascontiguousarray(flat[..., 0]), np.ascontiguousarray(flat[..., 1]),
                       cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    values = values.reshape(K, 4, _PROFILES, _SAMPLES).astype(np.float64)
    offset, valid = _edge_offsets(values, across)
    alpha, beta = np.zeros((K, 4)), np.zeros((K, 4))
    cov = np.full((K, 4, 2, 2), np.nan)
    rms = np.full((K, 4), np.nan)
    for _ in range(2):                                                    # fit, drop points beyond 3 RMS, refit
        w = valid.astype(np.float64)
        sw, st, stt = w.sum(2), (w * along).sum(2), (w * along ** 2).sum(2)
        so, sto = (w * offset).sum(2), (w * along * offset).sum(2)
        det = sw * stt - st ** 2
        with np.errstate(invalid="ignore", divide="ignore"):
            beta = (sw * sto - st * so) / det
            alpha = (so - beta * st) / sw
            res = offset - alpha[..., None] - beta[..., None] * along
            rms = np.sqrt((w * res ** 2).sum(2) / np.maximum(sw - 2, 1))
            valid = valid & (np.abs(res) <= 3 * np.maximum(rms[..., None], 0.02))
    with np.errstate(invalid="ignore", divide="ignore"):
        inv = np.stack([np.stack([stt, -st], -1), np.stack([-st, sw], -1)], -2) / det[..., None, None]
    cov = rms[..., None, None] ** 2 * inv                                 # (K, 4, 2, 2) of (alpha, beta)
    ok = np.all(valid.mean(axis=2) >= _MIN_VALID, axis=1) & np.all(np.isfinite(rms), axis=1)
    new_corners, centre = _corners_and_centre(base, u, n, alpha, beta)
    # covariance by linear propagation: finite differences over the 8 line parameters
    J_c = np.zeros((K, 4, 2, 4, 2))
    J_m = np.zeros((K, 2, 4, 2))
    h = 1e-4
    for side in range(4):
        for which in range(2):
            da, db = np.zeros((K, 4)), np.zeros((K, 4))
            (da if which == 0 else db)[:, side] = h if which == 0 else h / np.maximum(length[:, side], 1.0)
            hi = _corners_and_centre(base, u, n, alpha + da, beta + db)
            lo = _corners_and_centre(base, u, n, alpha - da, beta - db)
            scale = 2 * (da[:, side] + db[:, side])
            J_c[:, :, :, side, which] = (hi[0] - lo[0]) / scale[:, None, None]
            J_m[:, :, side, which] = (hi[1] - lo[1]) / scale[:, None]
    corner_cov = np.einsum("kcisp,kspq,kcjsq->kcij", J_c, cov, J_c)
    centre_cov = np.einsum("kisp,kspq,kjsq->kij", J_m, cov, J_m)
    edge_rms = np.sqrt(np.nanmean(rms ** 2, axis=1))
    return {"corners": new_corners, "centre": centre, "corner_cov": corner_cov, "centre_cov": centre_cov,
            "edge_rms": edge_rms, "ok": ok}


def _sigma(cov: np.ndarray) -> np.ndarray:
    """(K,) isotropic σ sqrt(trace / 2) of (K, 2, 2) covariances, floored at MIN_SIGMA_PX."""
    return np.maximum(np.sqrt(np.trace(cov, axis1=-2, axis2=-1) / 2.0), MIN_SIGMA_PX)


def detect_markers(image: np.ndarray, detector, *, point: str = "centre", bits: int = 4,
                   max_edge_rms_px: float = 0.5) -> Marks:
    """The ArUco markers of one image (any dtype, gray or colour): their ``point`` (``centre`` or
    ``corner0..3``) in COLMAP pixels, with σ from the edge fit; ``bits`` per side of the dictionary."""
    if point not in POINTS:
        raise ValueError(f"point={point!r} but expected one of {POINTS}")
    gray8 = imageio.as_8bit(image, gray=True)
    corners, ids, _ = detector.detectMarkers(gray8)
    empty = Marks(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    if ids is None or len(ids) == 0:
        return empty
    ids = ids.ravel().astype(np.int64)
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    gray = image.astype(np.float32) if image.ndim == 2 else imageio.cv2.cvtColor(
        image[:, :, :3], imageio.cv2.COLOR_BGR2GRAY).astype(np.float32)
    fit = refine_by_edges(gray, corners, bits)
    keep = fit["ok"] & (fit["edge_rms"] <= max_edge_rms_px)
    # a marker id seen twice in one image is ambiguous: neither is kept
    unique, counts = np.unique(ids[keep], return_counts=True)
    keep &= ~np.isin(ids, unique[counts > 1])
    if np.any(~keep):
        logger.debug("%d of %d detected markers rejected by the edge fit or as repeated ids",
                     int(np.sum(~keep)), len(ids))
    if point == "centre":
        uv, cov = fit["centre"], fit["centre_cov"]
    else:
        c = int(point[-1])
        uv, cov = fit["corners"][:, c], fit["corner_cov"][:, c]
    return Marks(ids[keep], uv[keep] + 0.5, _sigma(cov[keep]), fit["edge_rms"][keep])


# ------------------------------------------------------------------------------------------- ChArUco


@dataclass(frozen=True)
class Board:
    """A ChArUco board: ``squares`` (x, y), square and marker side (any unit), dictionary, legacy pattern."""

    squares: tuple[int, int]
    square_length: float
    marker_length: float
    dictionary: str
    legacy_pattern: bool = False

    def detector(self):
        aruco = imageio.cv2.aruco
        board = aruco.CharucoBoard(self.squares, self.square_length, self.marker_length, dictionary(self.dictionary))
        board.setLegacyPattern(self.legacy_pattern)
        return aruco.CharucoDetector(board)


def read_board(path: Path, default_dictionary: str) -> Board:
    """A board YAML: ``squares: [x, y]``, ``square_length``, ``marker_length``, optional ``dictionary``
    (else --dictionary) and ``legacy_pattern``; unknown keys are errors."""
    import yaml

    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise InputError(path, f"cannot read the board: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise InputError(path, f"not YAML: {exc}") from None
    keys = {"squares", "square_length", "marker_length", "dictionary", "legacy_pattern"}
    if not isinstance(doc, dict) or not {"squares", "square_length", "marker_length"} <= set(doc):
        raise InputError(path, "a board needs squares: [x, y], square_length and marker_length")
    unknown = sorted(set(doc) - keys)
    if unknown:
        raise InputError(path, f"unknown key {unknown[0]!r} (known: {', '.join(sorted(keys))})")
    try:
        board = Board(squares=(int(doc["squares"][0]), int(doc["squares"][1])),
                      square_length=float(doc["square_length"]), marker_length=float(doc["marker_length"]),
                      dictionary=str(doc.get("dictionary", default_dictionary)),
                      legacy_pattern=bool(doc.get("legacy_pattern", False)))
    except (TypeError, ValueError, IndexError) as exc:
        raise InputError(path, f"invalid board: {exc}") from None
    if not 0 < board.marker_length < board.square_length or min(board.squares) < 2:
        raise InputError(path, "expected 0 < marker_length < square_length and at least 2 × 2 squares")
    return board


def detect_charuco(image: np.ndarray, detector, board: Board) -> Marks:
    """The ChArUco corners of one image in COLMAP pixels; σ = RMS residual of the board homography."""
    cv2 = imageio.cv2
    gray8 = imageio.as_8bit(image, gray=True)
    corners, ids, _, _ = detector.detectBoard(gray8)
    if ids is None or len(ids) < 4:
        return Marks(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    ids = ids.ravel().astype(np.int64)
    uv = np.asarray(corners, dtype=np.float32).reshape(-1, 1, 2)
    # the saddle points again, in a window inside the white gap between a square's corner and its marker
    # (a tenth of the square as imaged; OpenCV's own window left 0.1–0.35 px errors on 50-px squares)
    gap = np.linalg.norm(uv[:, None, 0] - uv[None, :, 0], axis=2)
    np.fill_diagonal(gap, np.inf)
    win = int(np.clip(np.median(gap.min(axis=1)) / 10, 2, 20))
    cv2.cornerSubPix(gray8, uv, (win, win), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4))
    uv = uv.reshape(-1, 2).astype(np.float64)
    nx = board.squares[0] - 1
    grid = np.column_stack([ids % nx, ids // nx]).astype(np.float64)
    sigma = np.full(len(ids), np.nan)
    if len(ids) > 8:
        H, _ = cv2.findHomography(grid, uv, 0)
        proj = cv2.perspectiveTransform(grid[None], H)[0]
        sq = np.sum((proj - uv) ** 2)
        sigma[:] = max(float(np.sqrt(sq / (2 * len(ids) - 8))), MIN_SIGMA_PX)
    return Marks(ids, uv + 0.5, sigma, np.full(len(ids), np.nan))


# ------------------------------------------------------------------------------------------- the command


def image_files(images: Path) -> list[str]:
    """Image names (paths relative to ``images``, '/'-separated, sorted) of the image files under it."""
    images = Path(images)
    if not images.is_dir():
        raise InputError(images, "image folder not found")
    return sorted(p.relative_to(images).as_posix() for p in images.rglob("*")
                  if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def read_point_names(path: Path) -> dict[int, str]:
    """{id: point name} of a CSV with the columns ``id,point_name``."""
    table = CsvTable(Path(path), "point names", ("id", "point_name"), ())
    out = {}
    for line, row in table.rows:
        try:
            out[int(row["id"])] = table.text(line, row, "point_name")
        except ValueError:
            raise table.fail(line, f"id {row['id']!r} is not an integer") from None
    return out


def detect_marks(images: Path, out: Path, *, dict_name: str = "DICT_4X4_50", board: Path | None = None,
                 names: Path | None = None, point: str = "centre", workers: int = 2,
                 progress: bool | None = None) -> dict:
    """``colmap-rig marks detect``: detect the coded targets of every image under ``images`` and write the marks
    CSV ``out`` (image_name,point_name,u,v,sigma_px). ``names``: CSV id,point_name (ids not in it are ignored;
    without it the point name is the id). Returns a summary."""
    from tqdm import tqdm

    files = image_files(images)
    if not files:
        raise InputError(images, f"no image files ({', '.join(IMAGE_SUFFIXES)})")
    mapping = read_point_names(names) if names is not None else None
    charuco = read_board(board, dict_name) if board is not None else None
    bits = int(dictionary(charuco.dictionary if charuco else dict_name).markerSize)
    detector = charuco.detector() if charuco else marker_detector(dict_name)

    def one(name: str) -> Marks:
        image = imageio.read_image(Path(images) / name, unchanged=True)
        return detect_charuco(image, detector, charuco) if charuco else \
            detect_markers(image, detector, point=point, bits=bits)

    with ThreadPoolExecutor(max(1, int(workers))) as pool:
        found = list(tqdm(pool.map(one, files), total=len(files), desc="detecting", unit="image", leave=False,
                          disable=None if progress is None else not progress))
    rows = []
    for name, marks in zip(files, found):
        for pid, (u, v), s in zip(marks.point_id.tolist(), marks.uv, marks.sigma_px):
            if mapping is not None and pid not in mapping:
                continue
            rows.append({"image_name": name, "point_name": mapping[pid] if mapping is not None else str(pid),
                         "u": f"{u:.4f}", "v": f"{v:.4f}", "sigma_px": f"{s:.4f}" if np.isfinite(s) else ""})
    if not rows:
        raise InputError(images, f"no {'ChArUco corners' if charuco else dict_name + ' markers'} found in "
                                 f"{len(files)} images")
    from colmap_rig.io.control_files import write_csv

    Path(out).parent.mkdir(parents=True, exist_ok=True)
    write_csv(out, rows)
    points = sorted({r["point_name"] for r in rows})
    logger.info("%d marks of %d points in %d of %d images", len(rows), len(points),
                len({r["image_name"] for r in rows}), len(files))
    return {"images": len(files), "images_with_marks": len({r["image_name"] for r in rows}), "marks": len(rows),
            "points": points, "output": str(out)}
