"""Does the predicted precision cover the true errors? colmap-rig on an SfM rig model from rendered images,
with the a-priori image σ (1 px) and with the σ per sensor from variance components.

    nice python scripts/sfm_precision.py SPARSE_MODEL TRUTH_JSON

SPARSE_MODEL: a model from COLMAP's rig workflow whose reference sensor is the truth's (e.g.
``scripts/sfm_vs_colmap.py``'s ``WORK/sparse_rigs``); the relative rotations are compared with the
truth and with their formal σ (the total angle's σ taken as the root sum of squares of the three
axes' σ; a ratio error/σ of about 1 means the prediction covers the error).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import colmap_rig  # noqa: F401  (cv2 before pycolmap)
import numpy as np
import pycolmap

from colmap_rig.config import RefineOptions, StatisticsOptions
from colmap_rig.io.colmap_model import scene_from_reconstruction
from colmap_rig.pipeline import sfm_camera_options
from colmap_rig.simulate.evaluate import errors_against_truth


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("model", type=Path)
    ap.add_argument("truth", type=Path)
    args = ap.parse_args()
    truth = json.loads(args.truth.read_text())
    rec = pycolmap.Reconstruction(str(args.model))
    rows = {}
    for label, vc in (("a-priori σ", False), ("variance components", True)):
        options = sfm_camera_options(RefineOptions(statistics=StatisticsOptions(variance_components=vc)),
                                     scene_from_reconstruction(rec).cameras)
        result = colmap_rig.refine(pycolmap.Reconstruction(rec), options=options)
        err = {e["sensor"]: e for e in errors_against_truth(scene_from_reconstruction(result.reconstruction),
                                                            truth)["sensors"]}
        sigma = {s["name"]: float(np.linalg.norm(s["sensor_from_rig_std"]["rotation_arcsec"]))
                 for s in result.report["covariance"]["sensors"] if not s["is_reference"]}
        comps = {c["name"]: c["sigma_px"] for c in result.report.get("variance_components", {}).get("sensors", [])}
        rows[label] = {name: (err[name]["rotation_error_arcsec"], sigma[name], comps.get(name)) for name in sigma}
        rows[label]["σ0"] = result.report["sigma0"]
    print(f"model {args.model}: relative rotation error against the truth vs its formal σ (root sum of squares)")
    print('| sensor | error ["] | σ a-priori ["] | ratio | σ̂ image [px] | σ with VC ["] | ratio |')
    print("|---|---|---|---|---|---|---|")
    ratios = {k: [] for k in rows}
    for name in rows["a-priori σ"]:
        if name == "σ0":
            continue
        e, s1, _ = rows["a-priori σ"][name]
        _, s2, px = rows["variance components"][name]
        ratios["a-priori σ"].append(e / s1)
        ratios["variance components"].append(e / s2)
        print(f"| {name} | {e:.1f} | {s1:.1f} | {e / s1:.2f} | {px:.3f} | {s2:.1f} | {e / s2:.2f} |")
    print(f"RMS of error/σ: a-priori {np.sqrt(np.mean(np.square(ratios['a-priori σ']))):.2f}, "
          f"with variance components {np.sqrt(np.mean(np.square(ratios['variance components']))):.2f}; "
          f"σ0 (unit weight) {rows['a-priori σ']['σ0']:.3f} (a-priori σ 1 px) → "
          f"{rows['variance components']['σ0']:.3f} (σ per sensor)")


if __name__ == "__main__":
    main()
