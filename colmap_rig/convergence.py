"""Convergence from real starts: observations whose point is behind its camera or runs away are set
aside, the block converges without them, their points are re-triangulated robustly from the adjusted
poses and the observations that are then plausible come back (docs/convergence.md).

Why: an observation whose point is already behind its camera is projected through the clamped depth
of the pinhole module (a mirrored residual); LM's step test only stops observations from *newly*
going behind, so such observations stay in the cost, their cost rises without bound where the
point's depth would cross 0, and moving the point away lowers it: the solver walks those points to
10⁸ m and they bend the rest of the block. Out of the cost, they cannot.

The rounds, at most ``_MAX_ROUNDS`` adjustments:

1. set aside every image observation whose point is behind its camera at the start of the round,
   and the other observations of those points (a point behind one of its cameras is misplaced: its
   other residuals are gross too);
2. adjust the block on the observations left (ℓ, p and the redundancy are those of that problem);
3. set aside the observations of points that ran away (farther from the block centre than
   ``_RUNAWAY_RADII`` block radii, or with a largest intersection angle below
   ``_RUNAWAY_ANGLE_DEG``) and adjust again;
4. re-triangulate the points with set-aside observations from all their rays under the adjusted
   poses and intrinsics (``triangulate_robust``, inlier bound = the plausibility bound below), keeping
   for each point the position (adjusted or re-triangulated) under which more of its observations
   are plausible;
5. re-admit the set-aside observations that are then plausible: point in front of the camera and
   whitened residual ‖v‖/σ ≤ √χ²₂(1 − α) · max(σ̂0, 1) (σ̂0 of the last adjustment, α
   ``READMIT_ALPHA`` = 1e-6: 5.26); next round.

What cannot come back is finally excluded with its reason. When everything comes back, the last
adjustment is the problem of the whole scene, started from a converged state: ℓ, the redundancy and
the optimum are those of an adjustment that had set nothing aside.
"""

from __future__ import annotations

import logging
from collections import Counter
from typing import Callable, NamedTuple

import numpy as np

from colmap_rig.config import RefineOptions
from colmap_rig.geometry.triangulation import max_intersection_angle, triangulate_robust
from colmap_rig.indexsets import distinct, member, without
from colmap_rig.problem import Problem
from colmap_rig.problem.state import State
from colmap_rig.scene.types import Scene

log = logging.getLogger(__name__)

_MAX_ROUNDS = 5             # adjustments (set-aside / re-admission rounds), the runaway re-adjustments included
_RUNAWAY_RADII = 100.0      # a point this many block radii from the block centre has run away
_RUNAWAY_ANGLE_DEG = 1e-3   # ... or one whose rays meet at less than this
_ANGLE_CHECK_RADII = 10.0   # the angle is checked beyond this many radii only (all pairs of rays: Σ k²/2)
_START_BOUND_MEDIANS = 3.0  # --retriangulate: inlier bound = this × the median residual of the linear points
# the bound for re-admission: what is set aside here is suspected of a bad start, not of being an outlier
# (the outlier tests judge that); at α = 0.001 one good image point in a thousand stays out (measured: 1 of
# 354 set aside on a convergent block, 2.23 px against a bound of 1.87 px at σ 0.5 px); α = 1e-6: 5.26 σ
READMIT_ALPHA = 1e-6

# why an observation is set aside or finally excluded
BEHIND_AT_START = "behind_camera_at_start"
POINT_BEHIND = "point_behind_another_camera_at_start"
RUNAWAY = "point_ran_away"
STILL_BEHIND = "behind_camera_after_retriangulation"
IMPLAUSIBLE = "residual_above_bound"
NOT_TRIANGULABLE = "point_not_triangulable"
RAN_AWAY_AGAIN = "point_ran_away_after_readmission"
ROUNDS_EXHAUSTED = "rounds_exhausted"
# why an image point goes after the outlier tests
INCONSISTENT = "inconsistent_with_robustly_retriangulated_point"
UNTESTABLE = "track_thinned_to_two_exposures"


