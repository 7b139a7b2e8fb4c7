"""Laser altimeter: the 3-D optical triangulation sensor of Caccia (seed 001, section 4).

As in the paper: detect and track the spots, triangulate each along its calibrated ray
(eqs. 1-3), fit the seabed plane (eqs. 5, 7), read altitude and slope from it (eq. 4) and
cross-check the range with the area law (eq. 8). Choices the paper leaves open: spots are
detected on ``red - (green + blue) / 2``, where white things (the line's patches, caustics,
backscatter) cancel and the red lasers stand out; spots are matched to lasers by geometry,
not by order — a ray's spot at depth Z lies at ``(aX + X0 / Z, aY + Y0 / Z)``, a segment
over the configured depth range (which separates two lasers on one diagonal) — by brute
force over the few injective maps; altitude is the distance to the plane along the
vertical, from the roll and pitch of an :class:`~companion.types.Attitude` when one is
given, else along the camera z axis; with the attitude and the frame's time, the plane's
tilt is the one filtered over frames (:mod:`companion.vision.seabed_tilt`) and the frame's
spots set its depth.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from companion.params import param
from companion.types import AltimeterFix, Attitude
from companion.vision.camera import CameraModel, LaserParams, rotation_rpy
from companion.vision.seabed_tilt import (
    ConsecutiveNoise,
    TiltFilter,
    camera_tilt,
    gradient_of,
)
from companion.vision.swept_footprint import SweptFootprint

# Quality for a fix from 4, 3, 2, 1 spots before penalties (ArduSub trusts >= 90).
_BASE_QUALITY = {4: 100, 3: 95, 2: 70, 1: 50}
CENTROID_PIXELS = 13  # fewest pixels a spot's centroid weighs (spot_centroid)
RELIEF_MAX_M = 0.1  # a spot off the plane by more is not taken for the bed's relief
SWEPT_RADIUS_M = 0.2  # a token's swept depth: the nearest hit within this, m
TILT_MAX_GAP_S = 1.0  # longer without a tilt measured (3+ spots): the tilt filter restarts


@dataclass(frozen=True)
class AltimeterParams:
    green_weight: float = param(
        0.5, "spot score = red - green_weight green - blue_weight blue", lo=0.0, hi=2.0
    )
    blue_weight: float = param(0.0, "see green_weight", lo=0.0, hi=2.0)
    centroid_radius_px: int = param(
        5, "half-size of the neighbourhood of the intensity centroid, pixels", lo=1, hi=50
    )
    search_radius_px: int = param(
        20, "half-size of the tracking sub-window around a spot's last place, pixels",
        lo=3, hi=200,
    )
    min_contrast: float = param(
        30.0, "minimum spot peak above its neighbourhood's median in the score image",
        lo=1.0, hi=255.0,
    )
    extra_candidates: int = param(
        3, "peaks searched beyond the number of lasers in a global search (glints)",
        lo=0, hi=20,
    )
    trajectory_gate_px: float = param(
        6.0, "largest distance of a spot from its laser's image trajectory, pixels",
        lo=0.5, hi=100.0,
    )
    min_range_m: float = param(0.2, "nearest depth searched and reported, m", lo=0.01, hi=100)
    max_range_m: float = param(3.0, "farthest depth searched and reported, m", lo=0.02, hi=100)
    depth_outlier_rel: float = param(
        0.05, "a spot is rejected when its depth differs from the median by more than "
        "this fraction (plus depth_outlier_abs_m)", lo=0.0, hi=1.0,
    )
    depth_outlier_abs_m: float = param(
        0.01, "absolute part of the spot depth rejection bound, m", lo=0.0, hi=10.0
    )
    plane_residual_m: float = param(
        0.01, "plane-fit rms residual at which quality is fully penalized and the worst "
        "spot of four is dropped, m", lo=1e-4, hi=1.0,
    )
    area_tolerance_rel: float = param(
        0.03, "area-law (eq. 8) relative disagreement at which quality is fully penalized",
        lo=1e-4, hi=1.0,
    )
    image_margin_px: int = param(
        6, "spots closer than this to the image edge count as out of view (range limits)",
        lo=0, hi=100,
    )
    filter_tilt: bool = param(
        True, "with the autopilot's attitude, the seabed's tilt is filtered over frames in "
        "the world frame (companion.vision.seabed_tilt) and each frame's plane refitted "
        "through its spots with that tilt")
    tilt_gradient_noise: float = param(
        0.01, "how fast the seabed's gradient may change, per sqrt(second)", lo=1e-6, hi=100.0,
    )
    tilt_noise_window: int = param(
        30, "frames over which the tilt's measurement noise is averaged", lo=1, hi=10000,
    )
    footprint_window_s: float = param(
        1.0, "with the attitude and the fused velocity, the altitude is that of the mean "
        "bed along the footprint's edges the spots swept over this long, and over relief "
        "their hits anchor the tokens' scale (companion.vision.swept_footprint); 0 = the "
        "spots' plane alone, s",
        lo=0.0, hi=10.0,
    )
    footprint_match_m: float = param(
        0.07, "a spot's past track is a footprint edge where it passes within this of "
        "another spot now, m", lo=1e-4, hi=1.0,
    )


def spot_score(image_bgr: np.ndarray, green_weight: float, blue_weight: float) -> np.ndarray:
    """The image in which laser spots are searched: ``R - wg G - wb B``, uint8 saturated.

    Without blue (the default) ``cv2.addWeighted`` on two channels gives the same bytes as
    ``cv2.transform`` on three at a fraction of the cost.
    """
    if blue_weight == 0.0:
        return cv2.addWeighted(cv2.extractChannel(image_bgr, 2), 1.0,
                               cv2.extractChannel(image_bgr, 1), -green_weight, 0.0)
    return cv2.transform(image_bgr, np.array([[-blue_weight, -green_weight, 1.0]]))


def median(a: np.ndarray) -> float:
    """Median (upper for even sizes) by partial sort, cheaper than np.median on small arrays."""
    k = a.size // 2
    return float(np.partition(a, k, axis=None)[k])


def spot_centroid(red: np.ndarray, peak_xy: tuple[int, int], radius: int
                  ) -> tuple[float, float, float]:
    """Intensity centre of the spot around a peak on the red channel: ``(x, y, contrast)``.

    Notes
    -----
    The weights are the red above a threshold: the spot's half maximum (the window's
    median plus half the peak's contrast), which drops the background texture and the
    codec's ringing around the spot and keeps its symmetric core; for a small spot, no
    higher than its ``CENTROID_PIXELS + 1``-th brightest pixel (fewer pixels lock the
    centre to the pixel grid) nor lower than a quarter of the contrast. Red, not the
    detection score, because underwater the seabed's texture is faint in red and the
    score (red minus the other channels) would carry the green-blue texture into it.
    """
    h, w = red.shape
    x, y = peak_xy
    x0, x1 = max(0, x - radius), min(w, x + radius + 1)
    y0, y1 = max(0, y - radius), min(h, y + radius + 1)
    win = red[y0:y1, x0:x1].astype(np.float32)
    ordered = np.sort(win, axis=None)
    contrast = float(ordered[-1] - ordered[ordered.size // 2])
    m = cv2.moments(np.maximum(4 * win - centroid_threshold4(ordered), 0.0))
    if m["m00"] <= 0.0:
        return float(x), float(y), contrast
    return x0 + m["m10"] / m["m00"], y0 + m["m01"] / m["m00"], contrast


def centroid_threshold4(ordered: np.ndarray) -> np.ndarray:
    """Four times :func:`spot_centroid`'s threshold from the window's values sorted along
    the last axis (exact integers for integer values)."""
    size = ordered.shape[-1]
    bg, peak = ordered[..., size // 2], ordered[..., -1]
    kth = ordered[..., -min(CENTROID_PIXELS + 1, size)]
    return np.minimum(2 * (bg + peak), np.maximum(4 * kth, 3 * bg + peak))


def find_peaks(score: np.ndarray, red: np.ndarray, count: int, radius: int,
               min_contrast: float, roi: tuple[int, int, int, int] | None = None
               ) -> list[tuple[float, float, float]]:
    """Global search: strongest peak of the score, its centroid, blacken around, repeat.

    Returns ``(x, y, contrast)`` per spot, the contrast being the score's peak above its
    neighbourhood's median. ``roi`` ``(x, y, w, h)``, when given, holds every nonzero
    score pixel: the peaks are searched only there (row order, hence ties, is unchanged).
    """
    ox, oy, w, h = roi if roi is not None else (0, 0, score.shape[1], score.shape[0])
    work = score[oy:oy + h, ox:ox + w].copy()
    found = []
    for _ in range(count):
        _, peak, _, loc = cv2.minMaxLoc(work)
        if peak <= 0:
            break
        x, y = loc[0] + ox, loc[1] + oy
        win = score[max(0, y - radius):y + radius + 1, max(0, x - radius):x + radius + 1]
        contrast = float(peak) - median(win)
        cv2.circle(work, loc, 2 * radius + 1, 0, -1)
        if contrast >= min_contrast:
            cx, cy, _ = spot_centroid(red, (x, y), radius)
            found.append((cx, cy, contrast))
    return found


def window_peaks(score: np.ndarray, red: np.ndarray, radius: int, min_contrast: float
                 ) -> list[tuple[float, float, float] | None | bool]:
    """:func:`find_peaks` of one spot in each of a stack of equal windows (n, h, w).

    Per window ``(x, y, contrast)`` in its pixels, None for no spot, or False where the
    peak lies within ``radius`` of the window's edge (such cut neighbourhoods are left to
    :func:`find_peaks`). The medians and the :func:`spot_centroid` moments of all windows
    are computed together, the centroid weights four times over in exact integers.
    """
    n, h, w = score.shape
    out: list[tuple[float, float, float] | None | bool] = [None] * n
    side = 2 * radius + 1
    score_wins = np.empty((n, side, side), score.dtype)
    red_wins = np.empty((n, side, side), np.int64)
    peaks = []
    for k in range(n):
        _, peak, _, (x, y) = cv2.minMaxLoc(score[k])
        if peak <= 0:
            continue
        if not (radius <= x < w - radius and radius <= y < h - radius):
            out[k] = False
            continue
        m = len(peaks)
        score_wins[m] = score[k, y - radius:y + radius + 1, x - radius:x + radius + 1]
        red_wins[m] = red[k, y - radius:y + radius + 1, x - radius:x + radius + 1]
        peaks.append((k, x, y, peak))
    if not peaks:
        return out
    m = len(peaks)
    size = side * side
    mid = size // 2
    bg_score = np.partition(score_wins[:m].reshape(m, size), mid, axis=1)[:, mid].tolist()
    red_win = red_wins[:m].reshape(m, size)
    thr = centroid_threshold4(np.sort(red_win, axis=1))
    weight = np.maximum(4 * red_win - thr[:, None], 0)
    moments = (weight @ _centroid_basis(radius)).tolist()
    for (k, x, y, peak), bg, (m00, m10, m01) in zip(peaks, bg_score, moments, strict=True):
        contrast = float(peak) - float(bg)
        if contrast < min_contrast:
            continue
        if m00 <= 0:
            out[k] = (float(x), float(y), contrast)
        else:
            out[k] = ((x - radius) + m10 / m00, (y - radius) + m01 / m00, contrast)
    return out


@functools.cache
def _centroid_basis(radius: int) -> np.ndarray:
    """Columns 1, x, y over a (2 radius + 1)^2 window, row order: its moments m00, m10, m01."""
    y, x = np.indices((2 * radius + 1,) * 2).reshape(2, -1)
    return np.column_stack((np.ones_like(x), x, y))


def few_median(values: list[float]) -> float:
    """``np.median`` of a few numbers (the mean of the middle two for even counts)."""
    v = sorted(values)
    k = len(v) // 2
    return v[k] if len(v) % 2 else (v[k - 1] + v[k]) / 2


def ray_depth(xy: np.ndarray, origins: np.ndarray, slopes: np.ndarray) -> np.ndarray:
    """Least-squares depth of each spot on its ray (eq. 3), normalized coordinates.

    Minimizes ``|x Z - X0 - aX Z|^2 + |y Z - Y0 - aY Z|^2`` over Z (eq. 1 in eq. 2).
    """
    d = xy - slopes
    return (d * origins).sum(axis=1) / (d * d).sum(axis=1)


def spot_points(depth: np.ndarray, origins: np.ndarray, slopes: np.ndarray) -> np.ndarray:
    """3-D spot positions in the camera frame from their depths (eq. 1), (N, 3)."""
    return np.column_stack((origins + slopes * depth[:, None], depth))


def fit_plane(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Plane ``Z = aX + bY + c`` through >= 3 points by least squares (eq. 7).

    Solved by the normal equations about the centroid (plain floats: a handful of points).
    Returns ``(a, b, c)`` and the rms depth residual.
    """
    pts = points.tolist()
    n = len(pts)
    mx, my, mz = (sum(col) / n for col in zip(*pts, strict=True))
    sxx = sxy = syy = sxz = syz = 0.0
    for x, y, z in pts:
        dx, dy, dz = x - mx, y - my, z - mz
        sxx += dx * dx
        sxy += dx * dy
        syy += dy * dy
        sxz += dx * dz
        syz += dy * dz
    det = sxx * syy - sxy * sxy
    if det <= 0.0:  # collinear spots: the minimum-norm solution
        coef, *_ = np.linalg.lstsq(np.column_stack((points[:, :2], np.ones(n))), points[:, 2],
                                   rcond=None)
        a, b, c = coef.tolist()
    else:
        a = (syy * sxz - sxy * syz) / det
        b = (sxx * syz - sxy * sxz) / det
        c = mz - a * mx - b * my
    res = sum((z - a * x - b * y - c) ** 2 for x, y, z in pts)
    return np.array((a, b, c)), math.sqrt(res / n)


