"""report.html's cameras (self-calibration) and control sections: the tables say what report.json says,
the figures are embedded and drawn again from report.json alone, and the distortion field a figure shows
is the camera's own (zero without distortion; analytic and pycolmap values with it)."""

from __future__ import annotations

import html
import json
import re

import numpy as np
import pycolmap
import pytest

from colmap_rig.config import CameraOptions, GroupingOptions, ImageVariantOptions, RefineOptions
from colmap_rig.jsonio import write_json
from colmap_rig.pipeline import REPORT_DATA, refine_scene, regenerate_report
from colmap_rig.report import figures
from colmap_rig.report.figure_data import figure_data, save_figure_data
from colmap_rig.report.html import render_report_html
from colmap_rig.simulate.maltese import maltese_block
from tests.svgcheck import PNG_URI, page_figures, svg_size

BASE_FIGURES = 6          # the figures every page has (test_report_html.FIGURE_IDS)
PIXEL_MM = 0.0052


def _figure(page: str, ident: str) -> str:
    m = re.search(rf'<figure id="{ident}">(.*?)</figure>', page, re.S)
    assert m, ident
    return m.group(1)


def _rows(page: str, ident: str) -> list[list[str]]:
    """The body rows of the table with id ``ident`` (or inside the element with that id), cells unescaped."""
    m = re.search(rf'id="{ident}"[^>]*>(.*?)</table>', page, re.S)
    assert m, ident
    body = m.group(1).split("<tbody>", 1)[1]
    return [[html.unescape(c) for c in re.findall(r"<td[^>]*>(.*?)</td>", r, re.S)]
            for r in re.findall(r"<tr[^>]*>(.*?)</tr>", body, re.S)]


@pytest.fixture(scope="module")
def block():
    return maltese_block(noise_px=0.5, seed=0, num_strips=2, exposures_per_strip=5)


@pytest.fixture(scope="module")
def files(block, tmp_path_factory):
    """Control (one without z, one without x and y), check points and GNSS priors of the nadir images."""
    d = tmp_path_factory.mktemp("control")
    truth = block.truth
    rng = np.random.default_rng(4)
    pick = rng.choice(len(truth.point_id), 10, replace=False)
    ids, xyz = truth.point_id[pick], truth.points_in_world[pick]
    sig = [("0.02", "0.02", "0.02")] * 5 + [("0.02", "0.02", ""), ("", "", "0.02")]
    lines = ["point3D_id,x,y,z,sx,sy,sz"]
    for pid, p, s in zip(ids[:7], xyz[:7], sig):
        lines.append(",".join([str(pid)] + [f"{v:.6f}" if si else "" for v, si in zip(p, s)] + list(s)))
    (d / "gcp.csv").write_text("\n".join(lines) + "\n")
    lines = ["point3D_id,x,y,z,sx,sy,sz"] + [f"{pid},{p[0]:.6f},{p[1]:.6f},{p[2]:.6f},0,0,0"
                                               for pid, p in zip(ids[7:], xyz[7:])]
    (d / "chk.csv").write_text("\n".join(lines) + "\n")
    centres = truth.cam_from_world().target_origin_in_source()
    lines = ["image_name,x,y,z,sx,sy,sz"] + [
        f"{n},{c[0] + e[0]:.4f},{c[1] + e[1]:.4f},{c[2] + e[2]:.4f},0.05,0.05,0.05"
        for n, c, e in zip(truth.image_name, centres, rng.normal(0, 0.05, (truth.num_images, 3)))
        if n.startswith("nadir/")]
    (d / "gnss.csv").write_text("\n".join(lines) + "\n")
    return d


@pytest.fixture(scope="module")
def outcome(block, files):
    """Camera 1 (nadir) self-calibrated, image-variant focal length per last digit of the image name; the
    other cameras held as they are (not in report.json's cameras)."""
    camera = CameraOptions(camera_id=1, model="photogrammetric", pixel_size_mm=PIXEL_MM, radial=3, tangential=2,
                           affinity="before_distortion",
                           refine=("focal", "principal_point", "radial", "tangential", "b1"),
                           image_variant=ImageVariantOptions(params=("focal",), groups=r"(?P<group>\d)\.jpg$",
                                                             prior_sigma={"focal_mm": 0.01}))
    options = RefineOptions(grouping=GroupingOptions(frame_pattern=r"(?P<sensor>[^/]+)/(?P<frame>.*)",
                                                     ref_sensor="nadir"),
                            image_sigma_px=0.5, cameras=(camera,), control_points=files / "gcp.csv",
                            check_points=files / "chk.csv", exposure_priors=files / "gnss.csv")
    return refine_scene(block.observed, options)


