"""Rendered images → ``colmap-rig sfm`` → refined rig model, against the rendered truth.

One small aerial block (6 exposures × 5 heads at 400×300) is rendered and run through the CLI once
(pycolmap SIFT, exhaustive matching, COLMAP's rig configuration, incremental mapping without its
closing global BA, our final adjustment); the tests read what it wrote. COLMAP's full mapper (its
closing rig BA kept) maps the same database once more for the comparison.
"""

import json
import shutil
from types import SimpleNamespace

import numpy as np
import pycolmap
import pytest

from colmap_rig import pipeline
from colmap_rig.cli import main
from colmap_rig.io import sfm as sfm_io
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
    events = []          # the skip-mode mapper's registrations and global refinements, in order
    register, refine = sfm_io._register_next_frame, sfm_io._global_refinement

    def registered(*args):
        image_id, candidates = register(*args)
        events.extend(["register"] if image_id is not None else [])
        return image_id, candidates

    shown = []           # what report.html is given to draw (the page itself is drawn in test_thumbnails)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sfm_io, "_register_next_frame", registered)
        mp.setattr(sfm_io, "_global_refinement", lambda *args: (events.append("global"), refine(*args)))
        mp.setattr(pipeline, "write_report_html", lambda *args, thumbnails=None, **kw: shown.append(thumbnails))
        code = main(["-q", "sfm", str(root / "block" / "images"), str(out), "--rig-config",
                     str(root / "block" / "rig_config.json"), "--keep-model-scale", "--max-features", "1000"])
    assert code == 0
    return SimpleNamespace(out=out, truth=truth, sfm=json.loads((out / "sfm.json").read_text()),
                           report=json.loads((out / "refined" / "report.json").read_text()), events=events,
                           shown=shown)


@pytest.fixture(scope="module")
def kept(run, tmp_path_factory):
    """COLMAP's mapper as it is (its closing global BA with rigs) on the same database."""
    root = tmp_path_factory.mktemp("kept")
    shutil.copyfile(run.out / "database.db", root / "database.db")
    models = sfm_io.incremental_mapping(root / "database.db", run.out.parent / "block" / "images", root / "sparse",
                                        sfm_io.SfmOptions(num_threads=2, mapper_final_ba="keep"))
    assert len(models) == 1 and models[0].num_reg_images() == 30
    return root / "sparse" / "0"


def test_every_image_registered_and_sigma0_in_sifts_range(run):
    out, truth, sfm, report = run.out, run.truth, run.sfm, run.report
    assert sfm["models"][0]["registered_images"] == 30 == len(truth["cam_from_world"])
    assert sfm["database"]["rigs"] == 1 and sfm["database"]["frames"] == 6
    assert 0.1 < report["sigma0_px"] < 1.5          # SIFT localisation on rendered texture
    assert (out / "database.db").exists() and (out / "sparse" / "0" / "images.bin").exists()
    assert pycolmap.Reconstruction(str(out / "refined")).num_reg_images() == 30


def test_relative_orientations_against_truth(run):
    out, truth = run.out, run.truth
    err = errors_against_truth(read_model(out / "refined"), truth)
    obliques = [s for s in err["sensors"] if s["sensor"] != "nadir/"]
    assert len(obliques) == 4
    assert max(s["rotation_error_arcsec"] for s in obliques) < ROTATION_ARCSEC
    assert max(s["lever_arm_direction_error_deg"] for s in obliques) < LEVER_DIRECTION_DEG


def test_the_mappers_closing_global_ba_is_skipped_and_said(run):
    sfm, events = run.sfm, run.events
    assert sfm["sfm"]["mapper_final_ba"] == "skip" and sfm["mapper_final_ba"].startswith("skipped")
    # every frame registered, then at most the periodic global refinement that registration triggered:
    # not the retry refinement nor the closing global BA COLMAP's pipeline runs after it
    assert events.count("register") == 6 - 2                       # the initial pair, then one per frame
    last = len(events) - 1 - events[::-1].index("register")
    assert events[last + 1:] in ([], ["global"])


def test_ours_at_least_as_close_to_the_truth_as_colmaps_rig_ba(run, kept):
    out, truth = run.out, run.truth
    ours = errors_against_truth(read_model(out / "refined"), truth)
    theirs = errors_against_truth(read_model(kept), truth)          # the mapper with its closing rig BA
    rot = lambda e: np.sqrt(np.mean([s["rotation_error_arcsec"] ** 2 for s in e["sensors"] if s["sensor"] != "nadir/"]))  # noqa: E731
    assert rot(ours) <= 1.05 * rot(theirs) + 1.0
    assert ours["exposure_centre_rms"] <= 1.05 * theirs["exposure_centre_rms"] + 1e-3


def test_report_html_gets_the_residuals_on_the_sfm_images(run):
    shown = run.shown
    assert len(shown) == 1
    thumbnails, scale = shown[0]
    assert len(thumbnails) == 6 and scale > 0                     # the 6 worst images by RMS
    assert all(t.jpeg is not None and t.jpeg[:3] == b"\xff\xd8\xff" for t in thumbnails)