def plausibility_factor(alpha: float) -> float:
    """√χ²₂(1 − α): the bound on ‖v‖/σ of an observation that may come back (times max(σ̂0, 1))."""
    return float(np.sqrt(-2.0 * np.log(alpha)))       # χ²₂: sf(x) = exp(−x/2)


def _state_with_points(state: State, points: np.ndarray) -> State:
    return State(sensor_from_rig=state.sensor_from_rig, rig_from_world=state.rig_from_world, points=points,
                 intrinsics=state.intrinsics, intrinsics_delta=state.intrinsics_delta)


def retriangulate(problem: Problem, state: State, point_index: np.ndarray, bound_px: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Robust triangulation of the points ``point_index`` (K,) from all their observations in
    ``problem`` under the poses and intrinsics of ``state``; ``bound_px`` (M,) inlier bound per
    observation in pixels -> points (K, 3) (NaN where not ok) and ok (K,)."""
    local = np.full(len(state.points), -1)
    local[point_index] = np.arange(len(point_index))
    rows = np.flatnonzero(local[problem.obs_point] >= 0)
    rays, per_px = problem.observation_rays(state, rows)
    cam = problem.cam_from_world(state)[problem.obs_image[rows]]
    points, ok, _ = triangulate_robust(cam, rays, local[problem.obs_point[rows]], len(point_index),
                                       bound_px[rows] * per_px)
    return points, ok


def retriangulate_all(problem: Problem, state: State, alpha: float) -> tuple[State, dict]:
    """``--retriangulate``: every free point robustly re-triangulated from the poses and intrinsics of
    ``state``; the inlier bound is max(√χ²₂(1 − α)·σ, 3 × the median residual of the linearly
    triangulated points) per observation, so that it follows how far the start is from the optimum."""
    from colmap_rig.geometry.triangulation import triangulate_rays

    free = np.flatnonzero(problem.point_free)
    rays, _ = problem.observation_rays(state)
    cam = problem.cam_from_world(state)[problem.obs_image]
    local = np.full(len(state.points), -1)
    local[free] = np.arange(len(free))
    rows = np.flatnonzero(local[problem.obs_point] >= 0)
    linear, ok_linear = triangulate_rays(cam[rows], rays[rows], local[problem.obs_point[rows]], len(free),
                                         min_angle_deg=0.0)
    trial = state.points.copy()
    trial[free[ok_linear]] = linear[ok_linear]
    image, _, front = problem.evaluate(_state_with_points(state, trial))
    norm_px = np.linalg.norm(image, axis=1) * problem.obs_sigma_px
    usable = front & np.isfinite(norm_px)
    median = float(np.median(norm_px[usable])) if usable.any() else 0.0
    bound_px = np.maximum(plausibility_factor(alpha) * problem.obs_sigma_px, _START_BOUND_MEDIANS * median)
    points, ok = retriangulate(problem, state, free, bound_px)
    new = state.points.copy()
    new[free[ok]] = points[ok]
    info = {"points": int(len(free)), "triangulated": int(np.count_nonzero(ok)),
            "kept_as_given": int(np.count_nonzero(~ok)), "inlier_bound_px": float(np.median(bound_px)),
            "linear_median_residual_px": median}
    log.info("re-triangulated %d of %d points robustly (inlier bound %.3g px); %d kept as given",
             info["triangulated"], info["points"], info["inlier_bound_px"], info["kept_as_given"])
    return _state_with_points(state, new), info


def runaway_points(problem: Problem, state: State, in_cost: np.ndarray) -> np.ndarray:
    """(P,) bool: free points farther than ``_RUNAWAY_RADII`` block radii from the block centre, or
    farther than ``_ANGLE_CHECK_RADII`` whose in-cost rays (``in_cost`` (M,) bool) meet at less than
    ``_RUNAWAY_ANGLE_DEG``.

    Block centre: the median projection centre; radius: the larger of the 90th percentile of the
    centres' distances from it and the median distance of the points."""
    all_centres = problem.cam_from_world(state).target_origin_in_source()
    centres = all_centres[distinct(problem.obs_image)]
    centre = np.median(centres, axis=0)
    seen = np.zeros(len(state.points), dtype=bool)
    seen[problem.obs_point[in_cost]] = True
    seen &= problem.point_free
    if not seen.any():
        return seen
    distance = np.linalg.norm(state.points - centre, axis=1)
    radius = max(float(np.percentile(np.linalg.norm(centres - centre, axis=1), 90)),
                 float(np.median(distance[seen])), np.finfo(float).tiny)
    far = ~(distance <= _RUNAWAY_RADII * radius)
    flat = np.zeros_like(far)
    distant = seen & ~far & ~(distance <= _ANGLE_CHECK_RADII * radius)     # only these can meet at ~0°
    rows = np.flatnonzero(in_cost & distant[problem.obs_point])
    if rows.size:
        direction = state.points[problem.obs_point[rows]] - all_centres[problem.obs_image[rows]]
        direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-300)
        angle = max_intersection_angle(direction, problem.obs_point[rows], len(state.points))
        flat = distant & (angle < np.deg2rad(_RUNAWAY_ANGLE_DEG))
    return seen & (far | flat)


