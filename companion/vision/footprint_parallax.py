"""The bed's mean over the lasers' footprint from the image's parallax (issue 32).

The swept edges (:mod:`companion.vision.swept_footprint`) see the footprint's sides, not
the boulders inside it that no spot's track touches. The image does: between two frames a
bed point at depth ``Z`` moves by the translation over ``Z`` (Caccia, seed 001, eq. 11).
Dense flow (DIS) over the spots' quadrilateral, the previous frame's window shifted by the
motion's whole pixels, is triangulated per pixel with the given rotation and translation
(eq. 11 for ``Z`` by least squares along both image axes). The depths' scale is the
translation's; a second scale sets the median depth in a ring about each spot to the
spot's own. At each, the mean residual of the footprint's pixels to the laser plane along
the vertical (area-weighted) is its shift; the shift is their mean. The relief's share of
a pixel's flow is the translation's times ``dZ / Z``: below ``min_flow_px`` of translation
it is within the flow's own error, and none is given. Added to the paper.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from companion.vision.camera import CameraModel

SPOT_MASK_PX = 10  # the spots stay still in the image: their flow is not the bed's
RING_PX = 24  # the dense depths about a spot, out to this, are scaled to its own
WINDOW_MARGIN_PX = 40  # the flow's window extends this far beyond the spots
SAMPLE_PX = 3  # the means are taken over every this many pixels along each axis
RELIEF_MAX_M = 0.1  # a pixel's residual beyond this is a failed match, not the bed


def ring_offsets(inner: float, outer: float, step: int) -> np.ndarray:
    """(x, y) offsets (n, 2) of the pixels, every ``step``-th along each axis, between
    ``inner`` and ``outer`` from a centre."""
    r = int(outer) - int(outer) % step
    grid = np.mgrid[-r:r + 1:step, -r:r + 1:step].reshape(2, -1).T
    d = np.hypot(grid[:, 0], grid[:, 1])
    return grid[(d >= inner) & (d <= outer)]


RING = ring_offsets(SPOT_MASK_PX, RING_PX, SAMPLE_PX)


@dataclass(frozen=True)
class ParallaxShift:
    """The footprint's mean bed below the laser plane (m, down positive) the parallax
    gives, and the translation's flow over the footprint (pixels) it was measured with."""

    shift_m: float
    flow_px: float


