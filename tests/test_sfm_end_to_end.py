"""Rendered images → ``colmap-rig sfm`` → refined rig model, against the rendered truth.

One small aerial block (6 exposures × 5 heads at 400×300) is rendered and run through the CLI once
(pycolmap SIFT, exhaustive matching, COLMAP's rig configuration, incremental mapping, our final
adjustment); the tests read what it wrote.
"""

import json

import numpy as np
import pycolmap
import pytest

from colmap_rig.cli import main
from colmap_rig.io.colmap_model import read_model
from colmap_rig.simulate.evaluate import errors_against_truth
from colmap_rig.simulate.render import simulate_images

ROTATION_ARCSEC = 300.0      # formal σ of the obliques here: 40–150″ (lever arms 0.2 m at 93 m flying height)
LEVER_DIRECTION_DEG = 45.0


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("sfm")
    truth = simulate_images("maltese", root / "block", num_exposures=6, width=400, height=300, progress=False)
    out = root / "out"
    code = main(["-q", "sfm", str(root / "block" / "images"), str(out), "--rig-config",
                 str(root / "block" / "rig_config.json"), "--keep-model-scale", "--max-features", "1000", "--no-html"])
    assert code == 0
    return out, truth, json.loads((out / "sfm.json").read_text()), json.loads((out / "refined" / "report.json").read_text())


def test_every_image_registered_and_sigma0_in_sifts_range(run):
    out, truth, sfm, report = run
    assert sfm["models"][0]["registered_images"] == 30 == len(truth["cam_from_world"])
    assert sfm["database"]["rigs"] == 1 and sfm["database"]["frames"] == 6
    assert 0.1 < report["sigma0_px"] < 1.5          # SIFT localisation on rendered texture
    assert (out / "database.db").exists() and (out / "sparse" / "0" / "images.bin").exists()
    assert pycolmap.Reconstruction(str(out / "refined")).num_reg_images() == 30


def test_relative_orientations_against_truth(run):
    out, truth, _, _ = run
    err = errors_against_truth(read_model(out / "refined"), truth)
    obliques = [s for s in err["sensors"] if s["sensor"] != "nadir/"]
    assert len(obliques) == 4
    assert max(s["rotation_error_arcsec"] for s in obliques) < ROTATION_ARCSEC
    assert max(s["lever_arm_direction_error_deg"] for s in obliques) < LEVER_DIRECTION_DEG


def test_ours_at_least_as_close_to_the_truth_as_colmaps_rig_ba(run):
    out, truth, _, _ = run
    ours = errors_against_truth(read_model(out / "refined"), truth)
    theirs = errors_against_truth(read_model(out / "sparse" / "0"), truth)    # the mapper's final BA with rigs
    rot = lambda e: np.sqrt(np.mean([s["rotation_error_arcsec"] ** 2 for s in e["sensors"] if s["sensor"] != "nadir/"]))  # noqa: E731
    assert rot(ours) <= 1.05 * rot(theirs) + 1.0
    assert ours["exposure_centre_rms"] <= 1.05 * theirs["exposure_centre_rms"] + 1e-3
