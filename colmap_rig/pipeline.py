"""The whole flow, in order: read → group → average → build → solve → stats → write.

Every CLI subcommand is one function here; the Python API (``colmap_rig.refine``) calls
:func:`refine_scene`. Nothing below this module knows the order of the stages.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from colmap_rig.compiled import blas_threads
from colmap_rig.config import Mode, RefineOptions
from colmap_rig.convergence import converge, false_alarms, inconsistent_rays, input_rows, subset_observations
from colmap_rig.errors import AdjustmentError, InputError
from colmap_rig.geometry.averaging import AveragingResult, average_rig
from colmap_rig.georeference import control_report, georeference
from colmap_rig.indexsets import distinct
from colmap_rig.io import colmap_model, rig_config
from colmap_rig.io.grouping_sources import read_grouping_sources
from colmap_rig.io.cameras_yaml import write_cameras_yaml
from colmap_rig.io.control_files import write_csv
from colmap_rig.io.output import check_output_folder, output_folder
from colmap_rig.jsonio import write_json
from colmap_rig.problem import Problem, build_problem
from colmap_rig.report.figure_data import figure_data, load_figure_data, save_figure_data
from colmap_rig.report.html import write_report_html
from colmap_rig.report.refine_report import refine_report, unit_weight_sigma0
from colmap_rig.scene.grouping import Grouping, group_images
from colmap_rig.scene.types import Scene
from colmap_rig.stages import stage
from colmap_rig.solve.lm import SolveResult, solve
from colmap_rig.problem.intrinsics import calibration_entries, image_groups, write_back_cameras
from colmap_rig.stats.covariance import covariance_report
from colmap_rig.stats.intrinsics import intrinsics_report
from colmap_rig.stats.network import network_report
from colmap_rig.stats.outliers import outlier_report_and_tests, outlier_table, point_tests, rejected_observations
from colmap_rig.stats.points import point_precision_report
from colmap_rig.stats.schur_inverse import SchurInverse

log = logging.getLogger(__name__)

MAX_BEHIND_FRACTION = 0.5   # more image points than this behind their cameras at the start: refused, not adjusted


@dataclass(frozen=True, kw_only=True)
class GroupedScene:
    """A scene regrouped into rigs and exposures, with averaged initial rig poses."""

    scene: Scene
    grouping: Grouping
    averaging: AveragingResult
    report: dict


def group_scene(scene: Scene, options: RefineOptions, *, source: Path | None = None,
                parsed_rig_config: list | None = None) -> GroupedScene:
    """Group images into rigs/exposures and average the relative orientations; apply the
    model-to-rig scale (a similarity about the local origin) when a metric rig config gives it.

    ``parsed_rig_config``: a rig config as COLMAP's JSON list (the Python API), instead of a file.
    """
    t0 = time.perf_counter()
    sources = read_grouping_sources(options.grouping)
    if parsed_rig_config is not None:
        sources["rig_config"] = rig_config.read_rig_config(parsed_rig_config)
    grouping = group_images(scene, options.grouping, **sources)
    t1 = time.perf_counter()
    averaging = average_rig(scene.cam_from_world(), scene.image_posed, grouping.layout, grouping.given,
                            options.averaging, image_name=scene.image_name, source=source)
    t2 = time.perf_counter()
    s = 1.0 if averaging.scale is None else float(averaging.scale)  # poses come back already scaled
    grouped = scene.with_changes(
        cameras=grouping.cameras,
        image_camera=grouping.image_camera,
        layout=grouping.layout,
        sensor_from_rig=averaging.sensor_from_rig,
        rig_from_world=averaging.rig_from_world,
        frame_posed=averaging.frame_posed,
        points_in_world=scene.points_in_world * s,
    )
    report = {
        "grouping": grouping.report,
        "averaging": averaging.report,
        "scale": averaging.scale,
        "timing_s": {"grouping": t1 - t0, "averaging": t2 - t1},
    }
    lay = grouping.layout
    if (all(v is None for v in sources.values()) and lay.num_frames == len(lay.image_frame)
            and Mode(options.mode) != Mode.UNCONSTRAINED):
        warning = (f"no rigs: the model has none and no grouping was given (--rig-config, --frame-pattern or "
                   f"--frame-map), so the {options.mode} adjustment runs on {lay.num_frames} one-image exposures "
                   "and equals an unconstrained one")
        report["warnings"] = [warning]      # logged once by the caller (refinement rounds group again)
    log.info("grouped %d images into %d rigs, %d sensors, %d exposures",
             scene.num_images, len(grouping.layout.rig_id), grouping.layout.num_sensors, grouping.layout.num_frames)
    return GroupedScene(scene=grouped, grouping=grouping, averaging=averaging, report=report)


def _log_warnings(report: dict) -> None:
    for warning in report.get("warnings", []):
        log.warning(warning)


def inspect_model(model: Path, options: RefineOptions) -> dict:
    """``colmap-rig inspect``: counts, grouping and averaging report of a model folder."""
    scene = colmap_model.read_model(model)
    grouped = group_scene(scene, options, source=model)
    _log_warnings(grouped.report)
    return {"model": str(model), "counts": _counts(grouped.scene), **grouped.report}


def group_model(model: Path, out: Path, options: RefineOptions, *, overwrite: bool = False, text: bool = False) -> dict:
    """``colmap-rig group``: write the rig model (averaged rigs, frames, exposure poses), no adjustment,
    plus ``rig_config.json``."""
    scene = colmap_model.read_model(model)
    grouped = group_scene(scene, options, source=model)
    _log_warnings(grouped.report)
    with output_folder(out, overwrite=overwrite, inputs=[model]) as tmp:
        colmap_model.write_model_files(grouped.scene, tmp, text=text)
        rig_config.write_rig_config(tmp / "rig_config.json", grouped.scene.layout, grouped.scene.cameras,
                                    grouped.scene.sensor_from_rig)
    return {"model": str(model), "output": str(out), "counts": _counts(grouped.scene), **grouped.report}


@dataclass(frozen=True, kw_only=True)
class RefineOutcome:
    """The refined scene, its view on the rig layout, the grouped input, the solver's result, the report.

    ``rig_scene`` is the result on the grouped rig layout: the refined scene itself, or in
    unconstrained mode the grouped layout with the relative orientations the refined images imply.
    """

    scene: Scene
    rig_scene: Scene
    input_scene: Scene
    grouped: GroupedScene
    problem: Problem
    solution: SolveResult
    report: dict
    observation_tests: dict | None = None    # stats.outliers.point_tests arrays, when the tests were run


def refine_scene(scene: Scene, options: RefineOptions, *, source: Path | None = None,
                 parsed_rig_config: list | None = None, progress=None) -> RefineOutcome:
    """group → average → build → solve → figures, under the set-aside / re-admission policy of
    :mod:`colmap_rig.convergence` (points behind cameras, runaway points); with ``statistics.reject_outliers`` K, image points
    whose test statistic exceeds K are removed and the block re-adjusted (at most
    ``max_rejection_rounds`` times); ``statistics.outlier_tests`` adds the tests to the report.

    BLAS runs with ``options.solver.blas_threads`` threads throughout, the statistics included: their
    many small products on a second OpenBLAS thread that spin-waits for a busy core took the Maltese
    block's outlier tests from 0.3 s to 3–4 s at a load of 2, and a worker woken by a threaded call
    spins for about 0.1 s after it (S: 90 ms of CPU in a 0.3 s refine)."""
    with blas_threads(options.solver.blas_threads):
        return _refine_scene(scene, options, source=source, parsed_rig_config=parsed_rig_config, progress=progress)


def _refine_scene(scene: Scene, options: RefineOptions, *, source: Path | None, parsed_rig_config: list | None,
                  progress) -> RefineOutcome:
    started = time.perf_counter()
    stats = options.statistics
    removed: list[dict] = []                   # by the χ² tests
    dropped: list[dict] = []                   # after them: inconsistent with the re-triangulated point, or untestable
    touched = np.zeros(0, dtype=np.int64)      # points that lost image points to the χ² tests
    given = scene
    kept = np.arange(len(scene.obs_image))     # rows of ``given`` still in the adjustment
    tested_out = np.zeros(0, dtype=np.int64)   # rows of ``given`` removed by the tests
    spent = _Spent()                           # the seconds of every build and solve of this refine

    def build(s, o):
        return spent.built(build_scene_problem(s, o, source=source, parsed_rig_config=parsed_rig_config))

    def adjust(s, o, start, built):
        return spent.solved(_solve_adjustment(s, o, progress=progress, start=start, built=built or build(s, o),
                                              source=source))

    def report(solved):
        return spent.reported(_adjustment_outcome, solved, source=source)

    def adjust_kept(start):
        return converge(
            given if len(kept) == len(given.obs_image) else subset_observations(given, kept), options,
            build=build, adjust=adjust, report=report, start=start)

    def rejection_rounds(outcome, first: int):
        """χ² rounds, then the rays inconsistent with their re-triangulated points, until neither removes any;
        the outcome, the next round and, when the last round removed nothing, the S⁻¹ products it was tested with."""
        nonlocal kept, tested_out, touched, removed, dropped
        for round_ in range(first, first + stats.max_rejection_rounds):
            scene = outcome.input_scene
            inverse = SchurInverse(outcome.solution)
            tests = point_tests(outcome, alpha=stats.alpha, inverse=inverse)
            rows = rejected_observations(outcome, tests, stats.reject_outliers)
            rows = rows[rows < len(scene.obs_image)]   # the input's image points; marks (added after them) stay
            if rows.size:
                chosen = set(rows.tolist())
                removed += [{"round": round_ + 1, **row} for row in outlier_table(outcome, tests, stats.reject_outliers)
                            if int(outcome.problem.obs_index[row["observation"]]) in chosen]
                touched = np.concatenate([touched, scene.obs_point[rows]])
                log.info("round %d: removing %d image points with a test statistic above %g", round_ + 1, rows.size,
                         stats.reject_outliers)
            else:       # the χ² tests are done: rays that disagree with their robustly re-triangulated points go
                rows, reasons = inconsistent_rays(outcome, distinct(touched), stats.alpha)
                touched = np.zeros(0, dtype=np.int64)
                if rows.size == 0:
                    return outcome, round_ + 1, inverse
                dropped += [{"round": round_ + 1, "image_name": scene.image_name[int(scene.obs_image[r])],
                             "point_id": int(scene.point_id[int(scene.obs_point[r])]), "reason": why}
                            for r, why in zip(rows, reasons)]
                log.info("round %d: removing %d image points inconsistent with their robustly re-triangulated point",
                         round_ + 1, rows.size)
            rows = input_rows(outcome, len(kept))[rows]       # rows of the scene converge was given
            tested_out = np.concatenate([tested_out, kept[rows]])
            kept = np.delete(kept, rows)
            inverse = None                   # not held through the adjustment
            outcome = adjust_kept(outcome.solution.state)
        return outcome, round_ + 1, None

    outcome = adjust_kept(None)
    _log_warnings(outcome.grouped.report)
    inverse = None                       # S⁻¹ and W_pᵀS⁻¹W_p at the solution, for the tests and covariances
    if stats.reject_outliers is not None:
        outcome, rounds, inverse = rejection_rounds(outcome, 0)
        if tested_out.size:    # false alarms: removed by a test, plausible at the solution without them
            back, start = false_alarms(outcome, build(given, options).problem, tested_out, stats.alpha)
            if back.size:      # once: what the rounds then remove again stays out
                log.info("re-admitting %d image points removed by the tests and plausible at the solution", back.size)
                kept = distinct(np.concatenate([kept, back]))
                readmitted = [{"input_row": int(r), "image_name": given.image_name[int(given.obs_image[r])],
                               "point_id": int(given.point_id[int(given.obs_point[r])])} for r in back]
                inverse = None
                outcome, _, inverse = rejection_rounds(adjust_kept(start), rounds)
                outcome.report["outliers_readmitted"] = readmitted
    if stats.variance_components:
        inverse = None
        outcome = _with_variance_components(outcome, options,
                                            readjust=lambda s, o, start: report(adjust(s, o, start, None)))
    t_tests = time.perf_counter()
    inverse = SchurInverse(outcome.solution) if inverse is None else inverse
    if stats.outlier_tests or stats.reject_outliers is not None:
        with stage("outlier tests (redundancy numbers)"):
            outcome.report["outliers"], tests = outlier_report_and_tests(outcome, alpha=stats.alpha,
                                                                         threshold=stats.reject_outliers,
                                                                         inverse=inverse)
        outcome.report["outliers"]["removed"] = removed
        outcome.report["outliers"]["removed_after_tests"] = dropped
        outcome.report["outliers"]["readmitted"] = outcome.report.pop("outliers_readmitted", [])
        outcome = dataclasses.replace(outcome, observation_tests=tests)
    if stats.point_covariances:
        with stage("point covariances"):
            outcome.report["points"], _ = point_precision_report(outcome, inverse=inverse)
    outcome.report["timing_s"] = spent.timing_s(total=time.perf_counter() - started,
                                                statistics=spent.last_report + time.perf_counter() - t_tests)
    return outcome


class _Spent:
    """Seconds spent building and solving over all the adjustments of one refine (the set-aside rounds,
    the outlier-rejection rounds, the variance-component rounds), and drawing up the last one's report,
    for report.json's ``timing_s``."""

    def __init__(self) -> None:
        self.seconds = dict(grouping=0.0, averaging=0.0, build=0.0, solve=0.0)
        self.solve_stages = dict(linearize=0.0, schur=0.0, factorize=0.0, evaluate=0.0)
        self.last_report = 0.0

    def reported(self, report, solved: SolvedAdjustment, **kwargs) -> RefineOutcome:
        t = time.perf_counter()
        outcome = report(solved, **kwargs)
        self.last_report = time.perf_counter() - t
        return outcome

    def built(self, built: BuiltProblem) -> BuiltProblem:
        self.seconds["grouping"] += built.grouped.report["timing_s"]["grouping"]
        self.seconds["averaging"] += built.grouped.report["timing_s"]["averaging"]
        self.seconds["build"] += built.build_s
        return built

    def solved(self, solved: SolvedAdjustment) -> SolvedAdjustment:
        self.seconds["solve"] += solved.solve_s
        timings = solved.solution.summary.timings
        for k in self.solve_stages:
            self.solve_stages[k] += getattr(timings, k)
        return solved

    def timing_s(self, *, total: float, statistics: float) -> dict:
        return {"total": total, **self.seconds, "statistics": statistics, "solve_stages": dict(self.solve_stages)}


