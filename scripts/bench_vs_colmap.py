"""Benchmark: colmap-rig's refinement against COLMAP's rig bundle adjustment on the same inputs.

    python scripts/bench_vs_colmap.py [--problems S,M,L,street,maltese,sfm] [--repeats 3] [--seed 0]
                                      [--json out.json] [--profile L] [--cli] [--ttc]

Problems (seeded synthetic blocks, every input a rig model: rigs, sensors, frames):
  S, M, L   generic 5-head rigs from ``pycolmap.synthesize_dataset`` (20/80/300 exposures), pruned
            tracks, 3-axis perturbations, 0.5 px noise (``colmap_rig.simulate.generic``);
  sfm       the size of a real SfM block: the generic 5-head rig, 32 exposures (160 images) and
            150 000 points, ≈ 750 000 image points (track length 2–8);
  street    the forward-moving 6-head street rig; maltese  the 5-head Maltese-cross block. Both are
            simulated unconstrained and grouped into their rig (``--frame-pattern sensor/frame``)
            with averaged relative orientations, so that COLMAP gets a rig model too.

Ours: ``colmap_rig.refine(reconstruction)`` with default options (grouping from the model's rigs,
averaging and adjustment included). COLMAP: ``pycolmap.bundle_adjustment(reconstruction,
BundleAdjustmentOptions())`` with the intrinsics fixed (all cores, its default tolerances), through
``colmap_rig.io.colmap_ba.run_colmap_bundle_adjustment(..., defaults=True)``.

Wall time: in this process, ours and COLMAP alternating, ``--repeats`` times each on fresh copies of
the same input; the median is reported. Before the first problem both run once, untimed, on S
(:func:`warm_up`): the first call in a process pays once-only costs (ours: the solver's and the
statistics' imports, OpenMP's threads, threadpoolctl's look at the BLAS libraries: 20–25 ms on S),
which would otherwise fall on whichever problem comes first. "ratio" is the ratio of the two medians,
"paired" the median of the repeats' own ratios (each run of ours and the COLMAP run right after it):
the machine's speed drifts over seconds (COLMAP's time on S moved between 0.25 and 0.45 s); a drift
between two pairs moves the first, only one within a pair moves the second. Ours is timed around
``refine`` (Reconstruction in → Reconstruction out, conversions included); COLMAP around
``pycolmap.bundle_adjustment`` only.
Final cost: Ceres' ½Σ‖r‖² (pixels) of both outputs, evaluated by the same function with COLMAP's own
camera models (``colmap_ba.colmap_cost``), both over the observations COLMAP's output holds
(``ColmapBAResult.kept_observations``). Relative cost difference = (ours − COLMAP) / COLMAP.
``pycolmap.bundle_adjustment`` first deletes the observations with negative depth, then the points
this leaves seen once; such a point is not adjusted by COLMAP and would add its stale residuals to
COLMAP's side (sfm at seed 0: one point with track length 2, one observation at depth −2.5, 1 762 px²
of 132 900). A footnote under the table counts what COLMAP dropped and gives our cost over every
observation.
Peak memory: a fresh child process per method and problem reads the model from disk and runs
the method once; its peak resident set ``VmHWM`` from /proc/self/status is reported (MiB), which
sees C++ allocations (tracemalloc does not). The resident set just before the run (imports +
input) is printed as "base" so that the method's own share is peak − base.

``--cli``: the whole command as a user runs it instead, each in a fresh process, alternating,
``--repeats`` times: ``colmap-rig refine MODEL OUT`` (default options and report: report.json,
report.html with its figures, outlier tests, point covariances; imports included) against a plain
pycolmap script (``_PYCOLMAP_SCRIPT``: read the model, ``pycolmap.bundle_adjustment`` with its
defaults and the intrinsics fixed, write the model). Median wall time and peak resident set
(``ru_maxrss`` of the child) of each, and our solve time from report.json. The package is
byte-compiled first (``compileall``), as ``pip install`` leaves it.

``--ttc``: time to convergence instead (issue 12: ours below Ceres' own time-to-convergence on S, M, L).
COLMAP's default adjustment is run as ``pycolmap.bundle_adjustment`` runs it (negative-depth
observations filtered, every registered image, gauge TWO_CAMS_FROM_WORLD,
``pycolmap.create_default_bundle_adjuster(BundleAdjustmentOptions())`` with the intrinsics fixed),
but with Ceres' per-iteration log on (``logging_type PER_MINIMIZER_ITERATION``,
``minimizer_progress_to_stdout``; pycolmap 4.2.1 binds no iteration callback and its solver summary
carries no iteration list), read from file descriptor 1. Ceres' time to convergence is the
``total_time`` (Ceres' ``cumulative_time_in_seconds``: from the start of ``Solve``, preprocessing
included, COLMAP's building of the problem not) of the first iteration whose cost is within 1e-6
(relative) of Ceres' final cost ½Σ‖r‖² (trivial loss, pixels; ``summary.final_cost``). The
distance to the final cost is the sum of the later successful steps' ``cost_change``
(``tr_ratio`` > ``min_relative_decrease``), which the log prints to 3 digits (its cost column has
only 7). Ours: the wall time of the whole ``colmap_rig.refine`` (as in the main table), and the time
from its start to the first accepted LM iteration of its last solve within 1e-6 of that solve's final
cost (``progress`` callback). Medians of ``--repeats`` alternating runs.

Threads: COLMAP uses all cores (Ceres num_threads −1). Ours runs with its defaults: the compiled
loops (C, OpenMP) use all cores (COLMAP_RIG_NUM_THREADS to change), the solver limits BLAS to
``SolverOptions.blas_threads`` (1) itself; the rest of numpy uses its default unless
OPENBLAS_NUM_THREADS / OMP_NUM_THREADS are set in the environment (inherited by the children; these
also reach pycolmap's statically linked BLAS/OpenMP). The header line prints what was in effect and
the load average at the start.
"""

