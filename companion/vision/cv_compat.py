"""The OpenCV calls whose Python API differs between OpenCV 4.6 and OpenCV 4.7+ / 5.x.

PyPI's wheels (OpenCV 5.1 in the development venv) and Debian bookworm's python3-opencv
4.6.0 (the only OpenCV on 32-bit ARM without compiling) spell three things differently;
each is chosen here by feature detection (``hasattr``), never by ``cv2.__version__``:

- :func:`undistort_points` to a termination criterion: ``cv2.undistortPointsIter`` in
  4.x, a 7th argument of ``cv2.undistortPoints`` in 5.
- ChArUco boards (:func:`charuco_board`, :func:`charuco_image`,
  :func:`charuco_object_points`, :class:`CharucoFinder`): contrib's ``CharucoBoard_create``,
  ``draw``, ``interpolateCornersCharuco`` in 4.6; ``CharucoBoard``, ``generateImage``,
  ``CharucoDetector`` from 4.7. Both draw the same board bit for bit.
- The corners' half pixel: 4.5.4-4.12 return every ChArUco corner +0.5 px in x and y
  (opencv_contrib PR 3024), 5.1 does not (:func:`charuco_half_pixel_bias`).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

# OpenCV 4.x: the criteria overload is its own name; OpenCV 5: a 7th argument.
HAS_UNDISTORT_POINTS_ITER = hasattr(cv2, "undistortPointsIter")
# OpenCV 4.7+: CharucoBoard((cols, rows), ...) and CharucoDetector; 4.6: the contrib API.
HAS_CHARUCO_DETECTOR = hasattr(cv2.aruco, "CharucoDetector")


def undistort_points(pts: np.ndarray, K: np.ndarray, dist: np.ndarray,
                     P: np.ndarray | None, criteria: tuple[int, int, float]) -> np.ndarray:
    """``cv2.undistortPoints`` iterated until ``criteria`` (no rectification ``R``): the
    normalised coordinates when ``P`` is None, else pixels of the camera matrix ``P``."""
    if HAS_UNDISTORT_POINTS_ITER:
        return cv2.undistortPointsIter(pts, K, dist, None, P, criteria)
    return cv2.undistortPoints(pts, K, dist, None, None, P, criteria)


def charuco_board(cols: int, rows: int, square_m: float, marker_m: float,
                  dictionary: Any) -> Any:
    """A ``cols`` x ``rows`` squares ChArUco board (``dictionary``: an ArUco dictionary)."""
    if HAS_CHARUCO_DETECTOR:
        return cv2.aruco.CharucoBoard((cols, rows), square_m, marker_m, dictionary)
    return cv2.aruco.CharucoBoard_create(cols, rows, square_m, marker_m, dictionary)


def charuco_image(board: Any, size: tuple[int, int], margin_px: int,
                  border_bits: int = 1) -> np.ndarray:
    """The board's picture, ``size`` = (width, height), uint8 grey."""
    if hasattr(board, "generateImage"):
        return board.generateImage(size, marginSize=margin_px, borderBits=border_bits)
    return board.draw(size, marginSize=margin_px, borderBits=border_bits)


def charuco_object_points(board: Any) -> np.ndarray:
    """The board's inner chessboard corners, (N, 3) float32, board frame, metres."""
    if hasattr(board, "getChessboardCorners"):
        corners = board.getChessboardCorners()
    else:
        corners = board.chessboardCorners
    return np.asarray(corners, np.float32).reshape(-1, 3)


class CharucoFinder:
    """The ChArUco corners in a grey image: markers detected with the default parameters,
    corners interpolated by local homography (no camera model), then refined sub-pixel;
    pixel centres at integer coordinates, as ``cornerSubPix`` and ``projectPoints`` have
    them (the half-pixel bias of some versions taken off)."""

    def __init__(self, board: Any) -> None:
        self.board = board
        self._detector = _charuco_detector(board)
        self._shift = np.float32(0.5 if charuco_half_pixel_bias() else 0.0)

    def find(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """``(corners (N, 2) float32 pixels, ids (N,) int64)``, or None when none is found."""
        hit = _detect_charuco(self.board, self._detector, gray)
        if hit is None or not self._shift:
            return hit
        return hit[0] - self._shift, hit[1]


def _charuco_detector(board: Any) -> Any:
    return cv2.aruco.CharucoDetector(board) if HAS_CHARUCO_DETECTOR else None


def _detect_charuco(board: Any, detector: Any, gray: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray] | None:
    """The corners as this OpenCV returns them (the half-pixel bias left in)."""
    if detector is not None:
        corners, ids, _, _ = detector.detectBoard(gray)
    else:
        marker_corners, marker_ids, _ = cv2.aruco.detectMarkers(gray, board.dictionary)
        if marker_ids is None or len(marker_ids) == 0:
            return None
        _, corners, ids = cv2.aruco.interpolateCornersCharuco(marker_corners, marker_ids,
                                                              gray, board)
    if corners is None or ids is None or len(corners) == 0:
        return None
    return corners.reshape(-1, 2).astype(np.float32), ids.ravel().astype(np.int64)


_HALF_PIXEL_BIAS: bool | None = None


def charuco_half_pixel_bias() -> bool:
    """Whether this OpenCV's ChArUco corners come out +0.5 px: 4.6's contrib and 4.7-4.12's
    ``detectBoard`` shift the corners by -0.5 px before ``cornerSubPix`` and +0.5 px after,
    5.1 and 4.13 (opencv PR 28380) do not, and no name tells them apart.

    Found once: a 5 x 4 board drawn 40 px a square (its inner corners exactly between
    pixels, at ``40 k - 0.5``), slightly blurred, detected without any correction; the
    mean offset is 0.47-0.50 px with the bias and under 0.01 px without.
    """
    global _HALF_PIXEL_BIAS
    if _HALF_PIXEL_BIAS is None:
        s, cols, rows = 40, 5, 4
        d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
        board = charuco_board(cols, rows, 1.0, 0.75, d)
        img = cv2.GaussianBlur(charuco_image(board, ((cols + 2) * s, (rows + 2) * s), s),
                               (0, 0), 1.0)
        hit = _detect_charuco(board, _charuco_detector(board), img)
        if hit is None:
            raise RuntimeError("OpenCV finds no ChArUco corner in its own board's picture")
        truth = charuco_object_points(board)[hit[1], :2] * s + s - 0.5
        _HALF_PIXEL_BIAS = bool(np.mean(hit[0] - truth) > 0.25)
    return _HALF_PIXEL_BIAS