def _with_variance_components(outcome: RefineOutcome, options: RefineOptions, *, readjust,
                              rounds: int = 4, tolerance: float = 0.02) -> RefineOutcome:
    """Re-adjust with each sensor's image σ set to its variance-component estimate until every factor
    is within ``tolerance`` of 1 (at most ``rounds`` re-adjustments); the report gains
    ``variance_components`` (the estimates of every round) and its σ0 / covariances use the final σ's.
    ``readjust(scene, options, start)``: the adjustment of ``scene`` with ``options`` from ``start``, reported."""
    from colmap_rig.config import SensorOptions
    from colmap_rig.stats.variance_components import sensor_variance_components

    history = []
    for _ in range(rounds):
        components = sensor_variance_components(outcome)
        history.append(components)
        if all(abs(c["factor"] - 1.0) <= tolerance for c in components if np.isfinite(c["factor"])):
            break
        sensors = dict(options.sensors)
        for c in components:
            if np.isfinite(c["factor"]) and c["factor"] > 0:
                base = sensors.get(c["name"], SensorOptions())
                sensors[c["name"]] = dataclasses.replace(base, image_sigma_px=c["sigma_px"])
        options = dataclasses.replace(options, sensors=sensors)
        log.info("variance components: image σ per sensor %s px; re-adjusting",
                 ", ".join(f"{c['name']} {c['sigma_px']:.3f}" for c in components))
        outcome = readjust(outcome.input_scene, options, outcome.solution.state)
    outcome.report["variance_components"] = {
        "definition": "per sensor ŝ² = Ω/r (Förstner): Ω = Σ w (v/σ)² over its image coordinates, r = Σ of their "
                      "redundancy numbers; σ̂ = ŝ·σ; re-adjusted with σ̂ until every ŝ is within "
                      f"{tolerance:.0%} of 1; σ0 and the covariances of this report use the final σ's",
        "rounds": history, "sensors": history[-1]}
    return outcome


