"""Camera intrinsics from views of a chessboard or ChArUco board (Zhang's method).

The commissioning step of seed 000 that gives the pinhole model and OpenCV's distortion
(k1, k2, p1, p2, k3) of DESIGN.md "Camera and lasers", by ``cv2.calibrateCamera``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from companion.calibrate.frames import CalibrationError, frames, grid_coverage, sharpness
from companion.vision import cv_compat

MIN_VIEWS = 4
MIN_CHARUCO_CORNERS = 6
OUTLIER_FACTOR = 3.0  # a view whose rms exceeds this times the median is dropped, once
MAX_VIEWS = 40
SAME_VIEW = 0.03  # outer-corner distance (fraction of the image) under which two views repeat


@dataclass(frozen=True)
class BoardSpec:
    """``cols`` x ``rows`` squares of side ``square_m`` (a chessboard has one corner fewer
    each way inside); a ChArUco board's markers are ``marker_m`` wide, from ``dictionary``."""

    kind: str
    cols: int
    rows: int
    square_m: float
    marker_m: float = 0.0
    dictionary: str = "DICT_4X4_50"


@dataclass(frozen=True)
class View:
    name: str
    image_points: np.ndarray  # (N, 2) float32, pixels
    object_points: np.ndarray  # (N, 3) float32, board frame, metres
    sharpness: float


@dataclass(frozen=True)
class Intrinsics:
    size: tuple[int, int]
    K: np.ndarray
    dist: np.ndarray  # k1, k2, p1, p2, k3
    rms_px: float
    views: list[View]
    view_rms_px: list[float]
    residuals: list[np.ndarray]  # per view (N, 2), detected - reprojected, pixels
    dropped: list[str] = field(default_factory=list)
    coverage: float = 0.0


class BoardDetector:
    """Finds the board's corners in a grey image: ``(image_points, object_points)``."""

    def __init__(self, spec: BoardSpec) -> None:
        self.spec = spec
        if spec.kind == "charuco":
            if not 0 < spec.marker_m < spec.square_m:
                raise CalibrationError(f"--marker {spec.marker_m}: must be smaller than the "
                                       f"square ({spec.square_m} m)")
            if not hasattr(cv2.aruco, spec.dictionary):
                raise CalibrationError(f"--dictionary {spec.dictionary}: not an OpenCV ArUco "
                                       "dictionary (e.g. DICT_4X4_50, DICT_5X5_100)")
            d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, spec.dictionary))
            self.board = cv_compat.charuco_board(spec.cols, spec.rows, spec.square_m,
                                                 spec.marker_m, d)
            self.charuco = cv_compat.CharucoFinder(self.board)
            self.board_points = cv_compat.charuco_object_points(self.board)
        else:
            self.pattern = (spec.cols - 1, spec.rows - 1)
            ii, jj = np.meshgrid(np.arange(self.pattern[0]), np.arange(self.pattern[1]))
            self.grid = np.column_stack((ii.ravel(), jj.ravel(), np.zeros(ii.size))).astype(
                np.float32) * spec.square_m

    def detect(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        if self.spec.kind == "charuco":
            hit = self.charuco.find(gray)
            if hit is None or len(hit[0]) < MIN_CHARUCO_CORNERS:
                return None
            return hit[0], self.board_points[hit[1]]
        flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
        ok, corners = cv2.findChessboardCornersSB(gray, self.pattern, flags=flags)
        if not ok:
            ok, corners = cv2.findChessboardCorners(gray, self.pattern)
            if not ok:
                return None
            crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-3)
            corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), crit)
        return corners.reshape(-1, 2).astype(np.float32), self.grid


def collect_views(source: Path, spec: BoardSpec) -> tuple[list[View], tuple[int, int], int]:
    """Detect the board in every image / frame; keep the sharpest of repeated poses.

    Views are considered sharpest first; one whose board outline lies within ``SAME_VIEW``
    of a kept view's (the board held still in a video) is left out, up to ``MAX_VIEWS``.
    Returns the views, the image size and the number of images read.
    """
    detector = BoardDetector(spec)
    found: list[View] = []
    size: tuple[int, int] | None = None
    n = 0
    for name, img in frames(source, "detecting the board"):
        n += 1
        if size is None:
            size = (img.shape[1], img.shape[0])
        elif size != (img.shape[1], img.shape[0]):
            raise CalibrationError(f"{name}: {img.shape[1]}x{img.shape[0]} pixels, the others "
                                   f"{size[0]}x{size[1]}; calibrate one resolution at a time")
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        hit = detector.detect(gray)
        if hit is not None:
            found.append(View(name, hit[0], hit[1], sharpness(gray)))
    assert size is not None
    kept: list[View] = []
    keys: list[np.ndarray] = []
    for v in sorted(found, key=lambda v: -v.sharpness):
        key = _outline(v, spec) / np.array(size, np.float32)
        if all(np.abs(key - k).max() > SAME_VIEW for k in keys) and len(kept) < MAX_VIEWS:
            kept.append(v)
            keys.append(key)
    kept.sort(key=lambda v: found.index(v))
    return kept, size, n


def _outline(view: View, spec: BoardSpec) -> np.ndarray:
    """The board's four outer corners in the image, by the homography of the corners found
    (a pose key that does not depend on which corners a blurred frame gave); the found
    corners' extreme points where no homography fits."""
    pts = view.image_points
    H, _ = cv2.findHomography(view.object_points[:, :2], pts, 0)
    if H is None:
        s, d = pts.sum(axis=1), pts[:, 0] - pts[:, 1]
        return pts[[s.argmin(), s.argmax(), d.argmin(), d.argmax()]]
    w, h = spec.cols * spec.square_m, spec.rows * spec.square_m
    box = np.array([[[0, 0]], [[w, 0]], [[w, h]], [[0, h]]], np.float64)
    return cv2.perspectiveTransform(box, H).reshape(4, 2)


def calibrate(views: list[View], size: tuple[int, int]) -> Intrinsics:
    """``cv2.calibrateCamera`` on the views; views far worse than the median are dropped
    and the calibration repeated once."""
    if len(views) < MIN_VIEWS:
        raise CalibrationError(
            f"the board was found in {len(views)} distinct views; need at least {MIN_VIEWS} "
            "(better 15 or more, tilted and spread over the whole image)")
    result = _solve(views, size)
    rms = np.array(result.view_rms_px)
    bad = rms > OUTLIER_FACTOR * max(float(np.median(rms)), 0.05)
    if bad.any() and (~bad).sum() >= MIN_VIEWS:
        dropped = [v.name for v, b in zip(views, bad, strict=True) if b]
        result = _solve([v for v, b in zip(views, bad, strict=True) if not b], size)
        result = dataclasses.replace(result, dropped=dropped)
    return result


def _solve(views: list[View], size: tuple[int, int]) -> Intrinsics:
    obj = [v.object_points for v in views]
    img = [v.image_points for v in views]
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    try:
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, size, None, None,
                                                         criteria=crit)
    except cv2.error as e:
        raise CalibrationError(f"the calibration did not converge ({e.msg.strip()})") from None
    residuals, view_rms = [], []
    for o, i, r, t in zip(obj, img, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(o, r, t, K, dist)
        res = i - proj.reshape(-1, 2)
        residuals.append(res)
        view_rms.append(float(np.sqrt((res**2).sum(axis=1).mean())))
    cover = grid_coverage(np.concatenate(img), size)
    return Intrinsics(size, K, dist.ravel()[:5], float(rms), views, view_rms, residuals,
                      coverage=cover)
