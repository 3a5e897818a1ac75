"""Residuals where they are: small JPEGs of chosen images with the residual vectors drawn at their points.

The images shown are the worst by RMS residual and any the user names. Every vector starts at
the measured point and shows the residual v = measured − projected, exaggerated by one factor
for all thumbnails (so they compare); its colour says the outlier test: passed, flagged (T above
the report's threshold, also circled) or untested (no test run, or the point's redundancy too
small). The image is shown in soft grey so that the colours read. Where an image has more points than
the thumbnail has room for (SfM images hold thousands), every flagged vector is drawn and of the others
one per cell of ``CELL_PX`` thumbnail pixels, so that the field of vectors stays readable. Thumbnails
are ``max_side`` pixels at most and JPEG-encoded, so that a page with a dozen of them stays well under
a few MB.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from colmap_rig import imageio
from colmap_rig.errors import InputError

logger = logging.getLogger(__name__)

MAX_SIDE = 480                 # thumbnail size [px], longer side
CELL_PX = 12                   # at most one passed or untested vector per cell of this many thumbnail pixels
JPEG_QUALITY = 80
_TARGET_LENGTH = 0.04          # the 95th percentile residual is drawn this fraction of the thumbnail's longer side
# BGR colours by outlier test
PASSED, FLAGGED, UNTESTED = (60, 200, 60), (40, 40, 255), (0, 200, 255)


@dataclass(frozen=True)
class Thumbnail:
    """One image of the page: the JPEG (None when the file is missing: ``note`` says why)."""

    image_name: str
    reason: str              # "worst RMS (rank k)" or "chosen"
    rms_px: float            # RMS residual per coordinate of the image's points [px]
    num_points: int
    num_flagged: int
    num_untested: int
    num_drawn: int           # vectors drawn: every flagged one, of the others at most one per CELL_PX cell
    jpeg: bytes | None
    note: str = ""


def image_rms(obs_image: np.ndarray, v_px: np.ndarray, num_images: int) -> tuple[np.ndarray, np.ndarray]:
    """(I,) RMS residual per coordinate sqrt(Σ v² / 2n) of each image's points (NaN without points), (I,) n."""
    count = np.bincount(obs_image, minlength=num_images)
    sq = np.bincount(obs_image, weights=np.sum(v_px ** 2, axis=1), minlength=num_images)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(sq / (2.0 * count)), count


def chosen_images(image_name: tuple[str, ...], rms: np.ndarray, show: tuple[str, ...] = (),
                  worst: int = 6) -> list[tuple[int, str]]:
    """(image index, reason) of the ``worst`` images by RMS and of the names in ``show`` (ValueError naming an
    unknown one), without repeats, worst first."""
    index = {n: i for i, n in enumerate(image_name)}
    unknown = [n for n in show if n not in index]
    if unknown:
        raise ValueError(f"--show-images: no image named {unknown[0]!r} in the adjustment")
    order = np.argsort(-np.nan_to_num(rms, nan=-np.inf), kind="stable")
    order = [int(i) for i in order if np.isfinite(rms[i])][:max(0, int(worst))]
    out = [(i, f"worst RMS (rank {k + 1})") for k, i in enumerate(order)]
    seen = set(order)
    out += [(index[n], "chosen") for n in dict.fromkeys(show) if index[n] not in seen]
    return out


def vector_scale(lengths_px: np.ndarray, image_size: np.ndarray, max_side: int = MAX_SIDE) -> float:
    """The exaggeration (1, 2 or 5 × 10^k) that draws the 95th percentile residual about 4 % of a thumbnail."""
    if lengths_px.size == 0 or not np.any(lengths_px > 0):
        return 1.0
    shrink = max_side / float(np.max(image_size))
    want = _TARGET_LENGTH * max_side / (np.percentile(lengths_px[lengths_px > 0], 95) * shrink)
    k = np.floor(np.log10(want))
    steps = np.array([1.0, 2.0, 5.0, 10.0]) * 10 ** k
    return float(steps[steps <= want].max())


def spread(xy: np.ndarray, flagged: np.ndarray, camera_size: tuple[int, int], max_side: int = MAX_SIDE,
           cell_px: int = CELL_PX) -> np.ndarray:
    """Indices (sorted) of the K points xy (K, 2) to draw: every ``flagged`` (K,) one and, of the others, one
    per cell of ``cell_px`` thumbnail pixels (chosen by a fixed pseudo-random order, so no residual size or
    position is preferred)."""
    shrink = min(1.0, max_side / float(max(camera_size)))
    cell = np.floor(xy * shrink / cell_px).astype(np.int64)
    key = cell[:, 0] * (int(max_side / cell_px) + 2) + cell[:, 1]
    order = np.random.default_rng(0).permutation(len(xy))
    order = order[~flagged[order]]
    _, first = np.unique(key[order], return_index=True)
    return np.sort(np.concatenate([np.flatnonzero(flagged), order[first]]))