@pytest.fixture(scope="module")
def page(outcome):
    return render_report_html(outcome.report, figure_data(outcome))


def test_sections_and_figures_are_embedded(page, outcome):
    rep = outcome.report
    cams = rep["cameras"]
    assert len(cams) == 1
    svgs = page_figures(page)
    assert len(svgs) == page.count("<svg aria-label=") == BASE_FIGURES + 2 * len(cams) + 1
    assert all(min(svg_size(s)) > 100 for s in svgs)
    for ident in ["cameras", "control", "control-summary", "control-points", "check-points", "exposure-priors",
                  "control-alignment"]:
        assert f'id="{ident}"' in page, ident
    for c in cams:
        cid = c["camera_id"]
        for ident in (f"fig-camera-{cid}-correlation", f"fig-camera-{cid}-distortion"):
            assert "<svg " in _figure(page, ident)
        for ident in (f"camera-{cid}", f"camera-{cid}-parameters", f"camera-{cid}-correlations",
                      f"camera-{cid}-write-back"):
            assert f'id="{ident}"' in page, ident
    assert "<svg " in _figure(page, "fig-control-residuals")
    low = page.lower()
    assert all(h.startswith(PNG_URI) for h in re.findall(r'href="([^"]*)"', page))    # embedded rasters only
    for banned in ("<script", 'src="http', "url(", "<link"):
        assert banned not in low
    # the new sections come before the outlier tests and the general figures
    assert page.index('id="cameras"') < page.index('id="control"') < page.index('id="figures"')


def test_camera_tables_say_what_the_report_says(page, outcome):
    rep = outcome.report
    fits = {f["camera_id"]: f for f in rep["camera_write_back"]}
    for c in rep["cameras"]:
        cid = c["camera_id"]
        rows = {r[0]: r for r in _rows(page, f"camera-{cid}-parameters")}
        assert list(rows) == c["param_names"]
        tests = {t["parameter"]: t for t in c["significance"]["tests"]}
        assert set(tests) == {"K1", "K2", "K3", "P1", "P2", "b1"}
        for name, unit in zip(c["param_names"], c["units"]):
            _, value, std, u, status, t, p, sig = rows[name]
            assert value == f"{c['values'][name]:.7g}"
            assert u == unit
            assert status == ("refined" if name in c["refined"] else "held")
            if c["std"][name] is None:
                assert std == "–" and status == "held"
            else:
                assert std == f"{c['std'][name]:.3g}"
            if name in tests:
                assert t == f"{tests[name]['t']:+.3f}" and p == f"{tests[name]['p_value']:.3g}"
                assert sig == ("yes" if tests[name]["significant"] else "no")
            else:
                assert (t, p, sig) == ("–", "–", "–")
        assert rows["b2"][4] == "held"                                   # affinity b2 is not refined
        wb = re.search(rf'id="camera-{cid}-write-back">(.*?)</td>', page).group(1)
        assert wb.startswith(fits[cid]["model"]) and f"{fits[cid]['fit_rms_px']:.3g} px" in wb
        flags = re.search(rf'id="camera-{cid}-correlations">(.*?)</', page, re.S).group(1)
        for h in c["high_correlations"]:
            assert f"{h['parameters'][0]}–{h['parameters'][1]} {h['rho']:+.3f}" in html.unescape(flags)
        if not c["high_correlations"]:
            assert "No pair" in flags
        # image-variant deltas: one row per group, delta ± σ of the focal length
        iv = c["image_variant"]
        block = page[page.index(f'id="camera-{cid}"'):page.index(f'id="fig-camera-{cid}-distortion"')]
        m = re.search(r"<h4>Image-variant deltas.*?<tbody>(.*?)</tbody>", block, re.S)
        assert m
        drows = [[html.unescape(x) for x in re.findall(r"<td[^>]*>(.*?)</td>", r)]
                 for r in re.findall(r"<tr>(.*?)</tr>", m.group(1))]
        assert [r[0] for r in drows] == [g["group"] for g in iv["groups"]] and len(drows) == 10
        for r, g in zip(drows, iv["groups"]):
            delta, std = r[1].split(" ± ")
            assert float(delta) == pytest.approx(g["delta"]["c_mm"], rel=1e-3, abs=1e-12)
            assert float(std) == pytest.approx(g["std"]["c_mm"], rel=0.05)
        assert "image-variant intrinsics: cameras.bin holds the block values" in html.unescape(block)
    assert "image-variant intrinsics" in re.search(r'id="warnings">(.*?)</div>', page, re.S).group(1)


