"""Reproduce paper 000 §5.1 (Maset, Magri, Fusiello 2023, Figs. 5 and 6) on the simulated Maltese block.

    python scripts/reproduce_maset2023.py [--trials 100] [--levels 10] [--seed 0] [--workers 1] [--out docs/]

The figures need matplotlib, which colmap-rig itself does not: ``pip install '.[reproduce]'``.

For each of ``--levels`` image-noise levels log-spaced from 0.5 to 5 px and each trial, a new seeded
Maltese-cross block (``colmap_rig.simulate.maltese.maltese_block``: new terrain, tie points, noise and
initial-value perturbation) is refined twice in memory with ``colmap_rig.pipeline.refine_scene``:
BBA (``Mode.UNCONSTRAINED``, every image its own pose) and CRO-BBA (``Mode.CONSTRAINED``, shared
relative orientations), grouped by the frame pattern ``sensor/frame`` with ``nadir/`` as reference.

Figures per trial and mode (DESIGN.md "Counting"):
  rmsre_px       sqrt(vᵀv / ℓ_image), paper eq. 19;
  sigma0_px      sqrt(vᵀPv / (ℓ − p + d)) · σ_image, the datum defect d = 7 counted;
  rrv_paper_px   sqrt(vᵀv / (ℓ − p)), paper eq. 20 as printed (d ignored), from the report's counts;
  points_rms_m, centres_rms_m   RMS of the 3-D residuals after a 7-parameter Helmert alignment of the
                 tie points and of the projection centres to the truth (``colmap_rig.demo.object_space_errors``).

Writes ``OUT/data/maset2023.csv`` (one row per level × mode × trial), ``OUT/data/maset2023_summary.csv``
(means per level × mode, standard deviations of the object-space figures), and
``OUT/figures/maset2023_image_space.png`` (Fig. 5 analogue), ``OUT/figures/maset2023_object_space.png``
(Fig. 6 analogue). Progress on stderr.
"""

from __future__ import annotations

import argparse
import csv
import logging
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

# one BLAS thread per process, set before numpy loads OpenBLAS: on the shared 2-core machine a
# multi-threaded dense Cholesky oversubscribes the cores (measured 6× slower per trial)
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from colmap_rig.config import GroupingOptions, Mode, RefineOptions  # noqa: E402
from colmap_rig.demo import object_space_errors  # noqa: E402
from colmap_rig.pipeline import refine_scene  # noqa: E402
from colmap_rig.simulate.maltese import maltese_block  # noqa: E402

FRAME_PATTERN = r"(?P<sensor>[a-z]+/)(?P<frame>.*)"
REF_SENSOR = "nadir/"
MODES = (Mode.UNCONSTRAINED, Mode.CONSTRAINED)
LABEL = {Mode.UNCONSTRAINED: "BBA (unconstrained)", Mode.CONSTRAINED: "CRO-BBA (constrained)"}
COLUMNS = ("noise_px", "mode", "trial", "seed", "rmsre_px", "sigma0_px", "rrv_paper_px", "points_rms_m",
           "centres_rms_m", "iterations", "converged", "seconds")
METRICS = ("rmsre_px", "sigma0_px", "rrv_paper_px", "points_rms_m", "centres_rms_m", "iterations", "seconds")
SUMMARY_COLUMNS = ("noise_px", "mode", "trials", "converged") + METRICS + ("points_rms_m_std", "centres_rms_m_std")


def noise_levels(n: int) -> np.ndarray:
    """(n,) noise σ in px, log-spaced from 0.5 to 5 (the paper's 10 levels for n = 10)."""
    if n < 1:
        raise SystemExit(f"--levels {n}: need at least one level")
    return np.geomspace(0.5, 5.0, n) if n > 1 else np.array([0.5])


def trial_seed(seed: int, level: int, trial: int) -> int:
    """The block seed of trial ``trial`` at level index ``level``: independent blocks per level and trial."""
    return int(np.random.SeedSequence([seed, level, trial]).generate_state(1)[0])


