"""The ``[follow]`` configuration section: speeds, accelerations, gains, timeouts.

Why each default is what it is: docs/follow.md.
"""

from __future__ import annotations

from dataclasses import dataclass

from companion.params import param


@dataclass(frozen=True)
class FollowParams:
    enabled: bool = param(
        False, "steer along the line when the autopilot is armed in GUIDED (ArduSub mode 4)")
    speed_mps: float = param(0.3, "surge speed on a straight, well-seen line, m/s",
                             lo=0.0, hi=1.0)
    max_sway_mps: float = param(0.2, "sway speed limit, m/s", lo=0.0, hi=1.0)
    max_heave_mps: float = param(0.2, "vertical speed limit, m/s", lo=0.0, hi=1.0)
    max_yaw_rate_rps: float = param(
        0.25, "yaw rate limit, rad/s (0.25 = 14 deg/s: faster turns spoil the vision's sway "
        "estimate, which the autopilot's sway now follows)", lo=0.0, hi=1.0)
    surge_accel_mps2: float = param(0.15, "surge acceleration limit, m/s^2", lo=0.01, hi=2.0)
    surge_brake_mps2: float = param(
        0.5, "surge deceleration limit (bends, line lost), m/s^2", lo=0.01, hi=2.0)
    sway_accel_mps2: float = param(0.2, "sway acceleration limit, m/s^2", lo=0.01, hi=2.0)
    heave_accel_mps2: float = param(0.2, "vertical acceleration limit, m/s^2", lo=0.01, hi=2.0)
    yaw_accel_rps2: float = param(1.0, "yaw acceleration limit, rad/s^2", lo=0.01, hi=5.0)
    k_offset: float = param(
        0.8, "sway per metre of offset, 1/s (cross-track time constant 1/k)", lo=0.0, hi=5.0)
    k_offset_i: float = param(
        0.15, "sway per metre-second of integrated offset, 1/s^2 (removes a steady "
        "cross-track left by the autopilot's own velocity error)", lo=0.0, hi=2.0)
    offset_i_limit_mps: float = param(
        0.02, "limit on the integral's share of the sway (a trim: the autopilot's own "
        "velocity loop holds the sway, setup-autopilot's PSC_VELXY_FF/I), m/s",
        lo=0.0, hi=0.5)
    offset_i_zone_m: float = param(
        0.10, "the offset is integrated only while smaller than this (no wind-up while "
        "a large offset is being recovered), m", lo=0.0, hi=1.0)
    lookahead_m: float = param(
        1.0, "line-of-sight look-ahead: the heading aims at the line this far ahead, "
        "atan(offset / lookahead), so the surge closes the offset too; 0 = off, m",
        lo=0.0, hi=10.0)
    k_angle: float = param(
        1.0, "yaw rate per radian of line angle, 1/s (heading time constant 1/k)",
        lo=0.0, hi=5.0)
    k_altitude: float = param(0.5, "vertical speed per metre of altitude error, 1/s",
                              lo=0.0, hi=5.0)
    line_rate_tau_s: float = param(
        0.3, "time constant of the filter on the line's own turn rate (feed-forward), s",
        lo=0.0, hi=5.0)
    latency_s: float = param(
        0.1, "frame-to-thruster delay the errors are predicted over, s", lo=0.0, hi=1.0)
    bend_angle_rad: float = param(
        0.2, "line angle at which surge is down to bend_speed_fraction, rad", lo=0.01, hi=1.5)
    bend_speed_fraction: float = param(
        0.4, "surge fraction kept in a bend or far off the line", lo=0.0, hi=1.0)
    offset_slow_m: float = param(
        0.3, "offset at which surge is down to bend_speed_fraction, m", lo=0.01, hi=5.0)
    end_slow_m: float = param(
        0.35, "surge slows (to bend_speed_fraction) as the line's end or a bend's corner, "
        "seen ahead in the image, comes nearer than this; 0 = off, m", lo=0.0, hi=5.0)
    confidence_tau_s: float = param(
        0.5, "time constant of the line confidence (recent fraction of frames with the "
        "line), s", lo=0.01, hi=10.0)
    confidence_min: float = param(
        0.5, "line confidence at and below which surge is zero", lo=0.0, hi=0.99)
    brake_gain: float = param(
        1.0, "in hold, surge and sway against the measured motion (-gain x fused velocity) "
        "until it stops: an autopilot's velocity integrator left wound up by the cruise "
        "otherwise creeps on (0.09 m/s for seconds in SITL); 0 = plain zero, 1/1",
        lo=0.0, hi=3.0)
    brake_max_mps: float = param(0.1, "limit of that braking command, m/s", lo=0.0, hi=0.5)
    lost_line_timeout_s: float = param(
        0.5, "line not seen for this long: zero velocity and hold, s", lo=0.05, hi=5.0)
    altitude_m: float = param(
        0.0, "altitude to hold, m; 0 = the laser altitude when following starts",
        lo=0.0, hi=50.0)
    command_rate_hz: float = param(
        15.0, "SET_POSITION_TARGET_LOCAL_NED rate while in GUIDED, Hz (15: stays above "
        "10 Hz with the scheduling jitter of a loaded computer)", lo=10.0, hi=50.0)
    command_timeout_s: float = param(
        0.5, "a command older than this (vision loop stalled) is replaced by hold, s",
        lo=0.05, hi=2.0)
    # -- gaps and other lines (issue 33): companion/follow/line_memory.py, docs/follow.md
    gap_max_m: float = param(
        1.0, "the longest buried stretch crossed: the line lost ahead after its end was "
        "seen, go on along its dead-reckoned line to this (and 0.25 m more, where the "
        "detector sees a line again) past that end, then back to the end and hold; 0 = "
        "hold as on any loss, m", lo=0.0, hi=5.0)
    gap_look_s: float = param(
        1.5, "the line lost at its seen end: hold the position this long first, while the "
        "detector looks for a corner's new leg (in view only around the corner), then go "
        "on; 0 = go on at once, s", lo=0.0, hi=10.0)
    gap_speed_fraction: float = param(
        0.4, "surge in a gap and back to the line's end, as a fraction of speed_mps",
        lo=0.05, hi=1.0)
    track_offset_tol_m: float = param(
        0.2, "a fix whose offset is farther than this from the dead-reckoned line's is "
        "another line (a parallel one 0.5 m away, clutter): taken as not seen, m",
        lo=0.01, hi=2.0)
    track_angle_tol_rad: float = param(
        0.35, "a fix whose angle is farther than this from the dead-reckoned line's is "
        "another line too (0.35 = 20 deg; a crossing at 30 deg or more), rad",
        lo=0.01, hi=1.5)
    corner_tol_m: float = param(
        0.15, "a fix off the dead-reckoned line that passes within this of the line's last "
        "seen end is a corner's new leg, and taken, m", lo=0.0, hi=1.0)