from __future__ import annotations

import argparse
import compileall
import cProfile
import io
import json
import os
import pstats
import re
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pycolmap

from colmap_rig.config import GroupingOptions, RefineOptions
from colmap_rig.io.colmap_ba import colmap_cost, observation_keys, run_colmap_bundle_adjustment
from colmap_rig.io.colmap_model import read_model, write_model
from colmap_rig.scene.types import Scene

PROBLEMS = ("S", "M", "L", "street", "maltese", "sfm")
_PATTERN = r"(?P<sensor>[^/]+)/(?P<frame>[^/]+)"


def make_problem(name: str, seed: int) -> Scene:
    """The rig scene (perturbed initial values, noisy observations) of benchmark problem ``name``."""
    from colmap_rig.pipeline import group_scene
    from colmap_rig.simulate.forward_rig import forward_rig_block
    from colmap_rig.simulate.generic import generic_block, generic_size
    from colmap_rig.simulate.maltese import maltese_block

    if name in ("S", "M", "L"):
        return generic_size(name, seed=seed, with_rigs=True).observed
    if name == "sfm":       # 749 229 image points at seed 0 (a real 160-image SfM block had 740 592)
        return generic_block(num_frames_per_rig=32, num_points3D=150_000, seed=seed, with_rigs=True).observed
    if name == "street":
        block, ref = forward_rig_block(seed=seed), "front"
    elif name == "maltese":
        block, ref = maltese_block(seed=seed), "nadir"
    else:
        raise SystemExit(f"unknown problem {name!r} (choose from {', '.join(PROBLEMS)})")
    options = RefineOptions(grouping=GroupingOptions(frame_pattern=_PATTERN, ref_sensor=ref))
    return group_scene(block.observed, options).scene


def run_ours(rec: pycolmap.Reconstruction) -> tuple[float, Scene]:
    """Wall time of ``colmap_rig.refine`` on ``rec`` (default options) and the refined scene."""
    import colmap_rig

    t0 = time.perf_counter()
    result = colmap_rig.refine(rec)
    wall = time.perf_counter() - t0
    return wall, result.outcome.scene


def run_colmap(scene: Scene) -> tuple[float, Scene, np.ndarray]:
    """Wall time of ``pycolmap.bundle_adjustment`` (defaults, intrinsics fixed), its result and the
    (M,) bool observations of ``scene`` it kept."""
    out, summary = run_colmap_bundle_adjustment(scene, defaults=True)
    return summary.wall_time_s, out, summary.kept_observations


