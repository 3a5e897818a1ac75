"""Robust averaging of the initial relative orientations of a rig from an unconstrained SfM model.

Per non-reference sensor, every exposure where it and the reference are both posed gives one
``sensor_from_ref = cam_from_world(sensor) ∘ cam_from_world(ref)⁻¹``. A robust pass (geodesic
median on SO(3) by Weiszfeld, geometric median of the sensor centre in the reference frame,
a MAD-based scatter with a floor) flags outlier exposures by a χ²₃-type bound; the estimate over
the kept exposures is the chordal L2 (Markley quaternion eigenvector) rotation mean and the
arithmetic mean of the centre — on clean data COLMAP's ``apply_rig_config`` average. A rig's
sensors are averaged in one batch (:func:`average_sensors`), each with the result it has alone; a
sensor whose relative poses agree far below the robust scales' floors (an exact rig model's agree
to round-off) skips the robust pass, which could flag nothing there (:func:`_flags_nothing`).

Scale: when a rig config gives sensor poses with translations, ``scale`` (model → rig units) is
the median ratio of given to averaged lever-arm lengths. Every returned pose is already in rig
units; the caller must scale the model's points (and any pose it keeps) by the same factor,
see :func:`scale_points_and_poses`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from colmap_rig.config import AveragingOptions
from colmap_rig.distributions import chi2_cdf, chi2_quantile, f_quantile
from colmap_rig.errors import InputError
from colmap_rig.geometry import so3
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.indexsets import distinct

if TYPE_CHECKING:
    from colmap_rig.scene.grouping import GivenRigPoses
    from colmap_rig.scene.types import RigLayout

log = logging.getLogger(__name__)

_ARCSEC = 180.0 / np.pi * 3600.0
_MAD_TO_SIGMA = 1.4826          # σ of a normal from its median absolute deviation
_MAD_EFFICIENCY = 0.37          # degrees of freedom of a MAD variance per sample (normal data)
_WEISZFELD_ITERATIONS = 200
_WEISZFELD_TOL = 1e-14
_WEISZFELD_DECREASE = 1e-15   # relative decrease of the sum of distances below this (round-off): converged
_COINCIDENT_ULPS = 8            # points within this many ulps of their mean coincide
_FULL_SCATTER_MIN = 20          # fewer exposures: per-axis scales only (a 3×3 scatter needs more)
_CHI2_3_MEDIAN = chi2_quantile(3, 0.5)           # χ²₃ quantiles
_TRIM_Q = chi2_quantile(3, 0.975)
_TRIM_CORRECTION = chi2_cdf(5, _TRIM_Q) / 0.975   # E[vvᵀ | d² ≤ q] = Σ · this


@dataclass(frozen=True, kw_only=True)
class AveragingResult:
    """Initial rig parametrisation: S sensors, F frames, poses in rig units (model × ``scale``)."""

    sensor_from_rig: Rigid    # (S,) identity for reference sensors
    rig_from_world: Rigid     # (F,) identity where not posed
    frame_posed: np.ndarray   # (F,) bool
    scale: float | None       # model-to-rig scale applied (None when no translations are given)
    report: dict              # JSON-serialisable, see average_rig


# ---------------------------------------------------------------- batched robust means


def chordal_mean(R: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Chordal L2 rotation mean (Markley: top eigenvector of Σ q qᵀ): R (B, K, 3, 3), mask (B, K) -> (B, 3, 3).

    Every batch row needs at least one True in ``mask``.
    """
    q = so3.quat_from_matrix(R)                                    # (B, K, 4)
    M = np.einsum("bk,bki,bkj->bij", mask.astype(np.float64), q, q)
    _, vecs = np.linalg.eigh(M)
    return so3.matrix_from_quat(vecs[..., :, -1])


