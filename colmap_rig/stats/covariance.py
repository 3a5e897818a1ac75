"""Posterior covariance of the relative orientations (sensor_from_rig) and exposure poses (rig_from_world).

Covariance = σ0² · N⁻¹ (DESIGN.md "Counting"), N = JᵀPJ of the whitened (IRLS-weighted) residuals
at the solution. The points are eliminated: the reduced camera system S is the Schur complement of
N over the camera-side columns, so the camera-side block of N⁻¹ is exactly S⁻¹. The blocks asked
for are solved as S X = E (E: their unit columns) with the factorisation the solver left at the
solution; N is never formed or inverted. (Points the solver could not eliminate — a singular 3×3
point block, counted in ``Reduced.num_degenerate_points`` — are then missing from S; a warning says so.)

Basis: the local increments of docs/conventions.md, per pose block ``[δθ (rad, left perturbation,
axes of the target frame b), δt (model units)]``, order ``rx ry rz tx ty tz``.

Datum. The relative rotations of ``sensor_from_rig`` do not change under a world similarity: they
are estimable and their covariance is the same in every minimal datum. Their translations scale
with the world, and the exposure poses move with it: their covariance is the one in the gauge the
problem actually holds (docs/conventions.md "Datum defect, gauge"): the first exposure's
``rig_from_world`` held entirely, plus — when nothing else fixes the scale (datum defect 7) — one
translation component of a second exposure. A minimum-trace (inner-constraint) datum is not
provided.

Held dofs: a block none of whose dofs is adjusted (reference sensor, sensor or exposure held, the
gauge's first exposure, unconstrained mode's sensors) is NaN; in a partly adjusted block the rows
and columns of held dofs are 0 and ``held_dofs`` flags them.
"""

from __future__ import annotations

import logging
from typing import Protocol

import numpy as np

from colmap_rig.config import Mode
from colmap_rig.geometry import so3
from colmap_rig.geometry.se3 import Rigid
from colmap_rig.indexsets import distinct
from colmap_rig.problem.problem import Problem
from colmap_rig.scene.types import Scene
from colmap_rig.solve.lm import SolveResult

logger = logging.getLogger(__name__)

DOF_NAMES = ("rx", "ry", "rz", "tx", "ty", "tz")
_UPPER = np.triu_indices(6, k=1)                          # the 15 dof pairs of a 6 × 6 correlation
_UPPER_NAMES = tuple((DOF_NAMES[i], DOF_NAMES[j]) for i, j in zip(*_UPPER))
_ARCSEC_PER_RAD = 180.0 / np.pi * 3600.0


class Adjusted(Protocol):
    """What the covariance needs of ``colmap_rig.pipeline.RefineOutcome``."""

    problem: Problem
    solution: SolveResult
    report: dict           # "sigma0": a-posteriori σ0 (unit weight)
    rig_scene: Scene


def report_sigma0(outcome: Adjusted, sigma0: float | None) -> float:
    s0 = outcome.report.get("sigma0") if sigma0 is None else sigma0
    return float("nan") if s0 is None else float(s0)


