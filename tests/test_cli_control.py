"""`colmap-rig refine` end to end with self-calibration, control/check points and GNSS exposure priors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from colmap_rig.cli import main
from colmap_rig.config import load_options
from colmap_rig.geometry import so3


@pytest.fixture(scope="module")
def sim(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "m"
    assert main(["-q", "simulate", "maltese", str(out)]) == 0
    return out


def _refine(sim: Path, out: Path, *extra: str) -> dict:
    """`colmap-rig refine` of the simulated block with its rig config and ``extra`` flags; the report."""
    assert main(["-q", "refine", str(sim / "model"), str(out), "--rig-config", str(sim / "rig_config.json"),
                 *extra]) == 0
    return json.loads((out / "report.json").read_text())


def _truth(sim: Path) -> dict:
    return json.loads((sim / "truth.json").read_text())


def _spread_points(truth: dict, k: int, seed: int) -> list[tuple[int, np.ndarray]]:
    """k truth points spread over the block (farthest-point order from a random start)."""
    ids = np.array([int(i) for i in truth["points3D"]])
    xyz = np.array([truth["points3D"][str(i)] for i in ids])
    rng = np.random.default_rng(seed)
    chosen = [int(rng.integers(len(ids)))]
    d = np.linalg.norm(xyz - xyz[chosen[0]], axis=1)
    for _ in range(k - 1):
        chosen.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(xyz - xyz[chosen[-1]], axis=1))
    return [(int(ids[c]), xyz[c]) for c in chosen]


def _write_control(path: Path, rows: list[tuple[int, np.ndarray]], sigmas: list[tuple]) -> None:
    lines = ["point3D_id,x,y,z,sx,sy,sz"]
    for (pid, xyz), sig in zip(rows, sigmas):
        vals = [f"{v:.6f}" if s != "" else "" for v, s in zip(xyz, sig)]
        lines.append(",".join([str(pid), *vals, *(str(s) for s in sig)]))
    path.write_text("\n".join(lines) + "\n")


def _write_gnss(path: Path, truth: dict, sigma: float, seed: int, attitude_sigma_deg: float | None = None) -> None:
    """GNSS positions of the nadir (reference) cameras, optionally with their INS attitude (ω, φ, κ)."""
    rng = np.random.default_rng(seed)
    lines = ["image_name,x,y,z,sx,sy,sz" + (",omega,phi,kappa,somega,sphi,skappa" if attitude_sigma_deg else "")]
    for name, pose in truth["cam_from_world"].items():
        if not name.startswith("nadir/"):
            continue
        q, t = np.array(pose["quat_wxyz"]), np.array(pose["translation"])
        R = pycolmap.Rotation3d(np.array([q[1], q[2], q[3], q[0]])).matrix()
        centre = -R.T @ t + rng.normal(0, sigma, 3)
        line = f"{name},{centre[0]:.4f},{centre[1]:.4f},{centre[2]:.4f},{sigma},{sigma},{sigma}"
        if attitude_sigma_deg:
            opk = np.rad2deg(so3.omega_phi_kappa_from_world_from_rig(R.T[None])[0])
            opk += rng.normal(0, attitude_sigma_deg, 3)
            line += "," + ",".join(f"{a:.6f}" for a in opk) + f",{attitude_sigma_deg}" * 3
        lines.append(line)
    path.write_text("\n".join(lines) + "\n")


def test_self_calibration_with_control_check_points_and_gnss(sim, tmp_path, capsys):
    truth = _truth(sim)
    points = _spread_points(truth, 10, seed=1)
    control, check = points[:7], points[7:]
    # fixed, weighted, planimetric-only, height-only
    sig = [(0, 0, 0), (0.02, 0.02, 0.02), (0.02, 0.02, 0.02), (0.02, 0.02, ""), ("", "", 0.02), (0.02, 0.02, 0.03),
           (0.02, 0.02, 0.02)]
    _write_control(tmp_path / "gcp.csv", control, sig)
    _write_control(tmp_path / "chk.csv", check, [(0.0, 0.0, 0.0)] * len(check))
    _write_gnss(tmp_path / "gnss.csv", truth, 0.05, seed=2)
    (tmp_path / "cfg.yaml").write_text(
        "image_sigma_px: 0.5\n"
        "cameras:\n  - {camera_id: all, refine: [focal, principal_point], priors: {}}\n"
        "control_points: gcp.csv\ncheck_points: chk.csv\nexposure_priors: gnss.csv\n")
    out = tmp_path / "r"
    report = _refine(sim, out, "--config", str(tmp_path / "cfg.yaml"))
    assert report["counts"]["datum_defect"] == 0 and report["counts"]["gauge"] == []
    assert abs(report["sigma0_px"] - 0.5) < 0.05
    points = report["points"]                      # per-point covariances: on by default in the CLI
    assert points["adjustment"]["num_points"] > 800 and "control" in points["adjustment"]["datum"]
    assert points["inner_constraint"] is None      # the control defines the datum
    ctl = report["control"]
    assert ctl["control_points"]["rms"]["x"] < 0.05 and ctl["control_points"]["rms"]["z"] < 0.1
    fixed = ctl["control_points"]["points"][0]
    np.testing.assert_allclose(fixed["residual"], 0.0, atol=1e-6)
    height_only = ctl["control_points"]["points"][4]
    assert height_only["residual"][0] is None and height_only["residual"][2] is not None
    assert ctl["check_points"]["rms"]["x"] < 0.2 and ctl["check_points"]["rms"]["z"] < 0.3
    assert ctl["exposure_priors"]["num_exposures"] == 80 and ctl["exposure_priors"]["rms"]["z"] < 0.1
    cams = report["cameras"]
    assert len(cams) == 5 and all(c["std"]["fx"] > 0 for c in cams)
    # the output is in the control frame: a check point's adjusted coordinates are near the truth
    rec = pycolmap.Reconstruction(str(out))
    pid, xyz = check[0]
    assert np.linalg.norm(rec.points3D[pid].xyz - xyz) < 0.5
    assert len(rec.rigs) == 1 and len(rec.frames) == 80
    # cameras.yaml is a config the loader reads back, holding every parameter
    options = load_options(out / "cameras.yaml")
    assert len(options.cameras) == 5 and all(c.refine == () for c in options.cameras)
    assert "cameras.yaml" not in capsys.readouterr().err


def test_photogrammetric_camera_is_written_back_and_reused(sim, tmp_path):
    truth = _truth(sim)
    _write_control(tmp_path / "gcp.csv", _spread_points(truth, 6, seed=3), [(0.02, 0.02, 0.02)] * 6)
    (tmp_path / "cfg.yaml").write_text(
        "cameras:\n  - {camera_id: all, model: photogrammetric, pixel_size_mm: 0.004, radial: 2, tangential: 2,\n"
        "     refine: [focal, principal_point, radial]}\ncontrol_points: gcp.csv\n")
    out = tmp_path / "p"
    report = _refine(sim, out, "--config", str(tmp_path / "cfg.yaml"), "--image-sigma-px", "0.5")
    assert abs(report["sigma0_px"] - 0.5) < 0.05
    cam = report["cameras"][0]
    assert cam["calibration"].startswith("photogrammetric") and "c_mm" in cam["values"]
    assert {"K1", "K2"} <= {t["parameter"] for t in cam["significance"]["tests"]}
    assert report["camera_write_back"][0]["model"] == "FULL_OPENCV"
    assert report["camera_write_back"][0]["fit_rms_px"] < 0.05
    rec = pycolmap.Reconstruction(str(out))
    assert all(c.model.name == "FULL_OPENCV" for c in rec.cameras.values())
    # reuse: cameras.yaml as the config (all held) reproduces the adjusted calibration's residuals
    reuse = tmp_path / "cfg2.yaml"
    reuse.write_text((out / "cameras.yaml").read_text() + "control_points: gcp.csv\nimage_sigma_px: 0.5\n")
    out2 = tmp_path / "p2"
    again = _refine(sim, out2, "--config", str(reuse))
    assert again["counts"]["parameters"] == report["counts"]["parameters"] - 5 * 5
    assert again["cameras"][0]["values"]["c_mm"] == pytest.approx(cam["values"]["c_mm"], rel=1e-12)
    assert again["rmsre_px"] == pytest.approx(report["rmsre_px"], rel=2e-3)


def test_partial_control_is_one_clear_error(sim, tmp_path, capsys):
    truth = _truth(sim)
    _write_control(tmp_path / "gcp.csv", _spread_points(truth, 2, seed=4), [(0.02, 0.02, 0.02)] * 2)
    rc = main(["-q", "refine", str(sim / "model"), str(tmp_path / "x"), "--rig-config", str(sim / "rig_config.json"),
               "--control-points", str(tmp_path / "gcp.csv")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and len(err) == 1 and "gcp.csv" in err[0] and "at least 3" in err[0]
    assert not (tmp_path / "x").exists()


def test_rig_self_calibrates_per_sensor_with_gnss_only(sim, tmp_path):
    """Constrained mode, one camera per sensor self-calibrated, the datum from GNSS antenna positions alone."""
    truth = _truth(sim)
    _write_gnss(tmp_path / "gnss.csv", truth, 0.03, seed=5, attitude_sigma_deg=0.005)
    (tmp_path / "cfg.yaml").write_text(
        "image_sigma_px: 0.5\nexposure_priors: gnss.csv\n"
        "cameras:\n  - {camera_id: all, refine: [focal, principal_point]}\n")
    out = tmp_path / "g"
    report = _refine(sim, out, "--config", str(tmp_path / "cfg.yaml"))
    assert report["mode"] == "constrained" and report["counts"]["datum_defect"] == 0
    assert abs(report["sigma0_px"] - 0.5) < 0.05
    assert report["datum"]["consistent"] is True
    cams = {c["camera_id"]: c for c in report["cameras"]}
    assert len(cams) == 5
    truth_focal = json.loads((sim / "truth.json").read_text())["settings"].get("focal_px")
    for c in cams.values():
        assert c["refined"] == ["fx", "fy", "cx", "cy"]
        if truth_focal is not None:      # the simulated cameras are exact: within 4 σ of the truth
            assert abs(c["values"]["fx"] - truth_focal) < 4 * c["std"]["fx"] + 1e-9
    assert report["control"]["exposure_priors"]["rms"]["z"] < 0.06
    attitude = report["control"]["exposure_priors"]["attitude"]
    assert attitude["num_exposures"] == 80 and max(attitude["rms_arcsec"].values()) < 3 * 0.005 * 3600
    # the output is georeferenced: projection centres of nadir images near their GNSS positions
    rec = pycolmap.Reconstruction(str(out))
    image = next(i for i in rec.images.values() if i.name.startswith("nadir/"))
    pose = truth["cam_from_world"][image.name]
    q, t = np.array(pose["quat_wxyz"]), np.array(pose["translation"])
    R = pycolmap.Rotation3d(np.array([q[1], q[2], q[3], q[0]])).matrix()
    assert np.linalg.norm(image.projection_center() - (-R.T @ t)) < 0.2


def test_database_pose_priors_are_exposure_priors(sim, tmp_path):
    """`--database`: COLMAP's pose priors (camera centres of the nadir images) georeference the block."""
    truth = _truth(sim)
    rec = pycolmap.Reconstruction(str(sim / "model"))
    db = pycolmap.Database.open(str(tmp_path / "db.db"))
    for cam in rec.cameras.values():
        db.write_camera(cam, use_camera_id=True)
    rng = np.random.default_rng(6)
    for image_id in sorted(rec.images):
        image = rec.images[image_id]
        db.write_image(pycolmap.Image(name=image.name, camera_id=image.camera_id, image_id=image_id),
                       use_image_id=True)
        if image.name.startswith("nadir/"):
            pose = truth["cam_from_world"][image.name]
            q, t = np.array(pose["quat_wxyz"]), np.array(pose["translation"])
            R = pycolmap.Rotation3d(np.array([q[1], q[2], q[3], q[0]])).matrix()
            db.write_pose_prior(pycolmap.PosePrior(
                position=-R.T @ t + rng.normal(0, 0.03, 3), position_covariance=np.eye(3) * 0.03 ** 2,
                corr_data_id=db.read_image(image_id).data_id,
                coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN))
    db.close()
    out = tmp_path / "d"
    report = _refine(sim, out, "--database", str(tmp_path / "db.db"), "--image-sigma-px", "0.5")
    assert report["counts"]["datum_defect"] == 0
    priors = report["control"]["exposure_priors"]
    assert priors["num_exposures"] == 80 and max(priors["rms"].values()) < 0.06
    assert abs(report["sigma0_px"] - 0.5) < 0.05


