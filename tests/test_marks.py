"""Coded targets → marks (colmap_rig.imagetools.marks) on planar plates warped by known homographies: the
marks' accuracy and σ, ChArUco corners, the CSV that refine --marks reads, bad inputs."""

from __future__ import annotations

import numpy as np
import pytest

from colmap_rig import imageio
from colmap_rig.cli import main
from colmap_rig.imagetools import marks
from colmap_rig.io.control_files import read_marks

cv2 = imageio.cv2
SS = 4                                   # supersampling of the warped plates


def _shift(t):
    return np.array([[1, 0, t], [0, 1, t], [0, 0, 1.0]])


def plate_image(plates, size=(1024, 768), noise=2.0, seed=0, ss=SS):
    """An 8-bit image of ``plates`` [(plate (h, w) uint8, homography plate px → image px, both COLMAP corner
    coordinates)] on a smooth textured background, rendered at ``ss``× and area-averaged (anti-aliased;
    an edge parallel to the pixel grid is then exact to about 0.2/ss px)."""
    rng = np.random.default_rng(seed)
    W, H = size
    big = cv2.resize(rng.uniform(40, 200, (24, 32)).astype(np.float32), (W * ss, H * ss),
                     interpolation=cv2.INTER_CUBIC)
    big += cv2.resize(rng.uniform(-40, 40, (192, 256)).astype(np.float32), (W * ss, H * ss),
                      interpolation=cv2.INTER_CUBIC)
    for plate, H_img in plates:
        M = _shift(-0.5) @ np.diag([ss, ss, 1.0]) @ H_img @ _shift(0.5)      # OpenCV centre convention
        warped = cv2.warpPerspective(plate.astype(np.float32), M, (W * ss, H * ss), flags=cv2.INTER_LINEAR)
        cover = cv2.warpPerspective(np.ones(plate.shape, np.float32), M, (W * ss, H * ss), flags=cv2.INTER_LINEAR)
        big = big * (1 - cover) + warped
    img = cv2.resize(big, (W, H), interpolation=cv2.INTER_AREA) + rng.normal(0, noise, (H, W))
    return np.clip(img, 0, 255).astype(np.uint8)


def marker_plate(marker_id, side=600, dictionary="DICT_4X4_50"):
    """A marker with a white margin of a third of its side; (plate, plate px of the marker's unit square)."""
    m = cv2.aruco.generateImageMarker(marks.dictionary(dictionary), marker_id, side)
    pad = side // 3
    plate = np.full((side + 2 * pad, side + 2 * pad), 255, np.uint8)
    plate[pad:pad + side, pad:pad + side] = m
    unit = np.array([[side, 0, pad], [0, side, pad], [0, 0, 1.0]])        # marker unit square → plate px
    return plate, unit


def homography(centre, side, angle, tilt=(0.05, 0.1)):
    """Unit square (centred) → image px: rotation, an affine tilt and a slight perspective."""
    c, s = np.cos(angle), np.sin(angle)
    A = np.array([[c, -s], [s, c]]) @ np.array([[1, tilt[0]], [0.02, 1 + tilt[1]]]) * side
    H = np.eye(3)
    H[:2, :2], H[:2, 2] = A, centre
    H[2, :2] = [0.0004, -0.0003]
    return H @ _shift(-0.5)


MARKERS = [(0, (200, 200), 30, 0.3), (1, (500, 300), 45, 1.0), (2, (800, 600), 60, -0.4), (7, (300, 600), 34, 2.0),
           (9, (850, 180), 32, -2.5)]


