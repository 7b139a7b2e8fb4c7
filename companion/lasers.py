"""Laser altimeter: the 3-D optical triangulation sensor of Caccia (seed 001, section 4).

Three steps, as in the paper: (i) detect and track the laser spots in the image, (ii)
triangulate each spot along its calibrated ray (eqs. 1-3), (iii) fit the seabed plane
(eqs. 5, 7), read altitude and slope from it (eq. 4) and cross-check the range with the
area law (eq. 8).

Choices the paper leaves open, written down here:

- Spots are detected on ``red - (green + blue) / 2`` (saturated at 0..255), not on plain
  red: the red lasers stand out in it as in plain red, while white things (the line's
  patches, caustics, backscatter in turbid water) are bright in all channels and cancel.
- Spots are matched to lasers by geometry, not by order of discovery. By eqs. 1-2 a ray's
  spot at depth Z has normalized image coordinates ``(aX + X0 / Z, aY + Y0 / Z)``: a line
  through the ray's vanishing point ``(aX, aY)`` along ``(X0, Y0)`` (for rays parallel to
  the optical axis, the half-line from the principal point toward the laser's origin).
  Only the segment for the configured depth range is used, which separates two lasers
  lying on one diagonal. The assignment minimizing the summed distance is chosen by brute
  force over the (at most 4! x a few) injective maps.
- Altitude is the distance from the camera to the fitted plane along the vertical: the
  camera z axis for a level vehicle in the default mount, or the vertical computed from
  the roll and pitch when an :class:`~companion.types.Attitude` is passed.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import cv2
import numpy as np

from companion.camera import CameraModel, LaserParams, rotation_rpy
from companion.params import param
from companion.types import AltimeterFix, Attitude

# Quality for a fix from 4, 3, 2, 1 spots before penalties (ArduSub trusts >= 90).
_BASE_QUALITY = {4: 100, 3: 95, 2: 70, 1: 50}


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

    The weights are the red above the window's median plus a quarter of the peak's
    contrast, which drops the background texture and keeps the symmetric spot body. Red,
    not the detection score, because underwater the seabed's texture is faint in red and
    the score (red minus the other channels) would carry the green-blue texture into it.
    """
    h, w = red.shape
    x, y = peak_xy
    x0, x1 = max(0, x - radius), min(w, x + radius + 1)
    y0, y1 = max(0, y - radius), min(h, y + radius + 1)
    win = red[y0:y1, x0:x1].astype(np.float32)
    bg = median(win)
    contrast = float(win.max()) - bg
    m = cv2.moments(np.maximum(win - np.float32(bg + 0.25 * contrast), 0.0))
    if m["m00"] <= 0.0:
        return float(x), float(y), contrast
    return x0 + m["m10"] / m["m00"], y0 + m["m01"] / m["m00"], contrast


def find_peaks(score: np.ndarray, red: np.ndarray, count: int, radius: int,
               min_contrast: float) -> list[tuple[float, float, float]]:
    """Global search: strongest peak of the score, its centroid, blacken around, repeat.

    Returns ``(x, y, contrast)`` per spot, the contrast being the score's peak above its
    neighbourhood's median.
    """
    work = score.copy()
    found = []
    for _ in range(count):
        _, peak, _, loc = cv2.minMaxLoc(work)
        if peak <= 0:
            break
        x, y = loc
        win = score[max(0, y - radius):y + radius + 1, max(0, x - radius):x + radius + 1]
        contrast = float(peak) - median(win)
        cv2.circle(work, loc, 2 * radius + 1, 0, -1)
        if contrast >= min_contrast:
            cx, cy, _ = spot_centroid(red, loc, radius)
            found.append((cx, cy, contrast))
    return found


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

    Returns ``(a, b, c)`` and the rms depth residual.
    """
    A = np.column_stack((points[:, 0], points[:, 1], np.ones(len(points))))
    coef, *_ = np.linalg.lstsq(A, points[:, 2], rcond=None)
    res = points[:, 2] - A @ coef
    return coef, float(np.sqrt(np.mean(res * res)))


def plane_altitude(plane: np.ndarray, down_cam: np.ndarray) -> float:
    """Distance from the camera to the plane ``Z = aX + bY + c`` along ``down_cam``."""
    a, b, c = plane
    return float(c / (down_cam[2] - a * down_cam[0] - b * down_cam[1]))


def plane_slope(plane: np.ndarray, down_cam: np.ndarray) -> tuple[float, float]:
    """Seabed maximum slope and its orientation (eq. 4 with eq. 5).

    The slope is the angle between the plane's normal ``(a, b, -1)`` and the vertical; its
    orientation is ``atan2(b, a)``, the camera-frame direction in which depth grows fastest.
    """
    a, b, _ = plane
    n = np.array([a, b, -1.0]) / np.sqrt(a * a + b * b + 1.0)
    return float(np.arccos(min(1.0, abs(float(n @ down_cam))))), float(np.arctan2(b, a))


def polygon_area(xy: np.ndarray) -> float:
    """Shoelace area of a polygon whose vertices are sorted by angle about their mean."""
    c = xy - xy.mean(axis=0)
    ring = c[np.argsort(np.arctan2(c[:, 1], c[:, 0]))]
    nxt = np.vstack((ring[1:], ring[:1]))
    return 0.5 * abs(float((ring[:, 0] * nxt[:, 1] - ring[:, 1] * nxt[:, 0]).sum()))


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
    return float(np.sqrt(k / s)) if s > 0 else float("nan")


def segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points ``p`` (N, 2) to segments ``a[j]``-``b[j]`` (L, 2): (N, L)."""
    ab = b - a
    pa = p[:, None, :] - a[None, :, :]
    t = np.clip((pa * ab).sum(axis=2) / np.maximum((ab * ab).sum(axis=1), 1e-18), 0.0, 1.0)
    d = pa - t[..., None] * ab[None, :, :]
    return np.sqrt((d * d).sum(axis=2))


