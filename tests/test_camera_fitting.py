"""Conversions between COLMAP and photogrammetric cameras (colmap_rig.camera.fitting): exact
equivalences recovered to rounding, approximate ones within stated pixel figures, write-back
checked with pycolmap, errors."""

import numpy as np
import pycolmap
import pytest

from colmap_rig.camera.calibration import ColmapCalibration, PhotogrammetricCalibration
from colmap_rig.camera.fitting import (colmap_from_calibration, image_grid,
                                       photogrammetric_from_colmap)

W, H, S = 6000, 4000, 0.004
# DBAT-style model 2 of a 24 mm lens on a 24 x 16 mm sensor (K in mm^-2i, P in mm^-1)
MODEL2 = np.array([24.3, 0.11, -0.07, -2.1e-4, 3.3e-7, -1.2e-10, 1.1e-5, -2.3e-5])
# an OPENCV camera with non-square pixels (fx ≠ fy by 0.17 %)
OPENCV = np.array([6075.0, 6085.0, 3027.5, 1982.5, -0.11, 0.025, 2.1e-4, -3.2e-4])


def photogrammetric(formulation="photogrammetric", **kw):
    return PhotogrammetricCalibration(formulation=formulation, pixel_size_mm=S, width=W,
                                      height=H, **kw)


def pixel_rms(cal_a, params_a, cal_b, params_b):
    """rms and max 2-D distance between the two cameras' pixels of the grid rays of cal_a."""
    grid = image_grid(W, H)
    rays = cal_a.unproject(grid, params_a)
    d = np.linalg.norm(cal_b.project(rays, params_b) - grid, axis=1)
    return np.sqrt(np.mean(d * d)), d.max()


def test_image_grid_covers_the_image():
    g = image_grid(W, H, (30, 20))
    assert g.shape == (600, 2)
    np.testing.assert_array_equal(g.min(axis=0), [0.5, 0.5])
    np.testing.assert_array_equal(g.max(axis=0), [W - 0.5, H - 0.5])


def test_model2_to_full_opencv_and_back():
    """Measured: write-back rms 0.023 px (max 0.13 px) — FULL_OPENCV's forward polynomial cannot
    equal the inverse of the backward one; back again the camera is reproduced to 0.0004 px rms
    (max 0.003 px) and c, xp, yp to 1e-5 mm."""
    cal = photogrammetric()
    q, rms, mx = colmap_from_calibration(cal, MODEL2, "FULL_OPENCV")
    assert rms < 0.05 and mx < 0.25
    assert np.all(q[9:] == 0.0)                              # denominator k4..k6 held at 0
    np.testing.assert_allclose(q[:4], [24.3 / S, 24.3 / S, W / 2 + 0.11 / S, H / 2 - 0.07 / S],
                               rtol=1e-4)
    # the figures are the pixel differences pycolmap sees
    camera = pycolmap.Camera(model="FULL_OPENCV", width=W, height=H, params=q)
    grid = image_grid(W, H)
    rays = cal.unproject(grid, MODEL2)
    d = np.linalg.norm(camera.img_from_cam(rays) - grid, axis=1)
    np.testing.assert_allclose([np.sqrt(np.mean(d * d)), d.max()], [rms, mx], rtol=1e-6)
    colmap = ColmapCalibration("FULL_OPENCV", W, H)
    p, rms_back, mx_back = photogrammetric_from_colmap(colmap, q, cal)
    assert rms_back < 0.05
    rms_rt, mx_rt = pixel_rms(cal, MODEL2, cal, p)
    assert rms_rt < 0.002 and mx_rt < 0.01
    np.testing.assert_allclose(p[:3], MODEL2[:3], rtol=0, atol=1e-4)
    np.testing.assert_allclose(p[3:5], MODEL2[3:5], rtol=1e-2)


def test_full_opencv_with_free_denominator_on_request():
    cal = photogrammetric()
    q_free, rms_free, _ = colmap_from_calibration(cal, MODEL2, "FULL_OPENCV", hold=())
    _, rms_held, _ = colmap_from_calibration(cal, MODEL2, "FULL_OPENCV")
    assert np.any(q_free[9:] != 0.0) and rms_free <= rms_held * (1 + 1e-6)


def test_computer_vision_model2_equals_opencv_exactly():
    cal = photogrammetric("computer_vision", radial=2, tangential=2)
    p = np.array([24.3, 0.11, -0.07, -0.11, 0.025, 2.1e-4, -3.2e-4])
    q, rms, mx = colmap_from_calibration(cal, p, "OPENCV")
    assert rms < 1e-9 and mx < 1e-9
    expected = [24.3 / S, 24.3 / S, W / 2 + 0.11 / S, H / 2 - 0.07 / S, -0.11, 0.025,
                -3.2e-4, 2.1e-4]                                   # p1 = P2, p2 = P1
    np.testing.assert_allclose(q, expected, rtol=1e-9, atol=1e-14)
    back, rms, mx = photogrammetric_from_colmap(ColmapCalibration("OPENCV", W, H), q, cal)
    assert rms < 1e-9 and mx < 1e-9
    np.testing.assert_allclose(back, p, rtol=1e-9, atol=1e-14)