def test_control_tables_say_what_the_report_says(page, outcome):
    ctl = outcome.report["control"]
    summary = _rows(page, "control-summary")
    for row, key in zip(summary, ("control_points", "exposure_priors", "check_points")):
        assert row[1] == ctl[key]["source"] and int(row[2]) == len(ctl[key]["points"])
        for cell, axis in zip(row[3:], "xyz"):
            assert float(cell) == pytest.approx(ctl[key]["rms"][axis], abs=6e-5)
    for key, ident in (("control_points", "control-points"), ("check_points", "check-points")):
        rows = _rows(page, ident)
        assert [r[0] for r in rows] == [p["label"] for p in ctl[key]["points"]]
        for r, p in zip(rows, ctl[key]["points"]):
            np.testing.assert_allclose([float(x) for x in r[1].split()], p["adjusted"], atol=6e-5)
            for cell, res in zip(r[2:5], p["residual"]):
                assert cell == "–" if res is None else float(cell) == pytest.approx(res, abs=6e-5)
    # the planimetric-only point has no z residual, the height-only point no x and y
    residuals = [p["residual"] for p in ctl["control_points"]["points"]]
    assert residuals[5][2] is None and residuals[6][:2] == [None, None]
    assert _rows(page, "control-points")[6][2:4] == ["–", "–"]
    a = ctl["alignment"]
    assert a["from"] in html.unescape(re.search(r'id="control-alignment">(.*?)</td>', page).group(1))
    assert f"{a['scale']:.7g}" in page


def test_without_cameras_and_control_the_sections_are_absent(outcome):
    rep = {k: v for k, v in outcome.report.items() if k not in ("cameras", "camera_write_back", "control")}
    rep["warnings"] = []
    text = render_report_html(rep, figure_data(outcome))
    assert len(page_figures(text)) == BASE_FIGURES
    for ident in ('id="cameras"', 'id="control"', "fig-camera-", "fig-control-residuals", 'id="control-points"'):
        assert ident not in text


def test_report_command_draws_the_new_figures_from_the_saved_files(outcome, page, tmp_path):
    src = tmp_path / "refined"
    src.mkdir()
    write_json(src / "report.json", outcome.report)
    save_figure_data(src / REPORT_DATA, figure_data(outcome))
    regenerate_report(src, tmp_path / "again")
    again = (tmp_path / "again" / "report.html").read_text(encoding="utf-8")
    ids = re.findall(r'<figure id="([^"]+)"', page)
    assert re.findall(r'<figure id="([^"]+)"', again) == ids
    assert len(page_figures(again)) == len(page_figures(page))
    # from report.json alone the camera figures are the same pictures
    for c in json.loads((src / "report.json").read_text())["cameras"][:1]:
        for ident in (f"fig-camera-{c['camera_id']}-correlation", f"fig-camera-{c['camera_id']}-distortion"):
            assert _figure(again, ident) == _figure(page, ident)


# ---------------------------------------------------------------- the distortion field itself


def _photo(formulation: str, values: dict, affinity: str = "none", radial: int = 3, tangential: int = 2) -> dict:
    names = ["c_mm", "xp_mm", "yp_mm"] + [f"K{i + 1}" for i in range(radial)] + (["P1", "P2"] if tangential else []) \
        + (["b1", "b2"] if affinity != "none" else [])
    return {"camera_id": 7, "calibration": formulation, "width": 4000, "height": 3000,
            "structure": {"formulation": formulation, "pixel_size_mm": 0.004, "radial": radial,
                          "tangential": tangential, "affinity": affinity},
            "values": {n: values.get(n, 0.0) for n in names}}


GRID = np.stack(np.meshgrid(np.linspace(0.5, 3999.5, 9), np.linspace(0.5, 2999.5, 7)), -1).reshape(-1, 2)


@pytest.mark.parametrize("formulation", ["photogrammetric", "computer_vision"])
@pytest.mark.parametrize("affinity", ["none", "before_distortion", "after_distortion"])
def test_no_distortion_gives_a_zero_field(formulation, affinity):
    entry = _photo(formulation, {"c_mm": 16.0, "xp_mm": 0.03, "yp_mm": -0.02}, affinity)
    np.testing.assert_allclose(figures.distortion_at(entry, GRID), 0.0, atol=1e-9)
    x, y, d = figures.distortion_grid(entry, 12)
    assert d.shape == (len(y), len(x), 2) and len(x) == 12 and len(y) == 9
    np.testing.assert_allclose(d, 0.0, atol=1e-9)
    radii, radial, tangential = figures.radial_profile(entry)
    assert np.isfinite(radial).any()
    np.testing.assert_allclose(np.nan_to_num(radial), 0.0, atol=1e-9)
    np.testing.assert_allclose(np.nan_to_num(tangential), 0.0, atol=1e-9)
    pinhole = {"camera_id": 1, "calibration": "PINHOLE", "width": 640, "height": 480,
               "structure": {"model": "PINHOLE"}, "values": {"fx": 500.0, "fy": 510.0, "cx": 321.0, "cy": 239.0}}
    np.testing.assert_allclose(figures.distortion_at(pinhole, GRID[:5] / 7.0), 0.0, atol=1e-9)