def _status_mib(key: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no {key} in /proc/self/status")


def child(method: str, model: Path) -> None:
    """One measurement in a fresh process: read the model, run ``method`` once, print JSON."""
    if method == "ours":
        rec = pycolmap.Reconstruction(str(model))
        base = _status_mib("VmRSS")
        wall, _ = run_ours(rec)
    else:
        scene = read_model(model)
        base = _status_mib("VmRSS")
        wall, _, _ = run_colmap(scene)
    print(json.dumps({"wall_s": wall, "peak_mib": _status_mib("VmHWM"), "base_mib": base}))


def measure_memory(method: str, model: Path) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", method, "--model", str(model)],
                         check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def warm_up(seed: int, workdir: Path) -> None:
    """One untimed run of each method on S, so that every timed run is one of many in its process."""
    model = workdir / "warm_up"
    write_model(make_problem("S", seed), model, overwrite=True)
    run_ours(pycolmap.Reconstruction(str(model)))
    run_colmap(read_model(model))


def bench_problem(name: str, seed: int, repeats: int, workdir: Path) -> dict:
    scene = make_problem(name, seed)
    model = workdir / name
    write_model(scene, model, overwrite=True)
    scene = read_model(model)                       # both methods start from exactly what is on disk
    rec0 = pycolmap.Reconstruction(str(model))
    ours_t, colmap_t = [], []
    ours_out = colmap_out = None
    for _ in range(repeats):
        t, ours_out = run_ours(pycolmap.Reconstruction(rec0))
        ours_t.append(t)
        t, colmap_out, kept = run_colmap(scene)
        colmap_t.append(t)
    ours_kept = np.isin(observation_keys(ours_out), observation_keys(scene)[kept])
    ours_cost, colmap_cost_ = colmap_cost(ours_out, ours_kept), colmap_cost(colmap_out, kept)
    mem_ours, mem_colmap = measure_memory("ours", model), measure_memory("colmap", model)
    return {
        "problem": name, "observations": int(len(scene.obs_image)), "images": int(scene.num_images),
        "points": int(len(scene.point_id)), "initial_cost": colmap_cost(scene),
        "ours_s": statistics.median(ours_t), "colmap_s": statistics.median(colmap_t),
        "ours_times_s": ours_t, "colmap_times_s": colmap_t,
        "paired_ratio": statistics.median(o / c for o, c in zip(ours_t, colmap_t)),
        "ours_cost": ours_cost, "colmap_cost": colmap_cost_,
        "rel_cost_diff": (ours_cost - colmap_cost_) / colmap_cost_,
        "colmap_dropped_obs": int(np.count_nonzero(~kept)),
        "colmap_dropped_points": int(len(np.unique(scene.obs_point[~kept]))),
        "ours_cost_all_obs": colmap_cost(ours_out),
        "ours_peak_mib": mem_ours["peak_mib"], "colmap_peak_mib": mem_colmap["peak_mib"],
        "ours_base_mib": mem_ours["base_mib"], "colmap_base_mib": mem_colmap["base_mib"],
    }


_PYCOLMAP_SCRIPT = """
import os, sys
import pycolmap
rec = pycolmap.Reconstruction(sys.argv[1])
options = pycolmap.BundleAdjustmentOptions()
options.print_summary = False
options.refine_focal_length = options.refine_extra_params = options.refine_principal_point = False
pycolmap.bundle_adjustment(rec, options)
os.makedirs(sys.argv[2], exist_ok=True)
rec.write(sys.argv[2])
"""


_PEAK_AT_EXIT = ("import atexit, sys\n"
                 "def _peak():\n"
                 "    hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM:')][0]\n"
                 "    sys.stderr.write('\\npeak_kib ' + hwm.split()[1] + '\\n')\n"
                 "atexit.register(_peak)\n")
_REFINE = "import runpy, sys\nsys.argv[0] = 'colmap-rig'\nrunpy.run_module('colmap_rig', run_name='__main__')\n"


def _run_child(code: str, args: list[str]) -> tuple[float, float]:
    """Wall time (s) and peak resident set (MiB: VmHWM at exit, which a fork's ru_maxrss is not — it
    starts at the parent's) of ``python -c code args`` in a child process."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).resolve().parents[1]),
                                                       os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", _PEAK_AT_EXIT + code, *args], env=env, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise RuntimeError(f"{args} failed ({out.returncode}): {out.stderr[-2000:]}")
    return wall, int(out.stderr.split("peak_kib ")[-1].split()[0]) / 1024.0


def bench_cli(name: str, seed: int, repeats: int, workdir: Path) -> dict:
    """``colmap-rig refine`` against the plain pycolmap script, each as a fresh process."""
    model = workdir / name
    write_model(make_problem(name, seed), model, overwrite=True)
    refine = (_REFINE, ["-q", "refine", str(model), str(workdir / f"{name}_ours"), "--overwrite"])
    script = (_PYCOLMAP_SCRIPT, [str(model), str(workdir / f"{name}_colmap")])
    # byte-compiled as pip install leaves it: with PYTHONDONTWRITEBYTECODE set (as on these machines) every
    # child would otherwise compile each module from source at its start (about 0.7 s of the command)
    compileall.compile_dir(str(Path(__file__).resolve().parents[1] / "colmap_rig"), quiet=1)
    _run_child(*refine)               # a warm-up of each (the page cache; nothing is compiled at a first run)
    _run_child(*script)
    ours, colmap = [], []
    for _ in range(repeats):
        ours.append(_run_child(*refine))
        colmap.append(_run_child(*script))
    timing = json.loads((workdir / f"{name}_ours" / "report.json").read_text())["timing_s"]
    return {"problem": name, "ours_s": statistics.median(t for t, _ in ours),
            "colmap_s": statistics.median(t for t, _ in colmap), "ours_solve_s": timing["solve"],
            "ours_peak_mib": max(m for _, m in ours), "colmap_peak_mib": max(m for _, m in colmap),
            "ours_times_s": [t for t, _ in ours], "colmap_times_s": [t for t, _ in colmap]}


_CERES_LINE = re.compile(r"^\s*(\d+)\s+" + r"\s+".join([r"(\S+)"] * 9) + r"\s*$")
_WITHIN = 1e-6     # relative distance to the final cost that counts as converged (issue 12)


def _fd1_output(fn):
    """``fn()`` with file descriptor 1 (where Ceres writes its log) sent to a file; (result, text)."""
    sys.stdout.flush()
    saved = os.dup(1)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 1)
        try:
            result = fn()
        finally:
            os.dup2(saved, 1)
            os.close(saved)
        tmp.seek(0)
        return result, tmp.read().decode(errors="replace")


def ceres_iterations(log: str) -> list[dict]:
    """Ceres' per-iteration lines (``iter cost cost_change |gradient| |step| tr_ratio tr_radius ls_iter
    iter_time total_time``) as dicts."""
    rows = []
    for line in log.splitlines():
        m = _CERES_LINE.match(line)
        if m:
            v = m.groups()
            rows.append({"iteration": int(v[0]), "cost": float(v[1]), "cost_change": float(v[2]),
                         "tr_ratio": float(v[5]), "total_time_s": float(v[9])})
    return rows


def ceres_time_to_convergence(scene: Scene) -> dict:
    """COLMAP's default bundle adjustment of ``scene`` (as ``pycolmap.bundle_adjustment``, intrinsics
    fixed) with Ceres' iteration log: the Ceres time at which its cost first comes within 1e-6 of its
    final cost, and what it is measured against."""
    from colmap_rig.io.colmap_ba import _with_adjustable_points
    from colmap_rig.io.colmap_model import reconstruction_from_scene, scene_from_reconstruction

    rec = reconstruction_from_scene(_with_adjustable_points(scene))
    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    options.refine_focal_length = options.refine_extra_params = options.refine_principal_point = False
    solver = options.ceres.solver_options
    solver.logging_type = type(solver.logging_type).PER_MINIMIZER_ITERATION
    solver.minimizer_progress_to_stdout = True

    def adjust():
        t0 = time.perf_counter()
        pycolmap.ObservationManager(rec).filter_observations_with_negative_depth()
        config = pycolmap.BundleAdjustmentConfig()
        for image_id in rec.reg_image_ids():
            config.add_image(image_id)
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
        summary = pycolmap.create_default_bundle_adjuster(options, config, rec).solve()
        return summary, time.perf_counter() - t0

    (summary, wall), log = _fd1_output(adjust)
    ceres = summary.ceres_summary
    rows = ceres_iterations(log)
    if not rows:
        raise RuntimeError(f"no Ceres iteration lines in its log: {log[-500:]!r}")
    final = float(ceres.final_cost)
    gains = [r["cost_change"] if r["tr_ratio"] > solver.min_relative_decrease else 0.0 for r in rows]
    above = np.cumsum(gains[::-1])[::-1].tolist()[1:] + [0.0]     # cost_k − final, k = 0..n−1
    first = next(k for k, gap in enumerate(above) if gap <= _WITHIN * final)
    return {"ceres_ttc_s": rows[first]["total_time_s"], "ceres_ttc_iteration": rows[first]["iteration"],
            "ceres_total_s": float(ceres.total_time_in_seconds), "ceres_wall_s": wall,
            "ceres_iterations": len(rows) - 1, "ceres_final_cost": final,
            "ceres_cost_check": colmap_cost(scene_from_reconstruction(rec))}


def ours_time_to_convergence(rec: pycolmap.Reconstruction) -> dict:
    """``colmap_rig.refine`` on ``rec``: its wall time and the time from its start to the first accepted
    iteration of its last solve whose cost is within 1e-6 of that solve's final cost."""
    import colmap_rig

    records: list[tuple[float, int, float, bool]] = []
    t0 = time.perf_counter()
    result = colmap_rig.refine(rec, progress=lambda r: records.append(
        (time.perf_counter() - t0, r.iteration, r.cost, r.accepted)))
    wall = time.perf_counter() - t0
    final = result.summary.final_cost
    last = max((k for k in range(1, len(records)) if records[k][1] <= records[k - 1][1]), default=0)
    hits = [t for t, _, cost, accepted in records[last:] if accepted and cost - final <= _WITHIN * final]
    return {"ours_s": wall, "ours_ttc_s": hits[0] if hits else float("nan"),
            "ours_cost": colmap_cost(result.outcome.scene)}