def _project_truth(truth: dict, rec: pycolmap.Reconstruction, xyz: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """(image name, pixel) of a world point in every image that sees it, through the true poses and the
    model's (exact, PINHOLE) cameras."""
    out = []
    for image in rec.images.values():
        pose = truth["cam_from_world"][image.name]
        q, t = np.array(pose["quat_wxyz"]), np.array(pose["translation"])
        R = pycolmap.Rotation3d(np.array([q[1], q[2], q[3], q[0]])).matrix()
        p = R @ xyz + t
        if p[2] <= 0:
            continue
        cam = rec.cameras[image.camera_id]
        fx, fy, cx, cy = cam.params
        uv = np.array([fx * p[0] / p[2] + cx, fy * p[1] / p[2] + cy])
        if 0 < uv[0] < cam.width and 0 < uv[1] < cam.height:
            out.append((image.name, uv))
    return out


def test_named_control_and_check_points_measured_in_the_images(sim, tmp_path):
    """Ground control as it is surveyed: named points with their image marks, not SfM tie points."""
    truth = _truth(sim)
    rec = pycolmap.Reconstruction(str(sim / "model"))
    rng = np.random.default_rng(8)
    pts = np.array(list(truth["points3D"].values()))
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    names, xyz = [], []
    for k, (fx, fy) in enumerate([(0.25, 0.25), (0.75, 0.25), (0.25, 0.75), (0.75, 0.75), (0.5, 0.5), (0.35, 0.6),
                                  (0.65, 0.4)]):
        names.append(f"GCP{k}")
        x, y = lo[0] + fx * (hi[0] - lo[0]), lo[1] + fy * (hi[1] - lo[1])
        nearest = np.argmin(np.hypot(pts[:, 0] - x, pts[:, 1] - y))          # on the terrain (40 m relief)
        xyz.append([x, y, pts[nearest, 2]])
    xyz = np.array(xyz)
    marks = ["image_name,point_name,u,v,sigma_px"]
    for name, X in zip(names, xyz):
        seen = _project_truth(truth, rec, X)
        assert len(seen) >= 3
        for image, uv in seen:
            uv = uv + rng.normal(0, 0.3, 2)
            marks.append(f"{image},{name},{uv[0]:.3f},{uv[1]:.3f},0.3")
    (tmp_path / "marks.csv").write_text("\n".join(marks) + "\n")
    control = ["name,x,y,z,sx,sy,sz"] + [f"{n},{x:.4f},{y:.4f},{z:.4f},0.01,0.01,0.02" for n, (x, y, z) in
                                          zip(names[:5], xyz[:5])]
    check = ["name,x,y,z,sx,sy,sz"] + [f"{n},{x:.4f},{y:.4f},{z:.4f},0,0,0" for n, (x, y, z) in
                                        zip(names[5:], xyz[5:])]
    (tmp_path / "gcp.csv").write_text("\n".join(control) + "\n")
    (tmp_path / "chk.csv").write_text("\n".join(check) + "\n")
    out = tmp_path / "n"
    report = _refine(sim, out, "--image-sigma-px", "0.5", "--control-points", str(tmp_path / "gcp.csv"),
                     "--check-points", str(tmp_path / "chk.csv"), "--marks", str(tmp_path / "marks.csv"))
    assert report["counts"]["datum_defect"] == 0
    assert report["counts"]["points"] == len(truth["points3D"]) + 5          # the control points were added
    ctl = report["control"]
    assert max(ctl["control_points"]["rms"].values()) < 0.05
    assert [p["label"] for p in ctl["check_points"]["points"]] == names[5:]
    assert max(ctl["check_points"]["rms"].values()) < 0.3
    refined = pycolmap.Reconstruction(str(out))
    assert len(refined.points3D) == len(truth["points3D"]) + 5


def test_image_variant_focal_per_group_is_written_to_cameras_yaml(sim, tmp_path):
    truth = _truth(sim)
    _write_control(tmp_path / "gcp.csv", _spread_points(truth, 6, seed=9), [(0.02, 0.02, 0.02)] * 6)
    (tmp_path / "cfg.yaml").write_text(
        "control_points: gcp.csv\nimage_sigma_px: 0.5\n"
        "cameras:\n  - {camera_id: all, refine: [focal],\n"
        "     image_variant: {params: [focal], groups: '/\\d\\d(?P<group>\\d)', prior_sigma: {focal_px: 2.0}}}\n")
    out = tmp_path / "v"
    report = _refine(sim, out, "--config", str(tmp_path / "cfg.yaml"))
    cam = report["cameras"][0]
    groups = cam["image_variant"]["groups"]
    assert {g["group"] for g in groups} == set("012345678")         # tens of the exposure number
    assert all(abs(g["delta"]["fx"]) < 5 * g["std"]["fx"] for g in groups)   # no true variation: deltas ~ 0
    assert any("image-variant" in w for w in report["warnings"])
    options = load_options(out / "cameras.yaml")
    values = options.cameras[0].image_values
    assert set(values) == {g["group"] for g in groups}
    assert values["3"]["fx"] == pytest.approx(cam["values"]["fx"] + groups[3]["delta"]["fx"], rel=1e-12)
    # image_groups.csv says which image is in which group: undistort gives every image its group's camera
    from colmap_rig.csvtable import read_image_groups
    from colmap_rig.imagetools.cameras import image_cameras
    from colmap_rig.io.colmap_model import read_model

    scene = read_model(out)
    image_group = read_image_groups(out / "image_groups.csv")
    assert set(image_group) == set(scene.image_name)
    entries = {e.camera_id: e for e in options.cameras}
    for i, camera in enumerate(image_cameras(scene, out)):
        name, cid = scene.image_name[i], int(scene.cameras.camera_id[scene.image_camera[i]])
        assert camera.key == f"camera {cid}, group {image_group[name]}"
        assert camera.params[0] == entries[cid].image_values[image_group[name]]["fx"]


@pytest.mark.parametrize("case", ["gnss_unknown_image", "camera_not_in_model", "named_without_marks",
                                  "photogrammetric_refine_unknown"])
def test_bad_control_and_camera_inputs_are_one_error_line(sim, tmp_path, capsys, case):
    args = ["-q", "refine", str(sim / "model"), str(tmp_path / "out"), "--rig-config", str(sim / "rig_config.json")]
    if case == "gnss_unknown_image":
        (tmp_path / "gnss.csv").write_text("image_name,x,y,z,sx,sy,sz\nnadir/9999.jpg,1,2,3,0.1,0.1,0.1\n")
        args += ["--exposure-priors", str(tmp_path / "gnss.csv")]
        expected = ("gnss.csv", "nadir/9999.jpg")
    elif case == "camera_not_in_model":
        (tmp_path / "c.yaml").write_text("cameras:\n  - {camera_id: 77, refine: [focal]}\n")
        args += ["--config", str(tmp_path / "c.yaml")]
        expected = ("c.yaml", "no camera with id 77")
    elif case == "named_without_marks":
        (tmp_path / "gcp.csv").write_text("name,x,y,z,sx,sy,sz\nA,1,2,3,0.1,0.1,0.1\n")
        args += ["--control-points", str(tmp_path / "gcp.csv")]
        expected = ("gcp.csv", "marks")
    else:
        (tmp_path / "c.yaml").write_text("cameras:\n  - {camera_id: 1, model: photogrammetric, pixel_size_mm: 0.004,"
                                         " refine: [K4]}\n")
        args += ["--config", str(tmp_path / "c.yaml")]
        expected = ("c.yaml", "K4")
    assert main(args) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and all(e in err[0] for e in expected), err
    assert not (tmp_path / "out").exists()
