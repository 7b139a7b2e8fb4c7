"""The seabed's tilt, filtered over frames in the world frame.

One frame's laser plane (Caccia, seed 001, eq. 7) carries its spots' noise in its tilt, and
its tilt sets every token's depth (eq. 6). The seabed's gradient does not turn with the
vehicle: expressed in the world frame (from the autopilot's roll, pitch and yaw) it changes
only as the vehicle moves over the bed, so a Kalman filter with a random-walk gradient
averages the spots' noise out, and the noise it averages is measured from the frames
themselves. Added to the paper, which fits each frame alone.
"""

from __future__ import annotations

import math

import numpy as np

from companion.types import Attitude
from companion.vision.camera import rotation_rpy


def world_from_camera(attitude: Attitude, R_body_cam: np.ndarray) -> np.ndarray:
    """Rotation camera to world (NED) at ``attitude``."""
    return rotation_rpy(attitude.roll, attitude.pitch, attitude.yaw) @ R_body_cam


def gradient_of(plane: np.ndarray, R_world_cam: np.ndarray) -> np.ndarray:
    """World-frame gradient ``(gx, gy)`` of the plane ``Z = aX + bY + c`` (camera frame):
    the bed's depth below the camera grows by ``gx`` per metre north, ``gy`` east."""
    a, b = float(plane[0]), float(plane[1])
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R_world_cam.tolist()
    n0, n1, n2 = r02 - a * r00 - b * r01, r12 - a * r10 - b * r11, r22 - a * r20 - b * r21
    return np.array([-n0 / n2, -n1 / n2])


def camera_tilt(gradient: np.ndarray, R_world_cam: np.ndarray) -> tuple[float, float]:
    """The camera-frame ``(a, b)`` of a plane with the world ``gradient`` (inverse of
    :func:`gradient_of`)."""
    gx, gy = float(gradient[0]), float(gradient[1])
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R_world_cam.tolist()
    n0, n1, n2 = r20 - gx * r00 - gy * r10, r21 - gx * r01 - gy * r11, r22 - gx * r02 - gy * r12
    return -n0 / n2, -n1 / n2


class ConsecutiveNoise:
    """Measurement noise of a slowly changing quantity, from the measurements themselves.

    Half the mean square of the change between consecutive measurements (von Neumann),
    averaged over ``window`` of them: where the quantity's own change over one frame is
    far below the noise, that is the noise's variance per component.
    """

    def __init__(self, window: int) -> None:
        self.beta = 1.0 - 1.0 / max(window, 1)
        self.reset()

    def reset(self) -> None:
        self.R: float | None = None
        self.forget_last()

    def forget_last(self) -> None:
        """The next measurement does not follow the last one (a gap)."""
        self._last: np.ndarray | None = None

    def update(self, z: np.ndarray) -> float | None:
        """Take a measurement; returns ``R``, None until two have come in a row."""
        last, self._last = self._last, z
        if last is not None:
            d = (z - last).tolist()
            d2 = 0.5 * (sum(c * c for c in d) / len(d))
            self.R = d2 if self.R is None else self.beta * self.R + (1 - self.beta) * d2
        return self.R


class TiltFilter:
    """Kalman filter of the seabed's world gradient, one random walk per component.

    Parameters
    ----------
    gradient_noise : float
        Process noise of the gradient, per sqrt(second): how fast the bed's slope may
        change under a moving vehicle.
    window : int
        Frames over which the measurement noise is averaged.
    max_gap_s : float
        A longer time without a measurement restarts the filter.

    Notes
    -----
    The measurement noise ``R`` is half the running mean square of the change between
    consecutive measured gradients (von Neumann): the bed's own change over one frame is
    far below the spots' noise, so the filter follows a clean laser plane closely and
    averages a compressed video's over many frames, with no setting per camera.
    """

    def __init__(self, gradient_noise: float, window: int, max_gap_s: float) -> None:
        self.q2 = gradient_noise**2
        self.window = max(window, 1)
        self.max_gap_s = max_gap_s
        self.noise = ConsecutiveNoise(self.window)
        self.reset()

    @property
    def R(self) -> float | None:
        """The measurement noise per component, None before two measurements."""
        return self.noise.R

    def reset(self) -> None:
        self.x: np.ndarray | None = None  # gradient (gx, gy)
        self.P = 0.0  # its variance per component (the components are alike)
        self.noise.reset()
        self._t: float | None = None
        self.n = 0  # measurements since the (re)start

    def variance(self, t: float) -> float:
        """How far each component of the filtered gradient may be off at ``t``: ``P`` grown
        by the process noise since the last measurement, or, while fewer measurements than
        the noise ``window`` have come (``R`` itself not yet measured, and a compressed
        video's noise correlated over frames), one measurement's ``R``."""
        if self._t is None or self.R is None or not math.isfinite(self.P):
            return math.inf
        if self.n < self.window:
            return self.R
        return self.P + self.q2 * max(t - self._t, 0.0)

    def predict(self, t: float) -> np.ndarray | None:
        """The gradient at ``t``; None before the first measurement or more than
        ``max_gap_s`` after the last one (the filter restarts)."""
        if self.x is None or self._t is None:
            return None
        if t - self._t > self.max_gap_s:
            self.reset()
            return None
        return self.x

    def update(self, z: np.ndarray, t: float) -> np.ndarray:
        """Correct with a measured gradient ``z`` at ``t``; returns the filtered one."""
        self.predict(t)
        self.n += 1
        self.noise.update(z)
        if self.x is None or self._t is None or self.R is None:
            self.x, self.P, self._t = z.copy(), math.inf, t
            return self.x
        P = self.R if not math.isfinite(self.P) else self.P + self.q2 * max(t - self._t, 0.0)
        k = P / (P + max(self.R, 1e-12))
        self.x = self.x + k * (z - self.x)
        self.P = (1.0 - k) * P
        self._t = t
        return self.x