def subset_observations(scene: Scene, rows: np.ndarray) -> Scene:
    """``scene`` with only the observation rows ``rows``."""
    return scene.with_changes(obs_image=scene.obs_image[rows], obs_point=scene.obs_point[rows],
                              obs_keypoint=scene.obs_keypoint[rows], obs_xy=scene.obs_xy[rows])


def converge(scene: Scene, options: RefineOptions, *, build: Callable, adjust: Callable, report: Callable,
             start: State | None = None):
    """Adjust ``scene`` under the set-aside / re-admission policy (module docstring), from ``start`` (a
    state of this scene's problems, e.g. the solution of an earlier outlier-rejection round) or the
    scene's own values (robustly re-triangulated first with ``options.retriangulate``).

    build(scene, options) -> BuiltProblem; adjust(scene, options, start, built) -> a solved adjustment
    (``.solution``, ``.problem``, ``.sigma0``; ``built`` may be None); report(solved) -> its RefineOutcome,
    drawn up for the last adjustment only (the rounds before it need their solution and σ0).
    Returns the last adjustment's RefineOutcome with ``report["convergence"]`` (docs/report.md).
    """
    full = build(scene, options)
    problem = full.problem
    state = problem.initial_state if start is None else start
    convergence: dict = {"stages": [], "retriangulated_at_start": None}
    stages = convergence["stages"]
    if options.retriangulate and start is None:
        state, convergence["retriangulated_at_start"] = retriangulate_all(problem, state, READMIT_ALPHA)
        stages.append({"stage": "retriangulate_all", **convergence["retriangulated_at_start"]})
    M = problem.num_observations
    own = problem.obs_index < len(scene.obs_image)      # the input's image points (marks are never set aside)
    aside = np.zeros(M, dtype=bool)
    reason = np.full(M, "", dtype=object)
    ever_readmitted = np.zeros(len(state.points), dtype=bool)
    factor = plausibility_factor(READMIT_ALPHA)
    rounds = iterations = 0
    solved = adjusted = None      # the last adjustment and its stage

    def set_aside(rows: np.ndarray, why: str, round_: int) -> None:
        aside[rows] = True
        reason[rows] = why
        stages.append({"stage": "set_aside", "round": round_, "reason": why, "observations": int(rows.size),
                       "points": int(distinct(problem.obs_point[rows]).size)})
        log.info("round %d: %d observations of %d points set aside (%s)", round_, rows.size,
                 stages[-1]["points"], why)

    def run(round_: int):
        nonlocal solved, adjusted, state, iterations, rounds
        if solved is not None:      # not the last adjustment: its σ0 from its residuals, without a report
            adjusted["sigma0"] = float(solved.sigma0)
        rounds += 1
        keep = without(len(scene.obs_image), problem.obs_index[aside])
        solved = None       # the last adjustment's problem and normal blocks: freed before the next is built
        solved = adjust(scene, options, state, full) if not aside.any() else \
            adjust(subset_observations(scene, keep), options, state, None)
        state = solved.solution.state
        summary = solved.solution.summary
        iterations += summary.iterations
        adjusted = {"stage": "adjust", "round": round_, "observations_in_cost": int(M - aside.sum()),
                    "iterations": int(summary.iterations), "status": summary.status.value,
                    "final_cost": float(summary.final_cost), "sigma0": None}     # σ0: below, or from the report
        stages.append(adjusted)

    round_ = 1
    while True:
        behind = own & ~aside & ~problem.cheirality(state)
        if behind.any():       # the point is inconsistent: all its observations go, the behind ones first
            set_aside(np.flatnonzero(behind), BEHIND_AT_START, round_)
            others = np.flatnonzero(own & ~aside & member(problem.obs_point, problem.obs_point[behind]))
            if others.size:
                set_aside(others, POINT_BEHIND, round_)
        run(round_)
        ran = runaway_points(problem, state, ~aside)
        rows = np.flatnonzero(own & ~aside & ran[problem.obs_point])
        if rows.size and rounds < _MAX_ROUNDS:        # (the last adjustment keeps what it holds)
            again = ever_readmitted[problem.obs_point[rows]]
            set_aside(rows[~again], RUNAWAY, round_)
            if again.any():
                set_aside(rows[again], RAN_AWAY_AGAIN, round_)
            run(round_)
        if not aside.any() or rounds >= _MAX_ROUNDS:
            break
        readmit = _readmission(problem, state, solved.sigma0, aside, reason, factor, ever_readmitted, round_, stages)
        state = _state_with_points(state, readmit.points)
        if readmit.rows.size == 0:
            break
        aside[readmit.rows] = False
        reason[readmit.rows] = ""
        ever_readmitted[problem.obs_point[readmit.rows]] = True
        round_ += 1
    outcome = report(solved)
    solved = None
    adjusted["sigma0"] = float(outcome.report["sigma0"])
    _final_reasons(problem, state, outcome.report["sigma0"], aside, reason, factor)
    convergence.update(_summary(problem, scene, full, outcome, aside, reason, stages, iterations, factor))
    outcome.report["convergence"] = convergence
    outcome.report.setdefault("behind_camera", {})["initial"] = int(problem.initial_behind_camera)   # the input's
    return outcome