def bench_ttc(name: str, seed: int, repeats: int, workdir: Path) -> dict:
    """Ours (whole refine, and to 1e-6 of its final cost) against Ceres' time to 1e-6 of its final cost."""
    model = workdir / name
    write_model(make_problem(name, seed), model, overwrite=True)
    scene = read_model(model)
    rec0 = pycolmap.Reconstruction(str(model))
    ours, ceres = [], []
    for _ in range(repeats):
        ours.append(ours_time_to_convergence(pycolmap.Reconstruction(rec0)))
        ceres.append(ceres_time_to_convergence(scene))
    row = {"problem": name, "observations": int(len(scene.obs_image))}
    for runs in (ours, ceres):
        for key in runs[0]:
            row[key] = statistics.median(r[key] for r in runs)
    row["ours_times_s"] = [r["ours_s"] for r in ours]
    row["ceres_ttc_times_s"] = [r["ceres_ttc_s"] for r in ceres]
    return row


def _print_rows(columns: list[tuple[str, int, Callable[[dict], str]]], rows: list[dict]) -> None:
    """A table: per column (title, width, cell text of a row), the first column left-aligned, the others right."""
    def line(texts) -> str:
        return " ".join(f"{t:<{w}s}" if i == 0 else f"{t:>{w}s}"
                        for i, (t, (_, w, _)) in enumerate(zip(texts, columns)))

    head = line(title for title, _, _ in columns)
    print(head)
    print("-" * len(head))
    for r in rows:
        print(line(cell(r) for _, _, cell in columns))