def run_trial(noise_px: float, level: int, trial: int, seed: int) -> list[dict]:
    """Simulate one block and refine it in both modes; one CSV row (dict) per mode."""
    s = trial_seed(seed, level, trial)
    block = maltese_block(noise_px=noise_px, seed=s)
    grouping = GroupingOptions(frame_pattern=FRAME_PATTERN, ref_sensor=REF_SENSOR)
    rows = []
    for mode in MODES:
        t0 = time.perf_counter()
        outcome = refine_scene(block.observed, RefineOptions(mode=mode, grouping=grouping))
        seconds = time.perf_counter() - t0
        report = outcome.report
        counts = report["counts"]
        # vᵀv = σ0_px² · r (unit image weights, no priors); the paper divides it by ℓ − p
        rrv = report["sigma0_px"] * np.sqrt(counts["redundancy"] / (counts["observations"] - counts["parameters"]))
        errors = object_space_errors(outcome.scene, block.truth)
        rows.append({
            "noise_px": float(noise_px), "mode": str(mode), "trial": trial, "seed": s,
            "rmsre_px": report["rmsre_px"], "sigma0_px": report["sigma0_px"], "rrv_paper_px": float(rrv),
            "points_rms_m": errors["points_rms"], "centres_rms_m": errors["centres_rms"],
            "iterations": report["iterations"], "converged": report["termination"]["converged"],
            "seconds": seconds,
        })
    return rows


def _worker_init() -> None:
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)


def run_all(levels: np.ndarray, trials: int, seed: int, workers: int) -> list[dict]:
    """Every level × trial (both modes per trial), in ``workers`` processes; rows sorted by level, mode, trial."""
    from tqdm import tqdm

    jobs = [(float(noise), k, t, seed) for k, noise in enumerate(levels) for t in range(trials)]
    rows: list[dict] = []
    with tqdm(total=len(jobs), desc="trials", unit="trial", file=sys.stderr) as bar:
        if workers <= 1:
            for job in jobs:
                rows += run_trial(*job)
                bar.update()
        else:
            # spawned children inherit the one-BLAS-thread environment set at import
            with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                                     initializer=_worker_init) as pool:
                for result in pool.map(run_trial, *zip(*jobs)):
                    rows += result
                    bar.update()
    order = {str(m): i for i, m in enumerate(MODES)}
    return sorted(rows, key=lambda r: (r["noise_px"], order[r["mode"]], r["trial"]))


def summarise(rows: list[dict]) -> list[dict]:
    """Means per level × mode of :data:`METRICS`, trial and convergence counts, std of object-space RMS."""
    out = []
    keys = sorted({(r["noise_px"], r["mode"]) for r in rows}, key=lambda k: (k[0], [str(m) for m in MODES].index(k[1])))
    for noise, mode in keys:
        group = [r for r in rows if r["noise_px"] == noise and r["mode"] == mode]
        entry = {"noise_px": noise, "mode": mode, "trials": len(group),
                 "converged": sum(bool(r["converged"]) for r in group)}
        for m in METRICS:
            entry[m] = float(np.mean([r[m] for r in group]))
        for m in ("points_rms_m", "centres_rms_m"):
            entry[f"{m}_std"] = float(np.std([r[m] for r in group], ddof=1)) if len(group) > 1 else float("nan")
        out.append(entry)
    return out