@dataclass(frozen=True, kw_only=True)
class BuiltProblem:
    """A scene grouped, georeferenced and made into a Problem (``build_s``: seconds for the problem)."""

    grouped: GroupedScene
    geo: object
    problem: Problem
    build_s: float


def build_scene_problem(scene: Scene, options: RefineOptions, *, source: Path | None = None,
                        parsed_rig_config: list | None = None) -> BuiltProblem:
    """group → average → georeference → build_problem of ``scene`` (nothing solved)."""
    with stage("grouping and averaging"):
        grouped = group_scene(scene, options, source=source, parsed_rig_config=parsed_rig_config)
    geo = georeference(grouped.scene, options)
    grouped = dataclasses.replace(grouped, scene=geo.scene)
    t1 = time.perf_counter()
    try:
        problem = build_problem(grouped.scene, options, control=geo.control, exposure=geo.exposure,
                                observation_sigma_px=geo.marks_sigma_px)
    except InputError as exc:        # an option that does not fit this model: name the config file
        if exc.path is None and options.source is not None:
            raise InputError(options.source, exc.problem) from None
        raise
    behind = problem.initial_behind_camera
    if behind > MAX_BEHIND_FRACTION * len(problem.obs_image):
        raise InputError(source, f"{behind} of {len(problem.obs_image)} image points are behind their cameras at the "
                                 f"start: poses or points mirrored (world_from_cam given as cam_from_world, a "
                                 f"quaternion convention?); nothing adjusted")
    return BuiltProblem(grouped=grouped, geo=geo, problem=problem, build_s=time.perf_counter() - t1)