def test_computer_vision_model4_radial3_equals_full_opencv_exactly():
    """Aspect after the distortion is fx ≠ fy; three K are k1..k3 with a unit denominator."""
    cal = photogrammetric("computer_vision", affinity="after_distortion")
    p = np.array([24.3, 0.11, -0.07, -0.11, 0.025, -0.004, 2.1e-4, -3.2e-4, 0.0017, 0.0])
    q, rms, mx = colmap_from_calibration(cal, p, "FULL_OPENCV")
    assert rms < 1e-9 and mx < 1e-9
    expected = [24.3 * 1.0017 / S, 24.3 / S, W / 2 + 0.11 / S, H / 2 - 0.07 / S, -0.11, 0.025,
                -3.2e-4, 2.1e-4, -0.004, 0.0, 0.0, 0.0]
    np.testing.assert_allclose(q, expected, rtol=1e-9, atol=1e-13)


def test_opencv_fitted_by_photogrammetric_and_computer_vision_models():
    colmap = ColmapCalibration("OPENCV", W, H)
    # forward model 4 is OPENCV with b1 = fx/fy − 1 (aspect after the distortion): exact
    cv4 = photogrammetric("computer_vision", radial=2, affinity="after_distortion")
    p, rms, mx = photogrammetric_from_colmap(colmap, OPENCV, cv4)
    assert rms < 1e-9 and mx < 1e-9
    np.testing.assert_allclose(p[cv4.groups["b1"]], OPENCV[0] / OPENCV[1] - 1, rtol=1e-9)
    np.testing.assert_allclose(p[cv4.groups["b2"]], 0.0, atol=1e-12)
    # without an affinity the aspect ratio cannot be represented: about fx−fy pixels at the edge
    cv2 = photogrammetric("computer_vision", radial=2)
    _, rms, mx = photogrammetric_from_colmap(colmap, OPENCV, cv2)
    assert 1.0 < mx < 5.0
    # backward models 2, 3, 4 (measured: 1.6, 0.027, 0.035 px rms)
    _, rms2, _ = photogrammetric_from_colmap(colmap, OPENCV, photogrammetric())
    assert rms2 > 1.0
    for affinity in ("before_distortion", "after_distortion"):
        cal = photogrammetric(affinity=affinity)
        p, rms, mx = photogrammetric_from_colmap(colmap, OPENCV, cal)
        assert rms < 0.05 and mx < 0.3, (affinity, rms, mx)
        # backward: (1 + b1)·fx = fy
        np.testing.assert_allclose(p[cal.groups["b1"]], OPENCV[1] / OPENCV[0] - 1, rtol=0.01)
        rms_check, _ = pixel_rms(colmap, OPENCV, cal, p)
        np.testing.assert_allclose(rms_check, rms, rtol=1e-6)


def test_hold_keeps_start_values():
    colmap = ColmapCalibration("OPENCV", W, H)
    cal = photogrammetric(affinity="before_distortion")
    p, _, _ = photogrammetric_from_colmap(colmap, OPENCV, cal, hold=("b2", "K3"))
    assert p[cal.groups["b2"]] == 0.0 and p[cal.groups["K3"]] == 0.0
    with pytest.raises(ValueError, match="hold=.*parameter names"):
        photogrammetric_from_colmap(colmap, OPENCV, cal, hold=("k1",))


def test_fisheye_write_back():
    """A moderate wide-angle forward camera written to OPENCV_FISHEYE (θ polynomial)."""
    cal = photogrammetric("computer_vision", radial=2, tangential=0)
    p = np.array([12.0, 0.0, 0.0, -0.05, 0.004])
    q, rms, mx = colmap_from_calibration(cal, p, "OPENCV_FISHEYE")
    assert rms < 0.05 and mx < 0.3


def test_errors():
    cal = photogrammetric()
    with pytest.raises(ValueError, match="EQUIRECTANGULAR"):
        colmap_from_calibration(cal, MODEL2, "EQUIRECTANGULAR")
    colmap = ColmapCalibration("OPENCV", W, H)
    with pytest.raises(ValueError, match="is not a PhotogrammetricCalibration"):
        photogrammetric_from_colmap(colmap, OPENCV, ColmapCalibration("OPENCV", W, H))
    with pytest.raises(ValueError, match="image sizes differ"):
        photogrammetric_from_colmap(ColmapCalibration("OPENCV", 640, 480), OPENCV, cal)
    with pytest.raises(ValueError, match=r"params.shape"):
        colmap_from_calibration(cal, MODEL2[:5])
    with pytest.raises(ValueError, match="only 0 grid pixels unproject"):
        colmap_from_calibration(cal, np.array([0.0] + list(MODEL2[1:])))
