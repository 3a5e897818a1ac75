"""What a pycolmap user meets between incremental_mapping and refine (issue 11, items 3 and 5)."""

from __future__ import annotations

import logging
import time

import numpy as np
import pycolmap
import pytest

import colmap_rig
from colmap_rig import pipeline
from colmap_rig.cli import main
from colmap_rig.errors import InputError
from colmap_rig.io.colmap_model import reconstruction_from_scene, write_model
from colmap_rig.io.rig_config import write_rig_config
from colmap_rig.report.summary import grouping_summary, refine_summary
from colmap_rig.simulate.generic import generic_block


@pytest.fixture(scope="module")
def block():
    return generic_block(num_rigs=1, num_cameras_per_rig=3, num_frames_per_rig=10, num_points3D=300,
                         with_rigs=False, seed=21)


def test_pycolmaps_own_rig_config_objects_are_accepted(block, tmp_path):
    write_rig_config(tmp_path / "rig.json", block.layout_truth, block.truth.cameras, block.sensor_from_rig_initial)
    configs = pycolmap.read_rig_config(str(tmp_path / "rig.json"))
    from_objects = colmap_rig.refine(reconstruction_from_scene(block.observed), rig_config=configs)
    from_file = colmap_rig.refine(reconstruction_from_scene(block.observed), rig_config=tmp_path / "rig.json")
    assert from_objects.report["counts"]["sensors"] == 3
    assert from_objects.summary.final_cost == pytest.approx(from_file.summary.final_cost, rel=1e-9)


def test_an_image_that_did_not_register_is_posed_by_its_exposure_and_the_rig(block, tmp_path):
    write_rig_config(tmp_path / "rig.json", block.layout_truth, block.truth.cameras, block.sensor_from_rig_initial)
    rec = reconstruction_from_scene(block.observed)
    image = next(im for im in rec.images.values() if im.name.endswith("0003.png") and not im.name.startswith(
        block.layout_truth.sensor_name[0]))
    rec.deregister_frame(image.frame_id)
    result = colmap_rig.refine(rec, rig_config=tmp_path / "rig.json")
    assert result.summary.status.converged and rec.num_reg_images() == 29
    out = result.reconstruction
    assert out.num_reg_images() == 30 and out.image(image.image_id).has_pose     # rig_from_world ∘ sensor_from_rig
    assert out.image(image.image_id).num_points3D == 0                           # no observations invented


def test_no_rigs_and_no_grouping_is_said_in_the_log_and_the_summary(block, caplog):
    with caplog.at_level(logging.WARNING):
        result = colmap_rig.refine(reconstruction_from_scene(block.observed))
    assert any("no rigs" in r.message for r in caplog.records)
    assert "warning: no rigs: the model has none and no grouping was given" in refine_summary(result.report)


def test_existing_output_is_refused_before_any_work(block, tmp_path, monkeypatch):
    write_model(block.observed, tmp_path / "model")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "keep.txt").write_text("x")
    monkeypatch.setattr(pipeline, "refine_scene", lambda *a, **k: pytest.fail("adjusted before the check"))
    with pytest.raises(InputError, match="output folder exists and is not empty"):
        pipeline.refine_model(tmp_path / "model", tmp_path / "out", colmap_rig.RefineOptions())


def test_averaging_table_labels_dispersions_in_model_units(block, tmp_path):
    write_model(block.observed, tmp_path / "model")
    write_rig_config(tmp_path / "rig.json", block.layout_truth, block.truth.cameras, block.sensor_from_rig_initial)
    report = pipeline.inspect_model(tmp_path / "model", colmap_rig.RefineOptions(
        grouping=colmap_rig.config.GroupingOptions(rig_config=tmp_path / "rig.json")))
    assert report["averaging"]["dispersion_units"] == "model"
    assert "centre dispersion in model units, lever arms in" in grouping_summary(report)


def test_sfm_refuses_a_flat_image_folder_and_an_existing_output_at_once(tmp_path, capsys):
    from colmap_rig.imageio import write_image

    write_image(tmp_path / "flat" / "a.png", np.zeros((8, 8), np.uint8))
    assert main(["sfm", str(tmp_path / "flat"), str(tmp_path / "o1")]) == 2
    assert "one folder per sensor" in capsys.readouterr().err
    (tmp_path / "o2").mkdir()
    (tmp_path / "o2" / "x").write_text("x")
    t0 = time.perf_counter()
    assert main(["sfm", str(tmp_path / "flat"), str(tmp_path / "o2")]) == 2
    assert "output folder exists" in capsys.readouterr().err and time.perf_counter() - t0 < 60


def test_python_sfm_refuses_an_existing_output_before_any_work(tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "x").write_text("x")
    with pytest.raises(InputError, match="output folder exists"):
        colmap_rig.sfm(tmp_path / "images", tmp_path / "out")
