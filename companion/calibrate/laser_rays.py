"""The laser rays (Caccia eq. 1) and the area-law constant (eq. 8) from spots at known depths.

Spots are found as the altimeter finds them (:mod:`companion.vision.laser_triangulation`),
over the whole image, and told apart by their order around the spots' centre, which a
flat target keeps whatever the rays' slopes. Each ray is then a straight-line fit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.calibrate.frames import CalibrationError
from companion.vision.camera import CameraModel, LaserParams
from companion.vision.laser_triangulation import (
    AltimeterParams,
    find_peaks,
    polygon_area,
    ray_depth,
    spot_score,
)

MIN_DEPTHS = 3
STEADY_PX = 1.5
MIN_STEADY_FRAMES = 2
MIN_DEPTH_RATIO = 1.15  # farthest / nearest: below it origin and slope cannot be told apart


@dataclass(frozen=True)
class RayFit:
    origins_m: np.ndarray  # (L, 2) X0, Y0
    slopes: np.ndarray  # (L, 2) aX, aY
    residual_px: np.ndarray  # (L,) rms image residual of each ray
    depth_residual_m: np.ndarray  # (L,) rms of eq. 3's depth against the reference
    k_px2m2: float  # eq. 8, fitted: Z^2 S = k
    k_origins_px2m2: float  # fx fy A0, what the altimeter uses with these origins
    area_residual_rel: float  # rms relative depth error of the fitted area law
    n_samples: int


def detect_spots(image: np.ndarray, camera: CameraModel, nominal: LaserParams,
                 params: AltimeterParams) -> tuple[np.ndarray, int]:
    """Pixel positions (L, 2) of the laser spots in laser order and the number of spots
    found; with fewer spots than lasers which one is missing stays unknown and every row
    is NaN.

    The ``L`` strongest peaks of the spot score (eq. 1's spots, red minus green) are
    matched to the nominal lasers by their angular order about the spots' centroid: the
    cyclic shift that best aligns the angles of the nominal origins is chosen.
    """
    n = len(nominal.origins_m)
    score = spot_score(image, params.green_weight, params.blue_weight)
    peaks = find_peaks(score, image[:, :, 2], n, params.centroid_radius_px, params.min_contrast)
    if len(peaks) < n:
        return np.full((n, 2), np.nan), len(peaks)
    px = np.array([p[:2] for p in peaks])
    xy = camera.normalize(px)
    nominal_dir = np.asarray(nominal.origins_m, float)
    order_spots = _angle_order(xy)
    order_nominal = _angle_order(nominal_dir)
    ang_s = _angles(xy)[order_spots]
    ang_n = _angles(nominal_dir)[order_nominal]
    best, best_cost = 0, math.inf
    for shift in range(n):
        d = np.angle(np.exp(1j * (np.roll(ang_s, shift) - ang_n)))
        cost = float((d * d).sum())
        if cost < best_cost:
            best, best_cost = shift, cost
    out = np.empty((n, 2))
    out[order_nominal] = px[np.roll(order_spots, best)]
    return out, n


def _angles(xy: np.ndarray) -> np.ndarray:
    c = xy - xy.mean(axis=0)
    return np.arctan2(c[:, 1], c[:, 0])


def _angle_order(xy: np.ndarray) -> np.ndarray:
    return np.argsort(_angles(xy))


def steady_runs(spots_px: list[np.ndarray], tol_px: float = STEADY_PX,
                min_frames: int = MIN_STEADY_FRAMES) -> list[list[int]]:
    """Frame indices of each stretch in which the target stood still.

    Consecutive frames belong together while every spot moves less than ``tol_px``; a
    frame without all its spots ends a stretch; stretches shorter than ``min_frames`` (the
    target being moved) are left out.
    """
    runs: list[list[int]] = []
    current: list[int] = []
    for k, px in enumerate(spots_px):
        ok = bool(np.isfinite(px).all())
        if ok and current and np.abs(px - spots_px[current[-1]]).max() < tol_px:
            current.append(k)
            continue
        if len(current) >= min_frames:
            runs.append(current)
        current = [k] if ok else []
    if len(current) >= min_frames:
        runs.append(current)
    return runs


def check_depths(depth: np.ndarray, what: str) -> None:
    """Refuse depths that cannot separate each ray's origin from its slope."""
    distinct = np.unique(np.round(depth, 3))
    if len(distinct) < MIN_DEPTHS:
        raise CalibrationError(
            f"{what}: {len(distinct)} distinct distance(s); need at least {MIN_DEPTHS} "
            "(the paper used 8 between 0.60 and 0.95 m)")
    if distinct[-1] / distinct[0] < MIN_DEPTH_RATIO:
        raise CalibrationError(
            f"{what}: distances {distinct[0]:.3f}-{distinct[-1]:.3f} m are too close together; "
            f"the farthest must be at least {MIN_DEPTH_RATIO}x the nearest")


def fit_rays(depth: np.ndarray, xy: np.ndarray, fx: float, fy: float,
             noisy_depth: bool = False) -> RayFit:
    """Each ray's ``(X0, Y0, aX, aY)`` from normalized spot coordinates ``xy`` (K, L, 2)
    seen at depths ``depth`` (K,).

    By eqs. 1-2 a spot at depth Z lies at ``x = aX + X0 / Z``, ``y = aY + Y0 / Z``: a line
    in ``1 / Z``. With exact depths (a tape measure) it is fitted by least squares on the
    image coordinates. With noisy depths (an echo sounder, ``noisy_depth``) the noise
    lies in ``1 / Z``, and regressing the image on it would shrink the origins (errors
    in the regressor); the depth is then regressed on the spot's position along its track
    (the first principal axis of its image positions), and the ray read from that fit.

    Notes
    -----
    The area law ``Z = sqrt(k / S)`` (eq. 8) is fitted as ``1 / Z^2 = S / k`` by least
    squares, ``S`` the spots' polygon area in pixels after removing the rays' vanishing
    points (as :func:`~companion.vision.laser_triangulation.area_law_depth` does).
    """
    s = 1.0 / depth
    k_n, n_lasers = xy.shape[:2]
    origins, slopes = np.empty((n_lasers, 2)), np.empty((n_lasers, 2))
    res_px = np.empty_like(xy)
    for j in range(n_lasers):
        p = xy[:, j, :]
        if noisy_depth:
            c = p - p.mean(axis=0)
            e = np.linalg.svd(c, full_matrices=False)[2][0]
            u = c @ e
            s_fit = _depth_on_track(u, depth)
        else:
            s_fit = s
        A = np.column_stack((np.ones(k_n), s_fit))
        coef, *_ = np.linalg.lstsq(A, p, rcond=None)  # rows: (aX, aY), (X0, Y0)
        slopes[j], origins[j] = coef[0], coef[1]
        # Off the fitted track: with noisy depths, not the spread the depth noise causes.
        res_px[:, j] = (p - A @ coef) * np.array([fx, fy])
    residual_px = np.sqrt((res_px**2).sum(axis=2).mean(axis=0))
    z_hat = np.stack([ray_depth(xy[:, j], origins[j][None], slopes[j][None])
                      for j in range(n_lasers)], axis=1)
    depth_res = np.sqrt(((z_hat - depth[:, None]) ** 2).mean(axis=0))
    areas = np.array([polygon_area(xy[k] - slopes) * fx * fy for k in range(k_n)])
    inv_k = float((areas * s**2).sum() / (areas**2).sum())
    k = 1.0 / inv_k
    area_z = np.sqrt(k / areas)
    area_rel = float(np.sqrt((((area_z - depth) / depth) ** 2).mean()))
    return RayFit(origins, slopes, residual_px, depth_res, k,
                  polygon_area(origins) * fx * fy, area_rel, k_n)


def _depth_on_track(u: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """``1 / Z`` as the line ``alpha + beta u`` of the track position ``u``, fitted so
    that ``Z = 1 / (alpha + beta u)`` matches the noisy depths in least squares
    (Gauss-Newton from the straight fit of ``1 / Z``: the noise is additive in Z, and
    ``1 / Z`` of a noisy depth is biased by its variance)."""
    alpha, beta = np.polyfit(u, 1.0 / depth, 1)[::-1]
    for _ in range(5):
        s = alpha + beta * u
        r = depth - 1.0 / s
        J = np.column_stack((-1.0 / s**2, -u / s**2))
        step, *_ = np.linalg.lstsq(J, r, rcond=None)
        alpha, beta = alpha + step[0], beta + step[1]
    return alpha + beta * u


def laser_params(fit: RayFit) -> LaserParams:
    return LaserParams(origins_m=[[round(float(v), 6) for v in o] for o in fit.origins_m],
                       slopes=[[round(float(v), 6) for v in a] for a in fit.slopes])
