"""Rendered images → ``colmap-rig sfm`` → refined rig model, against the rendered truth.

One small aerial block (6 exposures × 5 heads at 400×300) is rendered and run through the CLI once
(pycolmap SIFT, exhaustive matching, COLMAP's rig configuration, incremental mapping without its
closing global BA, our final adjustment); the tests read what it wrote. COLMAP's full mapper (its
closing rig BA kept) maps the same database once more for the comparison.
"""

import copy
import json
import logging
import shutil
from types import SimpleNamespace

import numpy as np
import pycolmap
import pytest

import colmap_rig
from colmap_rig import pipeline
from colmap_rig.cli import main
from colmap_rig.config import AveragingOptions, GroupingOptions, RefineOptions
from colmap_rig.errors import InputError
from colmap_rig.io import sfm as sfm_io
from colmap_rig.io.colmap_model import read_model
from colmap_rig.report.summary import sfm_summary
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
    colours = np.array([p.color for p in pycolmap.Reconstruction(str(out / "sparse" / "0")).points3D.values()])
    assert np.mean(colours.sum(axis=1) > 0) > 0.99                 # taken from the images (black: none)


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


# ---------------------------------------------------------------- what real SfM output needs (issue 11, item 5),
# built from the mapper's model of the rendered block by pycolmap edits

KEEP_SCALE = RefineOptions(averaging=AveragingOptions(estimate_scale=False))   # its 0.1–0.2 m lever arms at 93 m
CAMERA = pycolmap.SensorType.CAMERA


@pytest.fixture(scope="module")
def model(run):
    return pycolmap.Reconstruction(str(run.out / "sparse" / "0")), run.out.parent / "block" / "rig_config.json"


def unrigged(rec, *, per_image_cameras=False, keep=lambda name: True):
    """``rec`` as pycolmap's mapper gives it without rigs: a trivial rig and frame per image, per-image cameras
    or the sensors' cameras, only the images ``keep`` accepts (tracks cut to them, shorter than 2 dropped)."""
    out = pycolmap.Reconstruction()
    kept = {i: im for i, im in sorted(rec.images.items()) if im.has_pose and keep(im.name)}
    for i, im in kept.items():
        cid = i if per_image_cameras else im.camera_id
        if cid not in out.cameras:
            camera = copy.copy(rec.cameras[im.camera_id])
            camera.camera_id = cid
            out.add_camera(camera)
            rig = pycolmap.Rig(rig_id=cid)
            rig.add_ref_sensor(pycolmap.sensor_t(CAMERA, cid))
            out.add_rig(rig)
        frame = pycolmap.Frame()
        frame.frame_id, frame.rig_id, frame.rig_from_world = i, cid, im.cam_from_world()
        frame.add_data_id(pycolmap.data_t(pycolmap.sensor_t(CAMERA, cid), i))
        out.add_frame(frame)
        points2D = pycolmap.Point2DList([pycolmap.Point2D(p.xy) for p in im.points2D])
        out.add_image(pycolmap.Image(name=im.name, points2D=points2D, camera_id=cid, image_id=i, frame_id=i))
    for point in rec.points3D.values():
        track = [e for e in point.track.elements if e.image_id in kept]
        if len(track) >= 2:
            out.add_point3D(point.xyz, pycolmap.Track(track), point.color)
    return out


def lever_arms(result):
    return np.linalg.norm(result.outcome.rig_scene.sensor_from_rig.target_origin_in_source(), axis=1)