@dataclass(frozen=True, kw_only=True)
class SolvedAdjustment:
    """An adjustment solved, its report not drawn up yet (:func:`_adjustment_outcome`): what the convergence
    rounds need of an adjustment that is not the last (its solution and σ0) costs no report.

    ``initial_image_residual`` (M, 2) whitened at the initial values (the input after averaging), None when
    the adjustment started from another state (a later round); ``solve_s``: seconds of the solve."""

    scene: Scene
    built: BuiltProblem
    solution: SolveResult
    options: RefineOptions
    initial_image_residual: np.ndarray | None
    solve_s: float

    @property
    def problem(self) -> Problem:
        return self.built.problem

    @functools.cached_property
    def sigma0(self) -> float:
        """σ0 at the solution, as the report has it."""
        return unit_weight_sigma0(self.problem, *self.problem.residuals(self.solution.state), self.options)[0]


def _solve_adjustment(scene: Scene, options: RefineOptions, *, built: BuiltProblem, source: Path | None, progress,
                      start=None) -> SolvedAdjustment:
    """The adjustment of ``built`` (the problem of ``scene``) from ``start`` (a State of it, e.g. an earlier
    solution) or its initial values, up to the solution (:func:`_adjustment_outcome` draws up its report)."""
    problem = built.problem
    initial = start is None or start is problem.initial_state
    start = problem.initial_state if start is None else start
    image_r, prior_r = problem.residuals(start)
    bad = ~np.isfinite(image_r).all(axis=1)
    if bad.any() or not np.isfinite(prior_r).all():
        raise InputError(source, f"{int(bad.sum())} image residuals and {int((~np.isfinite(prior_r)).sum())} "
                                 f"prior rows are not finite at the start (NaN or infinite coordinates, points at "
                                 f"infinity?): nothing adjusted")
    t2 = time.perf_counter()
    solution = solve(problem, start, options.solver, progress=progress)
    return SolvedAdjustment(scene=scene, built=built, solution=solution, options=options,
                            initial_image_residual=image_r if initial else None,
                            solve_s=time.perf_counter() - t2)


