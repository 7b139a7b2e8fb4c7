"""companion.vision.cv_compat: the same results from OpenCV 4.6 and OpenCV 4.7+ / 5.

Each test runs whichever branch the installed OpenCV selects and checks the result itself,
not which branch was taken: a wrong branch either raises (the other version's names) or
gives a different answer (undistortion stopped at 5 iterations, another board picture,
corners half a pixel off). CI and the development venv (OpenCV 5.1) run the 4.7+/5
branches; the 4.6 branches are run by the Debian-stack run (a ``--system-site-packages``
venv over bookworm's python3-opencv 4.6.0 and python3-numpy 1.24.2).
"""

from __future__ import annotations

import hashlib

import cv2
import numpy as np
import pytest

from companion.sim.calibration import TRUE_CAMERA, Board, BoardRenderer, board_poses
from companion.vision import cv_compat
from companion.vision.camera import CameraModel

CRIT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


def _grid_points() -> np.ndarray:
    xs, ys = np.meshgrid(np.arange(0.0, 640.0, 7.0), np.arange(0.0, 480.0, 7.0))
    return np.column_stack((xs.ravel(), ys.ravel())).reshape(-1, 1, 2)


def test_undistort_points_iterates_to_the_criteria():
    model = CameraModel(TRUE_CAMERA)
    pts = _grid_points()
    und = cv_compat.undistort_points(pts, model.K, model.dist, None, CRIT)
    assert und.shape == pts.shape and und.dtype == np.float64
    rays = np.column_stack((und.reshape(-1, 2), np.ones(len(pts))))
    back, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), model.K, model.dist)
    assert np.abs(back - pts).max() < 1e-9
    # Not vacuous: OpenCV's default 5 iterations leave ~1e-3 px in the corners.
    five = cv2.undistortPoints(pts, model.K, model.dist)
    rays5 = np.column_stack((five.reshape(-1, 2), np.ones(len(pts))))
    back5, _ = cv2.projectPoints(rays5, np.zeros(3), np.zeros(3), model.K, model.dist)
    assert np.abs(back5 - pts).max() > 1e-4


def test_undistort_points_to_a_new_camera_matrix():
    model = CameraModel(TRUE_CAMERA)
    pts = _grid_points()
    norm = cv_compat.undistort_points(pts, model.K, model.dist, None, CRIT).reshape(-1, 2)
    px = cv_compat.undistort_points(pts, model.K, model.dist, model.K, CRIT).reshape(-1, 2)
    K = model.K
    assert np.allclose(px, norm * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]], atol=1e-9)


# The board's picture, md5 of its bytes: the same from OpenCV 4.6.0 and 5.1.0 (the even
# row count too: 4.6.0 already draws the pattern 4.8+ call non-legacy).
BOARD_PICTURES = {(9, 7, 48): "2c10a81b7bca8360f3c2d1e0f9ad138d",
                  (8, 6, 48): "0a56b90bcd3e873b04e32f97d1441523"}


@pytest.mark.parametrize("cols, rows, px", sorted(BOARD_PICTURES))
def test_charuco_board_is_drawn_the_same_by_both_versions(cols, rows, px):
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    board = cv_compat.charuco_board(cols, rows, 0.03, 0.022, d)
    img = cv_compat.charuco_image(board, ((cols + 2) * px, (rows + 2) * px), px, 1)
    assert img.shape == ((rows + 2) * px, (cols + 2) * px) and img.dtype == np.uint8
    assert hashlib.md5(img.tobytes()).hexdigest() == BOARD_PICTURES[(cols, rows, px)]


def test_charuco_object_points_are_the_inner_corners_row_by_row():
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    cols, rows, square = 9, 7, 0.03
    obj = cv_compat.charuco_object_points(cv_compat.charuco_board(cols, rows, square, 0.022, d))
    assert obj.dtype == np.float32 and obj.shape == ((cols - 1) * (rows - 1), 3)
    k = np.arange(len(obj))
    expected = np.column_stack((k % (cols - 1) + 1, k // (cols - 1) + 1, 0 * k)) * square
    assert np.allclose(obj, expected, atol=1e-7)


def test_charuco_corners_are_found_where_they_are():
    # The rendered views of companion.sim.calibration (exact truth): every corner found,
    # and no offset left on average (OpenCV 4.6's interpolateCornersCharuco alone puts
    # them +0.5 px in x and y; its rms here would be ~0.7 px).
    board = Board(kind="charuco")
    renderer = BoardRenderer(TRUE_CAMERA, board)
    model = CameraModel(TRUE_CAMERA)
    cv_board = board.charuco()
    finder = cv_compat.CharucoFinder(cv_board)
    obj = cv_compat.charuco_object_points(cv_board)
    for i, (rvec, tvec) in enumerate(board_poses(TRUE_CAMERA, board, 3, seed=1)):
        img = renderer.render(rvec, tvec, np.random.default_rng(i))
        hit = finder.find(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
        assert hit is not None
        corners, ids = hit
        assert corners.dtype == np.float32 and corners.shape == (len(obj), 2)
        assert sorted(ids.tolist()) == list(range(len(obj)))
        R, _ = cv2.Rodrigues(rvec)
        err = corners - model.project(obj[ids] @ R.T + tvec)
        assert np.abs(err.mean(axis=0)).max() < 0.1, (i, err.mean(axis=0))
        assert np.sqrt(np.mean(np.sum(err**2, axis=1))) < 0.25, i


def test_charuco_finder_finds_nothing_in_a_blank_image():
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    finder = cv_compat.CharucoFinder(cv_compat.charuco_board(5, 4, 0.03, 0.022, d))
    assert finder.find(np.full((240, 320), 128, np.uint8)) is None