def test_a_model_from_colmaps_rig_workflow_is_grouped_by_its_own_rigs_with_or_without_the_config(model):
    rec, config = model
    assert rec.num_rigs() == 1 and rec.num_frames() == 6
    own = colmap_rig.refine(pycolmap.Reconstruction(rec), options=KEEP_SCALE)
    given = colmap_rig.refine(pycolmap.Reconstruction(rec), rig_config=config, options=KEEP_SCALE)
    assert own.report["grouping"]["source"] == "model" and given.report["grouping"]["source"] == "rig_config"
    for result in (own, given):
        assert (result.report["counts"]["sensors"], result.report["counts"]["exposures"]) == (5, 6)
        assert sorted(s["name"] for s in result.report["grouping"]["sensors"]) == ["backward/", "forward/", "left/",
                                                                                 "nadir/", "right/"]
        assert result.summary.status.converged
    # the config's calibration replaces the mapper's intrinsics (held here): the optimum moves a little
    assert len(given.report["grouping"]["replaced_intrinsics"]) == 5 and not own.report["grouping"].get(
        "replaced_intrinsics")
    assert own.summary.final_cost == pytest.approx(given.summary.final_cost, rel=1e-3)


def test_per_image_cameras_of_one_sensor_refused_in_one_line_or_merged(model):
    rec, config = model
    with pytest.raises(InputError, match=r"sensor 'nadir/' has images with 6 cameras .* --merge-cameras "
                                         r"\(grouping.merge_cameras: true\)"):
        colmap_rig.refine(unrigged(rec, per_image_cameras=True), rig_config=config, options=KEEP_SCALE)
    merge = RefineOptions(averaging=KEEP_SCALE.averaging, grouping=GroupingOptions(merge_cameras=True))
    merged = colmap_rig.refine(unrigged(rec, per_image_cameras=True), rig_config=config, options=merge)
    shared = colmap_rig.refine(unrigged(rec), rig_config=config, options=KEEP_SCALE)
    merges = merged.report["grouping"]["camera_merges"]
    assert len(merges) == 5 and {m["num_images"] for m in merges} == {6}
    assert merged.reconstruction.num_cameras() == 5 and merged.report["counts"]["exposures"] == 6
    assert merged.summary.final_cost == pytest.approx(shared.summary.final_cost, rel=1e-6)


def test_images_missing_from_some_exposures_leave_the_exposures_with_the_heads_they_have(model):
    rec, config = model
    missing = {"left/0002.png", "left/0004.png", "forward/0003.png"}
    result = colmap_rig.refine(unrigged(rec, keep=lambda name: name not in missing), rig_config=config,
                               options=KEEP_SCALE)
    assert (result.report["counts"]["images"], result.report["counts"]["exposures"]) == (27, 6)
    assert {(m["frame"], tuple(m["missing"])) for m in result.report["grouping"]["exposures_missing_sensors"]} == {
        ("0002.png", ("left/",)), ("0003.png", ("forward/",)), ("0004.png", ("left/",))}
    assert result.summary.status.converged


def test_heads_of_one_exposure_in_two_models_are_said_and_each_model_keeps_its_heads(model):
    rec, config = model
    in_a = lambda name: name[-8:] < "0005.png" or name in ("nadir/0005.png", "forward/0005.png")  # noqa: E731
    a, b = unrigged(rec, keep=in_a), unrigged(rec, keep=lambda name: not in_a(name))
    split = sfm_io.exposures_split_across_models({0: a, 1: b}, pycolmap.read_rig_config(str(config)))
    assert split == {"0005.png": [0, 1]}
    assert ("warning: 1 exposures have heads registered in different models (0005.png in models 0/1)"
            in sfm_summary({"num_images": 30, "images": "x", "exposures_split_across_models": split}))
    result = colmap_rig.refine(a, rig_config=config, options=KEEP_SCALE)
    assert result.report["counts"]["exposures"] == 5
    assert [(m["frame"], sorted(m["missing"])) for m in result.report["grouping"]["exposures_missing_sensors"]] == [
        ("0005.png", ["backward/", "left/", "right/"])]


def scaled(rec, scale):
    out = pycolmap.Reconstruction(rec)
    out.transform(pycolmap.Sim3d(scale, pycolmap.Rotation3d(), np.zeros(3)))
    return out


