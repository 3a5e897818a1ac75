"""Reproduce paper 001 §4.2, Table 1 (Börlin et al., DBAT): affinity before vs after the distortion.

    python scripts/reproduce_borlin.py [--quick] [--seed 0] [--noise-px 0] [--distortion-sign 1]
                                       [--decimals N] [--out docs/]

Two error-free data sets are simulated on the convergent self-calibration network
(``colmap_rig.simulate.convergent``: 24 stations, ≈ 100 targets, 1 m object, metres) with the
camera ``dslr_camera`` (6000 × 4000 px, 6 µm, c = 35 mm, Brown K1–K3, P1–P2 in mm) in DBAT's
backward formulation: model 3 (affinity before the distortion correction) and model 4 (after),
b1 = 0.01218, b2 = 0. Each is adjusted with models 2, 3 and 4 through ``colmap_rig.refine``
(unconstrained: every image its own pose; free network, 7 EO parameters held by the gauge; image
σ 0.1 px), estimating c, xp, yp, K1–K3, P1–P2 and, for models 3 and 4, b1 and b2.

Columns per row (DESIGN.md "Counting"):
  n            IO parameters estimated;
  b1_hat       estimated b1 (``report["cameras"]``), b1_std its standard deviation;
  sigma0       σ̂0 = sqrt(vᵀPv / r), unit weight with σ = 0.1 px (DBAT's "Sigma0", paper's σ̂0);
  rms_2d_px    RMS of the 2-D image-point residual lengths, sqrt(Σ|v_i|² / n_points) (paper's "RMS (px)");
  rmsre_px     ``report["rmsre_px"]``: per scalar coordinate, sqrt(vᵀv / ℓ) = rms_2d_px / √2;
  rmse_um      RMS of the 3-D object-point errors after a 7-parameter Helmert alignment to the truth, µm.

Writes ``OUT/data/borlin_table1.csv`` and ``OUT/data/borlin_table1.md`` (the table beside the
paper's values) and prints the table. ``--quick``: 12 stations and 50 targets (tests).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import logging
import math
import os
import sys
import time
from pathlib import Path

# one BLAS thread, set before numpy loads OpenBLAS (2 shared cores)
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from colmap_rig import RefineOptions, refine  # noqa: E402
from colmap_rig.config import CameraOptions, Mode  # noqa: E402
from colmap_rig.demo import object_space_errors  # noqa: E402
from colmap_rig.io.colmap_model import reconstruction_from_scene  # noqa: E402
from colmap_rig.simulate.convergent import PIXEL_SIZE_MM, convergent_network, dslr_camera  # noqa: E402

AFFINITY = {2: "none", 3: "before_distortion", 4: "after_distortion"}
IMAGE_SIGMA_PX = 0.1
IO_GROUPS = ("focal", "principal_point", "radial", "tangential")
COLUMNS = ("simulated_model", "analysis_model", "io_parameters", "n", "b1_true", "b1_hat", "b1_std", "sigma0",
           "sigma0_px", "rms_2d_px", "rmsre_px", "rmse_um", "c_mm", "xp_mm", "yp_mm", "K1", "b2_hat",
           "num_images", "num_points", "image_points", "redundancy", "iterations", "termination", "converged",
           "seconds")
# paper 001, Table 1 (simulated model, DBAT model) -> (n, b1_hat, sigma0, RMS px, RMSE µm), for comparison
PAPER = {(3, 2): (8, 0.0, 34.2847, 4.56, 620.60), (3, 3): (10, 0.01218, 0.0003, 0.00, 0.01),
         (3, 4): (10, 0.01223, 0.3773, 0.05, 8.26), (4, 2): (8, 0.0, 34.1330, 4.54, 616.59),
         (4, 3): (10, 0.01212, 0.3697, 0.05, 8.33), (4, 4): (10, 0.01218, 0.0003, 0.00, 0.01)}

log = logging.getLogger("reproduce_borlin")


def camera_options(model: int) -> CameraOptions:
    """Self-calibration of camera 1 with DBAT model 2, 3 or 4 (b1, b2 only with an affinity)."""
    refine_groups = IO_GROUPS + (("b1", "b2") if model != 2 else ())
    return CameraOptions(camera_id=1, model="photogrammetric", pixel_size_mm=PIXEL_SIZE_MM, radial=3,
                         tangential=2, affinity=AFFINITY[model], refine=refine_groups)


def camera_estimates(report: dict) -> dict:
    """The adjusted camera's report entry: {"param_names", "values", "std", ...}."""
    cameras = [c for c in report["cameras"] if int(c["camera_id"]) == 1]
    if not cameras:
        raise RuntimeError("the report has no entry for camera 1 in report['cameras']")
    return cameras[0]


def analyse(block, simulated: int, model: int) -> dict:
    """Adjust ``block.observed`` with DBAT model ``model``; one table row (dict, keys COLUMNS)."""
    options = RefineOptions(mode=Mode.UNCONSTRAINED, image_sigma_px=IMAGE_SIGMA_PX, cameras=(camera_options(model),))
    t0 = time.perf_counter()
    result = refine(reconstruction_from_scene(block.observed), options=options)
    seconds = time.perf_counter() - t0
    report, outcome = result.report, result.outcome
    image_r, _ = outcome.problem.residuals(outcome.solution.state)
    v_px = image_r * IMAGE_SIGMA_PX
    camera = camera_estimates(report)
    values, std = camera["values"], camera["std"]
    errors = object_space_errors(outcome.scene, block.truth)
    counts = report["counts"]
    return {
        "simulated_model": simulated, "analysis_model": model,
        "io_parameters": " ".join(camera["refined"]), "n": len(camera["refined"]),
        "b1_true": block.metadata["calibration"]["params"][block.metadata["calibration"]["param_names"].index("b1")],
        "b1_hat": values.get("b1", 0.0), "b1_std": std.get("b1", float("nan")),
        "sigma0": report["sigma0"], "sigma0_px": report["sigma0_px"],
        "rms_2d_px": float(np.sqrt(np.mean(np.sum(v_px * v_px, axis=1)))), "rmsre_px": report["rmsre_px"],
        "rmse_um": errors["points_rms"] * 1e6, "c_mm": values["c_mm"], "xp_mm": values["xp_mm"],
        "yp_mm": values["yp_mm"], "K1": values["K1"], "b2_hat": values.get("b2", 0.0),
        "num_images": counts["images"], "num_points": counts["points"], "image_points": counts["image_points"],
        "redundancy": counts["redundancy"], "iterations": report["iterations"],
        "termination": report["termination"]["status"], "converged": report["termination"]["converged"],
        "seconds": seconds,
    }