def write_csv(path: Path, rows: list[dict], columns: tuple[str, ...]) -> None:
    """Rows (dicts) as CSV with a header, floats in repr precision."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns, lineterminator="\n")
        writer.writeheader()
        writer.writerows([{c: r[c] for c in columns} for r in rows])


def plot(summary: list[dict], rows: list[dict], figures: Path, trials: int) -> list[Path]:
    """Fig. 5 analogue (RMSRE; σ0 and the paper's RRV) and Fig. 6 analogue (points, centres) vs noise,
    log-log, means over trials with ±1 std error bars; returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import LogLocator, NullFormatter, ScalarFormatter

    figures.mkdir(parents=True, exist_ok=True)
    style = {str(Mode.UNCONSTRAINED): dict(color="tab:red", marker="s"),
             str(Mode.CONSTRAINED): dict(color="tab:blue", marker="o")}

    def series(mode: Mode, key: str):
        entries = [e for e in summary if e["mode"] == str(mode)]
        x = np.array([e["noise_px"] for e in entries])
        std = np.array([np.std([r[key] for r in rows if r["mode"] == str(mode) and r["noise_px"] == e["noise_px"]],
                               ddof=1) if e["trials"] > 1 else 0.0 for e in entries])
        return x, np.array([e[key] for e in entries]), std

    def finish(ax, ylabel: str, title: str) -> None:
        ax.set_xscale("log")
        ax.set_yscale("log")
        for axis in (ax.xaxis, ax.yaxis):      # plain numbers at 1-2-5 steps instead of 3×10⁰
            axis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
            axis.set_major_formatter(ScalarFormatter())
            axis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("image noise σ [px]")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)

    noise = np.array(sorted({e["noise_px"] for e in summary}))
    paths = []
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.5), constrained_layout=True)
    for mode in MODES:
        x, y, s = series(mode, "rmsre_px")
        a.errorbar(x, y, s, label=LABEL[mode], capsize=2, **style[str(mode)])
        x, y, s = series(mode, "sigma0_px")
        b.errorbar(x, y, s, label=f"{LABEL[mode]}: σ0_px (d counted)", capsize=2, **style[str(mode)])
        x, y, _ = series(mode, "rrv_paper_px")
        b.plot(x, y, linestyle="--", marker="x", color=style[str(mode)]["color"],
               label=f"{LABEL[mode]}: RRV eq. 20 (ℓ − p)")
    for ax in (a, b):
        ax.plot(noise, noise, color="grey", linewidth=0.8, label="σ of the added noise")
    finish(a, "RMSRE [px]", "(a) RMS of the residuals (eq. 19)")
    finish(b, "σ0 / RRV [px]", "(b) root of the reference variance")
    fig.suptitle(f"Maltese block, image space (paper 000 Fig. 5 analogue), mean ± std of {trials} trials")
    paths.append(figures / "maset2023_image_space.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.5), constrained_layout=True)
    for mode in MODES:
        for ax, key in ((a, "points_rms_m"), (b, "centres_rms_m")):
            x, y, s = series(mode, key)
            ax.errorbar(x, y, s, label=LABEL[mode], capsize=2, **style[str(mode)])
    finish(a, "RMS of Helmert residuals [m]", "(a) tie points (all are control points)")
    finish(b, "RMS of Helmert residuals [m]", "(b) projection centres (COPs)")
    fig.suptitle(f"Maltese block, object space (paper 000 Fig. 6 analogue), mean ± std of {trials} trials")
    paths.append(figures / "maset2023_object_space.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=100, help="trials per noise level (default 100, as the paper)")
    p.add_argument("--levels", type=int, default=10, help="number of noise levels log-spaced 0.5–5 px (default 10)")
    p.add_argument("--seed", type=int, default=0, help="base seed of the per-trial block seeds (default 0)")
    p.add_argument("--workers", type=int, default=1,
                   help="processes over trials (default 1 = in process; 2 gained nothing on the loaded 2-core machine)")
    p.add_argument("--out", type=Path, default=Path("docs"),
                   help="output root: OUT/data/*.csv, OUT/figures/*.png (default docs/)")
    args = p.parse_args(argv)
    if args.trials < 1:
        p.error(f"--trials {args.trials}: need at least one trial")
    return args


def main(argv: list[str] | None = None) -> dict:
    """Run the experiment and write CSVs and figures; returns {"rows", "summary", "paths"}."""
    args = parse_args(argv)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    levels = noise_levels(args.levels)
    t0 = time.perf_counter()
    rows = run_all(levels, args.trials, args.seed, args.workers)
    summary = summarise(rows)
    paths = [args.out / "data" / "maset2023.csv", args.out / "data" / "maset2023_summary.csv"]
    write_csv(paths[0], rows, COLUMNS)
    write_csv(paths[1], summary, SUMMARY_COLUMNS)
    paths += plot(summary, rows, args.out / "figures", args.trials)
    print(f"{len(rows)} rows in {time.perf_counter() - t0:.0f} s; wrote " + ", ".join(map(str, paths)),
          file=sys.stderr)
    return {"rows": rows, "summary": summary, "paths": paths}


if __name__ == "__main__":
    main()