def test_markers_parallel_to_the_pixel_grid_do_not_lock_onto_it():
    """Markers with their sides along the pixel rows and columns (GCP plates laid square to a flight line,
    seen by a nadir head) at sub-pixel phases: within 0.1 px, like any other orientation (the peak of the
    gradient locked onto the grid here: errors up to 0.5 px on 32 px markers)."""
    plates, truth = [], {}
    for k, (angle, phase) in enumerate([(0.0, 0.125), (0.0, 0.375), (0.003, 0.6), (np.pi / 2, 0.875),
                                        (-0.002, 0.3), (np.pi, 0.55)]):
        plate, unit = marker_plate(k)
        centre = (60 + 110 * (k % 4) + phase, 70 + 150 * (k // 4) + 0.7 * phase)
        H = homography(centre, 32 + 3 * k, angle, tilt=(0.0, 0.0))
        plates.append((plate, H @ np.linalg.inv(unit)))
        p = H @ np.array([0.5, 0.5, 1.0])
        truth[k] = p[:2] / p[2]
    image = plate_image(plates, size=(480, 300), ss=16)
    found = marks.detect_markers(image, marks.marker_detector("DICT_4X4_50"))
    assert sorted(found.point_id) == list(range(6))
    err = np.array([np.linalg.norm(uv - truth[int(i)]) for i, uv in zip(found.point_id, found.uv)])
    assert err.max() < 0.1, err


@pytest.fixture(scope="module")
def marker_scene():
    plates, truth = [], {}
    for mid, centre, side, angle in MARKERS:
        plate, unit = marker_plate(mid)
        H = homography(centre, side, angle)
        plates.append((plate, H @ np.linalg.inv(unit)))
        p = H @ np.array([0.5, 0.5, 1.0])
        corners = (H @ np.array([[0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1.0]]).T).T
        truth[mid] = (p[:2] / p[2], corners[:, :2] / corners[:, 2:])
    return plate_image(plates), truth


@pytest.mark.parametrize("point", marks.POINTS)
def test_marks_within_a_tenth_of_a_pixel_with_their_own_sigma(marker_scene, point):
    image, truth = marker_scene
    found = marks.detect_markers(image, marks.marker_detector("DICT_4X4_50"), point=point)
    assert sorted(found.point_id.tolist()) == sorted(truth)              # every marker, nothing else
    expected = np.array([truth[i][0] if point == "centre" else truth[i][1][int(point[-1])] for i in found.point_id])
    err = np.linalg.norm(found.uv - expected, axis=1)
    assert err.max() < 0.1
    assert np.all((found.sigma_px > 0.005) & (found.sigma_px < 0.1))
    assert np.sqrt(np.mean(err ** 2)) < 3 * np.sqrt(2) * np.sqrt(np.mean(found.sigma_px ** 2))


def test_no_marker_on_texture_alone():
    image = plate_image([], seed=5, noise=4.0)
    assert len(marks.detect_markers(image, marks.marker_detector("DICT_4X4_50")).point_id) == 0


def test_charuco_corners(tmp_path):
    board = marks.Board(squares=(6, 5), square_length=0.04, marker_length=0.03, dictionary="DICT_4X4_50")
    cv_board = cv2.aruco.CharucoBoard(board.squares, board.square_length, board.marker_length,
                                      marks.dictionary(board.dictionary))
    px = 100                                                             # plate px per square
    plate = cv_board.generateImage((6 * px, 5 * px), marginSize=0)
    margin = np.full((5 * px + 2 * px, 6 * px + 2 * px), 255, np.uint8)
    margin[px:-px, px:-px] = plate
    H = homography((512, 384), 400, 0.2) @ np.array([[1 / (8 * px), 0, 0], [0, 1 / (8 * px), 0], [0, 0, 1.0]])
    image = plate_image([(margin, H)], noise=1.0)
    found = marks.detect_charuco(image, board.detector(), board)
    assert len(found.point_id) == 20                                     # (6 − 1) × (5 − 1) inner corners
    ij = np.column_stack([found.point_id % 5, found.point_id // 5]) + 2.0   # row-major inner corners, after the margin
    p = (H @ np.column_stack([ij * px, np.ones(len(ij))]).T).T
    err = np.linalg.norm(found.uv - p[:, :2] / p[:, 2:], axis=1)
    assert err.max() < 0.1
    assert np.all(found.sigma_px < 0.2)


def test_cli_writes_marks_that_refine_reads(marker_scene, tmp_path, capsys):
    image, truth = marker_scene
    folder = tmp_path / "images" / "nadir"
    imageio.write_image(folder / "0001.png", image)
    imageio.write_image(folder / "0002.jpg", plate_image([], seed=3))
    (tmp_path / "names.csv").write_text("id,point_name\n0,GCP_A\n7,GCP_B\n2,CHK_1\n")
    out = tmp_path / "marks.csv"
    assert main(["-q", "marks", "detect", str(tmp_path / "images"), "--dictionary", "DICT_4X4_50", "--names",
                 str(tmp_path / "names.csv"), "--out", str(out)]) == 0
    assert "3 marks of 3 points" in capsys.readouterr().out
    read = read_marks(out)
    assert set(read.image_name) == {"nadir/0001.png"}
    assert sorted(read.point_name) == ["CHK_1", "GCP_A", "GCP_B"]
    by_name = dict(zip(read.point_name, read.uv))
    assert np.linalg.norm(by_name["GCP_B"] - truth[7][0]) < 0.1
    assert np.all(read.sigma_px > 0)
    # bad inputs: one line naming the file or option
    assert main(["-q", "marks", "detect", str(tmp_path / "images"), "--dictionary", "DICT_9X9", "--out",
                 str(tmp_path / "x.csv")]) == 2
    (tmp_path / "board.yaml").write_text("squares: [5, 4]\nsquare_length: 0.04\n")
    assert main(["-q", "marks", "detect", str(tmp_path / "images"), "--board", str(tmp_path / "board.yaml"),
                 "--out", str(tmp_path / "x.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "DICT_9X9" in err[0] and "board.yaml" in err[1]