def test_forward_radial_field_is_the_analytic_one():
    c, s, K1 = 16.0, 0.004, -0.08
    entry = _photo("computer_vision", {"c_mm": c, "xp_mm": 0.05, "yp_mm": -0.04, "K1": K1})
    f = c / s
    pp = np.array([2000 + 0.05 / s, 1500 - 0.04 / s])
    n = (GRID - pp) / f
    expected = f * n * K1 * np.sum(n * n, axis=1, keepdims=True)
    np.testing.assert_allclose(figures.distortion_at(entry, GRID), expected, rtol=1e-10, atol=1e-9)
    assert np.abs(expected).max() > 10.0
    radii, radial, tangential = figures.radial_profile(entry)
    inside = np.isfinite(radial)
    np.testing.assert_allclose(radial[inside], np.broadcast_to(K1 * radii ** 3 / f ** 2, radial.shape)[inside],
                               atol=1e-8)
    np.testing.assert_allclose(tangential[inside], 0.0, atol=1e-8)


def test_backward_field_satisfies_the_correction_equation():
    """Photogrammetric (backward) K1, P1: the displaced pixel, corrected by the Brown formula, is the ideal point."""
    c, s, K1, P1 = 16.0, 0.004, -2e-4, 3e-5
    xp, yp = 0.05, -0.04
    entry = _photo("photogrammetric", {"c_mm": c, "xp_mm": xp, "yp_mm": yp, "K1": K1, "P1": P1})
    d = figures.distortion_at(entry, GRID)
    assert np.abs(d).max() > 5.0
    m = s * (GRID + d - [2000.0, 1500.0]) - [xp, yp]                 # measured point, mm about the pp
    r2 = np.sum(m * m, axis=1)
    corrected = m * (1 + K1 * r2)[:, None] + np.stack([P1 * (r2 + 2 * m[:, 0] ** 2), 2 * P1 * m[:, 0] * m[:, 1]], 1)
    ideal = s * (GRID - [2000.0, 1500.0]) - [xp, yp]                  # c·(X/Z, Y/Z) of the ray
    np.testing.assert_allclose(corrected, ideal, atol=1e-9)


def test_colmap_field_against_pycolmap():
    params = {"fx": 800.0, "fy": 790.0, "cx": 322.0, "cy": 241.0, "k1": -0.2, "k2": 0.05, "p1": 1e-3, "p2": -2e-3}
    entry = {"camera_id": 3, "calibration": "OPENCV", "width": 640, "height": 480, "structure": {"model": "OPENCV"},
             "values": params}
    cam = pycolmap.Camera(model="OPENCV", width=640, height=480, params=list(params.values()))
    xy = GRID * [640 / 4000, 480 / 3000]
    rays = np.concatenate([(xy - [322.0, 241.0]) / [800.0, 790.0], np.ones((len(xy), 1))], axis=1)
    expected = np.asarray(cam.img_from_cam(rays)) - xy
    np.testing.assert_allclose(figures.distortion_at(entry, xy), expected, atol=1e-9)
    assert np.abs(expected).max() > 5.0


def test_figures_from_hand_made_report_entries():
    entry = _photo("photogrammetric", {"c_mm": 16.0, "K1": -2e-4, "b1": 1e-4}, "after_distortion")
    entry.update(param_names=list(entry["values"]), refined=["c_mm", "K1", "b1"],
                 correlation=[[None if i in (1, 2, 4, 5, 6, 7, 9) or k in (1, 2, 4, 5, 6, 7, 9) else
                               (1.0 if i == k else 0.97) for k in range(10)] for i in range(10)])
    for svg in (figures.intrinsics_correlation(entry), figures.distortion(entry),
                figures.distortion(_photo("computer_vision", {"c_mm": 16.0}))):          # zero field
        assert min(svg_size(svg)) > 100
    pts = lambda n, res: {"source": "x.csv", "rms": {"x": 0.1, "y": 0.1, "z": 0.1},   # noqa: E731
                          "points": [{"label": f"p{i}", "adjusted": [10.0 * i, 5.0 * i * i, 1.0], "residual": res}
                                     for i in range(n)]}
    for control in ({"check_points": pts(3, [0.01, -0.02, None])},
                    {"control_points": pts(4, [None, None, 0.03]), "exposure_priors": pts(5, [0.1, 0.1, 0.1])},
                    {"control_points": pts(2, [0.0, 0.0, 0.0])}, {}):
        assert min(svg_size(figures.control_residuals(control))) > 100
