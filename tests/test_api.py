"""The Python API: colmap_rig.refine on a pycolmap.Reconstruction, input untouched."""

from __future__ import annotations

import json

import numpy as np
import pycolmap

import colmap_rig
from colmap_rig.io.colmap_model import reconstruction_from_scene
from colmap_rig.io.rig_config import write_rig_config
from colmap_rig.simulate.generic import generic_block


def _poses(rec: pycolmap.Reconstruction) -> dict:
    return {im.name: im.cam_from_world().matrix() for im in rec.images.values()}


def test_refine_reconstruction_with_parsed_rig_config(tmp_path):
    block = generic_block(num_rigs=1, num_cameras_per_rig=3, num_frames_per_rig=12, num_points3D=300,
                          with_rigs=False, seed=11)
    rec = reconstruction_from_scene(block.observed)
    before = _poses(rec)
    write_rig_config(tmp_path / "rig.json", block.layout_truth, block.truth.cameras, block.sensor_from_rig_initial)
    parsed = json.loads((tmp_path / "rig.json").read_text())

    result = colmap_rig.refine(rec, rig_config=parsed,
                               options=colmap_rig.RefineOptions(image_sigma_px=0.5))
    out = result.reconstruction
    assert out is not rec and out.num_rigs() == 1 and out.num_frames() == 12
    assert result.summary.status.converged
    assert result.report["counts"]["sensors"] == 3
    assert abs(result.report["sigma0_px"] - 0.5) < 0.1                    # 0.5 px simulated noise
    # the input is not mutated
    after = _poses(rec)
    assert rec.num_rigs() == 3 and rec.num_frames() == 36 and all(np.array_equal(before[k], after[k]) for k in before)
    # the refined relative orientations are close to the truth (rotation within 0.1°)
    rig = next(iter(out.rigs.values()))
    truth = dict(zip(block.layout_truth.sensor_name, block.sensor_from_rig_truth.rotation))
    for sensor_id, pose in rig.non_ref_sensors.items():
        name = next(im.name for im in out.images.values() if im.camera_id == sensor_id.id).split("/")[0] + "/"
        angle = np.rad2deg(np.arccos(np.clip((np.trace(pose.rotation.matrix().T @ truth[name]) - 1) / 2, -1, 1)))
        assert angle < 0.1
