"""Variance components per sensor recover a sensor's larger image noise (seeded synthetic truth)."""

from dataclasses import replace

import numpy as np

from colmap_rig import pipeline
from colmap_rig.config import RefineOptions, StatisticsOptions
from colmap_rig.io.rig_config import write_rig_config
from colmap_rig.simulate.maltese import maltese_block


def test_noisier_sensor_gets_its_sigma_and_sigma0_returns_to_one(tmp_path):
    block = maltese_block(num_strips=2, exposures_per_strip=4, seed=1, noise_px=0.5, points_per_image=60.0)
    obs = block.observed
    sensor = block.layout_truth.image_sensor[obs.obs_image]
    extra = np.random.default_rng(0).normal(0.0, 1.5, obs.obs_xy.shape)
    obs = obs.with_changes(obs_xy=obs.obs_xy + np.where(sensor[:, None] == 1, extra, 0.0))   # forward/: σ ≈ 1.58 px
    write_rig_config(tmp_path / "rig.json", block.layout_truth, block.truth.cameras, block.sensor_from_rig_initial)
    options = RefineOptions(statistics=StatisticsOptions(variance_components=True))
    options = replace(options, grouping=replace(options.grouping, rig_config=tmp_path / "rig.json"))
    outcome = pipeline.refine_scene(obs, options)
    vc = {c["name"]: c for c in outcome.report["variance_components"]["sensors"]}
    assert abs(vc["forward/"]["sigma_px"] - np.hypot(0.5, 1.5)) < 0.2
    for name in ("nadir/", "backward/", "left/", "right/"):
        assert abs(vc[name]["sigma_px"] - 0.5) < 0.1
    assert all(abs(c["factor"] - 1.0) < 0.05 for c in vc.values())
    assert abs(outcome.report["sigma0"] - 1.0) < 0.05