def plane_altitude(plane: np.ndarray, down_cam: np.ndarray) -> float:
    """Distance from the camera to the plane ``Z = aX + bY + c`` along ``down_cam``."""
    a, b, c = plane.tolist()
    d0, d1, d2 = down_cam.tolist()
    return c / (d2 - a * d0 - b * d1)


def plane_slope(plane: np.ndarray, down_cam: np.ndarray) -> tuple[float, float]:
    """Seabed maximum slope and its orientation (eq. 4 with eq. 5).

    The slope is the angle between the plane's normal ``(a, b, -1)`` and the vertical; its
    orientation is ``atan2(b, a)``, the camera-frame direction in which depth grows fastest.
    """
    a, b, _ = plane.tolist()
    d0, d1, d2 = down_cam.tolist()
    cos_slope = abs(a * d0 + b * d1 - d2) / math.sqrt(a * a + b * b + 1.0)
    return math.acos(min(1.0, cos_slope)), math.atan2(b, a)


def polygon_area(xy: np.ndarray) -> float:
    """Shoelace area of a polygon whose vertices are sorted by angle about their mean."""
    pts = xy.tolist()
    mx, my = (sum(col) / len(pts) for col in zip(*pts, strict=True))
    ring = sorted(((x - mx, y - my) for x, y in pts), key=lambda c: math.atan2(c[1], c[0]))
    nxt = ring[1:] + ring[:1]
    return 0.5 * abs(sum(x0 * y1 - y0 * x1 for (x0, y0), (x1, y1) in zip(ring, nxt, strict=True)))


