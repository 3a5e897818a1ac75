"""Residuals drawn on the images (colmap_rig.imagetools.thumbnails) and in report.html via refine/report --images."""

from __future__ import annotations

import base64
import re
from pathlib import Path

import numpy as np
import pytest

from colmap_rig import imageio
from colmap_rig.cli import main
from colmap_rig.imagetools.thumbnails import (CELL_PX, FLAGGED, chosen_images, draw_thumbnail, image_rms, spread,
                                              vector_scale)
from colmap_rig.report.figure_data import load_figure_data
from colmap_rig.simulate.block import write_block
from colmap_rig.simulate.maltese import maltese_block


def test_image_rms_and_choice():
    obs_image = np.array([0, 0, 1, 2, 2, 2])
    v = np.array([[1, 1], [1, 1], [3, 0], [0, 0], [0, 0], [0, 0.3]], dtype=float)
    rms, count = image_rms(obs_image, v, 4)
    assert np.allclose(rms[:3], [1.0, np.sqrt(9 / 2), np.sqrt(0.09 / 6)]) and np.isnan(rms[3])
    assert list(count) == [2, 1, 3, 0]
    names = ("a", "b", "c", "d")
    assert chosen_images(names, rms, ("c", "a"), worst=1) == [(1, "worst RMS (rank 1)"), (2, "chosen"),
                                                              (0, "chosen")]
    assert [i for i, _ in chosen_images(names, rms, (), worst=10)] == [1, 0, 2]     # no image without points
    with pytest.raises(ValueError, match="'zz'"):
        chosen_images(names, rms, ("zz",))


@pytest.mark.parametrize("p95,expected", [(0.5, 200.0), (0.05, 2000.0), (3.0, 50.0)])
def test_vector_scale_is_a_round_number(p95, expected):
    # 4 % of a 480-px thumbnail of a 4800-px image = 192 image px: 0.5 px wants ×384 → 200 (1-2-5 steps, below)
    assert vector_scale(np.full(100, p95), np.array([[4800, 3200]])) == pytest.approx(expected)