class FootprintParallax:
    """Dense parallax over the lasers' footprint (module docstring)."""

    def __init__(self, camera: CameraModel, min_flow_px: float) -> None:
        self.camera = camera
        self.min_flow_px = min_flow_px
        self._dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST)
        # the last frame's grey image about the footprint, and its origin (x, y) in pixels
        self._prev: tuple[np.ndarray, int, int] | None = None

    def reset(self) -> None:
        self._prev = None

    def update(self, image_bgr: np.ndarray, spots_px: tuple[tuple[float, float], ...],
               motion: tuple[np.ndarray, np.ndarray] | None,
               plane: tuple[float, float, float], R_level_cam: np.ndarray,
               spot_depths: np.ndarray) -> ParallaxShift | None:
        """This frame's shift, or None (no last frame, no ``motion``, a spot missing, too
        little flow, the window off the image). ``motion``: the rotation (3 x 3) and the
        translation (m) that take a current camera-frame point into the previous frame
        (the tokens' fit: ``X_prev = R X + d``); ``plane`` the laser plane ``Z = aX + bY
        + c`` (camera frame), ``R_level_cam`` the camera frame to the level one (z
        down)."""
        a, b, c = plane
        spots = np.asarray(spots_px, float)
        if motion is not None and len(spots) >= 3 and np.all(np.isfinite(spots)):
            rotation, translation = motion
            # the footprint's centre, on the plane, as the previous frame saw it
            x, y = self.camera.normalize(spots.mean(axis=0)).ravel().tolist()
            centre = np.array((x, y, 1.0)) * c / (1.0 - a * x - b * y)
            moved = self.camera.project(np.array((rotation @ centre + translation,
                                                  centre + translation)))
            dx, dy = np.round(moved[0] - spots.mean(axis=0)).astype(int).tolist()
            # the parallax is the translation's: its flow alone, not the turn's
            flow_px = float(np.hypot(*(moved[1] - self.camera.project(centre).ravel())))
        if motion is None or len(spots) < 3 or not np.all(np.isfinite(spots)) or \
                flow_px < self.min_flow_px:
            self._prev = None  # the next frame has no pair either: the image is not kept
            return None
        m = WINDOW_MARGIN_PX
        x0, y0 = (np.floor(spots.min(axis=0)).astype(int) - m).tolist()
        x1, y1 = (np.ceil(spots.max(axis=0)).astype(int) + m).tolist()
        h, w = image_bgr.shape[:2]
        # grey only about the window, with room for the next frame's motion
        room = round(2 * flow_px) + m
        kx0, ky0 = max(x0 - room, 0), max(y0 - room, 0)
        kx1, ky1 = min(x1 + room, w), min(y1 + room, h)
        grey = cv2.cvtColor(image_bgr[ky0:ky1, kx0:kx1], cv2.COLOR_BGR2GRAY)
        prev, self._prev = self._prev, (grey, kx0, ky0)
        if prev is None or min(x0, y0) < 0 or x1 > w or y1 > h:
            return None
        before, px0, py0 = prev
        bx0, by0 = x0 + dx - px0, y0 + dy - py0  # the window, moved, in the last grey
        bx1, by1 = bx0 + x1 - x0, by0 + y1 - y0
        if min(bx0, by0) < 0 or bx1 > before.shape[1] or by1 > before.shape[0]:
            return None
        flow = self._dis.calc(np.ascontiguousarray(grey[y0 - ky0:y1 - ky0, x0 - kx0:x1 - kx0]),
                              np.ascontiguousarray(before[by0:by1, bx0:bx1]), None)
        corners = np.round(spots - (x0, y0)).astype(int)
        mask = np.zeros(flow.shape[:2], np.uint8)
        cv2.fillConvexPoly(mask, cv2.convexHull(corners.astype(np.int32)), 1)
        for p in corners.tolist():
            cv2.circle(mask, p, SPOT_MASK_PX, 0, -1)

        def depths(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
            """Camera-frame points (n, 3) at the window's pixels ``rows``, ``cols``, at
            the depth eq. 11 gives their flow: ``xp (R r Z + d)_z = (R r Z + d)_x``,
            likewise in y, by least squares."""
            here = np.column_stack((cols + x0, rows + y0)).astype(float)
            there = here + (dx, dy) + flow[rows, cols]
            (xn, yn), (xp, yp) = self.camera.normalize(here).T, self.camera.normalize(there).T
            r = np.column_stack((xn, yn, np.ones_like(xn))) @ rotation.T
            ax, bx = xp * r[:, 2] - r[:, 0], translation[0] - xp * translation[2]
            ay, by = yp * r[:, 2] - r[:, 1], translation[1] - yp * translation[2]
            Z = (ax * bx + ay * by) / np.maximum(ax * ax + ay * ay, 1e-18)
            return np.column_stack((xn * Z, yn * Z, Z))

        rows, cols = np.nonzero(mask[::SAMPLE_PX, ::SAMPLE_PX])
        if not len(rows):
            return None
        level = depths(rows * SAMPLE_PX, cols * SAMPLE_PX) @ R_level_cam.T
        n = R_level_cam @ np.array((-a, -b, 1.0))  # the plane n . p = c in the level frame
        # the footprint's mean residual to the plane, at the depths' scale k
        shifts = []
        for k in (1.0, self._ring_scale(depths, corners, mask.shape, spot_depths)):
            residual = k * level[:, 2] - (c - k * (n[0] * level[:, 0] + n[1] * level[:, 1])) \
                / n[2]
            keep = np.abs(residual) <= RELIEF_MAX_M
            if not keep.any() or not np.isfinite(k):
                continue
            area = level[keep, 2] ** 2  # a pixel's area on the bed
            shifts.append(float(residual[keep] @ area / area.sum()))
        if not shifts:
            return None
        return ParallaxShift(float(np.mean(shifts)), flow_px)

    @staticmethod
    def _ring_scale(depths: Callable[[np.ndarray, np.ndarray], np.ndarray],
                    corners: np.ndarray, shape: tuple[int, int], spot_depths: np.ndarray
                    ) -> float:
        """The dense depths' scale against the spots' own: the spots' depths summed over
        the sum of the median dense depth in a ring about each (``SPOT_MASK_PX`` to
        ``RING_PX``); NaN where a ring is off the window."""
        pixels = corners[:, None, :] + RING[None, :, :]  # (spot, pixel, x y)
        h, w = shape
        if pixels.min() < 0 or pixels[..., 0].max() >= w or pixels[..., 1].max() >= h:
            return math.nan
        Z = depths(pixels[..., 1].ravel(), pixels[..., 0].ravel())[:, 2]
        total = float(np.median(Z.reshape(len(corners), -1), axis=1).sum())
        return float(np.sum(spot_depths)) / total if total > 0 else math.nan