def area_law_depth(xy: np.ndarray, origins: np.ndarray, slopes: np.ndarray,
                   fx: float, fy: float) -> float:
    """Range from the area of the spots' polygon, ``Z = sqrt(k / S)`` (eq. 8).

    ``S`` is the polygon's area in pixels (from undistorted coordinates) and ``k = fx fy
    A0`` with ``A0`` the area of the laser origins' polygon: for a plane at depth Z a spot
    lies at ``(aX + X0 / Z, aY + Y0 / Z)``, so after removing the vanishing point ``(aX, aY)``
    (zero for parallel rays) the polygon is the origins' scaled by ``1 / Z``.
    """
    s = polygon_area(xy - slopes) * fx * fy
    k = polygon_area(origins) * fx * fy
    return math.sqrt(k / s) if s > 0 else float("nan")


def segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points ``p`` (N, 2) to segments ``a[j]``-``b[j]`` (L, 2): (N, L)."""
    ab = b - a
    pa = p[:, None, :] - a[None, :, :]
    t = (pa * ab).sum(axis=2) / np.maximum((ab * ab).sum(axis=1), 1e-18)
    t = np.minimum(np.maximum(t, 0.0), 1.0)  # np.clip's value, without its overhead
    d = pa - t[..., None] * ab[None, :, :]
    return np.sqrt((d * d).sum(axis=2))


def own_segment_distance(x: float, y: float, ax: float, ay: float, bx: float, by: float
                         ) -> float:
    """:func:`segment_distance` of one point to one segment, in plain floats."""
    abx, aby = bx - ax, by - ay
    pax, pay = x - ax, y - ay
    t = min(max((pax * abx + pay * aby) / max(abx * abx + aby * aby, 1e-18), 0.0), 1.0)
    dx, dy = pax - t * abx, pay - t * aby
    return math.sqrt(dx * dx + dy * dy)


def assign_spots(cost: np.ndarray, gate: float) -> list[int]:
    """Laser -> candidate index (-1 for none) minimizing the summed trajectory distance.

    ``cost`` is (candidates, lasers). A laser left without a spot costs ``gate``, so a
    candidate is taken only where it lies within the gate. Brute force over the injective
    maps, each laser choosing among its candidates within the gate (or none).
    """
    per_laser = cost.T.tolist()
    options = [[c for c, d in enumerate(row) if d < gate] + [-1] for row in per_laser]
    best, best_cost = [-1] * len(per_laser), gate * len(per_laser)
    for combo in itertools.product(*options):
        taken = [c for c in combo if c >= 0]
        if len(set(taken)) < len(taken):
            continue
        total = sum(per_laser[j][c] if c >= 0 else gate for j, c in enumerate(combo))
        if total < best_cost:
            best, best_cost = list(combo), total
    return best


class LaserAltimeter:
    """Detects, tracks and triangulates the laser spots; fits the seabed plane."""

    def __init__(self, params: AltimeterParams, camera: CameraModel, lasers: LaserParams):
        self.params = params
        self.camera = camera
        self.origins = np.asarray(lasers.origins_m, dtype=float)
        self.slopes = np.asarray(lasers.slopes, dtype=float)
        self.n_lasers = len(self.origins)
        # Each laser's image trajectory (normalized) between the range bounds (eqs. 1-2).
        self._near = self.slopes + self.origins / params.min_range_m
        self._far = self.slopes + self.origins / params.max_range_m
        self._segments = np.hstack((self._near, self._far)).tolist()  # per laser, floats
        self._last: list[tuple[float, float] | None] = [None] * self.n_lasers
        self._mask, self._boxes = self._trajectory_mask()
        self._roi = cv2.boundingRect(self._mask)  # where the global search looks for peaks
        self._R_cam_body = camera.R_body_cam.T
        self.tilt = TiltFilter(params.tilt_gradient_noise, params.tilt_noise_window,
                               TILT_MAX_GAP_S)
        self.tilt_noise = ConsecutiveNoise(params.tilt_noise_window)  # unfiltered planes'
        self._prior: np.ndarray | None = None  # the last frame's plane, for _odd_spot
        self.footprint = SweptFootprint(params.footprint_window_s, params.footprint_match_m)
        self.footprint_shift_m = 0.0  # the last frame's swept mean bed below the plane, m
        # the last frame's camera-to-level rotation while the footprint is over relief (off the
        # spots' plane within footprint_window_s), else None; and each spot's depth along its
        # ray (NaN: not seen)
        self.level_rotation: np.ndarray | None = None
        self.spot_depths = np.full(self.n_lasers, np.nan)
        self._relief_t = -math.inf  # when the footprint was last off the spots' plane

    def _trajectory_mask(self) -> tuple[np.ndarray, list[tuple[int, int, int, int]]]:
        """255 where a spot can be: within the gate (+ the centroid window) of a trajectory.

        Spots are searched only there, which keeps caustics, the line's white patches and
        glints elsewhere in the image out of the search (the trajectories are drawn in
        pixels with the distortion model). Also returns each trajectory band's bounding
        box ``(x, y, w, h)``: the global search computes its score only inside them.
        """
        p, cam = self.params, self.camera.params
        mask = np.zeros((cam.height, cam.width), np.uint8)
        z = np.geomspace(p.min_range_m, p.max_range_m, 200)
        width = int(np.ceil(2 * (p.trajectory_gate_px + p.centroid_radius_px))) + 1
        boxes = []
        for o, s in zip(self.origins, self.slopes, strict=True):
            px = self.camera.project(spot_points(z, np.tile(o, (len(z), 1)), s[None, :]))
            pts = np.round(px * 16).astype(np.int32).reshape(-1, 1, 2)
            band = cv2.polylines(np.zeros_like(mask), [pts], False, 255, width, cv2.LINE_8,
                                 shift=4)
            box = cv2.boundingRect(band)
            if box[2] > 0 and box[3] > 0:
                boxes.append(box)
            cv2.bitwise_or(mask, band, dst=mask)
        return mask, boxes

    def _masked_score(self, image_bgr: np.ndarray) -> np.ndarray:
        """:func:`spot_score` where the trajectory mask is set, 0 elsewhere (whole image)."""
        p = self.params
        score = np.zeros(self._mask.shape, np.uint8)
        for x, y, w, h in self._boxes:  # overlapping boxes write the same values
            box = np.s_[y:y + h, x:x + w]
            score[box] = cv2.bitwise_and(spot_score(image_bgr[box], p.green_weight,
                                                    p.blue_weight), self._mask[box])
        return score

    def reset(self) -> None:
        self._last = [None] * self.n_lasers
        self._prior = None
        self.tilt.reset()
        self.tilt_noise.reset()
        self.footprint.reset()
        self._relief_t = -math.inf

    def distance_limits(self) -> tuple[float, float]:
        """Depth range over which every spot stays in the image, within the bounds.

        Sampled along each ray (with the distortion model) between ``min_range_m`` and
        ``max_range_m``; these are the DISTANCE_SENSOR min/max.
        """
        p, cam = self.params, self.camera.params
        z = np.geomspace(p.min_range_m, p.max_range_m, 400)
        m = p.image_margin_px
        inside = np.ones(len(z), dtype=bool)
        for o, s in zip(self.origins, self.slopes, strict=True):
            px = self.camera.project(spot_points(z, np.tile(o, (len(z), 1)), s[None, :]))
            inside &= ((px[:, 0] >= m) & (px[:, 0] <= cam.width - 1 - m)
                       & (px[:, 1] >= m) & (px[:, 1] <= cam.height - 1 - m))
        if not inside.any():
            return float("nan"), float("nan")
        idx = np.flatnonzero(inside)
        return float(z[idx[0]]), float(z[idx[-1]])

    def _trajectory_cost(self, xy: np.ndarray) -> np.ndarray:
        """Distance (pixels) of each candidate (normalized) to each laser's trajectory segment."""
        f = 0.5 * (self.camera.params.fx + self.camera.params.fy)
        return segment_distance(xy, self._near, self._far) * f

    def _window_spot(self, image_bgr: np.ndarray, x0: int, y0: int, x1: int, y1: int,
                     score: np.ndarray | None = None) -> tuple[float, float, float] | None:
        """The spot in one sub-window (image pixels), by :func:`find_peaks`."""
        p = self.params
        win = image_bgr[y0:y1, x0:x1]
        if score is None:
            score = cv2.bitwise_and(spot_score(win, p.green_weight, p.blue_weight),
                                    self._mask[y0:y1, x0:x1])
        found = find_peaks(score, win[:, :, 2], 1, p.centroid_radius_px, p.min_contrast)
        if not found:
            return None
        cx, cy, con = found[0]
        return cx + x0, cy + y0, con

    def _track(self, image_bgr: np.ndarray) -> dict[int, tuple[float, float, float]]:
        """Laser -> ``(x, y, contrast)`` of the peak in the sub-window around its last spot.

        The windows the image's edge does not cut are searched together (one score image,
        :func:`window_peaks`), the others one by one.
        """
        p = self.params
        h, w = image_bgr.shape[:2]
        r = p.search_radius_px
        size = 2 * r + 1
        tracked: dict[int, tuple[float, float, float]] = {}
        whole = []
        for j, last in enumerate(self._last):
            if last is None:
                continue
            x0, y0 = max(0, int(last[0]) - r), max(0, int(last[1]) - r)
            x1, y1 = min(w, int(last[0]) + r + 1), min(h, int(last[1]) + r + 1)
            if x1 - x0 == size and y1 - y0 == size:
                whole.append((j, x0, y0))
            elif x1 - x0 >= 3 and y1 - y0 >= 3:
                spot = self._window_spot(image_bgr, x0, y0, x1, y1)
                if spot is not None:
                    tracked[j] = spot
        if whole:
            wins = np.empty((len(whole), size, size, 3), np.uint8)
            masks = np.empty((len(whole), size, size), np.uint8)
            for k, (_, x0, y0) in enumerate(whole):
                wins[k] = image_bgr[y0:y0 + size, x0:x0 + size]
                masks[k] = self._mask[y0:y0 + size, x0:x0 + size]
            score = spot_score(wins.reshape(-1, size, 3), p.green_weight, p.blue_weight)
            score = np.bitwise_and(score.reshape(masks.shape), masks)
            found = window_peaks(score, wins[..., 2], p.centroid_radius_px, p.min_contrast)
            for k, ((j, x0, y0), spot) in enumerate(zip(whole, found, strict=True)):
                if spot is False:
                    spot = self._window_spot(image_bgr, x0, y0, x0 + size, y0 + size, score[k])
                if spot:
                    tracked[j] = (spot[0] + x0, spot[1] + y0, spot[2])
        return tracked

    def _detect(self, image_bgr: np.ndarray
                ) -> tuple[list[tuple[float, float, float] | None], np.ndarray]:
        """Per laser ``(x, y, contrast)`` or None: tracked in sub-windows, else global.

        Also returns the spots' normalized coordinates (N, 2), NaN where none.
        """
        p = self.params
        spots: list[tuple[float, float, float] | None] = [None] * self.n_lasers
        xy = np.full((self.n_lasers, 2), np.nan)
        tracked = self._track(image_bgr)
        if tracked:  # one trajectory test for all tracked spots, each on its own trajectory
            js = list(tracked)
            txy = self.camera.normalize(np.array([tracked[j][:2] for j in js]))
            f = 0.5 * (self.camera.params.fx + self.camera.params.fy)
            for j, (x, y) in zip(js, txy.tolist(), strict=True):
                if own_segment_distance(x, y, *self._segments[j]) * f < p.trajectory_gate_px:
                    spots[j], xy[j] = tracked[j], (x, y)
        missing = [j for j, s in enumerate(spots) if s is None]
        if missing and self._roi[2] > 0:
            score = self._masked_score(image_bgr)
            for s in spots:
                if s is not None:  # blacken spots already tracked
                    cv2.circle(score, (int(s[0]), int(s[1])), 2 * p.centroid_radius_px + 1, 0, -1)
            cands = find_peaks(score, image_bgr[:, :, 2], len(missing) + p.extra_candidates,
                               p.centroid_radius_px, p.min_contrast, self._roi)
            if cands:
                cxy = self.camera.normalize(np.array([c[:2] for c in cands]))
                cost = self._trajectory_cost(cxy)
                near = np.flatnonzero(cost[:, missing].min(axis=1) < p.trajectory_gate_px)
                if len(near):
                    pick = assign_spots(cost[np.ix_(near, missing)], p.trajectory_gate_px)
                    for k, c in zip(missing, pick, strict=True):
                        if c >= 0:
                            spots[k], xy[k] = cands[near[c]], cxy[near[c]]
        return spots, xy

    def _reject_outliers(self, idx: list[int], depth: list[float], spots3: np.ndarray
                         ) -> list[int]:
        """Drop spots whose depth disagrees with the median (a glint, a fish, an edge):
        their depth less the last frame's plane's there (``spots3``: every spot's 3-D
        point), when there is one (a sloping bed spreads the spots' depths; issue 32),
        else their depth."""
        p = self.params
        if len(idx) < 3:
            return idx
        med = few_median([depth[j] for j in idx])
        bound = p.depth_outlier_rel * med + p.depth_outlier_abs_m
        res = self._prior_residuals(spots3[idx]) \
            if self._prior is not None else [depth[j] for j in idx]
        mid = few_median(res)
        return [j for j, r in zip(idx, res, strict=True) if abs(r - mid) <= bound]

    def _prior_residuals(self, points: np.ndarray) -> list[float]:
        """Depths of ``points`` (camera frame) less the last frame's plane's there."""
        a, b, c = self._prior.tolist()
        return [z - a * x - b * y - c for x, y, z in points.tolist()]

    def update(self, image_bgr: np.ndarray, attitude: Attitude | None = None,
               t: float | None = None,
               velocity: tuple[float, float, float] | None = None) -> AltimeterFix:
        """Process one frame taken at ``t`` (s); ``attitude`` (roll, pitch) sets the
        vertical, else camera-level, and with ``t`` lets the tilt be filtered; with the
        body's ``velocity`` (u, v, w, m/s) too the altitude is that of the mean bed the
        spots swept (:mod:`companion.vision.swept_footprint`)."""
        p = self.params
        spots, xy = self._detect(image_bgr)
        spots_px = tuple((s[0], s[1]) if s is not None else (np.nan, np.nan) for s in spots)
        ray = self.spot_depths = ray_depth(xy, self.origins, self.slopes)  # NaN: no spot
        depth = ray.tolist()
        spots3 = spot_points(ray, self.origins, self.slopes)  # every spot's, once a frame
        idx = self._reject_outliers([j for j, z in enumerate(depth) if z > 0], depth, spots3)
        if not idx:
            self._last = [None] * self.n_lasers
            self._prior = None
            self.level_rotation = None
            self.tilt_noise.forget_last()
            return AltimeterFix(ok=False, spots_px=spots_px)

        down = self._down_cam(attitude)
        rms, area_z = 0.0, float("nan")
        points = spots3[idx]
        relief = -1  # a spot left out as lying on relief, still tracked
        if len(idx) >= 3:
            plane, rms = fit_plane(points)
            if len(idx) == 4 and rms > p.plane_residual_m:
                relief = self._odd_spot(idx, points, depth)
                idx.remove(relief)
                points = spots3[idx]
                plane, rms = fit_plane(points)
            area_z = area_law_depth(xy[idx], self.origins[idx], self.slopes[idx],
                                    self.camera.params.fx, self.camera.params.fy)
        else:
            plane = None
            if len(idx) == 2:
                rms = abs(depth[idx[0]] - depth[idx[1]]) / 2
        filtered = p.filter_tilt and attitude is not None and t is not None
        tilt_var = math.inf
        if plane is None or filtered:  # the unfiltered planes' sequence breaks
            self.tilt_noise.forget_last()
        elif (R := self.tilt_noise.update(plane[:2])) is not None:
            tilt_var = R
        # the body to the world (NED) at the attitude, once a frame: the tilt filter's and
        # the footprint's
        R_wb = rotation_rpy(attitude.roll, attitude.pitch, attitude.yaw) \
            if attitude is not None and t is not None else None
        if filtered:
            # over relief (the last frame's footprint off the spots' plane) the spots'
            # tilt is the relief's, not the bed's: the filter only predicts
            relief_under = self.footprint_shift_m != 0.0
            plane = self._filtered_plane(None if relief_under else plane, points,
                                         R_wb @ self.camera.R_body_cam, t)
            tilt_var = self.tilt.variance(t)
        tilt_known = plane is not None
        if plane is None:
            plane = np.array([0.0, 0.0, float(points[:, 2].mean())])
            slope, slope_dir = float("nan"), float("nan")
        else:
            slope, slope_dir = plane_slope(plane, down)
        self.footprint_shift_m = 0.0
        self.level_rotation = None
        altitude = plane_altitude(plane, down)
        if p.footprint_window_s > 0 and attitude is not None and t is not None:
            # the spots left out of the fit (relief, or a boulder beyond the outlier
            # bound) are the bed too, within RELIEF_MAX_M of the plane
            swept = [j for j in range(self.n_lasers) if j in idx or j == relief
                     or self._near_plane(plane, spots3[j], depth[j])]
            self.footprint_shift_m = self._footprint_shift(plane, swept, spots3, attitude,
                                                           R_wb, t, velocity)
            if self.footprint_shift_m != 0.0:
                self._relief_t = t
            if t - self._relief_t > p.footprint_window_s:
                self.level_rotation = None  # a plane's bed: the plane's depths stand
        # Track only the spots kept (and one on relief); a rejected or missing one is
        # searched globally next time.
        self._last = [spots_px[j] if j in idx or j == relief else None
                      for j in range(self.n_lasers)]
        self._prior = plane if tilt_known else None
        contrast = min(spots[j][2] for j in idx)
        a, b, c = plane.tolist()
        quality = self._quality(len(idx), rms, area_z, c, contrast)
        return AltimeterFix(
            ok=True, altitude_m=altitude + self.footprint_shift_m, quality=quality,
            n_spots=len(idx), plane=(a, b, c), footprint_shift_m=self.footprint_shift_m,
            tilt_known=tilt_known,
            tilt_var=tilt_var if tilt_known else 0.0,
            slope_rad=slope, slope_dir_rad=slope_dir, area_altitude_m=area_z,
            spots_px=spots_px,
        )

    def _odd_spot(self, idx: list[int], points: np.ndarray, depth: list[float]) -> int:
        """The spot of four that leaves the bed's plane: the farthest from the last
        frame's plane moved to this frame's spots (shifted by the median residual), else
        (no last plane) the farthest from the median depth.

        Four spots' least-squares residuals are all of one size (a plane through four
        points has one degree of freedom left, the twist), so they cannot tell which spot
        is off; the last plane can: the bed's plane moves little in a frame, a spot
        climbing a boulder by its height."""
        res = self._prior_residuals(points) if self._prior is not None else \
            [depth[j] for j in idx]
        mid = few_median(res)
        return idx[max(range(len(idx)), key=lambda i: abs(res[i] - mid))]

    def _filtered_plane(self, plane: np.ndarray | None, points: np.ndarray,
                        R_wc: np.ndarray, t: float) -> np.ndarray | None:
        """The plane through ``points`` (camera frame) with the filtered tilt: this frame's
        own tilt (``plane``, None below 3 spots) is the filter's measurement; the depth at
        the image centre is then refitted with the tilt held (least squares, one unknown).
        ``R_wc``: the camera to the world at the frame's attitude. None while no tilt is
        known."""
        g = self.tilt.predict(t) if plane is None else \
            self.tilt.update(gradient_of(plane, R_wc), t)
        if g is None:
            return None
        a, b = camera_tilt(g, R_wc)
        pts = points.tolist()
        c = sum(z - a * x - b * y for x, y, z in pts) / len(pts)
        return np.array((a, b, c))

    def _near_plane(self, plane: np.ndarray, point: np.ndarray, depth: float) -> bool:
        """Whether a spot's ``point`` (at ``depth``) lies within ``RELIEF_MAX_M`` of
        ``plane``."""
        if not depth > 0:
            return False
        x, y, z = point.tolist()
        a, b, c = plane.tolist()
        return abs(z - a * x - b * y - c) <= RELIEF_MAX_M

    def _footprint_shift(self, plane: np.ndarray, idx: list[int], spots3: np.ndarray,
                         attitude: Attitude, R_wb: np.ndarray, t: float,
                         velocity: tuple[float, float, float] | None) -> float:
        """How far the footprint's swept mean bed lies below ``plane`` (camera frame)
        along the vertical (:class:`SweptFootprint`, fed the spots ``idx`` of ``spots3``,
        every spot's camera-frame point, in the level frame; ``R_wb`` the body to the
        world at ``attitude``, for the velocity)."""
        R_lc = self.level_rotation = rotation_rpy(attitude.roll, attitude.pitch, 0.0) \
            @ self.camera.R_body_cam
        hits = np.full((self.n_lasers, 3), np.nan)
        hits[idx] = spots3[idx] @ R_lc.T
        a, b, c = plane.tolist()
        n = R_lc @ np.array((-a, -b, 1.0))  # the plane n . p = c in the level frame
        level = (c / n[2], -n[0] / n[2], -n[1] / n[2])
        world = None if velocity is None else R_wb @ np.asarray(velocity)
        return self.footprint.update(t, hits, attitude.yaw, world, level)

    def swept_depth(self, xy: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Camera-frame depths of the bed at normalized points ``xy`` (n, 2) of this
        frame, from the spots' swept hits near where the rays meet it at ``depth`` (n,)
        (:meth:`SweptFootprint.depth_at`, within ``SWEPT_RADIUS_M``); NaN where none, and
        everywhere unless the footprint has left the spots' plane (relief) within the
        last ``footprint_window_s``."""
        R = self.level_rotation
        if R is None:
            return np.full(len(xy), np.nan)
        rays = np.column_stack((xy, np.ones(len(xy)))) @ R.T  # level frame, camera z = 1
        level = self.footprint.depth_at(rays[:, :2] * depth[:, None], SWEPT_RADIUS_M)
        return level / rays[:, 2]

    def _down_cam(self, attitude: Attitude | None) -> np.ndarray:
        """Unit vector of the vertical (down) in the camera frame."""
        roll, pitch = (attitude.roll, attitude.pitch) if attitude is not None else (0.0, 0.0)
        # rotation_rpy(roll, pitch, 0).T @ (0, 0, 1): that matrix's last row.
        cp = math.cos(pitch)
        down_body = np.array((-math.sin(pitch), cp * math.sin(roll), cp * math.cos(roll)))
        return self._R_cam_body @ down_body

    def _quality(self, n: int, rms: float, area_z: float, depth: float, contrast: float) -> int:
        """0-100 from the spot count, plane residual, area-law agreement and spot contrast."""
        p = self.params
        q = float(_BASE_QUALITY.get(n, 100))
        q -= 30.0 * min(1.0, (rms / p.plane_residual_m) ** 2)
        if math.isfinite(area_z):
            q -= 30.0 * min(1.0, (abs(area_z - depth) / depth / p.area_tolerance_rel) ** 2)
        q -= 20.0 * max(0.0, 1.0 - contrast / (3.0 * p.min_contrast))
        return min(100, max(1, round(q)))
