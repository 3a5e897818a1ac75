"""Hard starts through colmap-rig and through COLMAP's rig bundle adjustment, side by side.

    python scripts/convergence_vs_colmap.py [--seed 1] [--markdown]

Every case is the seeded 5-head generic rig block of ``tests/test_convergence.py`` (12 exposures,
600 points, tracks of 5–10 rays, 0.5 px noise, intrinsics fixed, free network) started from:
exposure poses off by 1°, 3°, 10° (σ per axis) and by 1 %, 5 %, 20 % of the object distance; the
relative orientations off by 2° and 10°; 1 % and 5 % of the points mirrored through the centre of a
camera that sees them (behind it); 10 % of the image points moved by 10–60 px, with Huber at 1 px
(and for colmap-rig ``--reject-outliers 13.8``).

The optimum of a case is colmap-rig's solution from the true values with the same observations and
loss (no rejection). Both solutions, and the optimum, are evaluated by the same function: colmap-rig's
residuals over every image point of the input (a point behind its camera projects through the
clamped depth, as in the adjustment), cost = ½Σρ(‖v‖²) in px² with the case's loss. "cost / optimum"
is that ratio (1.000000 = the optimum). Converged: colmap-rig's termination; COLMAP's Ceres
termination (convergence, not NO_CONVERGENCE or failure) with the solution usable. Iterations:
colmap-rig's over all its adjustments (set-aside rounds and rejection rounds), Ceres' steps tried.
"Image points adjusted": in colmap-rig's final adjustment, of the input's (set-aside points that
came back count; the outlier case's rejected ones do not, and its cost is then not that of the loss'
optimum on all image points, hence the ratio above 1). Time: wall-clock of ``refine_scene`` (grouping, averaging, statistics included) and of COLMAP's
solver call. COLMAP runs with its default tolerances (``tight=False``), on all cores.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from colmap_rig.config import Loss, RefineOptions, SolverOptions, StatisticsOptions  # noqa: E402
from colmap_rig.io.colmap_ba import run_colmap_bundle_adjustment  # noqa: E402
from colmap_rig.pipeline import build_scene_problem, refine_scene  # noqa: E402
from colmap_rig.simulate.generic import generic_block  # noqa: E402
from colmap_rig.solve.loss import RobustLoss  # noqa: E402

SIGMA_PX = 0.5

CASES = [
    ("exposure poses 1°", dict(frame_sigma_deg=1.0), {}),
    ("exposure poses 3°", dict(frame_sigma_deg=3.0), {}),
    ("exposure poses 10°", dict(frame_sigma_deg=10.0), {}),
    ("exposure poses 1 % of distance", dict(frame_sigma_m=0.05), {}),
    ("exposure poses 5 % of distance", dict(frame_sigma_m=0.25), {}),
    ("exposure poses 20 % of distance", dict(frame_sigma_m=1.0), {}),
    ("rig config 2°", dict(relative_sigma_deg=2.0), {}),
    ("rig config 10°", dict(relative_sigma_deg=10.0), {}),
    ("1 % of points behind a camera", {}, dict(mirror=0.01)),
    ("5 % of points behind a camera", {}, dict(mirror=0.05)),
    ("10 % gross outliers, Huber", {}, dict(outliers=0.10)),
]


def make_case(seed: int, perturbation: dict, mirror: float = 0.0, outliers: float = 0.0):
    """The block, its start scene and the observations (the start's obs_xy)."""
    block = generic_block(num_frames_per_rig=12, num_points3D=600, track_length=(5, 10), seed=seed,
                          noise_px=SIGMA_PX, **perturbation)
    scene = block.observed
    rng = np.random.default_rng(seed + 100)
    if mirror:
        pick = rng.choice(len(scene.point_id), max(1, int(mirror * len(scene.point_id))), replace=False)
        first = np.array([np.flatnonzero(scene.obs_point == p)[0] for p in pick])
        centre = scene.cam_from_world().target_origin_in_source()[scene.obs_image[first]]
        points = scene.points_in_world.copy()
        points[pick] = 2.0 * centre - points[pick]
        scene = scene.with_changes(points_in_world=points)
    if outliers:
        bad = rng.choice(len(scene.obs_image), int(outliers * len(scene.obs_image)), replace=False)
        angle, size = rng.uniform(0, 2 * np.pi, len(bad)), rng.uniform(10, 60, len(bad))
        xy = scene.obs_xy.copy()
        xy[bad] += np.column_stack([np.cos(angle), np.sin(angle)]) * size[:, None]
        scene = scene.with_changes(obs_xy=xy)
    return block, scene


def cost_px2(problem, state, loss: Loss) -> tuple[float, int]:
    """½Σρ(‖v‖²) in px² over every image point of ``problem`` (ρ with the case's loss at 1 px) and the
    number of image points behind their camera."""
    image, _, front = problem.evaluate(state)
    v_px = image * problem.obs_sigma_px[:, None]
    value, _ = RobustLoss.from_pixels(loss, 1.0, np.ones(len(v_px))).cost_and_weights(v_px)
    return value, int(np.count_nonzero(~front))


def run_case(name: str, seed: int, perturbation: dict, extra: dict) -> dict:
    block, scene = make_case(seed, perturbation, **extra)
    loss = Loss.HUBER if extra.get("outliers") else Loss.TRIVIAL
    solver = SolverOptions(loss=loss, loss_scale_px=1.0)
    options = RefineOptions(image_sigma_px=SIGMA_PX, solver=solver)
    ours_options = RefineOptions(image_sigma_px=SIGMA_PX, solver=solver,
                                 statistics=StatisticsOptions(reject_outliers=13.8, max_rejection_rounds=10)) \
        if extra.get("outliers") else options
    built = build_scene_problem(scene, options)
    problem = built.problem

    truth_start = block.truth.with_changes(obs_xy=scene.obs_xy)
    optimum = refine_scene(truth_start, options)
    best, _ = cost_px2(problem, optimum.solution.state, loss)

    t0 = time.perf_counter()
    ours = refine_scene(scene, ours_options)
    ours_s = time.perf_counter() - t0
    ours_cost, ours_behind = cost_px2(problem, ours.solution.state, loss)
    conv = ours.report["convergence"]

    adjusted, colmap = run_colmap_bundle_adjustment(built.grouped.scene, loss=loss, loss_scale_px=1.0, tight=False)
    theirs_cost, theirs_behind = cost_px2(problem, problem.state_from_scene(adjusted), loss)
    message = colmap.termination
    colmap_converged = bool(colmap.usable) and "NO_CONVERGENCE" not in message.upper() \
        and "maximum number of iterations" not in message.lower() and "failure" not in message.lower()
    return {
        "case": name,
        "ours_converged": bool(ours.report["termination"]["converged"]), "ours_iterations": conv["iterations_total"],
        "ours_s": ours_s, "ours_ratio": ours_cost / best, "ours_behind": ours_behind,
        "ours_in_adjustment": f"{ours.problem.num_observations}/{problem.num_observations}",
        "colmap_converged": colmap_converged, "colmap_iterations": colmap.iterations, "colmap_s": colmap.wall_time_s,
        "colmap_ratio": theirs_cost / best, "colmap_behind": theirs_behind, "colmap_termination": message,
    }


def table(rows: list[dict]) -> str:
    head = ("| start | colmap-rig converged | iterations | time [s] | cost / optimum | image points adjusted | "
            "COLMAP converged | iterations | time [s] | cost / optimum | behind a camera at the end |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    yes = {True: "yes", False: "**no**"}
    for r in rows:
        lines.append(f"| {r['case']} | {yes[r['ours_converged']]} | {r['ours_iterations']} | {r['ours_s']:.2f} | "
                     f"{r['ours_ratio']:.6f} | {r['ours_in_adjustment']} | {yes[r['colmap_converged']]} | "
                     f"{r['colmap_iterations']} | {r['colmap_s']:.2f} | {r['colmap_ratio']:.6g} | "
                     f"{r['ours_behind']} / {r['colmap_behind']} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    rows = []
    for name, perturbation, extra in CASES:
        rows.append(run_case(name, args.seed, perturbation, extra))
        print(f"{name}: done ({rows[-1]['colmap_termination']})", file=sys.stderr)
    print(table(rows))
    return rows


if __name__ == "__main__":
    main()
