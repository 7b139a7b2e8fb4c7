"""Pinhole camera with OpenCV distortion, its mount on the vehicle, and the laser rays.

Frames (DESIGN.md): camera x to the image's right, y to the image's bottom, z along the
optical axis. Default mount looks straight down with the image top toward the bow, so
body x = -camera y, body y = camera x, body z = camera z.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from companion.params import param


@dataclass(frozen=True)
class CameraParams:
    width: int = param(640, "image width, pixels", lo=16, hi=8192)
    height: int = param(480, "image height, pixels", lo=16, hi=8192)
    fps: float = param(
        30.0, "frame rate used when the source gives none, frames/s", lo=0.1, hi=1000
    )
    fx: float = param(600.0, "focal length along x, pixels", lo=1.0, hi=1e5)
    fy: float = param(600.0, "focal length along y, pixels", lo=1.0, hi=1e5)
    cx: float = param(320.0, "principal point x, pixels", lo=0.0, hi=8192)
    cy: float = param(240.0, "principal point y, pixels", lo=0.0, hi=8192)
    distortion: list[float] = param(
        [0.0, 0.0, 0.0, 0.0, 0.0], "OpenCV distortion k1, k2, p1, p2, k3", lo=-10, hi=10,
        shape=(5,),
    )
    mount_rpy_deg: list[float] = param(
        [0.0, 0.0, 0.0],
        "extra rotation of the camera from the default downward mount (roll, pitch, yaw "
        "about body x, y, z), degrees",
        lo=-180, hi=180, shape=(3,),
    )


@dataclass(frozen=True)
class LaserParams:
    origins_m: list[list[float]] = param(
        [[-0.07, -0.07], [0.07, -0.07], [0.07, 0.07], [-0.07, 0.07]],
        "laser origins (X0, Y0) in the camera frame, metres (Caccia eq. 1)",
        lo=-2.0, hi=2.0, shape=(4, 2),
    )
    slopes: list[list[float]] = param(
        [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]],
        "laser ray slopes (aX, aY): a spot at depth Z lies at (X0 + aX Z, Y0 + aY Z, Z)",
        lo=-1.0, hi=1.0, shape=(4, 2),
    )


# Rotation taking camera-frame vectors to body-frame (FRD) vectors for the default mount.
R_BODY_CAM_DEFAULT = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def rotation_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """ZYX (yaw, pitch, roll) rotation matrix, body to parent, as in Fossen."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics, distortion and mount of the downward camera."""

    params: CameraParams

    @cached_property
    def K(self) -> np.ndarray:
        p = self.params
        return np.array([[p.fx, 0.0, p.cx], [0.0, p.fy, p.cy], [0.0, 0.0, 1.0]])

    @cached_property
    def dist(self) -> np.ndarray:
        return np.asarray(self.params.distortion, dtype=float)

    @cached_property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0.0))

    @cached_property
    def R_body_cam(self) -> np.ndarray:
        """Camera-to-body rotation: the default mount followed by the configured extra."""
        r, p, y = np.radians(self.params.mount_rpy_deg)
        return rotation_rpy(r, p, y) @ R_BODY_CAM_DEFAULT

    def normalize(self, pixels: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) to undistorted normalized image coordinates (N, 2)."""
        pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        if self.has_distortion:
            return cv2.undistortPoints(pts.reshape(-1, 1, 2), self.K, self.dist).reshape(-1, 2)
        p = self.params
        return np.column_stack(((pts[:, 0] - p.cx) / p.fx, (pts[:, 1] - p.cy) / p.fy))

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Camera-frame 3-D points (N, 3) to distorted pixel coordinates (N, 2)."""
        pts = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        img, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, self.dist)
        return img.reshape(-1, 2)

    def seabed_point_body(self, pixels: np.ndarray, depth_m: float | np.ndarray) -> np.ndarray:
        """Pixels seen at scene depth Z (camera z) to body-frame points (N, 3)."""
        xy = self.normalize(pixels)
        z = np.broadcast_to(np.asarray(depth_m, dtype=float), (len(xy),))
        cam = np.column_stack((xy[:, 0] * z, xy[:, 1] * z, z))
        return cam @ self.R_body_cam.T


def line_errors(p0_body: np.ndarray, p1_body: np.ndarray) -> tuple[float, float]:
    """``line_offset_m`` and ``line_angle_rad`` of the line through two body-frame points.

    Offset: signed perpendicular distance from the point below the camera (body origin
    in the horizontal plane), positive when the line lies to starboard. Angle: direction
    of the line (the end nearer the bow) from body x, positive toward starboard, in
    (-pi/2, pi/2].
    """
    d = np.asarray(p1_body[:2], float) - np.asarray(p0_body[:2], float)
    if d[0] < 0 or (d[0] == 0 and d[1] < 0):
        d = -d
    d = d / np.hypot(*d)
    angle = float(np.arctan2(d[1], d[0]))
    if angle <= -np.pi / 2:
        angle += np.pi
    # Left-hand normal of d in FRD (x fwd, y stbd) points to starboard when d is forward.
    normal = np.array([-d[1], d[0]])
    offset = float(np.dot(np.asarray(p0_body[:2], float), normal))
    return offset, angle
