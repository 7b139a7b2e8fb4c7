"""Vehicle trajectory over the line: closed-form pose, velocities by central differences.

In the path frame the vehicle advances ``xi(t) = integral of surge(t)`` and sits at
``eta = f(xi) + e(t)``: ``e`` is the gentle sway around the line plus the excursions that
take it off the line. Yaw follows the path tangent plus an oscillation, an optional
constant rate and turns; altitude, roll and pitch are sinusoids. Abrupt manoeuvres (surge
steps, turns) are piecewise-quadratic ramps with an acceleration step at each end; the
pose stays continuously differentiable, so the body velocity and rates (central
differences with a 0.1 ms step of the closed-form pose) are exact to ~1e-9 away from the
0.1 ms around a step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.sim.world import LinePath, Seabed
from companion.vision.camera import rotation_rpy

_DT = 1e-4


@dataclass(frozen=True)
class Trajectory:
    surge_mps: float = 0.3
    surge_amp_mps: float = 0.1
    surge_period_s: float = 7.0
    sway_amp_m: float = 0.1  # lateral oscillation around the line
    sway_period_s: float = 5.0
    sway_bias_m: float = 0.0
    # Off-line excursions: (t_start, t_end, lateral metres) with raised-cosine ramps.
    excursions: tuple[tuple[float, float, float], ...] = ()
    excursion_ramp_s: float = 2.0
    yaw_bias_rad: float = 0.0  # relative to the path tangent, clockwise
    yaw_amp_rad: float = float(np.radians(14.0))
    yaw_period_s: float = 8.0
    yaw_rate_rps: float = 0.0
    # Surge steps (t_start, duration_s, delta_mps): the surge changes by delta at the
    # constant acceleration delta / duration. Turns (t_start, t_end, rate_rps): the yaw
    # rate ramps linearly to rate over yaw_turn_ramp_s, holds, and ramps back by t_end.
    surge_steps: tuple[tuple[float, float, float], ...] = ()
    yaw_turns: tuple[tuple[float, float, float], ...] = ()
    yaw_turn_ramp_s: float = 0.25
    altitude_m: float = 0.8  # mean
    altitude_amp_m: float = 0.2  # h(t) = mean - amp * cos(2 pi t / period)
    altitude_period_s: float = 10.0
    roll_amp_rad: float = 0.0
    roll_period_s: float = 2.5
    pitch_amp_rad: float = 0.0
    pitch_period_s: float = 3.3


@dataclass(frozen=True)
class Pose:
    t: float
    position: np.ndarray  # camera NED (x, y, z)
    altitude_m: float
    roll: float
    pitch: float
    yaw: float

    @property
    def R_ned_body(self) -> np.ndarray:
        return rotation_rpy(self.roll, self.pitch, self.yaw)


def _ramp(t: float, t0: float, t1: float, ramp: float) -> float:
    up = np.clip((t - t0) / ramp, 0.0, 1.0)
    down = np.clip((t1 - t) / ramp, 0.0, 1.0)
    return float(0.5 * (1 - np.cos(np.pi * min(up, down))))


def _ramp_integral(t: float, t0: float, duration: float) -> float:
    """Integral from -inf to ``t`` of the ramp ``clip((s - t0) / duration, 0, 1)``."""
    if t <= t0:
        return 0.0
    if t < t0 + duration:
        return (t - t0) ** 2 / (2.0 * duration)
    return duration / 2.0 + (t - t0 - duration)


@dataclass(frozen=True)
class VehicleMotion:
    trajectory: Trajectory
    path: LinePath
    seabed: Seabed

    def pose(self, t: float) -> Pose:
        tr = self.trajectory
        w = 2 * np.pi / tr.surge_period_s
        xi = tr.surge_mps * t + tr.surge_amp_mps / w * (1 - np.cos(w * t))
        xi += sum(dv * _ramp_integral(t, t0, d) for t0, d, dv in tr.surge_steps)
        e = tr.sway_bias_m + tr.sway_amp_m * np.sin(2 * np.pi * t / tr.sway_period_s + 0.7)
        e += sum(a * _ramp(t, t0, t1, tr.excursion_ramp_s) for t0, t1, a in tr.excursions)
        xy = self.path.to_ned(np.array([xi, float(self.path.f(xi)) + e]))
        h = tr.altitude_m - tr.altitude_amp_m * np.cos(2 * np.pi * t / tr.altitude_period_s)
        z = float(self.seabed.z(xy[0], xy[1])) - h
        yaw = (
            self.path.heading_rad
            + np.arctan(float(self.path.f(xi, 1)))
            + tr.yaw_bias_rad
            + tr.yaw_amp_rad * np.sin(2 * np.pi * t / tr.yaw_period_s)
            + tr.yaw_rate_rps * t
            + sum(r * (_ramp_integral(t, t0, tr.yaw_turn_ramp_s)
                       - _ramp_integral(t, t1 - tr.yaw_turn_ramp_s, tr.yaw_turn_ramp_s))
                  for t0, t1, r in tr.yaw_turns)
        )
        roll = tr.roll_amp_rad * np.sin(2 * np.pi * t / tr.roll_period_s)
        pitch = tr.pitch_amp_rad * np.sin(2 * np.pi * t / tr.pitch_period_s + 1.0)
        return Pose(t, np.array([xy[0], xy[1], z]), float(h), float(roll), float(pitch),
                    float(np.arctan2(np.sin(yaw), np.cos(yaw))))

    def rates(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Body-frame (FRD) velocity (u, v, w) and body rates (p, q, r) at ``t``.

        Rates from the Euler-angle derivatives (Fossen): p = dphi - dpsi sin(theta),
        q = dtheta cos(phi) + dpsi cos(theta) sin(phi),
        r = -dtheta sin(phi) + dpsi cos(theta) cos(phi).
        """
        a, b, c = self.pose(t - _DT), self.pose(t + _DT), self.pose(t)
        vel_ned = (b.position - a.position) / (2 * _DT)
        uvw = c.R_ned_body.T @ vel_ned
        dphi, dth = (b.roll - a.roll) / (2 * _DT), (b.pitch - a.pitch) / (2 * _DT)
        dpsi = np.angle(np.exp(1j * (b.yaw - a.yaw))) / (2 * _DT)
        phi, th = c.roll, c.pitch
        pqr = np.array([
            dphi - dpsi * np.sin(th),
            dth * np.cos(phi) + dpsi * np.cos(th) * np.sin(phi),
            -dth * np.sin(phi) + dpsi * np.cos(th) * np.cos(phi),
        ])
        return uvw, pqr
