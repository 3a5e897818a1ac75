"""report.html and its figures: self-contained page, every figure present, numbers as in report.json,
figure data (relative-orientation offsets, covisibility) against truth and brute force."""

from __future__ import annotations

import dataclasses

import re
import subprocess
import sys

import numpy as np
import pytest

from colmap_rig.config import GroupingOptions, RefineOptions
from colmap_rig.pipeline import refine_scene
from colmap_rig.report import figures
from colmap_rig.report.figure_data import figure_data
from colmap_rig.report.html import render_report_html, write_report_html
from colmap_rig.simulate.maltese import maltese_block
from tests.svgcheck import PNG_URI, page_figures, svg_size, texts

FIGURE_IDS = ("fig-residual-histograms", "fig-residual-vectors", "fig-orientation-offsets", "fig-matches-matrix",
              "fig-network",
              "fig-cost-history")


@pytest.fixture(scope="module")
def block():
    return maltese_block(noise_px=0.5, seed=0, num_strips=2, exposures_per_strip=5)


@pytest.fixture(scope="module")
def outcome(block):
    options = RefineOptions(grouping=GroupingOptions(frame_pattern=r"(?P<sensor>[^/]+)/(?P<frame>.*)",
                                                     ref_sensor="nadir"))
    return refine_scene(block.observed, options)


@pytest.fixture(scope="module")
def page(outcome, block, tmp_path_factory):
    path = tmp_path_factory.mktemp("report") / "report.html"
    write_report_html(path, outcome.report, figure_data(outcome), title="block <A&B>")
    return path.read_text(encoding="utf-8")


def test_page_is_self_contained(page):
    assert page.startswith("<!DOCTYPE html>")
    low = page.lower()
    assert "<script" not in low
    assert all(h.startswith(PNG_URI) for h in re.findall(r'href="([^"]*)"', page))    # embedded rasters only
    assert 'src="http' not in low
    assert "url(" not in low
    assert "<link" not in low
    assert "<img" not in low
    svgs = page_figures(page)
    assert len(svgs) == len(FIGURE_IDS) == page.count("<svg aria-label=")
    for svg in svgs:
        w, h = svg_size(svg)
        assert w > 100 and h > 100


def test_every_figure_is_present(page):
    for ident in FIGURE_IDS:
        m = re.search(rf'<figure id="{ident}">(.*?)</figure>', page, re.S)
        assert m, ident
        assert "<svg " in m.group(1) and "<h3>" in m.group(1)


def test_summary_numbers_match_the_report(page, outcome):
    rep = outcome.report

    def cell(ident: str) -> str:
        m = re.search(rf'<td class="v" id="{ident}">(.*?)</td>', page)
        assert m, ident
        return m.group(1)

    assert float(cell("sigma0")) == pytest.approx(rep["sigma0"], abs=5e-5)
    assert cell("sigma0") == f"{rep['sigma0']:.4f}"
    assert cell("sigma0-px") == f"{rep['sigma0_px']:.4f}"
    before, after = (float(x) for x in cell("rmsre").split("→"))
    assert before == pytest.approx(rep["initial_rmsre_px"], abs=5e-5)
    assert after == pytest.approx(rep["rmsre_px"], abs=5e-5)
    c = rep["counts"]
    assert [int(cell(k)) for k in ("count-l", "count-p", "count-d", "count-r")] == \
        [c["observations"], c["parameters"], c["datum_defect"], c["redundancy"]]
    assert int(cell("count-r")) == c["observations"] - c["parameters"] + c["datum_defect"]
    assert int(cell("iterations")) == rep["iterations"]
    for s in rep["sensors"]:
        assert f"<td>{s['name']}</td>" in page
        assert f"{s['rms_px']:.4f}" in page


