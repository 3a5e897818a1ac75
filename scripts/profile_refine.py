"""Where ``colmap_rig.refine`` spends its time, stage by stage, on the benchmark problems.

    python scripts/profile_refine.py [--problems S,M,street,maltese] [--repeats 3] [--seed 0] [--top 25]

Per problem (the seeded inputs of ``scripts/bench_vs_colmap.py``, read back from a COLMAP model
as the benchmark does): the median over ``--repeats`` runs of the wall time of ``refine`` and of
each stage in ``report["timing_s"]`` (grouping, averaging, build, solve and its linearize / schur /
factorize / evaluate parts, statistics); "conversions" is refine's wall time minus the pipeline's
total: the pycolmap → Scene → pycolmap conversions ("read", "write back": the same two calls timed
again on their own, after the run) and what refine does outside the timed stages ("outside stages":
the problem built before the first solve, covariances, convergence rounds). Then one run under
cProfile: the ``--top`` functions by internal time. The load average is printed with the header: the machine is shared.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import pstats
import statistics
import sys
import tempfile
import time
from pathlib import Path

import pycolmap

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_vs_colmap import PROBLEMS, make_problem  # noqa: E402

import colmap_rig  # noqa: E402
from colmap_rig.io.colmap_model import (  # noqa: E402
    scene_from_reconstruction, updated_reconstruction, write_model)


def stage_times(rec: pycolmap.Reconstruction) -> dict[str, float]:
    """Wall time of one ``refine`` on a copy of ``rec`` and of its stages (s)."""
    rec = pycolmap.Reconstruction(rec)
    t0 = time.perf_counter()
    result = colmap_rig.refine(rec)
    wall = time.perf_counter() - t0
    t0 = time.perf_counter()
    scene = scene_from_reconstruction(rec)
    t1 = time.perf_counter()
    updated_reconstruction(rec, scene, result.outcome.scene)
    t2 = time.perf_counter()
    timing = result.report["timing_s"]
    out = {"refine": wall, "conversions": wall - timing["total"], "read": t1 - t0, "write back": t2 - t1,
           "outside stages": wall - timing["total"] - (t2 - t0)}
    out.update({k: v for k, v in timing.items() if k not in ("total", "solve_stages")})
    out.update({f"solve.{k}": v for k, v in timing["solve_stages"].items()})
    out["iterations"] = float(result.summary.iterations)
    return out


def profile(name: str, seed: int, repeats: int, top: int, workdir: Path) -> str:
    """The stage table and the cProfile listing of problem ``name``."""
    model = workdir / name
    write_model(make_problem(name, seed), model, overwrite=True)
    rec = pycolmap.Reconstruction(str(model))
    runs = [stage_times(rec) for _ in range(repeats)]
    lines = [f"== {name}: median of {repeats} (s)"]
    for key in runs[0]:
        lines.append(f"  {key:18s} {statistics.median(r[key] for r in runs):9.4f}")
    profiler = cProfile.Profile()
    profiler.enable()
    colmap_rig.refine(pycolmap.Reconstruction(rec))
    profiler.disable()
    buf = io.StringIO()
    pstats.Stats(profiler, stream=buf).sort_stats("tottime").print_stats(top)
    lines.append(buf.getvalue())
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", default="S,M,street,maltese", help="comma-separated: " + ",".join(PROBLEMS))
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--top", type=int, default=25, help="functions listed by internal time")
    args = parser.parse_args(argv)
    names = [p.strip() for p in args.problems.split(",") if p.strip()]
    unknown = [p for p in names if p not in PROBLEMS]
    if unknown:
        parser.error(f"unknown problem(s) {', '.join(unknown)} (choose from {', '.join(PROBLEMS)})")
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    print(f"pycolmap {pycolmap.__version__}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}, "
          f"repeats {args.repeats}, seed {args.seed}")
    with tempfile.TemporaryDirectory(prefix="profile_refine_") as tmp:
        for name in names:
            print(profile(name, args.seed, args.repeats, args.top, Path(tmp)))


if __name__ == "__main__":
    main()