def _cell(key: str, spec: str) -> Callable[[dict], str]:
    return lambda r: format(r[key], spec)


def _ratio(a: str, b: str, spec: str = ".2f") -> Callable[[dict], str]:
    return lambda r: format(r[a] / r[b], spec)


def print_ttc_table(rows: list[dict]) -> None:
    _print_rows([("problem", 8, _cell("problem", "s")), ("#obs", 7, _cell("observations", "d")),
                 ("ours s", 7, _cell("ours_s", ".3f")), ("(to 1e-6)", 9, _cell("ours_ttc_s", ".3f")),
                 ("Ceres to 1e-6 s", 15, _cell("ceres_ttc_s", ".3f")),
                 ("(iter)", 6, _cell("ceres_ttc_iteration", ".0f")),
                 ("Ceres total s", 13, _cell("ceres_total_s", ".3f")), ("(iters)", 7, _cell("ceres_iterations", ".0f")),
                 ("ours/Ceres-ttc", 14, _ratio("ours_s", "ceres_ttc_s")), ("our cost", 13, _cell("ours_cost", ".6f")),
                 ("Ceres cost", 13, _cell("ceres_final_cost", ".6f"))], rows)


def print_cli_table(rows: list[dict]) -> None:
    _print_rows([("problem", 8, _cell("problem", "s")), ("refine s", 9, _cell("ours_s", ".2f")),
                 ("(solve s)", 9, _cell("ours_solve_s", ".2f")), ("pycolmap s", 10, _cell("colmap_s", ".2f")),
                 ("ratio", 6, _ratio("ours_s", "colmap_s")), ("refine MiB", 10, _cell("ours_peak_mib", ".0f")),
                 ("pycolmap MiB", 12, _cell("colmap_peak_mib", ".0f")),
                 ("ratio", 6, _ratio("ours_peak_mib", "colmap_peak_mib"))], rows)