def assign_spots(cost: np.ndarray, gate: float) -> list[int]:
    """Laser -> candidate index (-1 for none) minimizing the summed trajectory distance.

    ``cost`` is (candidates, lasers). A laser left without a spot costs ``gate``, so a
    candidate is taken only where it lies within the gate. Brute force over injective maps.
    """
    n_c, n_l = cost.shape
    best, best_cost = [-1] * n_l, gate * n_l
    options = list(range(n_c)) + [-1] * n_l
    for combo in set(itertools.permutations(options, n_l)):
        total = sum(cost[c, j] if c >= 0 else gate for j, c in enumerate(combo))
        if total < best_cost and all(c < 0 or cost[c, j] < gate for j, c in enumerate(combo)):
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
        self._last: list[tuple[float, float] | None] = [None] * self.n_lasers
        self._mask, self._boxes = self._trajectory_mask()
        self._R_cam_body = camera.R_body_cam.T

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

    def _trajectory_cost(self, px: np.ndarray) -> np.ndarray:
        """Distance (pixels) of each candidate to each laser's trajectory segment."""
        f = 0.5 * (self.camera.params.fx + self.camera.params.fy)
        return segment_distance(self.camera.normalize(px), self._near, self._far) * f

    def _detect(self, image_bgr: np.ndarray) -> list[tuple[float, float, float] | None]:
        """Per laser ``(x, y, contrast)`` or None: tracked in sub-windows, else global."""
        p = self.params
        h, w = image_bgr.shape[:2]
        spots: list[tuple[float, float, float] | None] = [None] * self.n_lasers
        r = p.search_radius_px
        tracked: dict[int, tuple[float, float, float]] = {}
        for j, last in enumerate(self._last):
            if last is None:
                continue
            x0, y0 = max(0, int(last[0]) - r), max(0, int(last[1]) - r)
            x1, y1 = min(w, int(last[0]) + r + 1), min(h, int(last[1]) + r + 1)
            if x1 - x0 < 3 or y1 - y0 < 3:
                continue
            win = image_bgr[y0:y1, x0:x1]
            score = cv2.bitwise_and(spot_score(win, p.green_weight, p.blue_weight),
                                    self._mask[y0:y1, x0:x1])
            found = find_peaks(score, win[:, :, 2], 1, p.centroid_radius_px, p.min_contrast)
            if found:
                cx, cy, con = found[0]
                tracked[j] = (cx + x0, cy + y0, con)
        if tracked:  # one trajectory test for all tracked spots
            cost = self._trajectory_cost(np.array([c[:2] for c in tracked.values()]))
            for k, (j, cand) in enumerate(tracked.items()):
                if cost[k, j] < p.trajectory_gate_px:
                    spots[j] = cand
        if any(s is None for s in spots):
            score = self._masked_score(image_bgr)
            for s in spots:
                if s is not None:  # blacken spots already tracked
                    cv2.circle(score, (int(s[0]), int(s[1])), 2 * p.centroid_radius_px + 1, 0, -1)
            n_missing = sum(s is None for s in spots)
            cands = find_peaks(score, image_bgr[:, :, 2], n_missing + p.extra_candidates,
                               p.centroid_radius_px, p.min_contrast)
            if cands:
                cost = self._trajectory_cost(np.array([c[:2] for c in cands]))
                missing = [j for j, s in enumerate(spots) if s is None]
                near = np.flatnonzero(cost[:, missing].min(axis=1) < p.trajectory_gate_px)
                if len(near):
                    pick = assign_spots(cost[np.ix_(near, missing)], p.trajectory_gate_px)
                    for k, c in zip(missing, pick, strict=True):
                        if c >= 0:
                            spots[k] = cands[near[c]]
        return spots

    def _reject_outliers(self, idx: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Drop spots whose depth disagrees with the median (a glint, a fish, an edge)."""
        p = self.params
        if len(idx) < 3:
            return idx
        med = float(np.median(depth[idx]))
        keep = np.abs(depth[idx] - med) <= p.depth_outlier_rel * med + p.depth_outlier_abs_m
        return idx[keep]

    def update(self, image_bgr: np.ndarray, attitude: Attitude | None = None) -> AltimeterFix:
        """Process one frame; ``attitude`` (roll, pitch) sets the vertical, else camera-level."""
        p = self.params
        spots = self._detect(image_bgr)
        found = np.array([s is not None for s in spots])
        spots_px = tuple((s[0], s[1]) if s is not None else (np.nan, np.nan) for s in spots)
        px = np.array(spots_px, dtype=float)
        depth = np.full(self.n_lasers, np.nan)
        xy = np.full((self.n_lasers, 2), np.nan)
        if found.any():
            xy[found] = self.camera.normalize(px[found])
            depth[found] = ray_depth(xy[found], self.origins[found], self.slopes[found])
        found &= depth > 0
        idx = self._reject_outliers(np.flatnonzero(found), depth)
        if len(idx) == 0:
            self._last = [None] * self.n_lasers
            return AltimeterFix(ok=False, spots_px=spots_px)

        down = self._down_cam(attitude)
        pts = spot_points(depth[idx], self.origins[idx], self.slopes[idx])
        rms, area_z = 0.0, float("nan")
        if len(idx) >= 3:
            plane, rms = fit_plane(pts)
            if len(idx) == 4 and rms > p.plane_residual_m:
                med = np.median(depth[idx])
                idx = np.delete(idx, np.argmax(np.abs(depth[idx] - med)))
                pts = spot_points(depth[idx], self.origins[idx], self.slopes[idx])
                plane, rms = fit_plane(pts)
            area_z = area_law_depth(xy[idx], self.origins[idx], self.slopes[idx],
                                    self.camera.params.fx, self.camera.params.fy)
            slope, slope_dir = plane_slope(plane, down)
        else:
            plane = np.array([0.0, 0.0, float(np.mean(depth[idx]))])
            slope, slope_dir = float("nan"), float("nan")
            if len(idx) == 2:
                rms = float(abs(depth[idx[0]] - depth[idx[1]])) / 2
        altitude = plane_altitude(plane, down)
        # Track only the spots kept; a rejected or missing one is searched globally next time.
        self._last = [spots_px[j] if j in idx else None for j in range(self.n_lasers)]
        contrast = min(spots[j][2] for j in idx)
        quality = self._quality(len(idx), rms, area_z, plane[2], contrast)
        return AltimeterFix(
            ok=True, altitude_m=altitude, quality=quality, n_spots=len(idx),
            plane=(float(plane[0]), float(plane[1]), float(plane[2])),
            slope_rad=slope, slope_dir_rad=slope_dir, area_altitude_m=area_z,
            spots_px=spots_px,
        )

    def _down_cam(self, attitude: Attitude | None) -> np.ndarray:
        """Unit vector of the vertical (down) in the camera frame."""
        roll, pitch = (attitude.roll, attitude.pitch) if attitude is not None else (0.0, 0.0)
        down_body = rotation_rpy(roll, pitch, 0.0)[2]  # R.T @ (0, 0, 1): R's last row
        return self._R_cam_body @ down_body

    def _quality(self, n: int, rms: float, area_z: float, depth: float, contrast: float) -> int:
        """0-100 from the spot count, plane residual, area-law agreement and spot contrast."""
        p = self.params
        q = float(_BASE_QUALITY.get(n, 100))
        q -= 30.0 * min(1.0, (rms / p.plane_residual_m) ** 2)
        if np.isfinite(area_z):
            q -= 30.0 * min(1.0, (abs(area_z - depth) / depth / p.area_tolerance_rel) ** 2)
        q -= 20.0 * max(0.0, 1.0 - contrast / (3.0 * p.min_contrast))
        return int(np.clip(round(q), 1, 100))
