"""Rendered multi-head images → pycolmap SfM → final adjustments, side by side against the truth.

    nice python scripts/sfm_vs_colmap.py WORK [--exposures 40] [--width 1024 --height 768]
                                              [--max-features 4096] [--json out.json]

Renders the Maltese-cross block (``colmap-rig simulate maltese WORK/block --images``) unless it is
there, extracts SIFT features and matches them once (exhaustive; one camera per sensor folder), then
maps twice from copies of that database: without rigs, and with COLMAP's rig configuration
(``pycolmap.apply_rig_config`` with the block's rig_config.json; the mapper's BAs refine
``sensor_from_rig``). Rows:

  pycolmap SfM without rigs                   the mapper's model as it is (its final global BA, no rigs)
  COLMAP's rig workflow                       the mapper's model with rigs (its final global BA, rig-aware)
  colmap-rig constrained ← SfM without rigs   colmap_rig.refine(model, rig_config=…) (CRO-BBA)
  colmap-rig constrained ← rig workflow       colmap_rig.refine(model) (the model's rigs)
  colmap-rig unconstrained ← SfM without rigs colmap_rig.refine(model, mode=unconstrained)

colmap-rig refines focal length and the extra parameters of each sensor's camera (as the mapper's
BAs do). Figures per row: time (mapping, or our adjustment), σ0_px and RMSRE of the reprojection
residuals counted alike for all rows (colmap_rig.simulate.evaluate.image_figures: ℓ = 2·image
points, p by the row's parametrisation, d = 7), relative-orientation errors against the truth
(rotation; lever-arm direction, and length after the Helmert scale), exposure-centre RMS after a
Helmert fit onto the true centres (m), and the points' distance to the rendered surface (m,
median) after that fit. Relative orientations of rows without rigs are those implied by the image
poses (chordal mean of the rotations, median of the lever arms over the exposures).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import time
from pathlib import Path

import colmap_rig  # noqa: F401  (cv2 before pycolmap)
import numpy as np
import pycolmap

from colmap_rig.config import Mode, RefineOptions
from colmap_rig.io import sfm as sfm_io
from colmap_rig.io.colmap_model import scene_from_reconstruction
from colmap_rig.pipeline import sfm_camera_options
from colmap_rig.simulate.evaluate import errors_against_truth, image_figures
from colmap_rig.simulate.render import simulate_images


def _row(name: str, seconds: float, rec, truth: dict, *, rig: bool, intrinsics: int) -> dict:
    scene = scene_from_reconstruction(rec)
    err = errors_against_truth(scene, truth)
    others = [s for s in err["sensors"] if "lever_arm_direction_error_deg" in s]
    return {"name": name, "time_s": seconds, **image_figures(scene, rig=rig, intrinsics_per_camera=intrinsics),
            "registered": err["registered_images"],
            "rotation_error_arcsec_mean": float(np.mean([s["rotation_error_arcsec"] for s in others])),
            "rotation_error_arcsec_max": float(np.max([s["rotation_error_arcsec"] for s in others])),
            "lever_direction_error_deg_max": float(np.max([s["lever_arm_direction_error_deg"] for s in others])),
            "lever_length_error_m_max": float(np.max([s["lever_arm_error"] for s in others])),
            "exposure_centre_rms_m": err["exposure_centre_rms"],
            "points_to_surface_median_m": err["points_to_surface_median"], "sensors": err["sensors"]}


def _table(rows: list[dict], n_images: int) -> str:
    head = ["", "time s", "registered", "σ0_px", "RMSRE px", 'rot. err. mean/max ["]', "lever dir. max [°]",
            "lever len. max [m]", "centres RMS [m]", "points–surface med. [m]"]
    body = [[r["name"], f"{r['time_s']:.1f}", f"{r['registered']}/{n_images}", f"{r['sigma0_px']:.3f}",
             f"{r['rmsre_px']:.3f}", f"{r['rotation_error_arcsec_mean']:.1f}/{r['rotation_error_arcsec_max']:.1f}",
             f"{r['lever_direction_error_deg_max']:.2f}", f"{r['lever_length_error_m_max']:.3f}",
             f"{r['exposure_centre_rms_m']:.3f}", f"{r['points_to_surface_median_m']:.3f}"] for r in rows]
    widths = [max(len(x[k]) for x in [head, *body]) for k in range(len(head))]
    line = lambda cells: "| " + " | ".join(c.ljust(w) for c, w in zip(cells, widths)) + " |"  # noqa: E731
    return "\n".join([line(head), "|" + "|".join("-" * (w + 2) for w in widths) + "|", *map(line, body)])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("work", type=Path)
    ap.add_argument("--exposures", type=int, default=40)
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--height", type=int, default=768)
    ap.add_argument("--max-features", type=int, default=4096)
    ap.add_argument("--first-octave", type=int, default=-1,
                    help="SIFT's first octave (-1, COLMAP's default: from the image upsampled 2×; 0: ~4× faster)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname).1s %(name)s: %(message)s")
    pycolmap.logging.minloglevel = 1
    block = args.work / "block"
    load_start = os.getloadavg()[0]
    t0 = time.perf_counter()
    if not (block / "truth.json").exists():
        simulate_images("maltese", block, num_exposures=args.exposures, width=args.width, height=args.height)
    render_s = time.perf_counter() - t0
    truth = json.loads((block / "truth.json").read_text())
    images = block / "images"
    names = sfm_io.image_names(images)
    sfm = sfm_io.SfmOptions(max_features=args.max_features, first_octave=args.first_octave, num_threads=args.threads,
                            mapper_final_ba="keep")       # pycolmap's rows: its mapper as it is
    clock = sfm_io.Stopwatch()
    db = args.work / "database_without_rigs.db"
    if not db.exists():
        tmp = db.with_suffix(".tmp")
        tmp.unlink(missing_ok=True)
        clock.run("extraction", sfm_io.extract_features, tmp, images, names, sfm)
        clock.run("matching", sfm_io.match, tmp, sfm)
        os.replace(tmp, db)
    db_rig = args.work / "database_rigs.db"
    shutil.copyfile(db, db_rig)
    sfm_io.apply_rigs(db_rig, pycolmap.read_rig_config(str(block / "rig_config.json")))
    models = {}
    for key, database in (("without", db), ("rigs", db_rig)):
        out = args.work / f"sparse_{key}"
        shutil.rmtree(out, ignore_errors=True)
        t = time.perf_counter()
        maps = sfm_io.incremental_mapping(database, images, out, sfm)
        models[key] = (max(maps.values(), key=lambda r: r.num_reg_images()), time.perf_counter() - t)
        clock.times[f"mapping_{key}"] = models[key][1]
    rec0 = models["rigs"][0]
    cam0 = next(iter(rec0.cameras.values()))
    intr = len(cam0.focal_length_idxs()) + len(cam0.extra_params_idxs())      # refined per camera (focal, extra)
    rows = [_row("pycolmap SfM without rigs", models["without"][1], models["without"][0], truth, rig=False, intrinsics=intr),
            _row("COLMAP's rig workflow", models["rigs"][1], models["rigs"][0], truth, rig=True, intrinsics=intr)]
    folders = sfm_io.folder_rig_config(names)
    runs = (("colmap-rig constrained ← SfM without rigs", "without", Mode.CONSTRAINED, folders),
            ("colmap-rig constrained ← rig workflow", "rigs", Mode.CONSTRAINED, None),
            ("colmap-rig unconstrained ← SfM without rigs", "without", Mode.UNCONSTRAINED, folders))
    for name, key, mode, rig_config in runs:
        rec = pycolmap.Reconstruction(models[key][0])
        options = sfm_camera_options(RefineOptions(mode=mode), scene_from_reconstruction(rec).cameras)   # focal (+ extra), as colmap-rig sfm
        t = time.perf_counter()
        result = colmap_rig.refine(rec, rig_config=rig_config, options=options)
        rows.append(_row(name, time.perf_counter() - t, result.reconstruction, truth, rig=mode != Mode.UNCONSTRAINED,
                         intrinsics=intr))
    print(f"block: {len(names)} images ({args.exposures} exposures × 5 heads, {args.width}×{args.height}), "
          f"render {render_s:.0f} s; " + ", ".join(f"{k} {v:.0f} s" for k, v in clock.times.items())
          + f"; SIFT: {args.max_features} features, first octave {args.first_octave}, exhaustive matching"
          + f"; load average at the start {load_start:.1f}, at the end {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(_table(rows, len(names)))
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "timing_s": clock.times, "render_s": render_s}, indent=1))


if __name__ == "__main__":
    main()
