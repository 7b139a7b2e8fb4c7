"""Peer estimators the bench compares the token velocity and the line sensor against.

Each velocity peer reduces a frame pair to matched pixel pairs; :func:`velocity_from_pairs`
undistorts them, removes the rotational image motion of the camera turning at the body
rates (Longuet-Higgins & Prazdny), scales the rest by ``-Z / dt`` (the scene moves opposite
to the camera) and rotates the component-wise median to the body frame. The median is
robust to the laser spots, which move with the camera, and to the rope's aperture problem.
The peers get their best day: the TRUE altitude, body rates and ``image_usable`` (they
have no supervisor). The line peer (:class:`HoughLine`: grey, blur, Canny, probabilistic
Hough) meets the seabed at the true altitude, roll, pitch and slope ignored, and goes
through :func:`companion.vision.camera.line_errors`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from companion.vision.camera import CameraModel, line_errors


@dataclass(frozen=True)
class PeerVelocity:
    ok: bool
    u: float = float("nan")
    v: float = float("nan")
    n_points: int = 0


NO_VELOCITY = PeerVelocity(ok=False)


def rotational_flow(xy: np.ndarray, w_cam: np.ndarray) -> np.ndarray:
    """Image motion (N, 2), normalized units per second, of a camera turning at ``w_cam``."""
    x, y = xy[:, 0], xy[:, 1]
    wx, wy, wz = w_cam
    return np.column_stack((x * y * wx - (1 + x * x) * wy + y * wz,
                            (1 + y * y) * wx - x * y * wy - x * wz))


def velocity_from_pairs(camera: CameraModel, p0: np.ndarray, p1: np.ndarray, depth_m: float,
                        dt: float, rates: tuple[float, float, float] | None) -> PeerVelocity:
    """Body-frame (u, v) from pixel pairs seen at ``depth_m`` ``dt`` seconds apart."""
    if len(p0) == 0 or dt <= 0 or not np.isfinite(depth_m):
        return NO_VELOCITY
    x0, x1 = camera.normalize(p0), camera.normalize(p1)
    d = x1 - x0
    if rates is not None:
        w_cam = camera.R_body_cam.T @ np.asarray(rates, float)
        d = d - rotational_flow(0.5 * (x0 + x1), w_cam) * dt
    v_cam = np.median(-d * depth_m / dt, axis=0)
    u, v, _ = camera.R_body_cam @ np.array([v_cam[0], v_cam[1], 0.0])
    return PeerVelocity(True, float(u), float(v), len(p0))


class Peer:
    """One peer method: ``update(image, t, depth_m, rates, usable)`` per frame, in order."""

    name = "peer"

    def __init__(self, camera: CameraModel) -> None:
        self.camera = camera
        self._prev: np.ndarray | None = None
        self._t: float | None = None

    def update(self, image: np.ndarray, t: float, depth_m: float,
               rates: tuple[float, float, float] | None, usable: bool = True) -> PeerVelocity:
        if not usable:
            self._prev = self._t = None
            return NO_VELOCITY
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        prev, t_prev = self._prev, self._t
        self._prev, self._t = self.prepare(grey), t
        if prev is None or t_prev is None or t <= t_prev:
            return NO_VELOCITY
        pairs = self.match(prev, self._prev)
        if pairs is None:
            return NO_VELOCITY
        return velocity_from_pairs(self.camera, *pairs, depth_m, t - t_prev, rates)

    def prepare(self, grey: np.ndarray) -> np.ndarray:
        return grey

    def match(self, prev: np.ndarray, cur: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        raise NotImplementedError


class DisFlow(Peer):
    """OpenCV DIS optical flow, ULTRAFAST preset; the dense field sampled every ``step`` px."""

    name = "dis"

    def __init__(self, camera: CameraModel, step: int = 8) -> None:
        super().__init__(camera)
        self.dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST)
        h, w = camera.params.height, camera.params.width
        ys, xs = np.mgrid[step // 2:h:step, step // 2:w:step]
        self._grid = (ys.ravel(), xs.ravel())
        self._p0 = np.column_stack((xs.ravel(), ys.ravel())).astype(np.float64)

    def match(self, prev, cur):
        flow = self.dis.calc(prev, cur, None)
        return self._p0, self._p0 + flow[self._grid].astype(np.float64)


class PhaseCorrelation(Peer):
    """cv2.phaseCorrelate of consecutive grey frames under a Hanning window.

    One global shift, taken as the motion of the principal point; a correlation peak
    below ``min_response`` gives no estimate.
    """

    name = "phase"

    def __init__(self, camera: CameraModel, min_response: float = 0.02) -> None:
        super().__init__(camera)
        p = camera.params
        self.window = cv2.createHanningWindow((p.width, p.height), cv2.CV_32F)
        self.min_response = min_response
        self._centre = np.array([[p.cx, p.cy]])

    def prepare(self, grey):
        return grey.astype(np.float32)

    def match(self, prev, cur):
        (dx, dy), response = cv2.phaseCorrelate(prev, cur, self.window)
        if response < self.min_response:
            return None
        return self._centre, self._centre + (dx, dy)


class LucasKanade(Peer):
    """Pyramidal Lucas-Kanade on goodFeaturesToTrack corners of the previous frame."""

    name = "lk"

    def __init__(self, camera: CameraModel, max_corners: int = 200, min_points: int = 8) -> None:
        super().__init__(camera)
        self.max_corners = max_corners
        self.min_points = min_points
        self.lk = dict(winSize=(21, 21), maxLevel=3,
                       criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03))

    def match(self, prev, cur):
        p0 = cv2.goodFeaturesToTrack(prev, self.max_corners, 0.01, 10)
        if p0 is None or len(p0) < self.min_points:
            return None
        p1, status, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0, None, **self.lk)
        good = status.ravel() == 1
        if good.sum() < self.min_points:
            return None
        return p0.reshape(-1, 2)[good].astype(np.float64), p1.reshape(-1, 2)[good].astype(
            np.float64)


PEERS: dict[str, type[Peer]] = {cls.name: cls for cls in (DisFlow, PhaseCorrelation,
                                                           LucasKanade)}


@dataclass(frozen=True)
class PeerLine:
    ok: bool
    offset_m: float = float("nan")
    angle_rad: float = float("nan")


NO_LINE = PeerLine(ok=False)


class HoughLine:
    """Grey -> Gaussian blur -> Canny -> cv2.HoughLinesP; the rope is the longest segment.

    The longest segment fixes the direction; every segment within ``angle_tol_rad`` of
    it whose midpoint lies within ``band_px`` of its line (the rope's other edge, the
    band edges, the pieces broken by the bands) pulls the line across by its
    length-weighted mean perpendicular offset, so the result is the rope's axis rather
    than one of its edges. Those segments' extent along the line must reach
    ``min_length_px`` (default 1/3 of the image height, the truth's visibility rule),
    else no line is reported.
    """

    name = "hough"

    def __init__(self, camera: CameraModel, blur_sigma_px: float = 2.0,
                 canny: tuple[float, float] = (40.0, 120.0), min_length_px: float | None = None,
                 max_gap_px: float = 30.0, band_px: float = 40.0,
                 angle_tol_rad: float = np.radians(5.0)) -> None:
        self.camera = camera
        self.blur_sigma_px = blur_sigma_px
        self.canny = canny
        self.min_length_px = (camera.params.height / 3 if min_length_px is None
                              else min_length_px)
        self.max_gap_px = max_gap_px
        self.band_px = band_px
        self.angle_tol_rad = angle_tol_rad

    def detect(self, grey: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Two pixels (2,) on the detected image line, or None."""
        blur = cv2.GaussianBlur(grey, (0, 0), self.blur_sigma_px)
        edges = cv2.Canny(blur, *self.canny)
        segs = cv2.HoughLinesP(edges, 1.0, np.pi / 180, 50,
                               minLineLength=self.min_length_px / 8, maxLineGap=self.max_gap_px)
        if segs is None or len(segs) == 0:
            return None
        segs = segs.reshape(-1, 4).astype(np.float64)
        d = segs[:, 2:] - segs[:, :2]
        length = np.hypot(d[:, 0], d[:, 1])
        k = int(np.argmax(length))
        direction = d[k] / length[k]
        normal = np.array([-direction[1], direction[0]])
        mid = 0.5 * (segs[:, :2] + segs[:, 2:])
        across = (mid - mid[k]) @ normal
        cos_tol = np.cos(self.angle_tol_rad)
        near = (np.abs(d @ direction) >= cos_tol * length) & (np.abs(across) <= self.band_px)
        along = np.concatenate((segs[near, :2], segs[near, 2:])) @ direction
        if along.max() - along.min() < self.min_length_px:
            return None
        centre = mid[k] + normal * np.average(across[near], weights=length[near])
        base = centre - (centre @ direction) * direction
        return base + along.min() * direction, base + along.max() * direction

    def update(self, image: np.ndarray, depth_m: float, usable: bool = True) -> PeerLine:
        if not usable or not np.isfinite(depth_m):
            return NO_LINE
        ends = self.detect(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
        if ends is None:
            return NO_LINE
        p0, p1 = self.camera.seabed_point_body(np.array(ends), depth_m)
        offset, angle = line_errors(p0, p1)
        return PeerLine(True, offset, angle)


LINE_PEERS: dict[str, type[HoughLine]] = {HoughLine.name: HoughLine}
