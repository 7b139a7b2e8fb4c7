"""Line following as a state machine around the law: idle, following, gap, back, hold.

``idle`` while the autopilot is not armed in GUIDED (nothing is sent); ``following``
while the line is seen; ``gap`` when it is lost ahead after its end was seen, or only
another line is in view: on along the dead-reckoned line (line_memory.py) for up to
``gap_max_m`` past the end, then ``back`` to the end and ``hold`` there; ``hold`` (zero
velocity, heading kept) also when the image is unusable or the line has been lost for
``lost_line_timeout_s``, back to ``following`` by itself when the line returns. Fixes
off the dead-reckoned line are another line's. Acceleration limits: docs/follow.md.
"""

from __future__ import annotations

import math

from companion.follow.law import (
    LineRateFilter,
    RateLimiter,
    clip,
    heave_target,
    predict_errors,
    surge_across,
    surge_target,
    sway_target,
    yaw_rate_target,
)
from companion.follow.line_memory import LineMemory
from companion.follow.params import FollowParams
from companion.types import FollowCommand, FollowInput

IDLE, FOLLOWING, LOOK, GAP, BACK, HOLD = "idle", "following", "look", "gap", "back", "hold"
OWN, CORNER, OTHER = "own", "corner", "other"  # what a fix is (FollowController._judge)
AT_END = "at the line's end"
STOP_AT_END_M = 0.05  # back at the line's end within this: hold
# a gap of gap_max_m is searched this much further: the detector finds a line again only
# once it runs under the image's centre, 0.03-0.2 m after the gap's end in SITL
REACQUIRE_MARGIN_M = 0.25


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
        self.notice = ""
        self.memory = LineMemory()
        self._run_m = 0.0  # path run since engaged (odometry), m
        self._fresh_until_m = -math.inf  # a loss before this is still the gap's
        self._flicker = False  # in such a loss (not told again)
        self._look_t0 = -math.inf  # when the vehicle stopped at the line's end to look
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
        r_meas = inp.yaw_rate_rps if math.isfinite(inp.yaw_rate_rps) else self.limits["r"].value
        u_meas = inp.u if inp.speed_ok and math.isfinite(inp.u) else self.limits["u"].value
        v_meas = inp.v if inp.speed_ok and math.isfinite(inp.v) else self.limits["v"].value
        self.memory.move(u_meas, v_meas, r_meas, dt)
        self._run_m += math.hypot(u_meas, v_meas) * dt
        fixed = inp.line_ok and inp.image_usable and math.isfinite(
            inp.line_offset_m) and math.isfinite(inp.line_angle_rad)
        verdict = self._judge(inp) if fixed else ""
        seen = verdict in (OWN, CORNER)
        # the fix the way the vehicle goes along its line (a corner's new leg: away from
        # the corner), which may lie beyond +-90 deg of the bow
        e_fix, th_fix = (self.memory.leg_way(inp.line_offset_m, inp.line_angle_rad,
                                             inp.line_middle_m) if verdict == CORNER
                         else self.memory.unwrap(inp.line_offset_m, inp.line_angle_rad))
        if verdict == CORNER and self.memory.backwards(th_fix):
            verdict, seen = OTHER, False  # the old leg behind the corner, taken backwards
        if seen:
            self._last_seen = inp.t
        if self.state not in (LOOK, GAP, BACK):  # the dead-reckoned line is not doubtful
            a = 1.0 if p.confidence_tau_s <= 0 else dt / (p.confidence_tau_s + dt)
            self.confidence += a * (float(seen) - self.confidence)

        if self.state == HOLD and self.reason == AT_END:
            if not (seen and inp.image_usable and math.isinf(inp.line_end_ahead_m)):
                return self._hold(inp, AT_END)  # until the line runs on ahead again
        elif not inp.image_usable:
            return self._hold(inp, "image unusable")
        if seen and self.state in (LOOK, GAP, BACK) and not self._ahead_of_gap(inp):
            self.memory.accept(e_fix, th_fix, inp.line_end_ahead_m)
            seen = False  # the stretch before the gap, in view behind: its end refined
        elif seen:
            if self.state in (GAP, BACK) and not self._flicker:
                d = max(0.0, self.memory.past_end())
                self.notice = (f"line re-acquired {d:.1f} m into the gap"
                               if self.memory.s_end is not None
                               else f"line back after {d:.1f} m")
            self.memory.accept(e_fix, th_fix, inp.line_end_ahead_m, new_leg=verdict == CORNER)
            if verdict == CORNER or self.state in (LOOK, GAP, BACK):  # it may flicker yet
                self._fresh_until_m = self._run_m + p.gap_max_m
            if verdict == CORNER:
                self.line_rate.reset()
        if self.state == BACK and not seen:
            if self.memory.past_end() <= STOP_AT_END_M:
                return self._hold(inp, AT_END)
            return self._dead_reckoned(inp, u_meas, v_meas, r_meas, dt, back=True)
        if not seen and self._gap_allowed(verdict):
            if self.memory.past_end() > p.gap_max_m + REACQUIRE_MARGIN_M:
                self.notice = f"no line within {p.gap_max_m:.1f} m, back to its end"
                return self._dead_reckoned(inp, u_meas, v_meas, r_meas, dt, back=True)
            if self.state == FOLLOWING and self.memory.s_end is not None and p.gap_look_s > 0:
                self._look_t0 = inp.t  # at the line's end: stop, and look for a new leg
            if inp.t - self._look_t0 < p.gap_look_s:
                return self._look(inp)
            if self.state != GAP:
                # a new fix lost again within gap_max_m of being found: said once
                self._flicker = (self.memory.s_end is None and verdict != OTHER
                                 and self.notice.startswith(("line re", "line back")))
                if not self._flicker:
                    self.notice = ("gap ahead, going on along the line"
                                   if self.memory.s_end is not None
                                   else "another line in view, keeping to ours"
                                   if verdict == OTHER else "line lost again, going on along it")
            return self._dead_reckoned(inp, u_meas, v_meas, r_meas, dt, back=False)
        if not seen and inp.t - self._last_seen >= p.lost_line_timeout_s:
            return self._hold(inp, "line lost" if self._last_seen > -math.inf else "no line")
        if seen:
            r_line = self.line_rate.update(inp.t, th_fix, r_meas)
        else:
            self.line_rate.reset()
        self.state, self.reason = FOLLOWING, "line in view" if seen else "line lost briefly"
        self.hold_heading = math.nan

        if seen:
            e, th = predict_errors(e_fix, th_fix, u_meas, v_meas, r_meas, r_line,
                                   p.latency_s)
            u_ref = surge_across(surge_target(
                p.speed_mps, th, e, self.confidence, bend_angle=p.bend_angle_rad,
                offset_slow=p.offset_slow_m, fraction=p.bend_speed_fraction,
                confidence_min=p.confidence_min, end_ahead=inp.line_end_ahead_m,
                end_slow=p.end_slow_m), e, th, p.k_offset)
            if abs(e) < p.offset_i_zone_m and abs(th) < p.bend_angle_rad:  # not in a turn
                self.integral = clip(self.integral + p.k_offset_i * e * dt,
                                     p.offset_i_limit_mps)
            aim = math.atan2(e, p.lookahead_m) if p.lookahead_m > 0 else 0.0
            v_ref = sway_target(e, th + aim, u_meas, p.k_offset, self.integral)
            r_ref = yaw_rate_target(th + aim, r_line, p.k_angle)
        else:  # briefly lost: brake, no steering on errors we do not have
            u_ref, v_ref = self._braking(inp)
            r_ref = 0.0
        return self._command(inp, u_ref, v_ref, r_ref, dt)

    def _command(self, inp: FollowInput, u_ref: float, v_ref: float, r_ref: float,
                 dt: float) -> FollowCommand:
        """The targets through their limits, the heave from the altitude."""
        p = self.p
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
            heading_rad=inp.heading_rad, notice=self.notice,
        )

    def _judge(self, inp: FollowInput) -> str:
        """A fix is the vehicle's own line (OWN) when it lies within the tolerances of the
        dead-reckoned one, a corner's new leg (CORNER) when it passes through the line's
        last seen end (still in view, or within gap_max_m of a re-acquisition: the end
        may have been a corner), else another line (OTHER). Outside following, any line
        is ours."""
        p, mem = self.p, self.memory
        if self.state not in (FOLLOWING, LOOK, GAP, BACK, HOLD) or not mem.valid:
            return OWN
        d_e, d_th = mem.innovation(inp.line_offset_m, inp.line_angle_rad)
        if abs(d_e) <= p.track_offset_tol_m and abs(d_th) <= p.track_angle_tol_rad:
            return OWN
        near_end = mem.s_end is not None or self._run_m < self._fresh_until_m
        if near_end and mem.distance_to_end(inp.line_offset_m,
                                            inp.line_angle_rad) <= p.corner_tol_m:
            return CORNER
        return OTHER

    def _ahead_of_gap(self, inp: FollowInput) -> bool:
        """The fix's line runs on ahead, or ends farther on than the last seen end."""
        if math.isinf(inp.line_end_ahead_m) or self.memory.s_end is None:
            return True
        return inp.line_end_ahead_m - self.memory.s_end + self.memory.s > 0.1

    def _gap_allowed(self, verdict: str) -> bool:
        """Go on along the dead-reckoned line: lost ahead after its end was seen, or only
        another line in view, or within gap_max_m after a re-acquisition or a corner's new
        leg (the detector's new fix may flicker), while following or in a gap."""
        return (self.p.gap_max_m > 0 and self.memory.valid
                and self.state in (FOLLOWING, LOOK, GAP)
                and (self.memory.s_end is not None or verdict == OTHER
                     or self.state in (LOOK, GAP)
                     or self._run_m < self._fresh_until_m))

    def _dead_reckoned(self, inp: FollowInput, u_meas: float, v_meas: float, r_meas: float,
                       dt: float, *, back: bool) -> FollowCommand:
        """The law on the dead-reckoned line's errors at ``gap_speed_fraction`` of the
        speed; ``back``: astern to the line's last seen end, ``u = -k_offset d`` (d the
        distance past it, limited to that speed), without the look-ahead aim (astern it
        would lead away from the line)."""
        p = self.p
        self.state = BACK if back else GAP
        self.line_rate.reset()  # its differences would span the gap
        self.reason = "back to the line's end" if back else "on along the line"
        self.hold_heading = math.nan
        r_line = self.memory.kappa * u_meas
        e, th = predict_errors(*self.memory.predict(), u_meas, v_meas, r_meas, r_line,
                               p.latency_s)
        speed = p.gap_speed_fraction * p.speed_mps
        if back:
            u_ref, aim = -clip(p.k_offset * self.memory.past_end(), speed), 0.0
        else:
            u_ref = surge_across(surge_target(
                speed, th, e, 1.0, bend_angle=p.bend_angle_rad, offset_slow=p.offset_slow_m,
                fraction=p.bend_speed_fraction, confidence_min=p.confidence_min), e, th,
                p.k_offset)
            aim = math.atan2(e, p.lookahead_m) if p.lookahead_m > 0 else 0.0
        v_ref = sway_target(e, th + aim, u_meas, p.k_offset, self.integral)
        r_ref = yaw_rate_target(th + aim, r_line, p.k_angle)
        return self._command(inp, u_ref, v_ref, r_ref, dt)

    def _look(self, inp: FollowInput) -> FollowCommand:
        """Stopped where the line was lost at its seen end (the bridge holds the position
        of that moment) for ``gap_look_s``: a corner's new leg, in view only around the
        corner, may be found meanwhile; the dead-reckoned line kept."""
        if self.state != LOOK:
            self.hold_heading = inp.heading_rad
        self.state, self.reason = LOOK, "line's end, looking"
        self.line_rate.reset()
        for lim in self.limits.values():
            lim.reset()
        u, v = self._braking(inp)
        return FollowCommand(inp.t, HOLD, self.reason, u=u, v=v, heading_rad=self.hold_heading)

    def _hold(self, inp: FollowInput, reason: str) -> FollowCommand:
        """Zero velocity at once and the heading of the moment the hold began.

        While the image still gives the velocity, the target is ``-brake_gain`` times it
        (limited): the vehicle is braked to a stop rather than told "zero" alone.
        """
        if self.state != HOLD:
            self.hold_heading = inp.heading_rad
        self.state, self.reason = HOLD, reason
        self.notice = ""
        if reason != AT_END:
            self.memory.forget()  # any line is the vehicle's when it resumes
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
