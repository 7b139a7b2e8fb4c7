"""The page's camera image: the frame with what each stage found drawn on it, as JPEG.

Runs in the web thread at the page's rate, on a copy of the frame. Drawn: the line's
patch centroids (used ones green, rejected grey), the fitted line and its confidence zone
(seed 000 steps G-I), the line rate's template search zone (section V.D), the laser spots
and their quadrilateral (seed 001 section 4) and the tokens' displacement vectors,
magnified (sections 5-6).
"""

from __future__ import annotations

import cv2
import numpy as np

from companion.vision.camera import CameraModel
from companion.vision.supervisor import SCALE
from companion.web.hub import Snapshot

GREEN, GREY, CYAN, MAGENTA, YELLOW, RED = ((0, 220, 0), (150, 150, 150), (255, 255, 0),
                                           (255, 0, 255), (0, 230, 255), (40, 40, 255))
VECTOR_GAIN = 2.0  # token displacements are a few pixels per frame: drawn magnified


def _distorted(camera: CameraModel, und_px: np.ndarray) -> np.ndarray:
    """Undistorted pixels (as LineDetector keeps them) to pixels of the raw image."""
    c = camera.params
    xn = np.column_stack(((und_px[:, 0] - c.cx) / c.fx, (und_px[:, 1] - c.cy) / c.fy,
                          np.ones(len(und_px))))
    return camera.project(xn)


def _line_pts(camera: CameraModel, point: np.ndarray, d: np.ndarray, w: int, h: int,
              offset: float = 0.0) -> np.ndarray:
    n = np.array([-d[1], d[0]])
    reach = float(np.hypot(w, h))
    s = np.linspace(-reach, reach, 64)[:, None]
    pts = point + offset * n + s * d
    keep = (pts[:, 0] > -w) & (pts[:, 0] < 2 * w) & (pts[:, 1] > -h) & (pts[:, 1] < 2 * h)
    return _distorted(camera, pts[keep]) if keep.any() else np.zeros((0, 2))


def _poly(img: np.ndarray, pts: np.ndarray, colour: tuple, thick: int = 1) -> None:
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) >= 2:
        cv2.polylines(img, [np.round(pts).astype(np.int32)], False, colour, thick, cv2.LINE_AA)


def draw(snap: Snapshot, camera: CameraModel) -> np.ndarray:
    """A copy of the snapshot's frame with the overlays."""
    img = snap.frame.image.copy()
    h, w = img.shape[:2]
    m = snap.m
    if len(snap.line_centroids):
        pts = _distorted(camera, snap.line_centroids)
        flags = snap.line_flags if len(snap.line_flags) == len(pts) else np.zeros(len(pts), bool)
        for (x, y), used in zip(pts, flags, strict=True):
            if np.isfinite(x) and np.isfinite(y):
                cv2.circle(img, (int(x), int(y)), 5, GREEN if used else GREY, 2)
    zone = snap.line_zone  # the corrected line (step I) and its confidence zone (step J)
    if zone is not None:
        c, d = np.asarray(zone.c, float), np.asarray(zone.d, float)
        for off in (-snap.line_zone_half_px, snap.line_zone_half_px):
            _poly(img, _line_pts(camera, c, d, w, h, off), GREY)
        if m.line.ok:
            _poly(img, _line_pts(camera, c, d, w, h), GREEN, 2)
    if snap.rate_search is not None:
        (cx, cy), radius = snap.rate_search
        half = 0.5 * snap.rate_template_px
        r = radius + half
        cv2.rectangle(img, (int(cx - r), int(cy - r)), (int(cx + r), int(cy + r)), CYAN, 1)
    spots = np.array([s for s in m.altimeter.spots_px if np.all(np.isfinite(s))])
    if len(spots):
        for x, y in spots:
            cv2.drawMarker(img, (int(x), int(y)), RED, cv2.MARKER_CROSS, 14, 2)
        if len(spots) >= 3:
            c = spots.mean(axis=0)
            order = np.argsort(np.arctan2(spots[:, 1] - c[1], spots[:, 0] - c[0]))
            cv2.polylines(img, [np.round(spots[order]).astype(np.int32)], True, RED, 1,
                          cv2.LINE_AA)
    for prev, cur in snap.token_pairs:
        tip = cur + VECTOR_GAIN * (cur - prev)
        if np.all(np.isfinite(tip)):
            cv2.arrowedLine(img, (int(cur[0]), int(cur[1])), (int(tip[0]), int(tip[1])),
                            YELLOW, 1, cv2.LINE_AA, tipLength=0.3)
    return img


def jpeg(image: np.ndarray, quality: int = 75) -> bytes:
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    return buf.tobytes() if ok else b""


def histograms(snap: Snapshot, line_roi_px: int) -> dict[str, list[int]]:
    """Grey-level histograms (32 bins) of the supervisor's whole thumbnail and of its
    line ROI (seed 000 section VI.B: the ROI whose sigma and rho give the verdict)."""
    grey = snap.grey
    if grey is None:
        return {}
    out = {"image": _hist(grey)}
    if snap.m.line.ok:
        side = max(4, int(line_roi_px * SCALE))
        cx, cy = (v * SCALE for v in snap.m.line.midpoint_px)
        gh, gw = grey.shape
        side = min(side, gh, gw)
        x0 = int(min(max(round(cx - side / 2), 0), gw - side))
        y0 = int(min(max(round(cy - side / 2), 0), gh - side))
        out["line_roi"] = _hist(grey[y0:y0 + side, x0:x0 + side])
    return out


def _hist(grey: np.ndarray) -> list[int]:
    return [int(v) for v in cv2.calcHist([grey], [0], None, [32], [0, 256]).ravel()]