def draw_thumbnail(image: np.ndarray, camera_size: tuple[int, int], xy: np.ndarray, v_px: np.ndarray,
                   statistic: np.ndarray, threshold: float, scale: float, max_side: int = MAX_SIDE) -> bytes:
    """JPEG of ``image`` (any dtype, H × W[× C]) shrunk to ``max_side`` with the K residuals drawn: xy (K, 2)
    measured points in the camera's pixels (``camera_size`` W, H; COLMAP coordinates), v_px (K, 2) residuals,
    statistic (K,) the outlier test (NaN untested), flagged above ``threshold``; vectors ×``scale``."""
    cv2 = imageio.cv2
    h, w = image.shape[:2]
    f = min(1.0, max_side / max(w, h))
    gray = cv2.resize(imageio.as_8bit(image, gray=True), (max(1, round(w * f)), max(1, round(h * f))),
                      interpolation=cv2.INTER_AREA)
    thumb = cv2.cvtColor((gray.astype(np.float32) * 0.55 + 60).astype(np.uint8), cv2.COLOR_GRAY2BGR)  # grey, soft
    sx, sy = thumb.shape[1] / camera_size[0], thumb.shape[0] / camera_size[1]
    start = np.column_stack([xy[:, 0] * sx, xy[:, 1] * sy]) - 0.5
    end = start + np.column_stack([v_px[:, 0] * sx, v_px[:, 1] * sy]) * scale
    flagged = np.nan_to_num(statistic, nan=-np.inf) > threshold
    untested = ~np.isfinite(statistic)
    colour = np.where(flagged[:, None], FLAGGED, np.where(untested[:, None], UNTESTED, PASSED))
    order = np.argsort(flagged, kind="stable")                           # flagged drawn last, on top
    one = 16                                                             # cv2 shift=4: 1/16-px coordinates
    a, b = np.round(start * one).astype(np.int64), np.round(end * one).astype(np.int64)
    for k in order:
        c = tuple(int(x) for x in colour[k])
        p, q = (int(a[k, 0]), int(a[k, 1])), (int(b[k, 0]), int(b[k, 1]))
        cv2.line(thumb, p, q, (0, 0, 0), 4, cv2.LINE_AA, 4)              # a dark outline, then the colour
        cv2.line(thumb, p, q, c, 2, cv2.LINE_AA, 4)
        cv2.circle(thumb, p, 2 * one, c, -1, cv2.LINE_AA, 4)
        if flagged[k]:
            cv2.circle(thumb, (int(a[k, 0]), int(a[k, 1])), 6 * one, FLAGGED, 2, cv2.LINE_AA, 4)
    return imageio.encode_jpeg(thumb, JPEG_QUALITY)


def residual_thumbnails(data, images: Path, *, show: tuple[str, ...] = (), worst: int = 6,
                        max_side: int = MAX_SIDE) -> tuple[list[Thumbnail], float]:
    """The thumbnails of a report's :class:`~colmap_rig.report.figure_data.FigureData` with the image files in
    ``images`` (paths as the image names), and the common vector scale."""
    if not data.image_name:
        raise InputError(None, "the report data has no per-image arrays (written by an older colmap-rig): run "
                               "refine again to draw the residuals on the images")
    images = Path(images)
    if not images.is_dir():
        raise InputError(images, "image folder not found")
    rms, count = image_rms(data.obs_image, data.v_px, len(data.image_name))
    chosen = chosen_images(data.image_name, rms, show, worst)
    drawn = np.isin(data.obs_image, [i for i, _ in chosen])
    scale = vector_scale(np.linalg.norm(data.v_px[drawn], axis=1), data.image_size, max_side)
    out = []
    for i, reason in chosen:
        name = data.image_name[i]
        mine = data.obs_image == i
        stat = data.obs_statistic[mine] if data.obs_statistic.size else np.full(int(mine.sum()), np.nan)
        is_flagged = np.nan_to_num(stat, nan=-np.inf) > data.outlier_threshold
        size = tuple(int(x) for x in data.image_size[i])
        keep = spread(data.obs_xy[mine], is_flagged, size, max_side)
        common = dict(image_name=name, reason=reason, rms_px=float(rms[i]), num_points=int(count[i]),
                      num_flagged=int(is_flagged.sum()), num_untested=int(np.sum(~np.isfinite(stat))),
                      num_drawn=len(keep))
        path = images / name
        if not path.is_file():
            out.append(Thumbnail(**common, jpeg=None, note=f"{path} not found"))
            continue
        image = imageio.read_image(path, unchanged=True)
        jpeg = draw_thumbnail(image, size, data.obs_xy[mine][keep], data.v_px[mine][keep], stat[keep],
                              data.outlier_threshold, scale, max_side)
        out.append(Thumbnail(**common, jpeg=jpeg))
    logger.info("drew %d residual thumbnails (vectors ×%g)", sum(t.jpeg is not None for t in out), scale)
    return out, scale