def test_dense_images_draw_every_flagged_vector_and_one_per_cell_of_the_others():
    """An SfM image with 8 000 points in a 1024 × 768 thumbnail of 480 px: every flagged point is kept and
    the others thinned to one per CELL_PX cell; a sparse image keeps all of its points."""
    rng = np.random.default_rng(3)
    xy = rng.uniform([0, 0], [1024, 768], (8000, 2))
    flagged = np.zeros(8000, bool)
    flagged[rng.choice(8000, 25, replace=False)] = True
    keep = spread(xy, flagged, (1024, 768), 480)
    assert set(np.flatnonzero(flagged)) <= set(keep)
    cells = np.floor(xy[keep][~flagged[keep]] * 480 / 1024 / CELL_PX).astype(int)
    assert len(np.unique(cells, axis=0)) == len(cells)                  # one per cell
    assert len(cells) >= 0.9 * (480 // CELL_PX) * (360 // CELL_PX)      # and nearly every cell has one
    sparse = np.stack(np.meshgrid(np.arange(50, 1000, 100), np.arange(50, 700, 100)), -1).reshape(-1, 2) + 0.5
    assert len(spread(sparse, np.zeros(len(sparse), bool), (1024, 768), 480)) == len(sparse)


def test_flagged_point_is_circled_in_red():
    image = (np.arange(400 * 600, dtype=np.uint32).reshape(400, 600) * 7 % 4000).astype(np.uint16)
    xy = np.array([[100.5, 100.5], [400.5, 300.5]])
    v = np.array([[2.0, 0.0], [0.0, 2.0]])
    jpeg = draw_thumbnail(image, (1200, 800), xy, v, np.array([1.0, 50.0]), 13.8, 10.0, max_side=300)
    thumb = imageio.cv2.imdecode(np.frombuffer(jpeg, np.uint8), imageio.cv2.IMREAD_COLOR)
    assert thumb.shape == (200, 300, 3)          # a 600 × 400 file of a 1200 × 800 camera: 0.25 camera px
    red = (thumb[:, :, 2] > 180) & (thumb[:, :, 1] < 110) & (thumb[:, :, 0] < 110)
    ys, xs = np.nonzero(red)
    assert red.sum() > 20
    # the flagged point (400.5, 300.5) camera px → (99.6, 74.6) in the thumbnail; the other is not red
    assert np.all(np.hypot(xs - 99.6, ys - 74.6) < 9)
    assert FLAGGED[2] > 200


@pytest.fixture(scope="module")
def refined(tmp_path_factory):
    """A refined small Maltese block (2 strips × 6 exposures; outlier tests on) whose first image is in an image
    folder (at ⅛ size)."""
    import pycolmap

    tmp = tmp_path_factory.mktemp("thumbs")
    sim = tmp / "sim"
    write_block(maltese_block(num_strips=2, exposures_per_strip=6), sim)

    rec = pycolmap.Reconstruction(str(sim / "model"))
    images = tmp / "images"
    first = min(rec.images.values(), key=lambda im: im.name)
    cam = rec.cameras[first.camera_id]
    rng = np.random.default_rng(0)
    imageio.write_image(images / first.name, rng.integers(0, 255, (cam.height // 8, cam.width // 8), np.uint8))
    out = tmp / "out"
    assert main(["-q", "refine", str(sim / "model"), str(out), "--rig-config", str(sim / "rig_config.json"),
                 "--no-point-covariances", "--images", str(images), "--show-images", first.name,
                 "--worst-images", "2"]) == 0
    return out, images, rec, first.name


def _jpegs(html: str) -> list[bytes]:
    return [base64.b64decode(m) for m in re.findall(r'src="data:image/jpeg;base64,([^"]+)"', html)]


def test_refine_draws_the_chosen_image_and_names_the_missing_ones(refined):
    out, images, _, first = refined
    html = (out / "report.html").read_text()
    assert '<h2 id="image-residuals">' in html
    data = load_figure_data(out / "report_data.npz")
    rms, _ = image_rms(data.obs_image, data.v_px, len(data.image_name))
    worst = [data.image_name[i] for i in np.argsort(-rms)[:2]]
    assert len(_jpegs(html)) == 1                  # only the first image's file exists
    for name in worst:
        if name != first:
            assert f"{images / name} not found" in html
    assert np.isfinite(data.obs_statistic).mean() > 0.5 and np.isfinite(data.outlier_threshold)


def test_report_draws_them_again_without_adjusting(refined, tmp_path):
    out, images, rec, first = refined
    data = load_figure_data(out / "report_data.npz")
    rms, _ = image_rms(data.obs_image, data.v_px, len(data.image_name))
    worst = [data.image_name[i] for i in np.argsort(-rms)[:3]]
    by_name = {im.name: im for im in rec.images.values()}
    rng = np.random.default_rng(1)
    for name in worst:
        cam = rec.cameras[by_name[name].camera_id]
        imageio.write_image(images / name, rng.integers(0, 60000, (cam.height // 8, cam.width // 8), np.uint16))
    again = tmp_path / "again"
    assert main(["-q", "report", str(out), "--out", str(again), "--images", str(images), "--worst-images", "3",
                 "--show-images", first]) == 0
    html = (again / "report.html").read_text()
    jpegs = _jpegs(html)
    assert len(jpegs) == 3 + (first not in worst)
    assert all(j[:3] == b"\xff\xd8\xff" for j in jpegs)
    assert len(html.encode()) < 3e6
    for name in worst:
        assert f'<figure id="img-{name}">' in html
    assert main(["-q", "report", str(out), "--out", str(tmp_path / "bad"), "--images", str(images),
                 "--show-images", "nope.jpg"]) == 2
    assert not Path(tmp_path / "bad").exists()