def block_covariance(problem: Problem, solution: SolveResult, columns: np.ndarray, sigma0: float) -> np.ndarray:
    """σ0² · S⁻¹ restricted to pose blocks: ``columns`` (K,6) reduced-system column per dof (−1 held)
    -> (K,6,6); NaN for blocks without any adjusted dof, 0 rows/columns for held dofs.

    Solves S X = E for the unit columns of the adjusted dofs with ``solution.factorization``; NaN
    everywhere when S was singular (no factorisation) or σ0 is not finite.
    """
    columns = np.asarray(columns, dtype=np.int64)
    if columns.ndim != 2 or columns.shape[1] != 6:
        raise ValueError(f"{columns.shape=} but expected (K,6)")
    out = np.full((len(columns), 6, 6), np.nan)
    adjusted = np.any(columns >= 0, axis=1)
    if not adjusted.any():
        return out
    if not np.isfinite(sigma0):
        logger.warning("sigma0 is not finite (redundancy ≤ 0?): covariances are NaN")
        return out
    if solution.factorization is None:
        logger.warning("the reduced system at the solution is singular (gauge freedom?): covariances are NaN")
        return out
    if solution.reduced.num_degenerate_points:
        logger.warning("%d points were not eliminated (singular point block): S⁻¹ misses their coupling",
                       solution.reduced.num_degenerate_points)
    n = problem.num_columns
    cols = columns[adjusted]                                    # (K', 6)
    wanted = distinct(cols[cols >= 0])
    position = np.full(n, -1, dtype=np.int64)
    position[wanted] = np.arange(wanted.size)
    unit = np.zeros((n, wanted.size))
    unit[wanted, np.arange(wanted.size)] = 1.0
    X = np.asarray(solution.factorization.solve(unit))          # (n, k): columns of S⁻¹
    rows, cols_ = cols[:, :, None], cols[:, None, :]
    valid = (rows >= 0) & (cols_ >= 0)
    values = X[np.maximum(rows, 0), position[np.maximum(cols_, 0)]]
    blocks = np.where(valid, values, 0.0)
    out[adjusted] = sigma0 ** 2 * 0.5 * (blocks + np.swapaxes(blocks, 1, 2))
    return out


def columns_covariance(problem: Problem, solution: SolveResult, columns: np.ndarray, sigma0: float) -> np.ndarray:
    """σ0² · S⁻¹ over reduced-system ``columns`` (k,) (−1: a held dof, 0 row and column) -> (k, k);
    NaN when S was singular or σ0 is not finite."""
    flat = np.asarray(columns, dtype=np.int64).ravel()
    out = np.zeros((flat.size, flat.size))
    if solution.factorization is None or not np.isfinite(sigma0):
        return np.full_like(out, np.nan)
    free = np.flatnonzero(flat >= 0)
    unit = np.zeros((problem.num_columns, free.size))
    unit[flat[free], np.arange(free.size)] = 1.0
    X = np.asarray(solution.factorization.solve(unit))[flat[free]]          # (F, F) of S⁻¹
    out[np.ix_(free, free)] = sigma0 ** 2 * 0.5 * (X + X.T)
    return out


def joint_covariance(problem: Problem, solution: SolveResult, columns: np.ndarray, sigma0: float) -> np.ndarray:
    """σ0² · S⁻¹ over *all* the dofs of ``columns`` (K,6) jointly -> (6K, 6K), cross terms included;
    0 rows/columns for held dofs, NaN when S was singular or σ0 is not finite."""
    columns = np.asarray(columns, dtype=np.int64)
    if columns.ndim != 2 or columns.shape[1] != 6:
        raise ValueError(f"{columns.shape=} but expected (K,6)")
    return columns_covariance(problem, solution, columns, sigma0)


MAX_INNER_CONSTRAINT_EXPOSURES = 600   # the joint (6K)² covariance: 600 exposures ≈ 100 MB