def _adjustment_outcome(solved: SolvedAdjustment, *, source: Path | None) -> RefineOutcome:
    """The refined scene and the report of a solved adjustment (its ``timing_s``: see :class:`_Spent`)."""
    scene, built, solution, options = solved.scene, solved.built, solved.solution, solved.options
    grouped, geo, problem = built.grouped, built.geo, built.problem
    calibrated = problem.intrinsics.adjusted or problem.intrinsics.converted
    try:
        cameras, camera_fits = write_back_cameras(problem.intrinsics, solution.state, grouped.scene.cameras) \
            if calibrated else (grouped.scene.cameras, [])
    except ValueError as exc:        # the camera chain cannot be fitted: the calibration has degenerated
        raise AdjustmentError(f"the adjusted calibration is degenerate ({exc}) after {solution.summary.iterations} "
                              f"iterations ({solution.summary.status.value}): nothing written; start from better "
                              "intrinsics or hold them (refine: [])") from None
    refined = problem.to_scene(solution.state, grouped.scene, cameras=cameras)
    if Mode(options.mode) == Mode.UNCONSTRAINED:
        implied = average_rig(refined.cam_from_world(), refined.image_posed, grouped.scene.layout, None,
                              options.averaging, image_name=refined.image_name, source=source)
        rig_scene = grouped.scene.with_changes(sensor_from_rig=implied.sensor_from_rig,
                                               rig_from_world=implied.rig_from_world,
                                               frame_posed=implied.frame_posed,
                                               points_in_world=refined.points_in_world)
    else:
        rig_scene = refined
    initial_image = solved.initial_image_residual          # the report's initial RMSRE: at the input's values
    if initial_image is None:
        initial_image = problem.residuals(problem.initial_state)[0]
    report = refine_report(rig_scene, problem, solution, options, initial_image_residual=initial_image)
    report.update({k: v for k, v in grouped.report.items() if k not in ("timing_s", "warnings")})
    if grouped.report.get("warnings"):
        report["warnings"] = grouped.report["warnings"] + (report.get("warnings") or [])
    if geo.report:
        report["control"] = control_report(geo, refined, solution.state, problem)
    cams = refined.cameras
    report["network"] = network_report(
        refined.points_in_world, refined.cam_from_world(), problem.obs_image, problem.obs_point, problem.obs_xy,
        rig_scene.layout.image_sensor, rig_scene.layout.sensor_name, cams.width[refined.image_camera],
        cams.height[refined.image_camera])
    outcome = RefineOutcome(scene=refined, rig_scene=rig_scene, input_scene=scene, grouped=grouped,
                            problem=problem, solution=solution, report=report)
    if Mode(options.mode) != Mode.UNCONSTRAINED:       # cheap: 6 right-hand sides per non-reference sensor
        report["covariance"] = covariance_report(outcome)
        for entry, cov in zip(report["sensors"], report["covariance"]["sensors"]):
            entry["sensor_from_rig_std"] = cov["sensor_from_rig_std"]
            entry["lever_arm_std"] = cov["lever_arm_std"]
    if calibrated:
        report["cameras"] = intrinsics_report(outcome)
        report["camera_write_back"] = camera_fits
        if any("image_variant" in c for c in report["cameras"]):
            report.setdefault("warnings", []).append(
                "image-variant intrinsics: cameras.bin holds the block values (all images of a COLMAP camera "
                "share one); the per-group values are in cameras.yaml and report.json")
    return outcome


def refine_model(model: Path, out: Path, options: RefineOptions, *, overwrite: bool = False, text: bool = False,
                 html: bool = True, compare_colmap: bool = False, progress=None, images: Path | None = None,
                 show_images: tuple[str, ...] = (), worst_images: int = 6) -> RefineOutcome:
    """``colmap-rig refine``: read, refine, write the COLMAP model, ``rig_config.json``, ``report.json``
    and (``html``) the self-contained ``report.html`` with its figures; ``compare_colmap`` adds the
    side-by-side comparison with COLMAP's rig bundle adjustment to the report; ``images`` (the image
    folder) adds the residuals drawn on the ``worst_images`` worst images and on ``show_images``."""
    check_output_folder(out, overwrite=overwrite, inputs=[model])     # before any work, not after it
    if images is not None and not Path(images).is_dir():
        raise InputError(images, "image folder not found")
    if images is not None and not html:
        log.warning("--images is ignored without report.html (--no-html)")
    with stage(f"reading {model}"):
        scene = colmap_model.read_model(model)
    outcome = refine_scene(scene, options, source=model, progress=progress)
    outcome.report.update({"input": str(model), "output": str(out)})
    if compare_colmap:
        outcome.report["compare_colmap"] = compare_with_colmap(outcome, options)
    with output_folder(out, overwrite=overwrite, inputs=[model]) as tmp:
        write_refined(outcome, tmp, text=text, html=html, images=images, show_images=show_images,
                      worst_images=worst_images)
    return outcome


