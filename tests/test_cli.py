"""The command line end to end on temporary models: simulate → inspect → group → refine."""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pycolmap
import pytest

from colmap_rig.cli import main


def _tree_hash(folder: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(folder.rglob("*")):
        if f.is_file():
            h.update(f.name.encode())
            h.update(f.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def maltese_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "m"
    assert main(["-q", "simulate", "maltese", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def maltese_shared_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "ms"
    assert main(["-q", "simulate", "maltese", str(out), "--shared-camera"]) == 0
    return out


@pytest.mark.parametrize("fixture", ["maltese_dir", "maltese_shared_dir"])
def test_inspect_maltese_reports_rig(fixture, request, capsys):
    sim = request.getfixturevalue(fixture)
    assert main(["-q", "inspect", str(sim / "model"), "--rig-config", str(sim / "rig_config.json")]) == 0
    text = capsys.readouterr().out
    assert "sensors 5" in text and "exposures 80" in text and "unmatched images 0" in text
    for name in ("nadir/", "forward/", "backward/", "left/", "right/"):
        assert name in text
    assert main(["-q", "inspect", str(sim / "model"), "--rig-config", str(sim / "rig_config.json"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)          # stdout carries only the JSON document
    assert doc["counts"]["sensors"] == 5 and doc["counts"]["exposures"] == 80
    assert doc["grouping"]["unmatched_images"] == []
    assert all(len(s["exposures_rejected"]) == 0 for s in doc["averaging"]["sensors"])
    if fixture == "maltese_shared_dir":
        assert len(doc["grouping"]["camera_splits"]) == 1   # one camera split into five


def test_group_writes_rig_model(maltese_dir, tmp_path, capsys):
    before = _tree_hash(maltese_dir)
    out = tmp_path / "g"
    assert main(["-q", "group", str(maltese_dir / "model"), str(out),
                 "--rig-config", str(maltese_dir / "rig_config.json")]) == 0
    rec = pycolmap.Reconstruction(out)
    assert rec.num_rigs() == 1 and rec.num_frames() == 80 and rec.num_images() == 400
    rig = next(iter(rec.rigs.values()))
    assert rig.num_sensors() == 5
    rigs = pycolmap.read_rig_config(out / "rig_config.json")
    assert len(rigs) == 1 and rigs[0].cameras[0].ref_sensor
    assert _tree_hash(maltese_dir) == before                 # the input is never written to
    # a non-empty output folder is refused without --overwrite, with one error line
    assert main(["-q", "group", str(maltese_dir / "model"), str(out),
                 "--rig-config", str(maltese_dir / "rig_config.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--overwrite" in err[0] and str(out) in err[0]


def test_bad_input_is_one_line_naming_the_file(tmp_path, capsys):
    missing = tmp_path / "nope"
    assert main(["-q", "inspect", str(missing)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(missing) in err[0]
    bad = tmp_path / "model"
    bad.mkdir()
    (bad / "cameras.bin").write_bytes(b"\x01\x00")
    (bad / "images.bin").write_bytes(b"\x00" * 8)
    (bad / "points3D.bin").write_bytes(b"\x00" * 8)
    assert main(["-q", "inspect", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cameras.bin" in err[0]


def test_refine_maltese_end_to_end(maltese_dir, tmp_path, capsys):
    out = tmp_path / "r"
    before = _tree_hash(maltese_dir)
    assert main(["-q", "refine", str(maltese_dir / "model"), str(out),
                 "--rig-config", str(maltese_dir / "rig_config.json"), "--image-sigma-px", "0.5"]) == 0
    text = capsys.readouterr().out
    assert "σ0" in text and "RMSRE" in text
    rec = pycolmap.Reconstruction(out)
    assert rec.num_rigs() == 1 and rec.num_frames() == 80
    report = json.loads((out / "report.json").read_text())
    c = report["counts"]
    assert c["redundancy"] == c["observations"] - c["parameters"] + c["datum_defect"]
    assert c["datum_defect"] == 7 and c["exposures"] == 80 and c["sensors"] == 5
    # 0.5 px simulated noise with image_sigma_px 0.5: σ0 ≈ 1, σ0_px ≈ 0.5 (within 5 %)
    assert abs(report["sigma0_px"] - 0.5) < 0.025 and abs(report["sigma0"] - 1.0) < 0.05
    assert report["termination"]["converged"]
    assert report["datum"]["numerical_rank_deficiency"] == 0 and report["datum"]["consistent"]
    assert report["rmsre_px"] < report["initial_rmsre_px"]
    assert {s["name"] for s in report["sensors"]} == {"nadir/", "forward/", "backward/", "left/", "right/"}
    assert sum(s["is_reference"] for s in report["sensors"]) == 1
    assert len(report["images"]) == 400 and len(report["exposures"]) == 80 and len(report["rigs"]) == 1
    assert sum(e["num_observations"] for e in report["exposures"]) == c["image_points"]
    assert abs(report["rigs"][0]["rms_px"] - report["rmsre_px"]) < 1e-12
    net = report["network"]
    assert sum(int(k) * n for k, n in net["rays_per_point"]["histogram"].items()) == c["image_points"]
    assert sum(net["intersection_angle_deg"]["counts"]) == c["points"]
    assert all(0 < s["coverage_mean"] <= 1 for s in net["coverage"]["sensors"])
    pycolmap.read_rig_config(out / "rig_config.json")
    assert _tree_hash(maltese_dir) == before


def test_refine_unconstrained_and_fixed_rig(maltese_dir, tmp_path):
    for mode, defect in (("unconstrained", 7), ("fixed-rig", 6)):
        out = tmp_path / mode
        assert main(["-q", "refine", str(maltese_dir / "model"), str(out), "--mode", mode,
                     "--rig-config", str(maltese_dir / "rig_config.json")]) == 0
        report = json.loads((out / "report.json").read_text())
        assert report["mode"] == mode and report["counts"]["datum_defect"] == defect
        rec = pycolmap.Reconstruction(out)
        assert rec.num_images() == 400
        assert np.isfinite(report["sigma0"])


def test_compare_prints_the_side_by_side_table(maltese_dir, tmp_path, capsys):
    assert main(["-q", "compare", str(maltese_dir / "model"), "--rig-config", str(maltese_dir / "rig_config.json"),
                 "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    ours, theirs = doc["colmap_rig"], doc["colmap"]
    # the same problem solved by both: same σ0 (computed the same way) and relative orientations
    assert abs(ours["sigma0"] - theirs["sigma0"]) < 1e-6 * ours["sigma0"]
    assert max(s["rotation_difference_arcsec"] for s in doc["sensors"]) < 0.01
    assert max(s["lever_arm_difference"] for s in doc["sensors"]) < 1e-5
    assert main(["-q", "compare", str(maltese_dir / "model"), "--rig-config", str(maltese_dir / "rig_config.json")]) == 0
    text = capsys.readouterr().out
    assert "colmap-rig" in text and "COLMAP" in text and "σ0 (unit weight)" in text
    out = tmp_path / "r"
    assert main(["-q", "refine", str(maltese_dir / "model"), str(out), "--rig-config",
                 str(maltese_dir / "rig_config.json"), "--compare-colmap"]) == 0
    assert "compare_colmap" in json.loads((out / "report.json").read_text())
    assert 'id="compare"' in (out / "report.html").read_text()


def test_reject_outliers_removes_injected_blunders_only(maltese_dir, tmp_path, capsys):
    from colmap_rig.io.colmap_model import read_model, write_model

    scene = read_model(maltese_dir / "model")
    rng = np.random.default_rng(5)
    bad = rng.choice(len(scene.obs_xy), 10, replace=False)
    xy = scene.obs_xy.copy()
    xy[bad] += rng.choice([-1.0, 1.0], (10, 2)) * 15.0                 # 15 px blunders in both coordinates
    keypoints = [k.copy() for k in scene.keypoints]
    for m in bad:
        keypoints[scene.obs_image[m]][scene.obs_keypoint[m]] = xy[m]
    write_model(scene.with_changes(obs_xy=xy, keypoints=tuple(keypoints)), tmp_path / "bad")
    injected = {(scene.image_name[scene.obs_image[m]], int(scene.point_id[scene.obs_point[m]])) for m in bad}

    out = tmp_path / "r"
    assert main(["-q", "refine", str(tmp_path / "bad"), str(out), "--rig-config", str(maltese_dir / "rig_config.json"),
                 "--reject-outliers", "30", "--no-html"]) == 0
    assert "removed in" in capsys.readouterr().out
    report = json.loads((out / "report.json").read_text())
    removed = {(r["image_name"], r["point_id"]) for r in report["outliers"]["removed"]}
    assert removed <= injected and len(removed) >= 6                  # blunders on two-ray points are untestable
    assert report["outliers"]["num_flagged"] == 0
    rs = report["outliers"]["redundancy_sum"]
    assert abs(rs["total"] - rs["counted"]) < 1e-6 * rs["counted"]


def test_report_is_drawn_again_from_the_saved_state(maltese_dir, tmp_path, capsys):
    out, again = tmp_path / "r", tmp_path / "again"
    assert main(["-q", "refine", str(maltese_dir / "model"), str(out), "--rig-config",
                 str(maltese_dir / "rig_config.json"), "--no-outlier-tests"]) == 0
    assert main(["-q", "report", str(out), "--out", str(again)]) == 0
    assert json.loads((again / "report.json").read_text()) == json.loads((out / "report.json").read_text())
    first, second = (out / "report.html").read_text(), (again / "report.html").read_text()
    assert second.count("<svg aria-label=") == first.count("<svg aria-label=") == 6
    assert first.split('<h2 id="figures">')[0] == second.split('<h2 id="figures">')[0]   # same tables
    capsys.readouterr()
    assert main(["-q", "report", str(maltese_dir / "model"), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "report.json" in err[0]


def test_progress_bar_only_on_a_terminal(monkeypatch):
    """The LM bar is drawn on a terminal's stderr; elsewhere there is none (the log lines report progress)."""
    import io

    from colmap_rig import cli as cli_module

    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    monkeypatch.setattr(sys, "stderr", io.StringIO())
    assert cli_module._progress_bar() == (None, None)
    monkeypatch.setattr(sys, "stderr", Terminal())
    bar, update = cli_module._progress_bar()
    update(SimpleNamespace(cost=1.5, lam=1e-3))
    assert bar.n == 1
    bar.close()