def exposure_centres_inner_constraint(outcome: Adjusted, *, sigma0: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Covariance of the projection centres of the observed exposures in the inner-constraint
    (minimum-trace) datum of the free network: (frames (K,), covariance (K, 3, 3)).

    The gauge-datum covariance of the centres c = −Rᵀt (σ0²·S⁻¹ propagated, cross terms included) is
    S-transformed, Σ_ic = P Σ Pᵀ with P = I − G (GᵀG)⁻¹ Gᵀ, G (3K × d) the datum's null space acting on
    the centres: translation [I], rotation [−[c]×] and, when the scale is free (d = 7), scale [c].
    Unlike the gauge datum it does not depend on which exposure the gauge held. Problem frames are
    exposures (images in unconstrained mode); a block whose datum control or priors define (d = 0)
    has no null space and returns the gauge-datum covariance.
    """
    problem, solution = outcome.problem, outcome.solution
    s0 = report_sigma0(outcome, sigma0)
    frames = np.flatnonzero(np.bincount(problem.obs_frame))              # the observed frames, ascending
    pose = solution.state.rig_from_world[frames]
    K = len(frames)
    if solution.factorization is None or not np.isfinite(s0):
        return frames, np.full((K, 3, 3), np.nan)
    J = lever_arm_jacobian(pose)                                          # (K, 3, 6): ∂c/∂[δθ, δt], c = −Rᵀt
    columns = problem.frame_columns[frames]                               # (K, 6), −1 held
    A = np.zeros((problem.num_columns, 3 * K), order="F")                 # Jᵀ on the reduced system's columns
    k, j = np.nonzero(columns >= 0)
    A[columns[k, j][:, None], 3 * k[:, None] + np.arange(3)] = J[k, :, j]
    # σ0² J S⁻¹ Jᵀ = σ0² ZᵀZ, Z = half_solve(A) in A's memory; only its 3 × 3 diagonal blocks are
    # wanted, so neither the (3K)² covariance nor the (3K)² projector is formed: P Σ Pᵀ = (PZᵀ)(PZᵀ)ᵀ
    Zt = solution.factorization.half_solve(A, overwrite=True).T          # (3K, n), C-ordered
    del A
    d = int(problem.counts["datum_defect"])
    if d > 0:
        G = inner_constraint_basis(pose.target_origin_in_source(), d).reshape(3 * K, d)
        H = np.linalg.solve(G.T @ G, G.T)                                 # P = I − G H
        for c in range(0, Zt.shape[1], 256):      # in column blocks: no second (3K, n) array
            Zt[:, c:c + 256] -= G @ (H @ Zt[:, c:c + 256])
    Zk = Zt.reshape(K, 3, -1)
    blocks = s0 ** 2 * (Zk @ Zk.transpose(0, 2, 1))
    return frames, 0.5 * (blocks + np.swapaxes(blocks, 1, 2))


def inner_constraint_basis(points: np.ndarray, datum_defect: int) -> np.ndarray:
    """G (P,3,d) of the datum's null space on point coordinates (P,3): translation I, rotation
    −[X]× and, for d = 7, scale X, about the points' centroid (the same column space)."""
    if datum_defect not in (6, 7):
        raise ValueError(f"{datum_defect=} but expected 6 or 7")
    X = points - points.mean(axis=0)
    parts = [np.broadcast_to(np.eye(3), (len(X), 3, 3)), -so3.hat(X)]
    if datum_defect == 7:
        parts.append(X[:, :, None])
    return np.concatenate(parts, axis=2)


def held_dofs(outcome: Adjusted) -> np.ndarray:
    """(S,6) bool: dofs of each sensor's sensor_from_rig not adjusted (S sensors of ``rig_scene``)."""
    S = outcome.rig_scene.layout.num_sensors
    if Mode(outcome.problem.mode) == Mode.UNCONSTRAINED:
        return np.ones((S, 6), dtype=bool)
    return outcome.problem.sensor_columns < 0


def sensor_from_rig_covariance(outcome: Adjusted, *, sigma0: float | None = None) -> np.ndarray:
    """Covariance (S,6,6) of every sensor's sensor_from_rig increment [δθ (rad, sensor axes), δt].

    Scaled by the report's a-posteriori σ0² (``sigma0`` overrides it; 1.0 gives the a-priori
    covariance). NaN for reference and held sensors and in unconstrained mode (no relative
    orientations are adjusted there); rows/columns of held dofs 0 (see :func:`held_dofs`).
    """
    S = outcome.rig_scene.layout.num_sensors
    if Mode(outcome.problem.mode) == Mode.UNCONSTRAINED:
        return np.full((S, 6, 6), np.nan)
    return block_covariance(outcome.problem, outcome.solution, outcome.problem.sensor_columns,
                            report_sigma0(outcome, sigma0))


def rig_from_world_covariance(outcome: Adjusted, frames, *, sigma0: float | None = None) -> np.ndarray:
    """Covariance (len(frames),6,6) of exposure poses rig_from_world [δθ (rad, rig axes), δt].

    ``frames``: indices of the problem's frames (in unconstrained mode one frame per image). In the
    gauge datum actually held (module docstring): the first exposure is NaN (held), the second
    exposure's held translation component has 0 rows/columns.
    """
    frames = np.atleast_1d(np.asarray(frames, dtype=np.int64))
    F = outcome.problem.frame_columns.shape[0]
    if frames.ndim != 1 or (frames.size and (frames.min() < 0 or frames.max() >= F)):
        raise ValueError(f"{frames.shape=} but expected (K,) frame indices in [0, {F})")
    return block_covariance(outcome.problem, outcome.solution, outcome.problem.frame_columns[frames],
                            report_sigma0(outcome, sigma0))


def rotation_std_arcsec(covariance: np.ndarray) -> np.ndarray:
    """Standard deviations of δθ in arcseconds (K,3) from pose covariances (K,6,6)."""
    diag = np.diagonal(_check_blocks(covariance), axis1=1, axis2=2)
    return np.sqrt(diag[:, :3]) * _ARCSEC_PER_RAD


def translation_std(covariance: np.ndarray) -> np.ndarray:
    """Standard deviations of δt in model units (K,3) from pose covariances (K,6,6)."""
    diag = np.diagonal(_check_blocks(covariance), axis1=1, axis2=2)
    return np.sqrt(diag[:, 3:])


def lever_arm_jacobian(sensor_from_rig: Rigid) -> np.ndarray:
    """∂c/∂[δθ, δt] (S,3,6) of the lever arm c = −Rᵀt (sensor centre in the rig frame).

    Left perturbation R ← Exp(δθ)R, t ← t + δt: c(δ) = −Rᵀ Exp(δθ)ᵀ (t + δt)
    ≈ −Rᵀ(I − [δθ]×)(t + δt) = c + Rᵀ(δθ × t) − Rᵀδt, and δθ × t = −[t]× δθ, so
    ∂c/∂δθ = −Rᵀ[t]×, ∂c/∂δt = −Rᵀ.
    """
    Rt = np.swapaxes(sensor_from_rig.rotation, 1, 2)
    return np.concatenate([-Rt @ so3.hat(sensor_from_rig.translation), -Rt], axis=2)


def lever_arm_covariance(sensor_from_rig: Rigid, covariance: np.ndarray) -> np.ndarray:
    """Covariance (S,3,3) of the lever arms −Rᵀt from the sensor_from_rig covariances (S,6,6)."""
    covariance = _check_blocks(covariance)
    if len(covariance) != len(sensor_from_rig):
        raise ValueError(f"{covariance.shape=} but expected ({len(sensor_from_rig)},6,6)")
    J = lever_arm_jacobian(sensor_from_rig)
    return J @ covariance @ np.swapaxes(J, 1, 2)


def lever_arm_std(sensor_from_rig: Rigid, covariance: np.ndarray) -> np.ndarray:
    """Standard deviations (S,3) of the lever arms' rig-frame coordinates."""
    return np.sqrt(np.diagonal(lever_arm_covariance(sensor_from_rig, covariance), axis1=1, axis2=2))


def correlation(covariance: np.ndarray) -> np.ndarray:
    """Correlation matrices (K,6,6) of covariances (K,6,6); NaN in rows/columns of zero variance."""
    covariance = _check_blocks(covariance)
    std = np.sqrt(np.diagonal(covariance, axis1=1, axis2=2))
    with np.errstate(invalid="ignore", divide="ignore"):
        inv = np.where(std > 0, 1.0 / std, np.nan)
    return covariance * inv[:, :, None] * inv[:, None, :]


def covariance_report(outcome: Adjusted, *, correlation_threshold: float = 0.95) -> dict:
    """Per-sensor precision of sensor_from_rig and the lever arms for report.json.

    ``sensors``: one entry per sensor (``rig_scene`` order) with ``sensor_from_rig_std``
    (``rotation_arcsec`` [3] about the sensor axes, ``translation`` [3] model units),
    ``lever_arm_std`` [3] (rig axes), the 6×6 ``correlation`` (order ``dofs``), ``held_dofs`` and
    ``high_correlations``: pairs with |ρ| > ``correlation_threshold``. NaN (null in JSON) where not
    adjusted; ``correlation`` None for a sensor without adjusted dofs.
    """
    cov = sensor_from_rig_covariance(outcome)
    held = held_dofs(outcome)
    sfr = outcome.rig_scene.sensor_from_rig
    rot, tr, lever = rotation_std_arcsec(cov), translation_std(cov), lever_arm_std(sfr, cov)
    rho = correlation(cov)
    pairs = rho[:, _UPPER[0], _UPPER[1]]                                       # (S, 15)
    high = np.abs(np.nan_to_num(pairs)) > correlation_threshold
    lay = outcome.rig_scene.layout
    sensors = [{                        # a loop over sensors (a handful), not observations
        "name": name,
        "is_reference": bool(is_ref),
        "held_dofs": [dof for dof, h in zip(DOF_NAMES, held_s) if h],
        "sensor_from_rig_std": {"rotation_arcsec": rot_s, "translation": tr_s},
        "lever_arm_std": lever_s,
        "correlation": rho_s if not all(held_s) else None,
        "high_correlations": [{"dofs": list(dofs), "rho": r} for dofs, r, h in zip(_UPPER_NAMES, pairs_s, high_s) if h],
    } for name, is_ref, held_s, rot_s, tr_s, lever_s, rho_s, pairs_s, high_s in zip(
        lay.sensor_name, lay.sensor_is_ref.tolist(), held.tolist(), rot.tolist(), tr.tolist(), lever.tolist(),
        rho.tolist(), pairs.tolist(), high.tolist())]
    if np.count_nonzero(np.bincount(outcome.problem.obs_frame)) <= MAX_INNER_CONSTRAINT_EXPOSURES:
        frames, centre_cov = exposure_centres_inner_constraint(outcome)
        names = outcome.rig_scene.layout.frame_name if Mode(outcome.problem.mode) != Mode.UNCONSTRAINED \
            else outcome.rig_scene.image_name
        std = np.sqrt(np.maximum(np.einsum("kii->ki", centre_cov), 0.0))
        exposures = {"datum": "inner constraint (minimum trace) over the projection centres of these exposures",
                     "centre_std": [{"name": names[f], "std": std[k].tolist()} for k, f in enumerate(frames)]}
    else:
        exposures = {"datum": None, "centre_std": [],
                     "note": f"more than {MAX_INNER_CONSTRAINT_EXPOSURES} exposures: not computed"}
    flagged = sum(len(e["high_correlations"]) for e in sensors)
    if flagged:
        logger.info("%d sensor_from_rig dof pairs correlated beyond |rho| > %g", flagged, correlation_threshold)
    return {
        "definition": "sigma0^2 * S^-1 (S: reduced camera system at the solution = camera block of (J^T P J)^-1); "
                      "increments [rx ry rz] rad about the sensor axes (left perturbation), [tx ty tz] model units; "
                      "lever arm = -R^T t in the rig frame",
        "datum": "rotations: datum-invariant; translations and lever arms: in the gauge held by the problem ("
                 + ("; ".join(outcome.problem.counts.get("gauge") or []) or "none") + ")",
        "sigma0": report_sigma0(outcome, None),
        "dofs": list(DOF_NAMES),
        "correlation_threshold": correlation_threshold,
        "sensors": sensors,
        "exposures": exposures,
    }


def _check_blocks(covariance: np.ndarray) -> np.ndarray:
    covariance = np.asarray(covariance, dtype=np.float64)
    if covariance.ndim != 3 or covariance.shape[1:] != (6, 6):
        raise ValueError(f"{covariance.shape=} but expected (K,6,6)")
    return covariance