def geodesic_median(R: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Geodesic L1 median on SO(3) by Weiszfeld / IRLS: R (B, K, 3, 3), mask (B, K) -> (B, 3, 3).

    Starts from the chordal mean; steps in the tangent space at the current estimate. A row stops on
    a small step or when its sum of distances stops decreasing (rotations that agree to round-off,
    as the relative rotations of an exact rig do: the iteration then cycles); each row stops where
    it would alone, the others go on (alone to round-off: masked gaps change how its sums round, and
    the second test is at round-off level; :func:`_medians` packs rows without gaps).
    """
    Rm = chordal_mean(R, mask)
    w_mask = mask.astype(np.float64)
    previous = np.full(len(R), np.inf)
    rows = np.arange(len(R))                                       # the rows still iterating
    for _ in range(_WEISZFELD_ITERATIONS):
        v = so3.log(np.swapaxes(Rm[rows], -1, -2)[:, None] @ R[rows])   # (b, K, 3)
        d = np.linalg.norm(v, axis=-1)
        total = np.sum(w_mask[rows] * d, axis=1)
        going = total < previous[rows] * (1.0 - _WEISZFELD_DECREASE)
        if not going.all():
            rows, v, d, total = rows[going], v[going], d[going], total[going]
            if not rows.size:
                break
        previous[rows] = total
        w = w_mask[rows] / np.maximum(d, 1e-12)
        step = np.einsum("bk,bki->bi", w, v) / np.sum(w, axis=1)[:, None]
        Rm[rows] = Rm[rows] @ so3.exp(step)
        rows = rows[np.max(np.abs(step), axis=1) >= _WEISZFELD_TOL]
        if not rows.size:
            break
    return Rm


def geometric_median(x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Geometric (L1) median by Weiszfeld: x (B, K, 3), mask (B, K) -> (B, 3).

    A row stops on a small step (relative to its spread) or when its sum of distances stops
    decreasing (points that agree to round-off, as the lever arms of an exact rig do: the iteration
    then cycles); each row stops where it would alone, the others go on (see :func:`geodesic_median`).
    """
    w_mask = mask.astype(np.float64)
    m = np.einsum("bk,bki->bi", w_mask, x) / np.sum(w_mask, axis=1)[:, None]
    scale = np.maximum(np.max(np.abs(x - m[:, None]) * w_mask[..., None], axis=(1, 2), initial=0.0), 1e-300)
    # the points coincide to round-off (an exact rig's lever arms): so do mean and median
    rows = np.flatnonzero(scale > _COINCIDENT_ULPS * np.finfo(float).eps * np.max(np.abs(m), axis=1, initial=0.0))
    if not rows.size:
        return m
    previous = np.full(len(x), np.inf)
    for _ in range(_WEISZFELD_ITERATIONS):
        d = np.linalg.norm(x[rows] - m[rows, None], axis=-1)
        total = np.sum(w_mask[rows] * d, axis=1)
        going = total < previous[rows] * (1.0 - _WEISZFELD_DECREASE)
        if not going.all():
            rows, d, total = rows[going], d[going], total[going]
            if not rows.size:
                break
        previous[rows] = total
        w = w_mask[rows] / np.maximum(d, 1e-12 * scale[rows, None])
        new = np.einsum("bk,bki->bi", w, x[rows]) / np.sum(w, axis=1)[:, None]
        moving = np.max(np.abs(new - m[rows]), axis=1) >= _WEISZFELD_TOL * scale[rows]
        m[rows] = new
        rows = rows[moving]
        if not rows.size:
            break
    return m


def outlier_bound2(n: int, probability: float) -> float:
    """Squared bound on the Mahalanobis distance vᵀS⁻¹v of 3-DoF residuals, S a MAD-based scatter from n samples.

    3·F(3, ν) with ν = 0.37 n (the MAD's degrees of freedom), so that the rate of false rejections
    stays at or below ``probability`` also for few exposures (checked by simulation, isotropic and
    anisotropic errors); tends to the χ²₃ quantile as n grows.
    """
    nu = max(_MAD_EFFICIENCY * n, 1.0)
    return 3.0 * f_quantile(3, nu, 1.0 - probability)


def _masked_median(x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Median over axis 1 of the entries where ``mask``: x (B, K, ...), mask (B, K), a True in each row -> (B, ...).

    Each row's ``np.median`` bit for bit: its middle entry, or the mean of its two middle ones.
    """
    ordered = np.sort(np.where(mask.reshape(mask.shape + (1,) * (x.ndim - 2)), x, np.inf), axis=1)
    n, rows = mask.sum(axis=1), np.arange(len(x))
    return (ordered[rows, (n - 1) // 2] + ordered[rows, n // 2]) / 2


def _classify(v: np.ndarray, mask: np.ndarray, floor: np.ndarray, bound2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Residuals about the robust centres v (B, K, 3) where mask (B, K), floors (B,), squared bounds (B,)
    -> (outlier (B, K) bool, per-axis σ (B, 3)); each row as it would be alone.

    Scatter: per-axis MAD scales (floored); from ``_FULL_SCATTER_MIN`` exposures on, refined to a
    full 3×3 scatter by trimmed reweighting (97.5 % χ²₃ cut, median-consistency rescaling,
    eigenvalues floored), so that anisotropic errors in any direction keep the χ²₃ calibration.
    """
    S = np.zeros((len(v), 3, 3))
    S[:, [0, 1, 2], [0, 1, 2]] = np.maximum(_MAD_TO_SIGMA * _masked_median(np.abs(v), mask), floor[:, None]) ** 2
    full = np.flatnonzero(mask.sum(axis=1) >= _FULL_SCATTER_MIN)
    if full.size:
        v_f, mask_f, S_f, floor2_f = v[full], mask[full], S[full], floor[full, None] ** 2
        for _ in range(3):
            d2 = np.einsum("bki,bij,bkj->bk", v_f, np.linalg.inv(S_f), v_f)
            cut = _TRIM_Q / _CHI2_3_MEDIAN * np.maximum(_masked_median(d2, mask_f), 1e-300)
            keep = mask_f & (d2 <= cut[:, None])
            S_f = np.einsum("bk,bki,bkj->bij", keep.astype(np.float64), v_f, v_f) \
                / keep.sum(axis=1)[:, None, None] / _TRIM_CORRECTION
            lam, V = np.linalg.eigh(S_f)
            S_f = (V * np.maximum(lam, floor2_f)[:, None, :]) @ np.swapaxes(V, 1, 2)
        S[full] = S_f
    d2 = np.einsum("bki,bij,bkj->bk", v, np.linalg.inv(S), v)
    return mask & (d2 > bound2[:, None]), np.sqrt(np.diagonal(S, axis1=1, axis2=2))


@dataclass(frozen=True)
class SensorAverages:
    """The averaged relative poses of B sensors against their reference, from K exposures each (masked)."""

    rotation: np.ndarray      # (B, 3, 3) chordal mean over the kept exposures
    centre: np.ndarray        # (B, 3) mean centre of the sensor in the reference frame, kept exposures
    outlier: np.ndarray       # (B, K) bool, exposures flagged by the robust pass (False where masked)
    angle: np.ndarray         # (B, K) rad, of each exposure's rotation from ``rotation``
    distance: np.ndarray      # (B, K) of each exposure's centre from ``centre``
    outlier_test: list[dict]  # (B,) the report's "outlier_test" entries


def _masked_mean(x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Mean over axis 1 of the entries where ``mask``: x (B, K, 3), mask (B, K) -> (B, 3) (np.mean's sums of them:
    the masked entries add zeros)."""
    return np.sum(x * mask[..., None], axis=1) / mask.sum(axis=1)[:, None]


def _medians(R: np.ndarray, c: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Geodesic median of R (B, K, 3, 3) and geometric median of c (B, K, 3) where mask (B, K) -> (B, 3, 3), (B, 3).

    Rows with equal counts share one batch, packed without gaps: the medians stop when the sum of
    distances stops decreasing, a test at round-off level, so a row's sums must be those it would
    have alone, not sums over gaps (numpy's pairwise summation would group them differently).
    """
    n = mask.sum(axis=1)
    R_med, c_med = np.empty((len(n), 3, 3)), np.empty((len(n), 3))
    for k in np.unique(n).tolist():
        rows = np.flatnonzero(n == k)
        ones = np.ones((rows.size, k), dtype=bool)
        R_med[rows] = geodesic_median(R[rows][mask[rows]].reshape(rows.size, k, 3, 3), ones)
        c_med[rows] = geometric_median(c[rows][mask[rows]].reshape(rows.size, k, 3), ones)
    return R_med, c_med


def _flags_nothing(angle: np.ndarray, distance: np.ndarray, centre: np.ndarray, mask: np.ndarray,
                   floor_rot: float, floor_ctr: float, bound2: np.ndarray) -> np.ndarray:
    """(B,) bool: rows whose relative poses agree so far below the floors (an exact rig model's agree to
    round-off) that the robust pass cannot flag any exposure and returns the floors as σ.

    angle, distance (B, K): of each exposure from the mean rotation and the mean centre (B, 3), where
    mask (B, K); bound2 (B,). Why: the medians lie in the points' convex hull (Weiszfeld's iterates
    are positively weighted means; on SO(3) to O(r³) and round-off), so every residual about them is
    at most δ = 2r (r the largest distance from the mean) plus the medians' round-off, allowed here as
    64 ulps of the largest angle (π) and centre. With δ ≤ κ·floor, κ = ½·min(1/1.4826, √c, √bound²)
    (c = ``_TRIM_CORRECTION``): the MAD scales are below the floor, so the scatter starts as floor²·I;
    the trimmed scatter's eigenvalues are at most δ²/c < floor² and are floored to it again, so it stays
    floor²·I (to round-off); and every vᵀS⁻¹v ≤ δ²/floor² < bound²: nothing is flagged.
    """
    eps = np.finfo(float).eps
    kappa = 0.5 * np.minimum(min(1.0 / _MAD_TO_SIGMA, np.sqrt(_TRIM_CORRECTION)), np.sqrt(bound2))
    r_rot = np.max(angle, axis=1, where=mask, initial=0.0)
    r_ctr = np.max(distance, axis=1, where=mask, initial=0.0)
    size = np.max(np.abs(centre), axis=1)
    return (2 * r_rot + 64 * eps * np.pi <= kappa * floor_rot) & (2 * r_ctr + 64 * eps * size <= kappa * floor_ctr)


def average_sensors(R_e: np.ndarray, c_e: np.ndarray, mask: np.ndarray, floor_rot: float, floor_ctr: float,
                    p_half: float, min_exposures: int, names: Sequence[str]) -> SensorAverages:
    """Robust averages of B sensors' relative poses, each as it would be alone, in one batch.

    R_e (B, K, 3, 3) ``sensor_from_ref`` rotations and c_e (B, K, 3) the sensor's centres in the
    reference frame where mask (B, K) (finite values elsewhere); floors of the robust rotation (rad)
    and centre scales; ``p_half`` the false-rejection rate of each of the two tests; rows with fewer
    than ``min_exposures`` exposures are not tested; ``names`` (B,) for the log.
    """
    n = mask.sum(axis=1)
    R_mean = chordal_mean(R_e, mask)                     # the averages while nothing is flagged
    c_mean = _masked_mean(c_e, mask)
    angle = np.linalg.norm(so3.log(np.swapaxes(R_mean, 1, 2)[:, None] @ R_e), axis=-1)
    distance = np.linalg.norm(c_e - c_mean[:, None], axis=-1)
    outlier = np.zeros(mask.shape, dtype=bool)
    outlier_test: list[dict] = [{"applied": False} for _ in n]
    robust = np.flatnonzero(n >= min_exposures)
    bound2 = np.array([outlier_bound2(int(k), p_half) for k in n[robust]])
    sigma_rot = np.full((robust.size, 3), floor_rot)
    sigma_ctr = np.full((robust.size, 3), floor_ctr)
    tested = np.flatnonzero(~_flags_nothing(angle[robust], distance[robust], c_mean[robust], mask[robust],
                                            floor_rot, floor_ctr, bound2))
    if tested.size:
        rows, m, b = robust[tested], mask[robust[tested]], tested.size
        R_med, c_med = _medians(R_e[rows], c_e[rows], m)
        v = np.concatenate([so3.log(np.swapaxes(R_med, 1, 2)[:, None] @ R_e[rows]), c_e[rows] - c_med[:, None]])
        floors = np.repeat([floor_rot, floor_ctr], b)
        out, sigma = _classify(v, np.concatenate([m, m]), floors, np.tile(bound2[tested], 2))
        sigma_rot[tested], sigma_ctr[tested] = sigma[:b], sigma[b:]
        flagged = out[:b] | out[b:]
        count = flagged.sum(axis=1)
        for i in np.flatnonzero(2 * count > n[rows]):
            log.warning("sensor %s: the robust pass flags %d of %d exposures; none rejected",
                        names[rows[i]], count[i], n[rows[i]])
            flagged[i] = False
        outlier[rows] = flagged
    for i, row in enumerate(robust.tolist()):
        outlier_test[row] = {"applied": True, "bound_sigma": float(np.sqrt(bound2[i])),
                             "rotation_sigma_arcsec": (sigma_rot[i] * _ARCSEC).tolist(),
                             "centre_sigma": sigma_ctr[i].tolist()}
    again = np.flatnonzero(outlier.any(axis=1))          # the averages over the kept exposures
    if again.size:
        keep = mask[again] & ~outlier[again]
        R_mean[again] = chordal_mean(R_e[again], keep)
        c_mean[again] = _masked_mean(c_e[again], keep)
        angle[again] = np.linalg.norm(so3.log(np.swapaxes(R_mean[again], 1, 2)[:, None] @ R_e[again]), axis=-1)
        distance[again] = np.linalg.norm(c_e[again] - c_mean[again, None], axis=-1)
    return SensorAverages(rotation=R_mean, centre=c_mean, outlier=outlier, angle=angle, distance=distance,
                          outlier_test=outlier_test)


def _dispersions(values: np.ndarray, masks: np.ndarray, factor: float) -> list[dict]:
    """{median, max} × ``factor`` of each row of values (B, K) over its mask (B, K) (a True in each row)."""
    median = _masked_median(values, masks) * factor
    largest = np.max(np.where(masks, values, -np.inf), axis=1) * factor
    return [{"median": a, "max": b} for a, b in zip(median.tolist(), largest.tolist())]


def _robust_poses(R: np.ndarray, centre: np.ndarray, mask: np.ndarray) -> Rigid:
    """Robust mean of B sets of K ``b_from_a`` poses given as rotation (B,K,3,3), centre of b in a (B,K,3)."""
    Rm, c = _medians(R, centre, mask)
    return Rigid(Rm, -np.einsum("bij,bj->bi", Rm, c))


# ---------------------------------------------------------------- main entry


def average_rig(cam_from_world: Rigid, image_posed: np.ndarray, layout: "RigLayout", given: "GivenRigPoses | None",
                options: AveragingOptions, *, image_name: Sequence[str] = (),
                source: str | Path | None = None) -> AveragingResult:
    """Initial ``sensor_from_rig`` (S,) and ``rig_from_world`` (F,) from per-image poses.

    cam_from_world (I,) and image_posed (I,) bool come from an unconstrained model; ``layout``
    groups the images. ``given`` (or None) has ``sensor_from_rig`` (S,) and ``given`` (S,) bool:
    sensor poses from a rig config, used as initial values and, with ``options.estimate_scale``,
    to fix the scale. ``image_name`` (I,) names rejected images in the report; ``source`` (the
    model's path) names the file in errors. Raises InputError for a sensor never posed with its
    reference (and not given) and for an ill-determined scale.

    All returned poses are in rig units (model × ``scale`` when a scale was estimated, else model
    units; given poses are taken as they are): the caller scales the model with
    :func:`scale_points_and_poses`. A frame's rig pose is its reference image's pose, unless that
    image is missing or bad — bad when at least two sensors were compared with it in that frame
    and most of them were flagged — then the robust mean (geodesic median, geometric median of the
    centres) of ``sensor_from_rig⁻¹ ∘ cam_from_world`` over its other posed members.

    ``report``: ``units``, ``scale``, ``outlier_probability``, ``frames_from_other_members``,
    ``frames_unposed`` and ``sensors``: per sensor name, rig, reference, exposures_used /
    exposures_rejected (frame names), images_rejected (the sensor's own image judged off),
    rotation_dispersion_arcsec {median,max}
    and centre_dispersion {median,max} (model units) over the kept and over all exposures,
    the bounds used, the lever arm (−Rᵀt, rig frame, output units), sensor_from_rig as
    quaternion [w,x,y,z] and t, and for given sensors the given-vs-averaged difference.
    """
    n_img = len(cam_from_world)
    image_posed = np.asarray(image_posed, dtype=bool)
    if image_posed.shape != (n_img,):
        raise ValueError(f"{image_posed.shape=} but expected ({n_img},)")
    if layout.image_sensor.shape != (n_img,) or layout.image_frame.shape != (n_img,):
        raise ValueError(f"{layout.image_sensor.shape=} but expected ({n_img},)")
    if image_name and len(image_name) != n_img:
        raise ValueError(f"len(image_name)={len(image_name)} but expected {n_img}")
    n_sensors, n_frames = layout.num_sensors, layout.num_frames
    given_mask = np.zeros(n_sensors, dtype=bool)
    if given is not None:
        given_mask = np.asarray(given.given, dtype=bool)
        if given_mask.shape != (n_sensors,) or len(given.sensor_from_rig) != n_sensors:
            raise ValueError(f"{given_mask.shape=} but expected ({n_sensors},)")
    is_ref = layout.sensor_is_ref
    given_mask = given_mask & ~is_ref

    # (F, S) table of posed image indices, -1 where none
    table = np.full((n_frames, n_sensors), -1, dtype=np.int64)
    posed_idx = np.flatnonzero(image_posed)
    cell = layout.image_frame[posed_idx] * n_sensors + layout.image_sensor[posed_idx]
    if distinct(cell).size != cell.size:
        raise ValueError("layout has two posed images of one sensor in one frame")
    table[layout.image_frame[posed_idx], layout.image_sensor[posed_idx]] = posed_idx
    centres = cam_from_world.target_origin_in_source()
    extent = float(np.median(np.linalg.norm(centres[posed_idx] - np.median(centres[posed_idx], axis=0), axis=1))) \
        if posed_idx.size else 0.0

    p_half = 0.5 * options.outlier_probability   # rotation and centre tests share the rate
    floor_rot = np.deg2rad(options.min_rotation_sigma_deg)
    avg_R = np.broadcast_to(np.eye(3), (n_sensors, 3, 3)).copy()
    avg_c = np.zeros((n_sensors, 3))
    averaged = np.zeros(n_sensors, dtype=bool)
    centre_sem = np.full(n_sensors, np.inf)      # standard error of the mean centre
    flagged = np.zeros((n_frames, n_sensors), dtype=bool)
    compared = np.zeros((n_frames, n_sensors), dtype=bool)
    sensor_report: dict[int, dict] = {}
    rejected_frames: dict[int, np.ndarray] = {}

    for r in range(len(layout.rig_id)):
        ref = int(layout.rig_ref_sensor[r])
        frames = np.flatnonzero(layout.frame_rig == r)
        sensors = np.array([s for s in np.flatnonzero(layout.sensor_rig == r) if s != ref], dtype=np.int64)
        mask = (table[np.ix_(frames, sensors)] >= 0).T & (table[frames, ref] >= 0)    # (B, F_r): posed with ref
        posed_with_ref = mask.any(axis=1)
        never = sensors[~posed_with_ref & ~given_mask[sensors]]
        if never.size:
            raise InputError(source, f"sensor {layout.sensor_name[never[0]]!r} is never posed in the same exposure "
                                     f"as its reference sensor {layout.sensor_name[ref]!r}; give its pose "
                                     f"in a rig config")
        sensors, mask = sensors[posed_with_ref], mask[posed_with_ref]
        if not sensors.size:
            continue
        row, col = np.nonzero(mask)                                 # by sensor, then frame
        sensor_from_ref = cam_from_world[table[frames[col], sensors[row]]].compose(
            cam_from_world[table[frames[col], ref]].inverse())
        R_e = np.broadcast_to(np.eye(3), mask.shape + (3, 3)).copy()
        c_e = np.zeros(mask.shape + (3,))
        R_e[row, col], c_e[row, col] = sensor_from_ref.rotation, sensor_from_ref.target_origin_in_source()
        length_scale = max(float(np.median(np.linalg.norm(c_e[row, col], axis=1))), 1e-6 * extent, 1e-300)
        floor_ctr = options.min_translation_sigma * length_scale

        names = [layout.sensor_name[s] for s in sensors]
        means = average_sensors(R_e, c_e, mask, floor_rot, floor_ctr, p_half, options.min_exposures, names)
        keep = mask & ~means.outlier
        n_keep = keep.sum(axis=1)
        avg_R[sensors], avg_c[sensors], averaged[sensors] = means.rotation, means.centre, True
        flagged[np.ix_(frames, sensors)] = means.outlier.T
        compared[np.ix_(frames, sensors)] = mask.T
        several = n_keep > 1
        centre_sem[sensors[several]] = np.sqrt(np.sum(means.distance[several] ** 2 * keep[several], axis=1)
                                                / (n_keep[several] - 1) / n_keep[several])
        both_masks = np.concatenate([keep, mask])                  # over the kept and over all exposures
        rotation = _dispersions(np.concatenate([means.angle, means.angle]), both_masks, _ARCSEC)
        centre = _dispersions(np.concatenate([means.distance, means.distance]), both_masks, 1.0)
        B = len(sensors)
        for i, s in enumerate(sensors.tolist()):
            rejected_frames[s] = frames[means.outlier[i]]
            sensor_report[s] = {
                "exposures_used": [layout.frame_name[f] for f in frames[keep[i]]],
                "exposures_rejected": [layout.frame_name[f] for f in rejected_frames[s]],
                "rotation_dispersion_arcsec": rotation[i],
                "centre_dispersion": centre[i],
                "rotation_dispersion_all_arcsec": rotation[B + i],
                "centre_dispersion_all": centre[B + i],
                "outlier_test": means.outlier_test[i],
            }
            if rejected_frames[s].size:
                log.info("sensor %s: %d of %d exposures rejected", names[i], rejected_frames[s].size, mask[i].sum())

    scale = _estimate_scale(given, given_mask & averaged, avg_c, centre_sem, layout, options, source) \
        if options.estimate_scale and given_mask.any() else None
    kept_ratio = None          # model scale kept: how far the given lever arms are from the model's
    if scale is None and given_mask.any():
        ratio = _lever_arm_ratios(given, given_mask & averaged, avg_c, centre_sem, options)
        kept_ratio = float(np.median(ratio)) if ratio.size else None
        if kept_ratio is not None and not 0.5 <= kept_ratio <= 2.0:
            log.warning("the rig config's lever arms are %.3g× the model's (median of given / averaged): the model "
                        "is not at the rig's scale; with the model's scale kept they only start the adjustment "
                        "(a rig config without translations keeps the lever arms in model units)", kept_ratio)
    factor = 1.0 if scale is None else scale

    sensor_R = avg_R.copy()
    sensor_t = -np.einsum("sij,sj->si", avg_R, avg_c) * factor
    if given_mask.any():
        sensor_R[given_mask] = given.sensor_from_rig.rotation[given_mask]
        sensor_t[given_mask] = given.sensor_from_rig.translation[given_mask]
    sensor_from_rig = Rigid(sensor_R, sensor_t)

    rig_from_world, frame_posed, from_others = _rig_poses(cam_from_world, table, layout, sensor_from_rig,
                                                          flagged, compared, factor)
    ref_bad = from_others & (table[np.arange(n_frames), layout.rig_ref_sensor[layout.frame_rig]] >= 0)

    lever_arm = sensor_from_rig.target_origin_in_source()
    lever_arm_list, quat_list = lever_arm.tolist(), sensor_from_rig.quat_wxyz().tolist()
    t_list, averaged_lever_arm = sensor_from_rig.translation.tolist(), avg_c * factor
    given_vs_averaged_arcsec = (so3.angle_between(avg_R, sensor_R) * _ARCSEC).tolist()
    sensors_out = []
    for s in range(n_sensors):
        entry = {"name": layout.sensor_name[s], "rig": int(layout.rig_id[layout.sensor_rig[s]]),
                 "reference": bool(is_ref[s]), "given": bool(given_mask[s])}
        if is_ref[s]:
            mine = np.flatnonzero(layout.frame_rig == layout.sensor_rig[s])
            posed_ref = mine[table[mine, s] >= 0]
            entry["exposures_used"] = [layout.frame_name[f] for f in posed_ref[~ref_bad[posed_ref]]]
            entry["exposures_rejected"] = [layout.frame_name[f] for f in posed_ref[ref_bad[posed_ref]]]
            entry["images_rejected"] = [image_name[i] for i in table[posed_ref[ref_bad[posed_ref]], s]] \
                if image_name else []
        else:
            entry.update(sensor_report.get(s, {"exposures_used": [], "exposures_rejected": []}))
            own = rejected_frames.get(s, np.zeros(0, dtype=np.int64))
            own = own[~ref_bad[own]]                       # the sensor's image, not the reference, is off
            entry["images_rejected"] = [image_name[i] for i in table[own, s]] if image_name else []
        entry["lever_arm"] = lever_arm_list[s]
        entry["sensor_from_rig"] = {"quat_wxyz": quat_list[s], "t": t_list[s]}
        if given_mask[s] and averaged[s]:
            entry["given_vs_averaged"] = {
                "rotation_arcsec": given_vs_averaged_arcsec[s],
                "lever_arm_difference": float(np.linalg.norm(lever_arm[s] - averaged_lever_arm[s])),
                "averaged_lever_arm": averaged_lever_arm[s].tolist(),
            }
        sensors_out.append(entry)
    report = {
        "units": "model" if scale is None else "rig (model × scale)",   # of the lever arms and sensor_from_rig
        "dispersion_units": "model",     # the centre dispersions: measured in the model, before any scale
        "scale": scale,
        "given_to_model_lever_arm_ratio": kept_ratio,
        "outlier_probability": options.outlier_probability,
        "min_exposures": options.min_exposures,
        "frames_from_other_members": [layout.frame_name[f] for f in np.flatnonzero(from_others)],
        "frames_unposed": [layout.frame_name[f] for f in np.flatnonzero(~frame_posed)],
        "sensors": sensors_out,
    }
    return AveragingResult(sensor_from_rig=sensor_from_rig, rig_from_world=rig_from_world,
                           frame_posed=frame_posed, scale=scale, report=report)


def _lever_arm_ratios(given, use: np.ndarray, avg_c: np.ndarray, centre_sem: np.ndarray,
                      options: AveragingOptions) -> np.ndarray:
    """|given lever arm| / |averaged lever arm| over the ``use`` sensors whose given lever arm is non-zero and
    whose averaged one is at least ``min_lever_arm_snr`` × its standard error."""
    len_given = np.linalg.norm(given.sensor_from_rig.target_origin_in_source(), axis=1)
    len_avg = np.linalg.norm(avg_c, axis=1)
    ok = use & (len_given > 0) & (len_avg >= options.min_lever_arm_snr * centre_sem)
    return len_given[ok] / len_avg[ok]


def _estimate_scale(given, use: np.ndarray, avg_c: np.ndarray, centre_sem: np.ndarray,
                    layout: "RigLayout", options: AveragingOptions, source) -> float:
    """Model-to-rig scale: median over given sensors of |given lever arm| / |averaged lever arm|."""
    ratio = _lever_arm_ratios(given, use, avg_c, centre_sem, options)
    if not ratio.size:
        names = ", ".join(layout.sensor_name[s] for s in np.flatnonzero(use)) or "none averaged"
        raise InputError(source, f"model-to-rig scale is ill-determined: no given sensor ({names}) has a non-zero "
                                 f"given lever arm and an averaged lever arm ≥ {options.min_lever_arm_snr:g}× its "
                                 f"standard error; give lever arms, or use --keep-model-scale (averaging.estimate_scale: "
                                 f"false) if the model is already metric")
    scale = float(np.median(ratio))
    dispersion = float(_MAD_TO_SIGMA * np.median(np.abs(ratio - scale)) / scale) if ratio.size > 2 \
        else float(np.ptp(ratio) / scale)
    if dispersion > options.max_scale_dispersion:
        raise InputError(source, f"model-to-rig scale is ill-determined: the ratios of given to averaged lever arms "
                                 f"({', '.join(f'{x:.4g}' for x in ratio)}) disagree by {dispersion:.1%} "
                                 f"> {options.max_scale_dispersion:.1%} (median {scale:.4g}); "
                                 + ("the model is near the rig's scale already: use --keep-model-scale "
                                    "(averaging.estimate_scale: false)" if 0.5 <= scale <= 2.0 else
                                    "the model is not metric and these lever arms cannot make it so: use "
                                    "--keep-model-scale with a rig config without translations (lever arms in model "
                                    "units), or --control-points"))
    log.info("model-to-rig scale %.6g from %d sensors (relative dispersion %.2g)", scale, ratio.size, dispersion)
    return scale


def _rig_poses(cam_from_world: Rigid, table: np.ndarray, layout: "RigLayout", sensor_from_rig: Rigid,
               flagged: np.ndarray, compared: np.ndarray, factor: float):
    """rig_from_world (F,) in output units, frame_posed (F,), from_others (F,) bool.

    A frame's reference image is bad when at least two of its sensors were compared with it and
    most of them were flagged; such frames and frames without a posed reference image take the
    robust mean of the poses implied by their other members.
    """
    n_frames = table.shape[0]
    ref = layout.rig_ref_sensor[layout.frame_rig]                  # (F,)
    rows = np.arange(n_frames)
    ref_img = table[rows, ref]
    n_flag, n_cmp = flagged.sum(axis=1), compared.sum(axis=1)
    ref_bad = (n_flag >= 2) & (2 * n_flag > n_cmp)
    use_ref = (ref_img >= 0) & ~ref_bad
    others = table >= 0
    others[rows, ref] = False
    from_others = ~use_ref & others.any(axis=1)
    frame_posed = use_ref | from_others

    R = np.broadcast_to(np.eye(3), (n_frames, 3, 3)).copy()
    t = np.zeros((n_frames, 3))
    R[use_ref] = cam_from_world.rotation[ref_img[use_ref]]
    t[use_ref] = cam_from_world.translation[ref_img[use_ref]] * factor
    fo = np.flatnonzero(from_others)
    if fo.size:
        mask = others[fo]                                           # (B, S)
        img = np.where(mask, table[fo], 0)
        sens = np.broadcast_to(np.arange(table.shape[1]), mask.shape)
        flat_img, flat_sens = img.ravel(), sens.ravel()
        cfw = Rigid(cam_from_world.rotation[flat_img], cam_from_world.translation[flat_img] * factor)
        implied = sensor_from_rig[flat_sens].inverse().compose(cfw)     # rig_from_world per member
        B, S = mask.shape
        mean = _robust_poses(implied.rotation.reshape(B, S, 3, 3),
                             implied.target_origin_in_source().reshape(B, S, 3), mask)
        R[fo], t[fo] = mean.rotation, mean.translation
    return Rigid(R, t), frame_posed, from_others


def scale_points_and_poses(cam_from_world: Rigid, points_in_world: np.ndarray, scale: float) -> tuple[Rigid, np.ndarray]:
    """Bring a model to rig units by the similarity x ↦ scale·x about the local origin.

    cam_from_world (I,) -> translations × scale (rotations unchanged); points_in_world (P, 3) × scale.
    """
    points_in_world = np.asarray(points_in_world, dtype=np.float64)
    if points_in_world.ndim != 2 or points_in_world.shape[1] != 3:
        raise ValueError(f"{points_in_world.shape=} but expected (N,3)")
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"{scale=} but expected a positive finite scale")
    return Rigid(cam_from_world.rotation, cam_from_world.translation * scale), points_in_world * scale
