"""Line following as a state machine around the law: idle, following, hold.

``idle`` while the autopilot is not armed in GUIDED (nothing is sent); ``following``
while the line is seen; ``hold`` (zero velocity, heading kept) when the image is
unusable or the line has been lost for ``lost_line_timeout_s``; back to ``following`` by
itself when the line returns. Targets go through acceleration limits (docs/follow.md).
"""

from __future__ import annotations

import math

from companion.follow.law import (
    LineRateFilter,
    RateLimiter,
    clip,
    heave_target,
    predict_errors,
    surge_target,
    sway_target,
    yaw_rate_target,
)
from companion.follow.params import FollowParams
from companion.types import FollowCommand, FollowInput

IDLE, FOLLOWING, HOLD = "idle", "following", "hold"


class FollowController:
    def __init__(self, params: FollowParams) -> None:
        self.p = params
        self.line_rate = LineRateFilter(params.line_rate_tau_s, params.max_yaw_rate_rps)
        self.limits = {
            "u": RateLimiter(params.surge_accel_mps2, params.surge_brake_mps2),
            "v": RateLimiter(params.sway_accel_mps2),
            "w": RateLimiter(params.heave_accel_mps2), "r": RateLimiter(params.yaw_accel_rps2),
        }
        self._idle()

    def _idle(self) -> None:
        self.state = IDLE
        self.reason = "not in GUIDED"
        self.confidence = 0.0
        self.altitude_target = math.nan
        self.hold_heading = math.nan
        self.integral = 0.0  # sway share of the integrated offset, m/s
        self._t: float | None = None
        self._last_seen = -math.inf
        self.line_rate.reset()
        for lim in self.limits.values():
            lim.reset()

    def update(self, inp: FollowInput, engaged: bool) -> FollowCommand:
        """One frame. ``engaged``: the autopilot is armed in GUIDED (from its HEARTBEAT)."""
        if not engaged:
            if self.state != IDLE:
                self._idle()
            return FollowCommand(inp.t, IDLE, self.reason)
        p = self.p
        dt = 0.0 if self._t is None else max(0.0, inp.t - self._t)
        self._t = inp.t
        if math.isnan(self.altitude_target):
            self.altitude_target = p.altitude_m if p.altitude_m > 0 else (
                inp.altitude_m if inp.altitude_ok else math.nan)
        seen = inp.line_ok and inp.image_usable
        if seen:
            self._last_seen = inp.t
        a = 1.0 if p.confidence_tau_s <= 0 else dt / (p.confidence_tau_s + dt)
        self.confidence += a * (float(seen) - self.confidence)
        r_meas = inp.yaw_rate_rps if math.isfinite(inp.yaw_rate_rps) else self.limits["r"].value

        if not inp.image_usable:
            return self._hold(inp, "image unusable")
        if not seen and inp.t - self._last_seen >= p.lost_line_timeout_s:
            return self._hold(inp, "line lost" if self._last_seen > -math.inf else "no line")
        if seen:
            r_line = self.line_rate.update(inp.t, inp.line_angle_rad, r_meas)
        else:
            self.line_rate.reset()
        self.state, self.reason = FOLLOWING, "line in view" if seen else "line lost briefly"
        self.hold_heading = math.nan

        if seen:
            u_meas = inp.u if inp.speed_ok and math.isfinite(inp.u) else self.limits["u"].value
            v_meas = inp.v if inp.speed_ok and math.isfinite(inp.v) else self.limits["v"].value
            e, th = predict_errors(inp.line_offset_m, inp.line_angle_rad, u_meas, v_meas,
                                   r_meas, r_line, p.latency_s)
            u_ref = surge_target(p.speed_mps, th, e, self.confidence,
                                 bend_angle=p.bend_angle_rad, offset_slow=p.offset_slow_m,
                                 fraction=p.bend_speed_fraction, confidence_min=p.confidence_min,
                                 end_ahead=inp.line_end_ahead_m, end_slow=p.end_slow_m)
            if abs(e) < p.offset_i_zone_m:
                self.integral = clip(self.integral + p.k_offset_i * e * dt,
                                     p.offset_i_limit_mps)
            aim = math.atan2(e, p.lookahead_m) if p.lookahead_m > 0 else 0.0
            v_ref = sway_target(e, th + aim, u_meas, p.k_offset, self.integral)
            r_ref = yaw_rate_target(th + aim, r_line, p.k_angle)
        else:  # briefly lost: brake, no steering on errors we do not have
            u_ref, v_ref = self._braking(inp)
            r_ref = 0.0
        w_ref = 0.0
        if inp.altitude_ok and math.isfinite(inp.altitude_m) and math.isfinite(
                self.altitude_target):
            w_ref = heave_target(inp.altitude_m, self.altitude_target, p.k_altitude)
        lim = self.limits
        return FollowCommand(
            inp.t, FOLLOWING, self.reason,
            u=lim["u"].step(clip(u_ref, p.speed_mps), dt),
            v=lim["v"].step(clip(v_ref, p.max_sway_mps), dt),
            w=lim["w"].step(clip(w_ref, p.max_heave_mps), dt),
            yaw_rate_rps=lim["r"].step(clip(r_ref, p.max_yaw_rate_rps), dt),
            heading_rad=inp.heading_rad,
        )

    def _hold(self, inp: FollowInput, reason: str) -> FollowCommand:
        """Zero velocity at once and the heading of the moment the hold began.

        While the image still gives the velocity, the target is ``-brake_gain`` times it
        (limited): the vehicle is braked to a stop rather than told "zero" alone.
        """
        if self.state != HOLD:
            self.hold_heading = inp.heading_rad
        self.state, self.reason = HOLD, reason
        self.integral = 0.0
        self.line_rate.reset()
        for lim in self.limits.values():
            lim.reset()
        u, v = self._braking(inp)
        return FollowCommand(inp.t, HOLD, reason, u=u, v=v, heading_rad=self.hold_heading)

    def _braking(self, inp: FollowInput) -> tuple[float, float]:
        """Surge and sway against the measured motion; zero without a measurement."""
        p = self.p
        if inp.image_usable and inp.speed_ok and math.isfinite(inp.u) and math.isfinite(inp.v):
            return (clip(-p.brake_gain * inp.u, p.brake_max_mps),
                    clip(-p.brake_gain * inp.v, p.brake_max_mps))
        return 0.0, 0.0