def write_refined(outcome: RefineOutcome, folder: Path, *, text: bool = False, html: bool = True,
                  images: Path | None = None, show_images: tuple[str, ...] = (), worst_images: int = 6) -> None:
    """The refined COLMAP model, rig_config.json, report.json (+ cameras.yaml, image_groups.csv, report.html)
    into ``folder``; ``images``: the residuals drawn on the images in report.html (see :func:`refine_model`)."""
    folder.mkdir(parents=True, exist_ok=True)
    with stage(f"writing {folder}"):
        colmap_model.write_model_files(outcome.scene, folder, text=text)
        rs = outcome.rig_scene
        rig_config.write_rig_config(folder / "rig_config.json", rs.layout, rs.cameras, rs.sensor_from_rig)
        write_json(folder / "report.json", outcome.report)
        if "cameras" in outcome.report:
            write_cameras_yaml(folder / "cameras.yaml", calibration_entries(
                outcome.problem.intrinsics, outcome.solution.state, outcome.grouped.scene.cameras))
            groups = image_groups(outcome.problem.intrinsics, outcome.problem.obs_image, outcome.grouped.scene)
            if groups:       # which image is in which group of cameras.yaml's image_values (undistort reads it)
                write_csv(folder / "image_groups.csv", groups)
        data = figure_data(outcome)
        save_figure_data(folder / REPORT_DATA, data)
    if html:
        with stage("drawing report.html"):
            write_report_html(folder / "report.html", outcome.report, data,
                              thumbnails=_thumbnails(data, images, show_images, worst_images))


REPORT_DATA = "report_data.npz"   # the arrays report.html is drawn from, beside report.json


def _thumbnails(data, images: Path | None, show: tuple[str, ...], worst: int):
    """(thumbnails, vector scale) of the residuals on the images, or None without an image folder."""
    if images is None:
        return None
    from colmap_rig.imagetools.thumbnails import residual_thumbnails

    try:
        return residual_thumbnails(data, images, show=tuple(show), worst=worst)
    except ValueError as exc:
        raise InputError(None, str(exc)) from None


