"""Variance components of the image observations per sensor (Förstner's estimator).

After an adjustment with a-priori σ_s per sensor, the component of sensor s is
ŝ_s² = Ω_s / r_s: Ω_s = Σ w·(v/σ_s)² over its image coordinates (IRLS weights w of a robust loss),
r_s = Σ r_ii its share of the redundancy (exact redundancy numbers, ``stats.outliers``). The
a-posteriori σ of the sensor's image coordinates is σ̂_s = ŝ_s·σ_s; re-adjusting with σ̂_s until
every ŝ_s ≈ 1 weights the sensors as their data say (SIFT's localisation differs from head to head:
obliques see the texture foreshortened), and the covariances then carry that precision.
"""

from __future__ import annotations

import numpy as np

from colmap_rig.stats.outliers import observation_weights, redundancy_numbers


def sensor_variance_components(outcome) -> list[dict]:
    """Per sensor of ``outcome.rig_scene``: name, image coordinates ℓ_s, redundancy r_s, Ω_s, the factor
    ŝ_s = sqrt(Ω_s / r_s), the a-priori σ_s and the estimate σ̂_s (px)."""
    problem = outcome.problem
    lay = outcome.rig_scene.layout
    image_r = problem.residuals(outcome.solution.state)[0]                 # (M, 2) v / σ
    weights = observation_weights(outcome)
    red = redundancy_numbers(outcome)                                      # (M, 2)
    sensor = lay.image_sensor[problem.obs_image]
    n = lay.num_sensors
    omega = np.bincount(sensor, weights=weights * np.sum(image_r ** 2, axis=1), minlength=n)
    r = np.bincount(sensor, weights=np.sum(red, axis=1), minlength=n)
    count = np.bincount(sensor, minlength=n)
    sigma = np.bincount(sensor, weights=problem.obs_sigma_px, minlength=n) / np.maximum(count, 1)
    out = []
    for s in range(n):
        factor = float(np.sqrt(omega[s] / r[s])) if r[s] > 0 else float("nan")
        out.append({"name": lay.sensor_name[s], "image_coordinates": int(2 * count[s]), "redundancy": float(r[s]),
                    "omega": float(omega[s]), "factor": factor, "sigma_prior_px": float(sigma[s]),
                    "sigma_px": factor * float(sigma[s])})
    return out