def input_rows(outcome, num_rows: int) -> np.ndarray:
    """Rows (of the ``num_rows`` observations of the scene :func:`converge` was given) that
    ``outcome.input_scene`` holds, in its order: all but the finally excluded ones."""
    excluded = [e["observation"] for e in outcome.report["convergence"]["excluded"]]
    return without(num_rows, excluded)


class _Readmission(NamedTuple):
    rows: np.ndarray      # (K,) problem rows that come back
    points: np.ndarray    # (P, 3) the points, re-triangulated where that made more image points plausible


def _plausible(problem: Problem, state: State, factor: float, sigma0: float) -> tuple[np.ndarray, np.ndarray]:
    """(M,) bool plausible (in front, ‖v‖/σ within the bound) and (M,) ‖v‖ in px."""
    image, _, front = problem.evaluate(state)
    norm = np.linalg.norm(image, axis=1)
    ok = front & (norm <= factor * max(sigma0, 1.0))
    return ok, norm * problem.obs_sigma_px


def best_positions(problem: Problem, state: State, points: np.ndarray, factor: float, sigma0: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Re-triangulate ``points`` (K,) robustly from all their observations in ``problem`` (inlier bound
    ``factor``·max(σ0, 1)·σ) and keep, per point, the position — as in ``state`` or re-triangulated —
    under which more of its observations are plausible. Returns all points (P, 3), plausible (M,) bool
    under them, ok (K,) (triangulated) and the points moved (indices)."""
    bound_px = factor * max(sigma0, 1.0) * problem.obs_sigma_px
    new, ok = retriangulate(problem, state, points, bound_px) if points.size else \
        (np.zeros((0, 3)), np.zeros(0, dtype=bool))
    trial = state.points.copy()
    trial[points[ok]] = new[ok]
    now, _ = _plausible(problem, state, factor, sigma0)
    then, _ = _plausible(problem, _state_with_points(state, trial), factor, sigma0)
    P = len(state.points)
    better = np.bincount(problem.obs_point[then], minlength=P) > np.bincount(problem.obs_point[now], minlength=P)
    moved = points[ok & better[points]]
    out = state.points.copy()
    out[moved] = trial[moved]
    return out, np.where(member(problem.obs_point, moved), then, now), ok, moved


def _readmission(problem: Problem, state: State, sigma0: float, aside: np.ndarray, reason: np.ndarray,
                 factor: float, ever_readmitted: np.ndarray, round_: int, stages: list) -> _Readmission:
    """Re-triangulate the points with set-aside observations at the solution ``state`` (σ0 ``sigma0``); the
    rows that may come back and the points."""
    sigma0 = float(sigma0)
    candidates = aside & (reason != RAN_AWAY_AGAIN)
    points_aside = distinct(problem.obs_point[candidates])
    bound_px = factor * max(sigma0, 1.0) * problem.obs_sigma_px
    points, plausible, ok, moved = best_positions(problem, state, points_aside, factor, sigma0)
    rows = np.flatnonzero(candidates & plausible)
    stages.append({"stage": "retriangulate", "round": round_, "points": int(points_aside.size),
                   "triangulated": int(np.count_nonzero(ok)), "moved": int(moved.size),
                   "inlier_bound_px": float(np.median(bound_px))})
    stages.append({"stage": "readmit", "round": round_, "observations": int(rows.size),
                   "points": int(distinct(problem.obs_point[rows]).size),
                   "still_aside": int(np.count_nonzero(aside) - rows.size)})
    log.info("round %d: %d points re-triangulated (%d moved), %d of %d set-aside observations re-admitted",
             round_, int(np.count_nonzero(ok)), moved.size, rows.size, int(np.count_nonzero(aside)))
    return _Readmission(rows, points)


def _final_reasons(problem: Problem, state: State, sigma0: float, aside: np.ndarray, reason: np.ndarray,
                   factor: float) -> None:
    """Why each observation still set aside is excluded, at the final state (σ0 of the last adjustment)."""
    if not aside.any():
        return
    image, _, front = problem.evaluate(state)
    norm = np.linalg.norm(image, axis=1)
    rows = np.flatnonzero(aside & (reason != RAN_AWAY_AGAIN))
    finite = np.all(np.isfinite(state.points), axis=1)[problem.obs_point[rows]]
    bound = factor * max(float(sigma0), 1.0)
    reason[rows] = np.where(~finite | ~np.isfinite(norm[rows]), NOT_TRIANGULABLE,
                            np.where(~front[rows], STILL_BEHIND,
                                     np.where(norm[rows] > bound, IMPLAUSIBLE, ROUNDS_EXHAUSTED)))


def _summary(problem: Problem, scene: Scene, full, outcome, aside: np.ndarray, reason: np.ndarray, stages: list,
             iterations: int, factor: float) -> dict:
    """The convergence section of report.json (docs/report.md)."""
    rows = np.flatnonzero(aside)
    if rows.size:
        image, _, _ = problem.evaluate(outcome.solution.state)
        norm_px = np.linalg.norm(image, axis=1) * problem.obs_sigma_px
    grouped = full.grouped.scene
    excluded = [{"observation": int(problem.obs_index[m]), "image": grouped.image_name[problem.obs_image[m]],
                 "point3D_id": int(grouped.point_id[problem.obs_point[m]]), "reason": str(reason[m]),
                 "residual_px": float(norm_px[m]) if np.isfinite(norm_px[m]) else None} for m in rows]
    set_aside = sum(s["observations"] for s in stages if s["stage"] == "set_aside")
    readmitted = sum(s["observations"] for s in stages if s["stage"] == "readmit")
    return {
        "policy": "observations whose point is behind its camera at the start of an adjustment, or whose point "
                  f"ran away (> {_RUNAWAY_RADII:g} block radii, intersection angle < {_RUNAWAY_ANGLE_DEG:g}°), "
                  "are set aside; their points re-triangulated robustly from the adjusted poses; observations "
                  f"in front with ‖v‖/σ ≤ {factor:.3f}·max(σ0, 1) re-admitted (docs/convergence.md)",
        "plausibility_factor": factor,
        "adjustments": sum(1 for s in stages if s["stage"] == "adjust"),
        "iterations_total": int(iterations),
        "observations": {"image_points_total": int(problem.num_observations),
                         "image_points_adjusted": int(outcome.problem.num_observations),
                         "set_aside": int(set_aside), "readmitted": int(readmitted), "excluded": int(rows.size)},
        "excluded_by_reason": dict(Counter(str(reason[m]) for m in rows)),
        "excluded": excluded,
    }


def inconsistent_rays(outcome, thinned: np.ndarray, alpha: float) -> tuple[np.ndarray, list[str]]:
    """Observation rows of ``outcome.input_scene`` (the input's image points) that the robust
    re-triangulation of their point at the solution does not accept — outlier rays left in tracks whose
    redundancy is too low for the χ² test (e.g. two outliers in a track of four) — and those of the
    points ``thinned`` (indices) by the tests down to rays from two exposures (nothing can test an error
    along the epipolar line there: measured, one such point of a 600-point block doubled its Helmert RMS).
    Returns the rows and their reasons (``INCONSISTENT``, ``UNTESTABLE``)."""
    problem, state = outcome.problem, outcome.solution.state
    points = distinct(problem.obs_point)
    factor, sigma0 = plausibility_factor(alpha), float(outcome.report["sigma0"])
    new, ok = retriangulate(problem, state, points, factor * max(sigma0, 1.0) * problem.obs_sigma_px)
    trial = state.points.copy()
    trial[points[ok]] = new[ok]
    plausible, _ = _plausible(problem, _state_with_points(state, trial), factor, sigma0)
    pairs = distinct(problem.obs_point * (int(problem.obs_frame.max()) + 1) + problem.obs_frame)
    exposures = np.bincount(pairs // (int(problem.obs_frame.max()) + 1), minlength=len(state.points))
    thinned = distinct(thinned[member(thinned, points)])
    short = thinned[exposures[thinned] < 3]     # rays from two exposures: an error along the epipolar line is invisible
    inconsistent = member(problem.obs_point, points[ok]) & ~plausible
    untestable = member(problem.obs_point, short) & ~inconsistent
    rows = problem.obs_index[inconsistent | untestable]
    why = np.where(inconsistent, INCONSISTENT, UNTESTABLE)[inconsistent | untestable]
    own = rows < len(outcome.input_scene.obs_image)
    return rows[own], [str(w) for w in why[own]]


def false_alarms(outcome, problem: Problem, removed_rows: np.ndarray, alpha: float) -> tuple[np.ndarray, State]:
    """Rows (of the scene ``problem`` was built on, which holds every row of ``outcome``'s scene and the
    ``removed_rows``) removed by the outlier tests that are plausible at ``outcome``'s solution: in
    front, ‖v‖/σ ≤ √χ²₂(1 − α)·max(σ̂0, 1) at the adjusted or the robustly re-triangulated point
    (``best_positions``: a weak point moves when it loses a ray), and their point kept by ≥ 2 other image
    points. At α = 0.001 a few in a thousand good image points fail a test in
    some round; each one lost weakens its point (measured: one point of a 600-point block, left with
    rays from two exposures, tripled the block's Helmert RMS)."""
    state = outcome.solution.state
    factor = plausibility_factor(alpha)
    removed = member(problem.obs_index, removed_rows)
    points = distinct(problem.obs_point[removed])
    positions, plausible, _, _ = best_positions(problem, state, points, factor, float(outcome.report["sigma0"]))
    support = np.bincount(outcome.problem.obs_point, minlength=len(state.points))
    rows = np.flatnonzero(removed & plausible & (support[problem.obs_point] >= 2))
    return np.sort(problem.obs_index[rows]), _state_with_points(state, positions)