def regenerate_report(output: Path, out: Path, *, overwrite: bool = False, images: Path | None = None,
                      show_images: tuple[str, ...] = (), worst_images: int = 6) -> dict:
    """``colmap-rig report``: draw report.html again into a new folder from what ``refine`` saved in
    ``output`` (report.json and report_data.npz), without adjusting anything; ``images`` as in
    :func:`refine_model`."""
    import json

    source = Path(output) / "report.json"
    try:
        report = json.loads(source.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise InputError(source, "not UTF-8 text (is it a colmap-rig refine output?)") from None
    except OSError as exc:
        raise InputError(source, f"cannot read: {exc.strerror} (is {output} a colmap-rig refine output?)") from None
    except json.JSONDecodeError as exc:
        raise InputError(source, f"not JSON: {exc.msg} at line {exc.lineno}") from None
    data = load_figure_data(Path(output) / REPORT_DATA)
    with output_folder(out, overwrite=overwrite, inputs=[Path(output)]) as tmp:
        write_json(tmp / "report.json", report)
        save_figure_data(tmp / REPORT_DATA, data)
        write_report_html(tmp / "report.html", report, data,
                          thumbnails=_thumbnails(data, images, show_images, worst_images))
    return report


def _counts(scene: Scene) -> dict:
    lay = scene.layout
    return {
        "images": int(scene.num_images),
        "registered_images": int(np.count_nonzero(scene.image_posed)),
        "rigs": int(len(lay.rig_id)),
        "sensors": int(lay.num_sensors),
        "exposures": int(lay.num_frames),
        "points": int(len(scene.point_id)),
        "image_points": int(len(scene.obs_image)),
    }


def compare_with_colmap(outcome: RefineOutcome, options: RefineOptions) -> dict:
    """The same input adjusted by pycolmap's rig bundle adjustment with matching options (mode, loss,
    intrinsics fixed, COLMAP's TWO_CAMS_FROM_WORLD gauge, its default tolerances), from the same
    initial values; both solutions evaluated by our problem so that σ0 and RMSRE are computed the
    same way; per-sensor relative orientations side by side."""
    from colmap_rig.geometry import so3
    from colmap_rig.geometry.similarity import fit_similarity
    from colmap_rig.io.colmap_ba import run_colmap_bundle_adjustment

    if outcome.problem.counts["datum_defect"] == 0 or outcome.problem.intrinsics.adjusted:
        raise InputError(None, "compare: COLMAP's rig bundle adjustment is compared on the free network with "
                               "fixed intrinsics; run it without control, exposure priors and cameras")
    mode = Mode(options.mode)
    start = outcome.grouped.scene if mode != Mode.UNCONSTRAINED else outcome.problem.to_scene(
        outcome.problem.initial_state, outcome.grouped.scene)
    adjusted, colmap = run_colmap_bundle_adjustment(
        start, refine_sensor_from_rig=mode == Mode.CONSTRAINED, loss=options.solver.loss,
        loss_scale_px=options.solver.loss_scale_px, tight=False)
    problem = outcome.problem
    theirs = problem.state_from_scene(adjusted)
    ours_fig = _figures_of(problem, outcome.solution.state)
    theirs_fig = _figures_of(problem, theirs)
    if mode == Mode.UNCONSTRAINED:
        implied = average_rig(adjusted.cam_from_world(), adjusted.image_posed, outcome.grouped.scene.layout, None,
                              options.averaging)
        theirs_rig = implied.sensor_from_rig
    else:
        theirs_rig = adjusted.sensor_from_rig
    ours_rig = outcome.rig_scene.sensor_from_rig
    lay = outcome.rig_scene.layout
    angle = so3.angle_between(ours_rig.rotation, theirs_rig.rotation) * (180.0 / np.pi * 3600.0)
    # lever arms depend on the free network's scale, which the two gauges hold differently: compare
    # after the similarity that maps COLMAP's projection centres onto ours
    posed = outcome.scene.image_posed & adjusted.image_posed
    scale = fit_similarity(adjusted.cam_from_world().target_origin_in_source()[posed],
                           outcome.scene.cam_from_world().target_origin_in_source()[posed]).scale
    lever = np.linalg.norm(ours_rig.target_origin_in_source() - scale * theirs_rig.target_origin_in_source(), axis=1)
    return {
        "colmap": {"wall_time_s": colmap.wall_time_s, "iterations": colmap.iterations,
                   "termination": colmap.termination, "initial_cost": colmap.initial_cost,
                   "final_cost": colmap.final_cost, "linear_solver": colmap.linear_solver, **theirs_fig},
        "colmap_rig": {"wall_time_s": outcome.report["timing_s"]["solve"],
                       "iterations": outcome.report["iterations"],
                       "termination": outcome.report["termination"]["message"], **ours_fig},
        "sensors": [{"name": lay.sensor_name[s], "is_reference": bool(lay.sensor_is_ref[s]),
                     "rotation_difference_arcsec": float(angle[s]), "lever_arm_difference": float(lever[s])}
                    for s in range(lay.num_sensors)],
        "similarity_scale": float(scale),
        "definition": "σ0, σ0_px and RMSRE of both solutions evaluated by colmap-rig's residuals (ℓ, p, d as in "
                      "counts); cost = ½Σ‖r‖² in pixels (Ceres' definition); lever arms compared after the "
                      "similarity of COLMAP's projection centres onto ours (the gauges hold the scale "
                      "differently); wall times of the solvers only",
    }


def _figures_of(problem: Problem, state) -> dict:
    """σ0 (unit weight, trivial loss), σ0_px where σ is uniform, RMSRE and ½Σ‖v‖² (px²) of a state."""
    from colmap_rig.stats.residuals import rmsre, sigma0

    image, prior = problem.residuals(state)
    v_px = image * problem.obs_sigma_px[:, None]
    s0 = sigma0(float(np.sum(image ** 2) + np.sum(prior ** 2)), int(problem.counts["redundancy"]))
    uniform = bool(np.all(problem.obs_sigma_px == problem.obs_sigma_px[0]))
    behind = int(np.count_nonzero(~problem.cheirality(state)))
    return {"sigma0": s0, "sigma0_px": s0 * float(problem.obs_sigma_px[0]) if uniform else None,
            "rmsre_px": rmsre(v_px), "cost_px2": 0.5 * float(np.sum(v_px ** 2)), "behind_camera": behind}


def compare_model(model: Path, options: RefineOptions) -> dict:
    """``colmap-rig compare``: colmap-rig and COLMAP's rig bundle adjustment on the same input."""
    scene = colmap_model.read_model(model)
    outcome = refine_scene(scene, options, source=model)
    return {"model": str(model), "mode": str(options.mode), "counts": outcome.report["counts"],
            **compare_with_colmap(outcome, options)}


# ---------------------------------------------------------------- images → SfM → refined rig model


def sfm_camera_options(options: RefineOptions, cameras) -> RefineOptions:
    """The mapper estimated the intrinsics of ``cameras`` (a CameraTable): refine focal length and extra
    parameters by default, as COLMAP's own final BA does (a ``cameras`` section given in the config
    is used as it says)."""
    if options.cameras:
        return options
    from colmap_rig.camera.models import get_model
    from colmap_rig.config import CameraOptions

    basic = {"f", "fx", "fy", "cx", "cy"}
    extra = any(set(get_model(m).param_names) - basic for m in cameras.model)
    return dataclasses.replace(options, cameras=(CameraOptions(camera_id="all",
                                                               refine=("focal", "extra") if extra else ("focal",)),))


def sfm_images(images: Path, out: Path, options: RefineOptions, sfm, *, overwrite: bool = False,
               all_models: bool = False, text: bool = False, html: bool = True, compare_colmap: bool = False,
               progress=None, stage=None, on_image=None) -> dict:
    """``colmap-rig sfm``: pycolmap's SfM on ``images`` (``sfm``: :class:`colmap_rig.io.sfm.SfmOptions`),
    then colmap-rig's adjustment in place of the final one. Writes OUT/database.db, OUT/sparse/<k>
    (pycolmap's models), OUT/refined/ (the largest model refined; ``all_models``: OUT/refined/<k>/ for
    each) and OUT/sfm.json; returns that report. ``stage(name)`` is called as each stage starts,
    ``on_image()`` after each image the mapper registers, ``progress`` per LM iteration."""
    from colmap_rig.io import sfm as sfm_io

    stage = stage or (lambda name: None)
    images = Path(images)
    check_output_folder(out, overwrite=overwrite, inputs=[images])      # before any work
    if not images.is_dir():
        raise InputError(images, "not a folder of images")
    names = sfm_io.image_names(images)
    grouping = options.grouping
    if grouping.rig_config is not None:
        rig_config.read_rig_config(grouping.rig_config)             # our strict check: one clear line
        configs = sfm_io.read_rig_configs(grouping.rig_config)
    else:
        configs = sfm_io.folder_rig_config(names, grouping.ref_sensor)
    clock = sfm_io.Stopwatch()
    report: dict = {"images": str(images), "output": str(out), "num_images": len(names), "sfm": vars(sfm).copy()}
    with output_folder(out, overwrite=overwrite, inputs=[images]) as tmp:
        database, sparse = tmp / "database.db", tmp / "sparse"
        if grouping.rig_config is None and grouping.frame_pattern is None and grouping.frame_map is None:
            # the folder layout is the grouping of the refinement too (the model may come without rigs)
            folders = tmp / "rig_config_folders.json"
            folders.write_text(json.dumps([{"cameras": [
                {"image_prefix": c.image_prefix, **({"ref_sensor": True} if c.ref_sensor else {})}
                for c in configs[0].cameras]}], indent=1))
            report["grouping_from"] = "image folders (one sensor per folder, frames by file name)"
            options = dataclasses.replace(options, grouping=dataclasses.replace(grouping, rig_config=folders))
        stage("feature extraction")
        clock.run("extraction", sfm_io.extract_features, database, images, names, sfm)
        if sfm.use_rigs and not sfm_io.has_all_poses(configs):
            # COLMAP's workflow for unknown rig extrinsics: map without rigs, derive them, map again
            stage("matching (for the rig extrinsics)")
            clock.run("matching_without_rigs", sfm_io.match, database, sfm)
            stage("mapping (for the rig extrinsics)")
            first = clock.run("mapping_without_rigs", sfm_io.incremental_mapping, database, images,
                              tmp / "sparse_without_rigs", dataclasses.replace(sfm, mapper_final_ba="keep"))
            if not first:
                raise InputError(images, "the mapper reconstructed nothing (too few matches?)")
            clock.run("rig_config", sfm_io.apply_rigs, database, configs, first[sfm_io.models_by_size(first)[0]])
            report["rig_extrinsics"] = "derived from a first model without rigs (COLMAP's rig workflow)"
        elif sfm.use_rigs:
            clock.run("rig_config", sfm_io.apply_rigs, database, configs)
            report["rig_extrinsics"] = "from the rig config"
        if "matching_without_rigs" not in clock.times:      # the first pass's matches stay valid
            stage("matching")
            clock.run("matching", sfm_io.match, database, sfm)
        report["database"] = sfm_io.database_counts(database)
        stage("mapping")
        models = clock.run("mapping", sfm_io.incremental_mapping, database, images, sparse, sfm, on_image)
        if not models:
            raise InputError(images, f"the mapper reconstructed nothing ({report['database']['verified_pairs']} "
                                     "verified image pairs)")
        order = sfm_io.models_by_size(models)
        report["models"] = [sfm_io.model_summary(int(k), models[k]) for k in order]
        report["mapper_final_ba"] = sfm_io.final_ba_note(sfm)
        split = sfm_io.exposures_split_across_models(models, configs)
        if split:
            report["exposures_split_across_models"] = split
            log.warning("%d exposures have heads registered in different models (%s%s): each model is adjusted "
                        "with the heads it has", len(split), ", ".join(
                            f"{f} in models {'/'.join(map(str, ks))}" for f, ks in list(split.items())[:3]),
                        ", …" if len(split) > 3 else "")
        chosen = order if all_models else order[:1]
        if len(order) > 1:
            log.warning("the mapper made %d models (%s registered images); %s", len(order),
                        ", ".join(str(m["registered_images"]) for m in report["models"]),
                        "refining each" if all_models else "refining the largest (--all-models: each)")
        report["refined"] = []
        refused = None
        for k in chosen:
            stage(f"adjustment of model {k}")
            rec = models[k]
            scene = colmap_model.scene_from_reconstruction(rec)
            model_options = sfm_camera_options(options, scene.cameras)
            t0 = time.perf_counter()
            try:
                outcome = refine_scene(scene, model_options, source=out / "sparse" / str(k), progress=progress)
            except InputError as exc:        # keep the SfM (minutes of work): only the adjustment is run again
                refused = exc
                report["adjustment_refused"] = {"model": int(k), "error": str(exc)}
                break
            clock.times[f"adjustment_{k}"] = time.perf_counter() - t0
            outcome.report.update({"input": str(out / "sparse" / str(k)), "sfm_model": int(k)})
            if compare_colmap:
                outcome.report["compare_colmap"] = compare_with_colmap(outcome, model_options)
            folder = tmp / "refined" / (str(k) if all_models else "")
            stage(f"report of model {k}")
            write_refined(outcome, folder, text=text, html=html, images=images)   # residuals on the worst images
            report["refined"].append({"model": int(k), "folder": str(out / folder.relative_to(tmp)),
                                      "report": outcome.report})
        report["timing_s"] = clock.times
        write_json(tmp / "sfm.json", {k: v for k, v in report.items() if k != "refined"}
                   | {"refined": [{"model": r["model"], "folder": r["folder"]} for r in report["refined"]]})
    if refused is not None:
        raise InputError(refused.path, f"{refused.problem} (the SfM is kept in {out}: adjust it again with "
                                       f"colmap-rig refine {out / 'sparse' / str(report['adjustment_refused']['model'])} "
                                       "NEW_FOLDER and the options the line says)")
    return report
