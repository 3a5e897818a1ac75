"""Monte-Carlo check of the posterior covariances of colmap_rig.stats.covariance.

    python scripts/monte_carlo_covariance.py [--realisations 200] [--seed 0] [--block generic|maltese]
                                             [--noise-px 0.5]

One seeded rig block with known truth (same geometry every time); each realisation draws new
Gaussian image noise only (σ = ``--noise-px`` on the true projections), starts the constrained
adjustment (``colmap_rig.pipeline.refine_scene``, image σ 1 px, so σ0 ≈ noise) from the true
poses and points, and compares the estimate with the truth.

Why the comparison is valid in the gauge: the problem holds the first exposure's rig_from_world
and one translation component of a second exposure at their *initial* values; starting from the
truth, those held values are the true ones, so the estimate's datum is the truth's datum and
the covariance, computed in that same gauge, describes the errors directly — rotations (datum-
invariant anyway), translations, lever arms and exposure poses alike; no similarity alignment.

Errors: relative rotation Log(R̂ Rᵀ) (rad, sensor axes: the left increment), translation t̂ − t,
lever arm ĉ − c (c = −Rᵀt), exposures as their left increments. Printed per sensor, pooled over
realisations: mean(‖e‖²) / mean(trace Σ) (Σ scaled by each realisation's σ0²) for rotation,
translation and lever arm; NEES = mean(eᵀΣ⁻¹e) / 6 of the full 6-dof block (checks the
correlations too); the same pooled over the adjusted exposures. Next to each sensor's ratio its
standard error under the Gaussian model, sqrt(2 Σ trace(Σ²)) / Σ trace(Σ) (one block per
realisation; for the exposures, correlated with each other, it would be too small and is not
printed). All ratios should be ≈ 1.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from colmap_rig.config import RefineOptions  # noqa: E402
from colmap_rig.geometry import so3  # noqa: E402
from colmap_rig.geometry.se3 import Rigid  # noqa: E402
from colmap_rig.pipeline import refine_scene  # noqa: E402
from colmap_rig.scene.types import Scene  # noqa: E402
from colmap_rig.simulate.block import SimulatedBlock  # noqa: E402
from colmap_rig.simulate.generic import generic_block  # noqa: E402
from colmap_rig.simulate.maltese import maltese_block  # noqa: E402
from colmap_rig.stats.covariance import (lever_arm_covariance, rig_from_world_covariance,  # noqa: E402
                                         sensor_from_rig_covariance)

log = logging.getLogger("monte_carlo_covariance")


def make_block(kind: str, seed: int) -> SimulatedBlock:
    """The fixed geometry: a small generic 4-head rig, or the Maltese cross with 2 strips × 5 exposures."""
    if kind == "generic":
        return generic_block(num_rigs=1, num_cameras_per_rig=4, num_frames_per_rig=8, num_points3D=300,
                             noise_px=0.0, seed=seed)
    if kind == "maltese":
        return maltese_block(num_strips=2, exposures_per_strip=5, noise_px=0.0, seed=seed)
    raise ValueError(f"kind={kind!r} but expected 'generic' or 'maltese'")


def noisy_truth(truth: Scene, noise_px: float, rng: np.random.Generator) -> Scene:
    """The true scene (poses, points, rig layout) with new Gaussian noise on its exact observations."""
    xy = truth.obs_xy + rng.normal(0.0, noise_px, truth.obs_xy.shape)
    counts = np.bincount(truth.obs_image, minlength=truth.num_images)
    keypoints = tuple(np.split(xy, np.cumsum(counts)[:-1]))      # observations are sorted by image
    return truth.with_changes(obs_xy=xy, keypoints=keypoints)


def _left_error(estimate: Rigid, truth: Rigid) -> np.ndarray:
    """(N,6) [Log(R̂ Rᵀ), t̂ − t]: the left increment that takes the truth to the estimate."""
    return np.concatenate([so3.log(estimate.rotation @ np.swapaxes(truth.rotation, 1, 2)),
                           estimate.translation - truth.translation], axis=1)


def monte_carlo(block: SimulatedBlock, *, realisations: int, noise_px: float, seed: int,
                options: RefineOptions | None = None) -> dict:
    """Errors and covariances of ``realisations`` noise draws: arrays stacked over realisations.

    ``sensor_error`` (R,S,6), ``sensor_cov`` (R,S,6,6), ``lever_error`` (R,S,3), ``lever_cov`` (R,S,3,3),
    ``frame_error`` (R,F,6), ``frame_cov`` (R,F,6,6) (NaN for blocks not adjusted), ``sigma0`` (R,),
    ``sensor_name`` (S,), ``is_reference`` (S,).
    """
    options = options or RefineOptions()
    truth = block.truth
    lay = truth.layout
    rng = np.random.default_rng(seed)
    frames = np.arange(lay.num_frames)
    out = {k: [] for k in ("sensor_error", "sensor_cov", "lever_error", "lever_cov", "frame_error", "frame_cov",
                           "sigma0")}
    lever_true = truth.sensor_from_rig.target_origin_in_source()
    for r in range(realisations):    # a loop over independent adjustments
        outcome = refine_scene(noisy_truth(truth, noise_px, rng), options)
        rs = outcome.rig_scene
        if rs.layout.sensor_name != lay.sensor_name or rs.layout.frame_name != lay.frame_name:
            raise RuntimeError("the refined rig layout does not match the truth's (grouping changed it)")
        if not outcome.report["termination"]["converged"]:
            log.warning("realisation %d: %s", r, outcome.report["termination"]["message"])
        cov = sensor_from_rig_covariance(outcome)
        out["sensor_error"].append(_left_error(rs.sensor_from_rig, truth.sensor_from_rig))
        out["sensor_cov"].append(cov)
        out["lever_error"].append(rs.sensor_from_rig.target_origin_in_source() - lever_true)
        out["lever_cov"].append(lever_arm_covariance(rs.sensor_from_rig, cov))
        out["frame_error"].append(_left_error(rs.rig_from_world, truth.rig_from_world))
        out["frame_cov"].append(rig_from_world_covariance(outcome, frames))
        out["sigma0"].append(outcome.report["sigma0"])
    result = {k: np.asarray(v) for k, v in out.items()}
    result["sensor_name"] = lay.sensor_name
    result["is_reference"] = lay.sensor_is_ref
    return result


def pooled_ratio(error: np.ndarray, cov: np.ndarray) -> tuple[float, float]:
    """mean ‖e‖² / mean trace Σ over the leading axes of error (..., k), cov (..., k, k), and its
    standard error for independent blocks e ~ N(0, Σ): sqrt(2 Σ trace Σ²) / Σ trace Σ."""
    k = error.shape[-1]
    e, c = error.reshape(-1, k), cov.reshape(-1, k, k)
    trace = np.trace(c, axis1=1, axis2=2).sum()
    return float(np.sum(e * e) / trace), float(np.sqrt(2.0 * np.sum(c * np.swapaxes(c, 1, 2))) / trace)


def nees(error: np.ndarray, cov: np.ndarray) -> float:
    """mean eᵀΣ⁻¹e / k over the leading axes, on the dofs with non-zero variance of each block."""
    k = error.shape[-1]
    e, c = error.reshape(-1, k), cov.reshape(-1, k, k)
    free = np.diagonal(c, axis1=1, axis2=2) > 0                      # held dofs: zero rows/columns
    idx = np.arange(k)
    c = np.where(free[:, :, None] & free[:, None, :], c, 0.0)
    c[:, idx, idx] = np.where(free, c[:, idx, idx], 1.0)
    e = np.where(free, e, 0.0)
    return float(np.sum(e * np.linalg.solve(c, e[:, :, None])[:, :, 0]) / free.sum())


def ratios(result: dict) -> dict:
    """Per adjusted sensor and pooled over exposures: the ratios described in the module docstring."""
    out = {"sensors": {}}
    for s, name in enumerate(result["sensor_name"]):
        cov = result["sensor_cov"][:, s]
        if np.all(np.isnan(cov)):
            continue
        err = result["sensor_error"][:, s]
        out["sensors"][name] = {
            "rotation": pooled_ratio(err[:, :3], cov[:, :3, :3]),
            "translation": pooled_ratio(err[:, 3:], cov[:, 3:, 3:]),
            "lever_arm": pooled_ratio(result["lever_error"][:, s], result["lever_cov"][:, s]),
            "nees": nees(err, cov),
        }
    adjusted = ~np.all(np.isnan(result["frame_cov"][0]), axis=(1, 2))
    fe, fc = result["frame_error"][:, adjusted], result["frame_cov"][:, adjusted]
    out["exposures"] = {"rotation": pooled_ratio(fe[..., :3], fc[..., :3, :3]),
                        "translation": pooled_ratio(fe[..., 3:], fc[..., 3:, 3:]),
                        "nees": nees(fe, fc), "count": int(adjusted.sum())}
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--realisations", type=int, default=200, help="noise realisations (≥ 50)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the block geometry and of the noise")
    parser.add_argument("--block", choices=("generic", "maltese"), default="generic")
    parser.add_argument("--noise-px", type=float, default=0.5)
    args = parser.parse_args(argv)
    if args.realisations < 2:
        parser.error("--realisations must be at least 2")
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    block = make_block(args.block, args.seed)
    result = monte_carlo(block, realisations=args.realisations, noise_px=args.noise_px, seed=args.seed + 1)
    table = ratios(result)
    print(f"block {args.block} (seed {args.seed}): {len(block.truth.image_id)} images, "
          f"{len(block.truth.point_id)} points, {len(block.truth.obs_image)} observations; "
          f"{args.realisations} realisations, noise {args.noise_px} px, mean sigma0 {result['sigma0'].mean():.4f}")
    print("ratio = mean(|e|^2) / mean(trace Sigma)  (± standard error);  NEES = mean(e^T Sigma^-1 e) / dofs")
    print(f"{'sensor':<16} {'rotation':>16} {'translation':>16} {'lever arm':>16} {'NEES':>7}")
    for name, r in table["sensors"].items():
        cells = " ".join(f"{r[k][0]:8.3f} ± {r[k][1]:5.3f}" for k in ("rotation", "translation", "lever_arm"))
        print(f"{name:<16} {cells} {r['nees']:7.3f}")
    e = table["exposures"]
    print(f"{'exposures (' + str(e['count']) + ')':<16} {e['rotation'][0]:8.3f}{'':8} "
          f"{e['translation'][0]:8.3f}{'':8} {'':>16} {e['nees']:7.3f}")
    print("(exposures pooled: no standard error, their errors are correlated within a realisation)")
    sys.stdout.flush()
    return table


if __name__ == "__main__":
    main()
