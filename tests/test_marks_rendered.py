"""Coded targets on rendered aerial imagery (simulate.render: a Maltese-cross block at 1024 × 768 with
ArUco markers on the ground): marks against the projected truth, no false detections on the textured
background, and marks detect → refine --control-points … --marks … end to end (check points within
3σ of their predicted σ)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from colmap_rig.camera.models import get_model
from colmap_rig.cli import main
from colmap_rig.config import RefineOptions, StatisticsOptions
from colmap_rig.io.colmap_model import read_model
from colmap_rig.io.control_files import read_marks
from colmap_rig.pipeline import refine_scene
from colmap_rig.simulate.block import write_block
from colmap_rig.simulate.render import RenderOptions, render_block, rendered_block
from colmap_rig.stats.points import point_precision_report

DICTIONARY = "DICT_4X4_250"              # the renderer's markers
CONTROL = ("0", "2", "6", "8", "4")      # corners and middle of the 3 × 3 marker grid
CHECK = ("1", "3", "5", "7")


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """4 exposures × 5 heads at 1024 × 768 (the tie-point model of the same block in model/), 9 markers."""
    out = tmp_path_factory.mktemp("aruco") / "block"
    block, cameras, surface = rendered_block("maltese", num_exposures=4, width=1024, height=768, num_markers=9,
                                             seed=1)
    write_block(block, out)
    render_block(block, surface, out / "images", cameras=cameras, options=RenderOptions(seed=1), progress=False)
    assert main(["-q", "marks", "detect", str(out / "images"), "--dictionary", DICTIONARY,
                 "--out", str(out / "marks.csv")]) == 0
    return out, block, cameras, surface


def _projected_truth(block, cameras, surface, name: str, marker: dict) -> tuple[np.ndarray, float]:
    """The true marker centre projected into image ``name`` (COLMAP px) and the marker's side there [px]."""
    truth = block.truth
    i = truth.image_name.index(name)
    pose = truth.cam_from_world()[i]
    c = truth.image_camera[i]
    pts = np.vstack([marker["centre"], marker["corners"]]) - truth.origin
    uv = get_model(cameras.model[c]).project(pts @ pose.rotation[0].T + pose.translation[0], cameras.params[c])[0]
    q = uv[1:]
    a, b = q[2] - q[0], q[3] - q[1]
    side = np.sqrt(0.5 * abs(a[0] * b[1] - a[1] * b[0]))
    return uv[0], float(side)


def test_marks_against_the_projected_truth(rendered):
    """Every detection is a true marker; the centres of markers ≥ 30 px lie within 0.1 px of the projected
    truth (the issue's figure), in every head: the markers here are near-parallel to the pixel grid in the
    nadir and side heads, where an edge locator that locks onto the grid was 0.3 px off."""
    out, block, cameras, surface = rendered
    found = read_marks(out / "marks.csv")
    markers = {str(m["id"]): m for m in surface.markers}
    assert set(found.point_name) <= set(markers)                 # no false detections on the texture
    err, sides, nadir = [], [], []
    for name, point, uv in zip(found.image_name, found.point_name, found.uv):
        truth_uv, side = _projected_truth(block, cameras, surface, name, markers[point])
        err.append(np.linalg.norm(uv - truth_uv))
        sides.append(side)
        nadir.append(name.startswith("nadir/"))
    err, sides, nadir = np.array(err), np.array(sides), np.array(nadir)
    big = sides >= 30
    assert big.sum() >= 30
    assert np.max(err[big]) < 0.1, f"max {np.max(err[big]):.3f} px (nadir {np.max(err[big & nadir]):.3f} px)"


def test_every_marker_in_view_is_found(rendered):
    """Markers whose projection lies inside an image at ≥ 30 px are detected there."""
    out, block, cameras, surface = rendered
    found = read_marks(out / "marks.csv")
    seen = set(zip(found.image_name, found.point_name))
    missed = []
    for name in block.truth.image_name:
        for m in surface.markers:
            uv, side = _projected_truth(block, cameras, surface, name, m)
            if side >= 30 and np.all(uv > 1.5 * side) and np.all(uv < np.array([1024, 768]) - 1.5 * side):
                if (name, str(m["id"])) not in seen:
                    missed.append((name, m["id"]))
    assert not missed


def _write_points(path: Path, surface, names, sigma: float) -> None:
    by_id = {str(m["id"]): m for m in surface.markers}
    rows = ["name,x,y,z,sx,sy,sz"] + [",".join([n, *(f"{v:.4f}" for v in by_id[n]["centre"]), *([str(sigma)] * 3)])
                                       for n in names]
    path.write_text("\n".join(rows) + "\n")


def test_detected_marks_define_the_datum_and_check_points_agree(rendered, tmp_path):
    """marks detect → refine --control-points (5 markers) --check-points (4) --marks: the block is in the control
    frame and every check point's error is within 3σ of its predicted σ — σ of the same point adjusted as a
    loose control point (σ 1 km: a named tie point) with the same marks."""
    out, block, cameras, surface = rendered
    _write_points(tmp_path / "gcp.csv", surface, CONTROL, 0.01)
    _write_points(tmp_path / "chk.csv", surface, CHECK, 0.01)
    common = ["-q", "refine", str(out / "model"), "--rig-config", str(out / "rig_config.json"), "--image-sigma-px",
              "0.5", "--marks", str(out / "marks.csv")]
    assert main([*common[:3], str(tmp_path / "ref"), *common[3:], "--control-points", str(tmp_path / "gcp.csv"),
                 "--check-points", str(tmp_path / "chk.csv"), "--no-point-covariances"]) == 0
    report = json.loads((tmp_path / "ref" / "report.json").read_text())
    check = {p["label"]: np.array(p["residual"], dtype=float) for p in report["control"]["check_points"]["points"]}
    assert set(check) == set(CHECK)

    # predicted σ: the check points adjusted as very loose control points, with their point covariances
    lines = (tmp_path / "gcp.csv").read_text().splitlines()
    loose = [ln.rsplit(",", 3)[0] + ",1000,1000,1000" for ln in (tmp_path / "chk.csv").read_text().splitlines()[1:]]
    (tmp_path / "loose.csv").write_text("\n".join(lines + loose) + "\n")
    options = dataclasses.replace(
        RefineOptions(), image_sigma_px=0.5, control_points=tmp_path / "loose.csv", marks=out / "marks.csv",
        grouping=dataclasses.replace(RefineOptions().grouping, rig_config=out / "rig_config.json"),
        statistics=dataclasses.replace(StatisticsOptions(), outlier_tests=False))
    outcome = refine_scene(read_model(out / "model"), options)
    _, arrays = point_precision_report(outcome)
    std = dict(zip(arrays["point_index"].tolist(), arrays["std"]))
    rows = outcome.problem.point_priors.point[len(CONTROL):]          # the loose rows, in the file's order
    truth = {str(m["id"]): np.array(m["centre"]) for m in surface.markers}
    for name, p in zip(CHECK, rows.tolist()):
        sigma = np.sqrt(std[p] ** 2 + 0.01 ** 2 / len(CONTROL))        # plus the control's own σ over the datum
        adjusted = outcome.scene.points_in_world[p] + outcome.scene.origin
        assert np.all(np.abs(adjusted - truth[name]) < 3 * sigma + 1e-9), (name, adjusted - truth[name], sigma)
        assert np.all(np.abs(check[name]) < 3 * sigma), (name, check[name], sigma)