def simulate(simulated: int, *, quick: bool, seed: int, noise_px: float, distortion_sign: float,
             decimals: int | None):
    """The convergent network with data of DBAT model ``simulated`` (3 or 4); image coordinates
    rounded to ``decimals`` decimals of a pixel (None: not rounded)."""
    calibration, params = dslr_camera(AFFINITY[simulated])
    k = [calibration.param_names.index(n) for n in ("K1", "K2", "K3")]
    params[k] *= distortion_sign
    size = dict(num_stations=12, num_targets=50) if quick else dict(num_stations=24, num_targets=100)
    block = convergent_network(calibration=calibration, params=params, seed=seed, noise_px=noise_px, **size)
    if decimals is None:
        return block
    observed = block.observed.with_changes(obs_xy=np.round(block.observed.obs_xy, decimals),
                                           keypoints=tuple(np.round(kp, decimals) for kp in block.observed.keypoints))
    return dataclasses.replace(block, observed=observed)


def run(*, quick: bool = False, seed: int = 0, noise_px: float = 0.0, distortion_sign: float = 1.0,
        decimals: int | None = None) -> list[dict]:
    """The six rows of Table 1: data of models 3 and 4, each analysed with models 2, 3 and 4."""
    rows = []
    for simulated in (3, 4):
        block = simulate(simulated, quick=quick, seed=seed, noise_px=noise_px, distortion_sign=distortion_sign,
                         decimals=decimals)
        m = block.metadata
        log.info("simulated model %d: %d images, %d points, %d image points", simulated, m["num_images"],
                 m["num_points3D"], m["num_observations"])
        for model in (2, 3, 4):
            row = analyse(block, simulated, model)
            log.info("  analysed with model %d: sigma0 %.4g, b1 %.6f, %d iterations (%s), %.1f s", model,
                     row["sigma0"], row["b1_hat"], row["iterations"], row["termination"], row["seconds"])
            rows.append(row)
    return rows


def _g(x: float, digits: int = 4) -> str:
    """Fixed notation where it shows ``digits`` significant figures, else scientific."""
    if x == 0 or not math.isfinite(x):
        return f"{x:g}"
    return f"{x:.{digits - 1}e}" if abs(x) < 10 ** -(digits - 1) else f"{x:.{digits}g}"


def markdown_table(rows: list[dict]) -> str:
    """Table 1 in markdown: our figures, the paper's beside them (in brackets)."""
    lines = ["| simulated | DBAT model | IO parameters | n | b̂1 | σ̂0 | RMS 2-D (px) | RMSRE (px/coord) "
             "| RMSE (µm) | paper: b̂1 / σ̂0 / RMS / RMSE |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        n, b1, s0, rms, rmse = PAPER[(r["simulated_model"], r["analysis_model"])]
        io = "c x0 y0 K1–K3 P1 P2" + (" b1 b2" if r["analysis_model"] != 2 else "")
        lines.append(f"| {r['simulated_model']} | {r['analysis_model']} | {io} | {r['n']} | {r['b1_hat']:.5f} "
                     f"| {_g(r['sigma0'])} | {_g(r['rms_2d_px'], 3)} | {_g(r['rmsre_px'], 3)} "
                     f"| {_g(r['rmse_um'], 3)} | {b1:.5f} / {s0:.4f} / {rms:.2f} / {rmse:.2f} |")
    return "\n".join(lines)


def write_outputs(rows: list[dict], out: Path) -> tuple[Path, Path]:
    """OUT/data/borlin_table1.csv and .md."""
    data = out / "data"
    data.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = data / "borlin_table1.csv", data / "borlin_table1.md"
    with open(csv_path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    md_path.write_text(markdown_table(rows) + "\n")
    return csv_path, md_path


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="12 stations and 50 targets (tests)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise-px", type=float, default=0.0,
                        help="image noise σ (px); the paper's data are error-free")
    parser.add_argument("--distortion-sign", type=float, default=1.0, choices=(1.0, -1.0),
                        help="-1 flips K1..K3 (pincushion instead of barrel distortion)")
    parser.add_argument("--decimals", type=int, default=None,
                        help="round the image coordinates to this many decimals of a pixel")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    package_log = logging.getLogger("colmap_rig")
    level = package_log.level
    package_log.setLevel(logging.ERROR)        # the many adjustments' own lines; restored for an in-process caller
    try:
        rows = run(quick=args.quick, seed=args.seed, noise_px=args.noise_px, distortion_sign=args.distortion_sign,
                   decimals=args.decimals)
    finally:
        package_log.setLevel(level)
    csv_path, md_path = write_outputs(rows, args.out)
    print(markdown_table(rows))
    log.info("wrote %s and %s", csv_path, md_path)
    return rows


if __name__ == "__main__":
    main()
