"""``colmap-rig demo``: the built-in Maltese-cross block, refined constrained and unconstrained,
compared with its ground truth (per-sensor relative orientations, Helmert object-space errors)."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np

from colmap_rig import pipeline
from colmap_rig.config import GroupingOptions, Mode, RefineOptions
from colmap_rig.geometry import so3
from colmap_rig.geometry.similarity import helmert_rms
from colmap_rig.report.summary import refine_summary
from colmap_rig.scene.types import Scene
from colmap_rig.simulate.block import SimulatedBlock
from colmap_rig.simulate.maltese import simulate_maltese

log = logging.getLogger(__name__)
RAD_TO_ARCSEC = 180.0 / np.pi * 3600.0


def object_space_errors(estimate: Scene, truth: Scene) -> dict:
    """Helmert RMS (paper 000 §5) of points (matched by id) and projection centres (matched by image
    name) of ``estimate`` against ``truth``, in truth units, and the similarity's scale."""
    common_points, ie, it = np.intersect1d(estimate.point_id, truth.point_id, return_indices=True)
    pts_rms, _ = helmert_rms(estimate.points_in_world[ie] + estimate.origin, truth.points_in_world[it] + truth.origin)
    index = {n: i for i, n in enumerate(truth.image_name)}
    ei = np.flatnonzero(estimate.image_posed)
    ti = np.array([index[estimate.image_name[i]] for i in ei])
    c_est = estimate.cam_from_world().target_origin_in_source()[ei] + estimate.origin
    c_true = truth.cam_from_world().target_origin_in_source()[ti] + truth.origin
    ctr_rms, sim = helmert_rms(c_est, c_true)
    return {"points_rms": pts_rms, "centres_rms": ctr_rms, "scale_to_truth": sim.scale,
            "num_points": int(len(common_points)), "num_centres": int(len(ei))}


def relative_orientation_errors(rig_scene: Scene, block: SimulatedBlock, scale_to_truth: float) -> list[dict]:
    """Per sensor of ``rig_scene`` (matched by name): rotation error (arcsec) and lever-arm error
    (truth units, after the Helmert scale) against the simulated truth."""
    names = list(block.layout_truth.sensor_name)
    est, true = rig_scene.sensor_from_rig, block.sensor_from_rig_truth
    lever_est, lever_true = est.target_origin_in_source(), true.target_origin_in_source()
    out = []
    for s, name in enumerate(rig_scene.layout.sensor_name):
        k = names.index(name)
        angle = so3.angle_between(est.rotation[s][None], true.rotation[k][None])[0]
        out.append({"sensor": name, "rotation_arcsec": float(angle * RAD_TO_ARCSEC),
                    "lever_arm_error": float(np.linalg.norm(scale_to_truth * lever_est[s] - lever_true[k]))})
    return out


def run_demo(out: Path, *, noise_px: float = 0.5, seed: int = 0) -> str:
    """Simulate into ``out/block``, refine into ``out/constrained`` and ``out/unconstrained``; return
    the printed summary."""
    out = Path(out)
    block = simulate_maltese(out / "block", noise_px=noise_px, seed=seed, overwrite=True)
    options = RefineOptions(grouping=GroupingOptions(rig_config=out / "block" / "rig_config.json"))
    lines = [f"Maltese-cross block (paper 000 §5.1), image noise σ = {noise_px} px, seed {seed}: {out / 'block'}"]
    errors = {}
    for mode in (Mode.CONSTRAINED, Mode.UNCONSTRAINED):
        outcome = pipeline.refine_model(out / "block" / "model", out / mode.value,
                                        dataclasses.replace(options, mode=mode), overwrite=True)
        errors[mode] = object_space_errors(outcome.scene, block.truth)
        ro = relative_orientation_errors(outcome.rig_scene, block, errors[mode]["scale_to_truth"])
        lines += ["", f"== {mode.value}: {out / mode.value}", refine_summary(outcome.report, truth_errors=ro)]
    lines += ["", "object space vs truth after a 7-parameter Helmert alignment (RMS of 3-D residuals):"]
    for mode, e in errors.items():
        lines.append(f"  {mode.value:<13} points {e['points_rms']:.4f} m · projection centres {e['centres_rms']:.4f} m")
    lines.append("reports: " + " · ".join(str(out / mode.value / "report.html") for mode in errors))
    return "\n".join(lines)