def print_table(rows: list[dict]) -> None:
    _print_rows([("problem", 8, _cell("problem", "s")), ("#obs", 8, _cell("observations", "d")),
                 ("ours s", 8, _cell("ours_s", ".3f")), ("colmap s", 9, _cell("colmap_s", ".3f")),
                 ("ratio", 6, _ratio("ours_s", "colmap_s")), ("paired", 6, _cell("paired_ratio", ".2f")),
                 ("our cost", 13, _cell("ours_cost", ".6f")),
                 ("colmap cost", 13, _cell("colmap_cost", ".6f")), ("rel diff", 10, _cell("rel_cost_diff", ".2e")),
                 ("our MiB", 8, _cell("ours_peak_mib", ".1f")), ("colmap MiB", 10, _cell("colmap_peak_mib", ".1f")),
                 ("ratio", 6, _ratio("ours_peak_mib", "colmap_peak_mib")),
                 ("base MiB o/c", 13, lambda r: f"{r['ours_base_mib']:6.0f}/{r['colmap_base_mib']:<6.0f}")], rows)
    for r in rows:
        if r["colmap_dropped_obs"]:
            print(f"{r['problem']}: COLMAP deleted {r['colmap_dropped_obs']} observations of "
                  f"{r['colmap_dropped_points']} points before adjusting (negative depth, then tracks left "
                  f"shorter than 2); both costs are over the other {r['observations'] - r['colmap_dropped_obs']}; "
                  f"our cost over all {r['observations']}: {r['ours_cost_all_obs']:.6f}")


def profile_ours(name: str, seed: int, workdir: Path) -> str:
    """cProfile of ``colmap_rig.refine`` on problem ``name``: the top 15 by cumulative time."""
    model = workdir / f"{name}_profile"
    write_model(make_problem(name, seed), model, overwrite=True)
    rec = pycolmap.Reconstruction(str(model))
    profiler = cProfile.Profile()
    profiler.enable()
    run_ours(rec)
    profiler.disable()
    buf = io.StringIO()
    pstats.Stats(profiler, stream=buf).sort_stats("cumulative").print_stats(15)
    return buf.getvalue()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", default=",".join(PROBLEMS), help="comma-separated: " + ",".join(PROBLEMS))
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per method (median reported)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None, help="also write the rows as JSON here")
    parser.add_argument("--profile", default=None, help="profile ours on this problem (cProfile, top 15)")
    parser.add_argument("--cli", action="store_true",
                        help="the whole command: colmap-rig refine against a plain pycolmap script (fresh processes)")
    parser.add_argument("--ttc", action="store_true",
                        help="time to convergence: ours against Ceres' time to within 1e-6 of its final cost")
    parser.add_argument("--child", choices=("ours", "colmap"), help=argparse.SUPPRESS)
    parser.add_argument("--model", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        child(args.child, args.model)
        return
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    names = [p.strip() for p in args.problems.split(",") if p.strip()]
    unknown = [p for p in names if p not in PROBLEMS]
    if unknown:
        parser.error(f"unknown problem(s) {', '.join(unknown)} (choose from {', '.join(PROBLEMS)})")
    blas = {k: os.environ[k] for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS") if k in os.environ}
    from colmap_rig.compiled import NUM_THREADS

    print(f"pycolmap {pycolmap.__version__}, numpy {np.__version__}, compiled loops on {NUM_THREADS} threads, "
          f"{os.cpu_count()} cores, BLAS env "
          f"{blas or 'default'}, "
          f"load {os.getloadavg()[0]:.1f}, repeats {args.repeats}, seed {args.seed}")
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_vs_colmap_") as tmp:
        if not args.cli:                 # (--cli times fresh processes: their first calls are the point)
            warm_up(args.seed, Path(tmp))
        for name in names:
            bench = bench_cli if args.cli else bench_ttc if args.ttc else bench_problem
            rows.append(bench(name, args.seed, args.repeats, Path(tmp)))
            print(f"  {name}: done", file=sys.stderr)
        (print_cli_table if args.cli else print_ttc_table if args.ttc else print_table)(rows)
        if args.json is not None:
            args.json.write_text(json.dumps(rows, indent=1))
        if args.profile:
            print(f"\ncProfile of ours on {args.profile} (top 15 by cumulative time):")
            print(profile_ours(args.profile, args.seed, Path(tmp)))


if __name__ == "__main__":
    main()