def test_arbitrary_scale_without_metric_lever_arms_keeps_them_in_model_units(model, tmp_path):
    rec, config = model
    prefixes = tmp_path / "prefixes.json"          # the rig config without cam_from_rig
    prefixes.write_text(json.dumps([{"cameras": [{k: c[k] for k in ("image_prefix", "ref_sensor") if k in c}
                                                 for c in json.loads(config.read_text())[0]["cameras"]]}]))
    small, large = (colmap_rig.refine(scaled(rec, s), rig_config=prefixes) for s in (0.0123, 57.0))
    for result in (small, large):
        assert result.report["averaging"]["units"] == "model" and result.report["averaging"]["scale"] is None
    np.testing.assert_allclose(lever_arms(small)[1:] / 0.0123, lever_arms(large)[1:] / 57.0, rtol=1e-3)


def test_arbitrary_scale_with_metric_lever_arms_refused_in_one_line_or_warned(model, caplog):
    rec, config = model
    with pytest.raises(InputError, match="the model is not metric and these lever arms cannot make it so"):
        colmap_rig.refine(scaled(rec, 0.0123), rig_config=config)
    with caplog.at_level(logging.WARNING, logger="colmap_rig"):     # whatever level an earlier test left it at
        kept = colmap_rig.refine(scaled(rec, 0.0123), rig_config=config, options=KEEP_SCALE)
    assert any("the model is not at the rig's scale" in r.message for r in caplog.records)
    assert 40 < kept.report["averaging"]["given_to_model_lever_arm_ratio"] < 160        # metric / 0.0123 ≈ 81
    assert kept.summary.status.converged
    metric = colmap_rig.refine(pycolmap.Reconstruction(rec), rig_config=config, options=KEEP_SCALE)
    np.testing.assert_allclose(lever_arms(kept)[1:] / 0.0123, lever_arms(metric)[1:], rtol=1e-3)


def test_a_refused_adjustment_keeps_the_sfm_and_says_how_to_adjust_again(run, tmp_path, monkeypatch, capsys):
    """Without --keep-model-scale the block's short lever arms cannot fix the scale: the refusal comes after the
    SfM, which stays in OUT (the SfM stages replayed from the fixture's output)."""
    def mapping(database, images, sparse, options, on_image=None):
        shutil.copytree(run.out / "sparse" / "0", sparse / "0")
        return {0: pycolmap.Reconstruction(str(sparse / "0"))}

    monkeypatch.setattr(sfm_io, "extract_features",
                        lambda database, *a: shutil.copyfile(run.out / "database.db", database))
    monkeypatch.setattr(sfm_io, "apply_rigs", lambda *a: None)
    monkeypatch.setattr(sfm_io, "match", lambda *a: None)
    monkeypatch.setattr(sfm_io, "incremental_mapping", mapping)
    out = tmp_path / "out"
    assert main(["-q", "sfm", str(run.out.parent / "block" / "images"), str(out), "--rig-config",
                 str(run.out.parent / "block" / "rig_config.json"), "--no-html"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "scale is ill-determined" in err[0]
    assert f"the SfM is kept in {out}: adjust it again with colmap-rig refine {out / 'sparse' / '0'}" in err[0]
    assert (out / "database.db").exists() and (out / "sparse" / "0" / "images.bin").exists()
    assert not (out / "refined").exists()
    assert json.loads((out / "sfm.json").read_text())["adjustment_refused"]["model"] == 0


def test_pycolmaps_info_lines_are_held_back_during_the_stages_unless_debug(caplog):
    """pycolmap's glog INFO lines (several per image and per bundle adjustment) are not printed while an
    sfm stage runs, except with -vv; the level is restored afterwards."""
    before = pycolmap.logging.minloglevel
    caplog.set_level(logging.INFO, logger="colmap_rig")
    with sfm_io.pycolmap_log_level():
        assert pycolmap.logging.minloglevel == int(pycolmap.logging.Level.WARNING)
    assert pycolmap.logging.minloglevel == before
    caplog.set_level(logging.DEBUG, logger="colmap_rig")
    with sfm_io.pycolmap_log_level():
        assert pycolmap.logging.minloglevel == before