def test_text_is_escaped_and_warnings_shown(page, outcome):
    assert "<title>block &lt;A&amp;B&gt;</title>" in page
    assert "<A&B>" not in page
    assert 'id="warnings">No warnings' in page
    # a report that did not converge and had points behind cameras must say so
    rep = dict(outcome.report)
    rep["termination"] = {"status": "max_iterations", "message": "stopped after 4 <iterations>",
                          "converged": False}
    rep["behind_camera"] = {"initial": 3, "final": 1}
    rep["grouping"] = {**rep["grouping"], "unmatched_images": ["odd<1>.jpg"]}
    text = render_report_html(rep, figure_data(dataclasses.replace(outcome, input_scene=None)))
    warnings = re.search(r'<div class="warn" id="warnings">(.*?)</div>', text, re.S).group(1)
    assert "did not converge" in warnings and "stopped after 4 &lt;iterations&gt;" in warnings
    assert "3 at the start" in warnings and "1 at the end" in warnings
    assert "1 images matched no sensor/exposure: odd&lt;1&gt;.jpg" in warnings
    assert "odd<1>" not in text
    # without the input scene the offsets figure is announced as not drawn, the others still drawn
    assert len(page_figures(text)) == len(FIGURE_IDS) - 1
    assert re.search(r'<figure id="fig-orientation-offsets">.*?Not drawn', text, re.S)


def test_exposure_offsets_vanish_on_truth_and_average_to_zero(block, outcome):
    truth = block.truth
    sensor, frame, rot, ctr = figures.exposure_offsets(truth.cam_from_world(), truth.image_posed, truth.layout,
                                                       block.sensor_from_rig_truth)
    n_other = int(np.count_nonzero(~truth.layout.sensor_is_ref))
    assert len(sensor) == n_other * truth.layout.num_frames
    assert not np.any(truth.layout.sensor_is_ref[sensor])
    np.testing.assert_allclose(rot, 0.0, atol=1e-6)          # arcsec
    np.testing.assert_allclose(ctr, 0.0, atol=1e-9)
    # against the averaged initial values (no exposure rejected) the mean lever-arm offset is zero
    # and the rotation offsets centre on zero (chordal mean ≈ tangent mean at these dispersions)
    g = outcome.grouped
    assert all(not s["exposures_rejected"] for s in g.report["averaging"]["sensors"])
    sensor, _, rot, ctr = figures.exposure_offsets(block.observed.cam_from_world(), block.observed.image_posed,
                                                   g.scene.layout, g.scene.sensor_from_rig)
    for s in np.flatnonzero(~g.scene.layout.sensor_is_ref):
        mine = sensor == s
        assert mine.sum() == g.scene.layout.num_frames
        np.testing.assert_allclose(ctr[mine].mean(axis=0), 0.0, atol=1e-12)
        assert np.abs(rot[mine].mean(axis=0)).max() < 0.05 < np.abs(rot[mine]).max()
        # the averaging report's dispersion is the median of these offsets' norms
        disp = g.report["averaging"]["sensors"][s]
        assert np.median(np.linalg.norm(ctr[mine], axis=1)) == pytest.approx(disp["centre_dispersion"]["median"])
        assert np.median(np.linalg.norm(rot[mine], axis=1)) == \
            pytest.approx(disp["rotation_dispersion_arcsec"]["median"], rel=1e-3)


def test_covisibility_against_dense_incidence():
    rng = np.random.default_rng(3)
    I, P, M = 12, 40, 150
    obs_image, obs_point = rng.integers(0, I, M), rng.integers(0, P, M)
    A = np.zeros((I, P))
    A[obs_image, obs_point] = 1.0
    C = figures.covisibility(obs_image, obs_point, I)
    np.testing.assert_array_equal(C, A @ A.T)


