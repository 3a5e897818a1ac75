"""Precision of the self-calibration: estimates, standard deviations, correlations, significance.

Per adjusted camera (block-invariant values): σ0²·S⁻¹ over its intrinsics columns, the
correlation matrix with DBAT's |ρ| > 0.95 flags, and per distortion / affinity / extra parameter
the test of H0 "parameter = 0": t = estimate / σ, two-sided p-value of Student's t with r degrees
of freedom. Image-variant deltas get their value and standard deviation per image group.
"""

from __future__ import annotations

import logging

import numpy as np

from colmap_rig.camera.calibration import PhotogrammetricCalibration
from colmap_rig.distributions import student_t_two_sided_p
from colmap_rig.stats.covariance import Adjusted, report_sigma0, columns_covariance

logger = logging.getLogger(__name__)

MAX_DELTA_COLUMNS = 5000     # image-variant deltas whose standard deviations are computed (one solve each)
_NOT_TESTED = ("focal", "principal_point")   # parameters that are never 0: no significance test


def _groups_of(calibration, j: int) -> str:
    """The refine group a parameter is reported under (its smallest named group)."""
    hits = [g for g, idx in calibration.groups.items() if j in idx and g != calibration.param_names[j]]
    return min(hits, key=lambda g: len(calibration.groups[g])) if hits else calibration.param_names[j]


def intrinsics_report(outcome: Adjusted, *, correlation_threshold: float = 0.95, alpha: float = 0.05) -> list[dict]:
    """One entry per observed camera whose intrinsics are adjusted or not a COLMAP model."""
    problem, solution = outcome.problem, outcome.solution
    intr = problem.intrinsics
    s0 = report_sigma0(outcome, None)
    r = int(problem.counts["redundancy"])
    cams = outcome.rig_scene.cameras
    out = []
    for g, group in enumerate(intr.groups):
        cal = group.calibration
        if not group.adjusted and cal.name == cams.model[group.cameras[0]]:
            continue
        values = solution.state.intrinsics[g]
        for row, c in enumerate(group.cameras):
            cols = group.columns[row]
            cov = columns_covariance(problem, solution, cols, s0)
            std = np.sqrt(np.maximum(np.diagonal(cov), 0.0))
            free = cols >= 0
            with np.errstate(invalid="ignore", divide="ignore"):
                rho = cov / np.outer(std, std)
            names = cal.param_names
            i_up, j_up = np.triu_indices(len(names), k=1)
            pair = free[i_up] & free[j_up] & (np.abs(np.nan_to_num(rho[i_up, j_up])) > correlation_threshold)
            tests = []
            for j in np.flatnonzero(free):
                if _groups_of(cal, j) in _NOT_TESTED or not std[j] > 0:
                    continue
                t = float(values[row, j] / std[j])
                p = student_t_two_sided_p(max(r, 1), t)
                tests.append({"parameter": names[j], "estimate": float(values[row, j]), "std": float(std[j]),
                              "t": t, "p_value": p, "significant": bool(p < alpha)})
            entry = {
                "camera_id": int(cams.camera_id[c]),
                "calibration": cal.name,
                "width": int(cal.width), "height": int(cal.height),
                "structure": _structure(cal),
                "param_names": list(names),
                "units": list(cal.param_units),
                "values": {n: float(v) for n, v in zip(names, values[row])},
                "std": {n: (float(std[j]) if free[j] else None) for j, n in enumerate(names)},
                "refined": [names[j] for j in np.flatnonzero(free)],
                "correlation": [[float(x) if free[i] and free[k] else None for k, x in enumerate(line)]
                                for i, line in enumerate(rho)],
                "correlation_threshold": correlation_threshold,
                "high_correlations": [{"parameters": [names[i], names[k]], "rho": float(rho[i, k])}
                                      for i, k in zip(i_up[pair], j_up[pair])],
                "significance": {"alpha": alpha, "dof": r, "tests": tests},
            }
            mine = np.flatnonzero(group.delta_camera == row)
            if mine.size:
                entry["image_variant"] = _deltas(outcome, g, mine, s0)
            if pair.any():
                logger.warning("camera %d: %d intrinsics pairs correlated beyond |rho| > %g: %s", cams.camera_id[c],
                               int(pair.sum()), correlation_threshold,
                               ", ".join(f"{names[i]}/{names[k]}" for i, k in zip(i_up[pair], j_up[pair])))
            out.append(entry)
    return out


def _structure(calibration) -> dict:
    """What rebuilds the calibration from the report: {model: colmap name} or the photogrammetric options."""
    if isinstance(calibration, PhotogrammetricCalibration):
        return {"formulation": calibration.formulation, "pixel_size_mm": calibration.pixel_size_mm,
                "radial": calibration.radial, "tangential": calibration.tangential, "affinity": calibration.affinity}
    return {"model": calibration.name}


def _deltas(outcome: Adjusted, g: int, rows: np.ndarray, s0: float) -> dict:
    """Image-variant deltas of one camera: per group label {parameter: value}, and their std."""
    problem, solution = outcome.problem, outcome.solution
    group = problem.intrinsics.groups[g]
    names = group.calibration.param_names
    deltas = solution.state.intrinsics_delta[g][rows]
    cols = group.delta_columns[rows]
    std = np.full(cols.shape, np.nan)
    free = cols >= 0
    if np.count_nonzero(free) <= MAX_DELTA_COLUMNS and solution.factorization is not None and np.isfinite(s0):
        wanted = cols[free]
        unit = np.zeros((problem.num_columns, wanted.size))
        unit[wanted, np.arange(wanted.size)] = 1.0
        X = np.asarray(solution.factorization.solve(unit))
        std[free] = s0 * np.sqrt(np.maximum(X[wanted, np.arange(wanted.size)], 0.0))
    params = [names[j] for j in np.flatnonzero(free.any(axis=0))]
    return {
        "parameters": params,
        "groups": [{"group": group.delta_label[k],
                    "delta": {names[j]: float(deltas[i, j]) for j in np.flatnonzero(free[i])},
                    "std": {names[j]: (float(std[i, j]) if np.isfinite(std[i, j]) else None)
                            for j in np.flatnonzero(free[i])}}
                   for i, k in enumerate(rows)],
    }
