"""The line-following law: body-frame targets from the line errors (docs/follow.md).

Kinematics of the errors on a straight line (DESIGN.md signs, offset e, angle theta,
body velocity (u, v), yaw rate r, the line's own turn rate r_L):
``de/dt = u sin(theta) - v cos(theta)`` and ``dtheta/dt = r_L - r``.
"""

from __future__ import annotations

import math


def clip(x: float, limit: float) -> float:
    return max(-limit, min(limit, x))


def predict_errors(offset: float, angle: float, u: float, v: float, r: float,
                   line_rate: float, horizon_s: float) -> tuple[float, float]:
    """The errors ``horizon_s`` after the frame, by the kinematics above.

    Parameters
    ----------
    offset, angle : measured line errors (m, rad).
    u, v, r : the vehicle's fused body velocity (m/s) and yaw rate (rad/s).
    line_rate : the line's own turn rate r_L (rad/s).
    horizon_s : the frame-to-thruster delay.

    Returns
    -------
    (offset, angle) predicted.
    """
    e = offset + (u * math.sin(angle) - v * math.cos(angle)) * horizon_s
    return e, angle + (line_rate - r) * horizon_s


def sway_target(offset: float, angle: float, u: float, k_offset: float,
                integral: float = 0.0) -> float:
    """``v = k e cos(theta) + I + u sin(theta)``: with it, de/dt = -k e cos^2(theta) +
    O(theta^2 u).

    ``I`` is the integral term (``k_i`` times the integrated offset, limited), which
    takes up a steady sway error of the autopilot's velocity loop.

    The ``u sin(theta)`` term is the drift across the line that a heading error makes at
    the vehicle's measured surge; feeding it forward keeps the cross-track decoupled from
    the heading loop, so a bend does not push the vehicle off the line. ``cos(theta)``
    (1 on a line ahead) turns the offset's sway away where the sway runs along the line
    (a corner's new leg across the bow); :func:`surge_across` takes it up there.
    """
    return k_offset * offset * math.cos(angle) + integral + u * math.sin(angle)


def surge_across(speed: float, offset: float, angle: float, k_offset: float) -> float:
    """``u = U cos(theta) - k e sin(theta)``: the body surge of a velocity ``U`` along the
    line plus ``k e`` toward it; U on a line ahead, and at a corner's new leg across the
    bow (theta near 90 deg) a surge back toward it instead of on past it."""
    return speed * math.cos(angle) - k_offset * offset * math.sin(angle)


def yaw_rate_target(angle: float, line_rate: float, k_angle: float) -> float:
    """``r = k theta + r_L``: with it, dtheta/dt = -k theta; r_L turns with the line."""
    return k_angle * angle + line_rate


def surge_target(speed: float, angle: float, offset: float, confidence: float, *,
                 bend_angle: float, offset_slow: float, fraction: float,
                 confidence_min: float, end_ahead: float = math.inf,
                 end_slow: float = 0.0) -> float:
    """Cruise speed scaled down in bends, far off the line, where it ends ahead, and with
    a doubtful line.

    Each of |angle|/bend_angle and |offset|/offset_slow brings the speed linearly down to
    ``fraction`` of ``speed``, as does the line's end (or a corner) coming nearer than
    ``end_slow`` ahead (the smallest factor wins); the line confidence scales it linearly
    from 0 at ``confidence_min`` to 1 at 1.
    """
    s_bend = 1.0 - (1.0 - fraction) * min(1.0, abs(angle) / bend_angle)
    s_off = 1.0 - (1.0 - fraction) * min(1.0, abs(offset) / offset_slow)
    s_end = 1.0
    if end_slow > 0 and math.isfinite(end_ahead):
        s_end = 1.0 - (1.0 - fraction) * (1.0 - max(0.0, min(1.0, end_ahead / end_slow)))
    s_conf = max(0.0, min(1.0, (confidence - confidence_min) / (1.0 - confidence_min)))
    return speed * min(s_bend, s_off, s_end) * s_conf


def heave_target(altitude: float, target: float, k_altitude: float) -> float:
    """Vertical speed, positive down: ``w = k (h - h_target)`` (too high: go down)."""
    return k_altitude * (altitude - target)


class RateLimiter:
    """Moves a value toward its target by at most ``accel * dt`` per step.

    ``decel`` (default ``accel``) bounds the steps that bring the value toward zero, so a
    stop can brake harder than a start accelerates.
    """

    def __init__(self, accel: float, decel: float | None = None) -> None:
        self.accel = accel
        self.decel = accel if decel is None else decel
        self.value = 0.0

    def step(self, target: float, dt: float) -> float:
        slowing = abs(target) < abs(self.value) or target * self.value < 0
        step = (self.decel if slowing else self.accel) * max(0.0, dt)
        self.value += max(-step, min(step, target - self.value))
        return self.value

    def reset(self, value: float = 0.0) -> None:
        self.value = value


class LineRateFilter:
    """The line's own turn rate r_L = dtheta/dt + r, low-pass filtered.

    Seen from the vehicle the line angle changes by the vehicle's yaw rate and by the
    line's own bending under the camera; adding r back leaves the bending. First-order
    filter of time constant ``tau`` on the finite differences of consecutive fixes.
    """

    def __init__(self, tau: float, limit: float) -> None:
        self.tau = tau
        self.limit = limit
        self.reset()

    def reset(self) -> None:
        self.rate = 0.0
        self._last: tuple[float, float] | None = None

    def update(self, t: float, angle: float, yaw_rate: float) -> float:
        last, self._last = self._last, (t, angle)
        if last is None or t <= last[0]:
            return self.rate
        dt = t - last[0]
        raw = clip((angle - last[1]) / dt + yaw_rate, self.limit)
        a = 1.0 if self.tau <= 0 else dt / (self.tau + dt)
        self.rate += a * (raw - self.rate)
        return self.rate