@pytest.mark.parametrize("bins", [7, 30, 97])
def test_pooled_covisibility_against_the_sparse_product(bins, monkeypatch):
    """The dense pooled counts equal the sparse incidence product A·Aᵀ summed into the bins, with
    repeated (image, point) observations, points of one observation and the points in several chunks."""
    import scipy.sparse as sp

    rng = np.random.default_rng(5)
    I, P, M = 97, 400, 4000
    obs_image, obs_point = rng.integers(0, I, M), rng.integers(0, P, M)
    A = sp.csr_matrix((np.ones(M), (obs_image, obs_point)), shape=(I, P))
    A.data[:] = 1.0
    C = (A @ A.T).tocoo()
    expected = np.zeros((bins, bins))
    np.add.at(expected, (C.row * bins // I, C.col * bins // I), C.data)
    monkeypatch.setattr(figures, "_COVISIBILITY_PAIRS", 1000)     # several chunks
    np.testing.assert_array_equal(figures.covisibility(obs_image, obs_point, I, bins), expected)


def test_figures_with_an_empty_sensor():
    rng = np.random.default_rng(0)
    names = ["ref", "seen", "never"]
    M = 300
    obs_sensor = rng.integers(0, 2, M)            # sensor 2 has no observation
    xy = rng.uniform(0, 1000, (M, 2))
    v = rng.normal(0, 0.5, (M, 2))
    size = np.array([[1000, 800]] * 3)
    svgs = [
        figures.residual_histograms(v, obs_sensor, names, 0.5),
        figures.residual_histograms(v, obs_sensor, names, None),
        figures.residual_vectors(xy, v, obs_sensor, names, size),
        figures.residual_vectors(xy, v, obs_sensor, names, size, max_arrows=50),     # binned mean vectors
        figures.orientation_offsets(np.ones(7, dtype=np.int64), rng.normal(0, 20, (7, 3)), rng.normal(0, 0.01, (7, 3)),
                                    names, np.array([True, False, False])),
        figures.orientation_offsets(np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros((0, 3)), names,
                                    np.array([True, False, False])),
        figures.matches_matrix(rng.integers(0, 6, M), rng.integers(0, 50, M), np.array([0, 0, 0, 1, 1, 1]),
                               np.array([0, 1, 2, 0, 1, 2]), names),
        figures.matches_matrix(rng.integers(0, 6, M), rng.integers(0, 50, M), np.array([0, 0, 0, 1, 1, 1]),
                               np.array([0, 1, 2, 0, 1, 2]), names, max_cells=4),            # pooled
        figures.residual_histograms(np.zeros((0, 2)), np.zeros(0, dtype=np.int64), names, 0.5),
        figures.cost_history([]),
        figures.cost_history([10.0, 1.0, 0.5]),
    ]
    for svg in svgs:
        w, h = svg_size(svg)
        assert w > 100 and h > 100
    assert "never — 0 obs" in texts(svgs[0]) and "no observations" in texts(svgs[0])
    with pytest.raises(ValueError, match="expected"):
        figures.residual_histograms(np.zeros((5, 3)), np.zeros(5, dtype=np.int64), names, 0.5)


def test_importing_the_report_does_not_import_matplotlib():
    code = ("import sys, colmap_rig.report.html, colmap_rig.report.figures; "
            "sys.exit(1 if 'matplotlib' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


def test_a_free_network_page_has_no_camera_or_control_section(page, outcome):
    assert "cameras" not in outcome.report and "control" not in outcome.report
    for ident in ('id="cameras"', 'id="control"', "fig-camera-", "fig-control-residuals", "Image-variant"):
        assert ident not in page


def test_report_warnings_are_listed(outcome):
    rep = {**outcome.report, "warnings": ["image-variant intrinsics: <cameras.bin> holds the block values"]}
    text = render_report_html(rep, figure_data(outcome))
    warnings = re.search(r'<div class="warn" id="warnings">(.*?)</div>', text, re.S).group(1)
    assert "image-variant intrinsics: &lt;cameras.bin&gt; holds the block values" in warnings


def test_point_precision_section_only_with_point_covariances():
    from colmap_rig.report.html import _point_precision

    stats = {"median": 0.01, "rms": 0.02, "max": 0.05}
    report = {"points": {"definition": "sigma0^2 ...", "units": "model units",
                         "adjustment": {"datum": "gauge held", **{k: stats for k in ("std_x", "std_y", "std_z",
                                                                                     "std_3d")}},
                         "inner_constraint": None}}
    html = _point_precision(report)
    assert 'id="points"' in html and "gauge held" in html and html.count("<tr>") == 1 + 4
    assert _point_precision({}) == ""
