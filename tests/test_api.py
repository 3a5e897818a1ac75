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


def test_a_rig_model_is_updated_in_place_as_if_rebuilt():
    """A model that already has its rigs keeps its structure: the result is the input's copy with
    refined values, identical to the Reconstruction rebuilt from the refined scene; input untouched."""
    from colmap_rig.io.colmap_model import _same_structure, scene_from_reconstruction

    block = generic_block(num_rigs=1, num_cameras_per_rig=3, num_frames_per_rig=10, num_points3D=300,
                          with_rigs=True, seed=5)
    rec = reconstruction_from_scene(block.observed)
    before = _poses(rec)
    result = colmap_rig.refine(rec)
    assert _same_structure(scene_from_reconstruction(rec), result.outcome.scene)      # the in-place path
    out, rebuilt = result.reconstruction, reconstruction_from_scene(result.outcome.scene)
    assert out is not rec and all(np.array_equal(before[k], v) for k, v in _poses(rec).items())
    assert _poses(out).keys() == _poses(rebuilt).keys()
    for name, pose in _poses(out).items():
        np.testing.assert_allclose(pose, _poses(rebuilt)[name], atol=1e-12)
    assert sorted(out.points3D) == sorted(rebuilt.points3D)
    for pid, point in out.points3D.items():
        np.testing.assert_allclose(point.xyz, rebuilt.points3D[pid].xyz, atol=1e-12)
        assert abs(point.error - rebuilt.points3D[pid].error) < 1e-9
    for rid, rig in out.rigs.items():
        for sensor, pose in rig.non_ref_sensors.items():
            np.testing.assert_allclose(pose.matrix(), rebuilt.rigs[rid].non_ref_sensors[sensor].matrix(), atol=1e-12)
    again = scene_from_reconstruction(out)
    np.testing.assert_array_equal(again.obs_xy, scene_from_reconstruction(rec).obs_xy)


def test_updated_reconstruction_changes_camera_models_and_falls_back_on_new_structure():
    import dataclasses

    from colmap_rig.io import colmap_model

    block = generic_block(num_rigs=1, num_cameras_per_rig=2, num_frames_per_rig=6, num_points3D=120,
                          with_rigs=True, seed=3)
    rec = reconstruction_from_scene(block.observed)
    scene = colmap_model.scene_from_reconstruction(rec)
    cams = scene.cameras
    full = tuple(np.concatenate([p[:1], p[:1], p[1:3], np.zeros(8)]) if m == "SIMPLE_PINHOLE" else
                 np.concatenate([p[:4], np.zeros(8)]) for m, p in zip(cams.model, cams.params))
    changed = scene.with_changes(cameras=dataclasses.replace(cams, model=("FULL_OPENCV",) * len(cams), params=full),
                                 points_in_world=scene.points_in_world + 0.01)
    assert colmap_model._same_structure(scene, changed)
    out = colmap_model.updated_reconstruction(rec, scene, changed)
    for c, cid in enumerate(cams.camera_id.tolist()):
        assert out.cameras[cid].model_name == "FULL_OPENCV" and rec.cameras[cid].model_name == cams.model[c]
        np.testing.assert_array_equal(out.cameras[cid].params, full[c])
    pid = int(scene.point_id[0])
    np.testing.assert_allclose(out.points3D[pid].xyz, rec.points3D[pid].xyz + 0.01, atol=1e-12)
    fewer = scene.with_changes(obs_image=scene.obs_image[1:], obs_point=scene.obs_point[1:],
                               obs_keypoint=scene.obs_keypoint[1:], obs_xy=scene.obs_xy[1:])
    assert not colmap_model._same_structure(scene, fewer)
    rebuilt = colmap_model.updated_reconstruction(rec, scene, fewer)
    assert rebuilt.compute_num_observations() == rec.compute_num_observations() - 1
