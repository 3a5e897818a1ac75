"""report.json of an adjustment: counts (ℓ, p, d, r), σ0, RMSRE, termination, per-sensor figures.

All figures as defined in DESIGN.md "Counting": RMSRE per scalar coordinate (paper 000 eq. 19),
σ0 = sqrt(vᵀPv / r) unit weight, ``sigma0_px`` = σ0 · image_sigma_px where that σ is uniform.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from colmap_rig.config import Loss, RefineOptions
from colmap_rig.problem import Problem
from colmap_rig.scene.types import Scene
from colmap_rig.solve.lm import SolveResult
from colmap_rig.solve.loss import RobustLoss
from colmap_rig.stats.diagnosis import null_space_parameters
from colmap_rig.stats.residuals import grouped_rms, grouped_robust, rmsre, sigma0

log = logging.getLogger(__name__)


def unit_weight_sigma0(problem: Problem, image_r: np.ndarray, prior_r: np.ndarray, options: RefineOptions
                       ) -> tuple[float, str]:
    """σ0 = sqrt(vᵀPv / r) of ``problem`` from its whitened residuals at a solution (image (M, 2), prior
    (Q,)), with the IRLS weights of a robust loss, and what it is (for the report)."""
    if Loss(options.solver.loss) == Loss.TRIVIAL:
        vtpv = float(np.sum(image_r ** 2) + np.sum(prior_r ** 2))
        note = "vᵀPv / r with the a-priori weights"
    else:
        loss = RobustLoss.from_pixels(options.solver.loss, options.solver.loss_scale_px, problem.obs_sigma_px)
        _, weights = loss.cost_and_weights(image_r)
        vtpv = float(np.sum(weights[:, None] * image_r ** 2) + np.sum(prior_r ** 2))
        note = f"vᵀPv / r with the final IRLS weights of the {options.solver.loss} loss"
    return sigma0(vtpv, int(problem.counts["redundancy"])), note


def refine_report(rig_scene: Scene, problem: Problem, solution: SolveResult, options: RefineOptions, *,
                  initial_image_residual: np.ndarray) -> dict:
    """The report dict. ``rig_scene``: the result on the grouped rig layout (in unconstrained mode the
    relative orientations implied by the refined images); ``initial_image_residual`` (M, 2) whitened."""
    summary = solution.summary
    image_r, prior_r, in_front = problem.evaluate(solution.state)
    sigma_px = problem.obs_sigma_px
    v_px = -image_r * sigma_px[:, None]
    v0_px = -initial_image_residual * sigma_px[:, None]
    counts = dict(problem.counts)
    redundancy = int(counts["redundancy"])
    s0, sigma0_note = unit_weight_sigma0(problem, image_r, prior_r, options)
    uniform = bool(np.all(sigma_px == sigma_px[0])) if sigma_px.size else False

    lay = rig_scene.layout
    obs_frame = lay.image_frame[problem.obs_image]
    groupings = [(lay.image_sensor[problem.obs_image], lay.num_sensors), (problem.obs_image, rig_scene.num_images),
                 (obs_frame, lay.num_frames), (lay.frame_rig[obs_frame], len(lay.rig_id))]
    by_sensor, by_image, by_exposure, by_rig = (
        _residual_figures(*rms, *robust) for rms, robust in zip(grouped_rms(v_px, groupings),
                                                                 grouped_robust(v_px, groupings)))
    is_ref = lay.sensor_is_ref
    sfr = rig_scene.sensor_from_rig
    q = sfr.quat_wxyz()
    lever = sfr.target_origin_in_source()
    sensors = [{
        "rig_id": int(lay.rig_id[lay.sensor_rig[s]]),
        "camera_id": int(rig_scene.cameras.camera_id[lay.sensor_camera[s]]),
        "name": lay.sensor_name[s],
        "is_reference": bool(is_ref[s]),
        "sensor_from_rig": {"rotation_wxyz": q[s].tolist(), "translation": sfr.translation[s].tolist()},
        "lever_arm": lever[s].tolist(),
        **by_sensor[s],
    } for s in range(lay.num_sensors)]
    rig_ids = lay.rig_id.tolist()
    images = [{"name": name, "sensor": lay.sensor_name[s], "exposure": lay.frame_name[f], **figures}
              for name, s, f, figures in zip(rig_scene.image_name, lay.image_sensor.tolist(), lay.image_frame.tolist(),
                                             by_image)]
    exposures = [{"name": name, "rig_id": rig_ids[r], **figures}
                 for name, r, figures in zip(lay.frame_name, lay.frame_rig.tolist(), by_exposure)]
    rigs = [{"name": f"rig {r}", "rig_id": r, **figures} for r, figures in zip(rig_ids, by_rig)]
    expected = int(problem.expected_rank_deficiency)
    numerical = summary.rank_deficiency
    datum = {
        "datum_defect": int(counts["datum_defect"]),
        "gauge": counts.get("gauge"),
        "expected_rank_deficiency": expected,
        "numerical_rank_deficiency": numerical,     # None: not checked (too large)
        "consistent": None if numerical is None else bool(numerical == expected),
    }
    if numerical is not None and numerical != expected:
        matrix = solution.reduced.matrix
        datum["null_space"] = null_space_parameters(matrix, problem.column_names,
                                                    rtol=options.solver.rank_tolerance) \
            if isinstance(matrix, np.ndarray) else []
        named = "; ".join(", ".join(e["parameters"][:3]) for e in datum["null_space"][:3]) \
            if isinstance(matrix, np.ndarray) else "not named (sparse reduced system)"
        log.warning("the reduced system has numerical rank deficiency %d but the datum leaves %d: "
                    "not determined by the observations: %s", numerical, expected, named)
    return {
        "mode": str(options.mode),
        "counts": {
            "images": int(rig_scene.num_images),
            "exposures": int(lay.num_frames),
            "sensors": int(lay.num_sensors),
            "points": int(len(rig_scene.point_id)),
            "observations": int(counts["observations"]),
            "parameters": int(counts["parameters"]),
            "datum_defect": int(counts["datum_defect"]),
            "redundancy": redundancy,
            "image_points": int(problem.num_observations),
            "gauge": counts.get("gauge"),
        },
        "rmsre_px": rmsre(v_px),
        "initial_rmsre_px": rmsre(v0_px),
        "sigma0": s0,
        "sigma0_px": s0 * float(sigma_px[0]) if uniform else None,
        "sigma0_definition": sigma0_note,
        "image_sigma_px": float(sigma_px[0]) if uniform else None,
        "iterations": int(summary.iterations),
        "termination": {"status": str(summary.status), "message": summary.message,
                        "converged": bool(summary.status.converged)},
        "solver": {
            "initial_cost": summary.initial_cost, "final_cost": summary.final_cost,
            "cost_history": list(summary.cost_history), "linear_solver": str(summary.linear_solver),
            "reduced_unknowns": int(summary.num_columns), "rejected_steps": int(summary.num_rejected_steps),
            "cheirality_rejections": int(summary.num_cheirality_rejections),
            "rank_deficiency": summary.rank_deficiency,
            "loss": str(summary.loss), "loss_scale_px": summary.loss_scale_px,
            "inliers_initial": int(summary.num_inliers_initial), "inliers_final": int(summary.num_inliers_final),
        },
        "datum": datum,
        "behind_camera": {"initial": int(problem.initial_behind_camera),
                          "final": int(np.count_nonzero(~in_front))},
        "sensors": sensors,
        "rigs": rigs,
        "exposures": exposures,
        "images": images,
    }


def _residual_figures(counts: np.ndarray, rms: np.ndarray, median_norm: np.ndarray, mad_sigma: np.ndarray
                      ) -> list[dict]:
    """Per group: its number of observations, residual RMS and the robust figures of
    :func:`grouped_robust` (JSON: None where not finite)."""
    return [{"num_observations": k, "rms_px": _finite(r), "median_residual_px": _finite(m), "mad_sigma_px": _finite(d)}
            for k, r, m, d in zip(counts.tolist(), rms.tolist(), median_norm.tolist(), mad_sigma.tolist())]


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None
