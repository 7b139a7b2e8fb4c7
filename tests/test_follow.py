"""The line-following controller closed around a kinematic ROV (tests/kinematic_rov.py).

The world is the SITL default world's line (DESIGN.md): 11 m, a 30 deg turn to
starboard, 10 m more, then its end. Truth cross-track is the distance to the polyline.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from kinematic_rov import cross_track, polyline, simulate

from companion.config import ConfigError, config_from_dict
from companion.follow import FollowController, FollowParams
from companion.follow.law import LineRateFilter, RateLimiter, predict_errors, surge_target
from companion.types import FollowInput

LINE = polyline((0.0, 0.0), 0.0, [(0.0, 11.0), (math.radians(30.0), 10.0)])
FPS = 30.0


def truth(run):
    res = [cross_track(LINE, p) for p in run.pos]
    xt = np.array([r[0] for r in res])
    seg = np.array([r[1] for r in res])
    end_dir = (LINE[-1] - LINE[-2]) / np.linalg.norm(LINE[-1] - LINE[-2])
    past_end = (run.pos - LINE[-1]) @ end_dir
    return xt, seg, past_end


def test_straight_line_initial_offset_converges_below_1_cm():
    # 20 cm to port of the line and 10 deg off its direction
    run = simulate(LINE, np.array([1.0, -0.2]), math.radians(-10.0), 20.0)
    xt, _, _ = truth(run)
    settled = run.t >= 8.0
    assert xt[0] == pytest.approx(0.2, abs=1e-9)
    assert np.sqrt(np.mean(xt[settled] ** 2)) < 0.01
    assert xt[settled].max() < 0.01
    # no overshoot to the other side worth the name while converging
    east_of_line = run.pos[:, 1] > 0.0  # the first leg runs north along east = 0
    assert xt[east_of_line].max(initial=0.0) < 0.02
    assert abs(np.degrees(run.heading[settled]).mean()) < 0.5
    assert run.surge[settled].mean() == pytest.approx(0.3, abs=0.01)


def test_30_degree_bend_overshoot_below_10_cm_and_slows_down():
    run = simulate(LINE, np.array([8.0, 0.0]), 0.0, 25.0)
    xt, seg, past_end = truth(run)
    on = past_end < 0
    i_corner = int(np.argmax(seg == 1))
    near = np.abs(run.t - run.t[i_corner]) <= 5.0
    assert xt[on].max() < 0.10
    assert xt[on & near].max() > 0.005  # the bend is felt (the test can fail)
    assert run.surge[near].min() < 0.8 * 0.3  # slowed in the bend
    heading_err = np.degrees(run.heading) - np.where(seg == 0, 0.0, 30.0)
    after = run.t > run.t[i_corner] + 6.0
    assert np.abs(heading_err[after & on]).max() < 1.0
    assert np.degrees(run.heading).max() < 30.0 + 5.0  # heading overshoot


def test_end_of_line_stops_within_half_a_metre_and_holds():
    """Without the gap search (gap_max_m = 0): the hold 0.5 s after the line is lost."""
    start = LINE[1] + 7.0 * (LINE[2] - LINE[1]) / np.linalg.norm(LINE[2] - LINE[1])
    run = simulate(LINE, start, math.radians(30.0), 25.0,
                   FollowParams(enabled=True, gap_max_m=0.0))
    _, _, past_end = truth(run)
    lost = int(np.argmax(~run.line_seen))
    assert 0 < lost < len(run.t) - 1
    stop_cmd = [c for c in run.commands if c.state == "hold"]
    assert stop_cmd and stop_cmd[0].reason == "line lost"
    assert stop_cmd[0].t - run.t[lost] == pytest.approx(0.5, abs=1.5 / FPS)
    # braking against the measured motion (at most 0.1 m/s), nothing else, then zero
    assert all(abs(c.u) <= 0.1 and c.w == c.yaw_rate_rps == 0.0 for c in stop_cmd)
    assert stop_cmd[0].u < -0.05 and abs(stop_cmd[-1].u) < 1e-3
    assert past_end.max() < 0.5
    assert abs(run.surge[-1]) < 1e-3


def test_the_line_end_coming_into_view_slows_the_vehicle_before_it_is_lost():
    """With ``end_slow_m`` the surge is down to the bend fraction (0.4 x 0.3 m/s) by the
    time the line leaves the view, and the stop is shorter than without it."""
    start = LINE[1] + 7.0 * (LINE[2] - LINE[1]) / np.linalg.norm(LINE[2] - LINE[1])
    stops, at_loss = [], []
    for end_slow in (0.35, 0.0):
        run = simulate(LINE, start, math.radians(30.0), 25.0,
                       FollowParams(enabled=True, end_slow_m=end_slow, gap_max_m=0.0))
        _, _, past_end = truth(run)
        lost = int(np.argmax(~run.line_seen))
        stops.append(past_end.max())
        at_loss.append(run.surge[lost])
    assert at_loss[0] < 0.4 * 0.3 + 0.02 < at_loss[1]
    assert stops[0] < stops[1] - 0.05


def test_murk_holds_then_resumes_by_itself():
    run = simulate(LINE, np.array([3.0, 0.0]), 0.0, 25.0, blind=(8.0, 13.0))
    states = [(c.t, c.state, c.reason) for c in run.commands]
    first_hold = next(t for t, s, _ in states if s == "hold")
    assert first_hold == pytest.approx(8.0, abs=1.5 / FPS)  # at once, not after 0.5 s
    assert {r for t, s, r in states if 8.0 <= t < 13.0} == {"image unusable"}
    resumed = next(t for t, s, _ in states if t >= 13.0 and s == "following")
    assert resumed - 13.0 < 0.2
    t = run.t
    assert np.abs(run.surge[(t > 9.5) & (t < 13.0)]).max() < 0.01  # stopped in the murk
    assert run.surge[(t > 20.0)].min() > 0.285  # back to cruise
    xt, _, _ = truth(run)
    assert xt[t > 2.0].max() < 0.01


def test_limits_hold_on_every_command():
    p = FollowParams(enabled=True)
    run = simulate(LINE, np.array([1.0, -0.5]), math.radians(-40.0), 50.0, p)
    c = run.commands
    u = np.array([x.u for x in c])
    v = np.array([x.v for x in c])
    r = np.array([x.yaw_rate_rps for x in c])
    dt = 1.0 / FPS
    assert np.abs(v).max() <= p.max_sway_mps + 1e-12
    assert np.abs(r).max() <= p.max_yaw_rate_rps + 1e-12
    assert np.abs(v).max() > 0.5 * p.max_sway_mps  # the 0.5 m start uses the sway
    following = np.array([x.state == "following" for x in c])
    # > 0: speeding up, either way (a step through zero brakes to it, then speeds up)
    both = following[1:] & following[:-1] & (u[1:] * u[:-1] >= 0)
    du = np.diff(u) * np.sign(u[1:] + u[:-1])
    assert (du[both] <= p.surge_accel_mps2 * dt + 1e-9).all()
    assert (du[both] >= -p.surge_brake_mps2 * dt - 1e-9).all()
    assert (np.abs(np.diff(v)[both]) <= p.sway_accel_mps2 * dt + 1e-9).all()
    assert (np.abs(np.diff(r)[both]) <= p.yaw_accel_rps2 * dt + 1e-9).all()


def _inp(t, **kw):
    values = dict(t=t, line_ok=True, line_offset_m=0.0, line_angle_rad=0.0, speed_ok=True,
                  u=0.3, v=0.0, altitude_ok=True, altitude_m=1.2, image_usable=True,
                  heading_rad=0.5, yaw_rate_rps=0.0)
    values.update(kw)
    return FollowInput(**values)


def test_altitude_held_from_engagement_and_idle_outside_guided():
    ctrl = FollowController(FollowParams(enabled=True))
    assert ctrl.update(_inp(0.0), engaged=False).state == "idle"
    cmds = [ctrl.update(_inp(k / FPS, altitude_m=1.2 if k == 0 else 1.0), engaged=True)
            for k in range(90)]
    assert ctrl.altitude_target == 1.2
    assert cmds[-1].w == pytest.approx(0.5 * (1.0 - 1.2))  # climb (negative down) 10 cm/s
    # leaving GUIDED forgets the engagement; a new one takes the altitude of its moment
    assert ctrl.update(_inp(3.0), engaged=False).state == "idle"
    ctrl.update(_inp(3.1, altitude_m=0.9), engaged=True)
    assert ctrl.altitude_target == 0.9
    fixed = FollowController(FollowParams(enabled=True, altitude_m=1.5))
    fixed.update(_inp(0.0), engaged=True)
    assert fixed.altitude_target == 1.5


def test_hold_keeps_the_heading_of_its_start():
    ctrl = FollowController(FollowParams(enabled=True))
    ctrl.update(_inp(0.0), engaged=True)
    a = ctrl.update(_inp(0.1, image_usable=False, heading_rad=0.7), engaged=True)
    b = ctrl.update(_inp(0.2, image_usable=False, heading_rad=0.9), engaged=True)
    assert a.state == b.state == "hold"
    assert a.heading_rad == b.heading_rad == 0.7


def test_law_pieces():
    # de/dt = u sin(theta) - v cos(theta)
    e, th = predict_errors(0.1, 0.2, 0.3, 0.05, 0.1, 0.3, 0.5)
    assert e == pytest.approx(0.1 + (0.3 * math.sin(0.2) - 0.05 * math.cos(0.2)) * 0.5)
    assert th == pytest.approx(0.2 + 0.2 * 0.5)
    kw = dict(bend_angle=0.35, offset_slow=0.3, fraction=0.4, confidence_min=0.5)
    assert surge_target(0.3, 0.0, 0.0, 1.0, **kw) == pytest.approx(0.3)
    assert surge_target(0.3, 0.35, 0.0, 1.0, **kw) == pytest.approx(0.12)
    assert surge_target(0.3, 0.0, 0.15, 1.0, **kw) == pytest.approx(0.21)
    assert surge_target(0.3, 0.0, 0.0, 0.75, **kw) == pytest.approx(0.15)
    assert surge_target(0.3, 0.0, 0.0, 0.4, **kw) == 0.0
    lim = RateLimiter(0.1, 0.3)
    assert lim.step(1.0, 1.0) == pytest.approx(0.1)
    assert lim.step(-1.0, 0.1) == pytest.approx(0.07)
    f = LineRateFilter(tau=0.0, limit=1.0)
    f.update(0.0, 0.0, 0.0)
    # the angle grows by 0.02 rad in 0.1 s while the vehicle turns at 0.1 rad/s: r_L 0.3
    assert f.update(0.1, 0.02, 0.1) == pytest.approx(0.3)


def test_follow_section_is_validated():
    assert config_from_dict({}).follow.enabled is False
    assert config_from_dict({}).follow.lost_line_timeout_s == 0.5
    with pytest.raises(ConfigError, match="follow.command_rate_hz"):
        config_from_dict({"follow": {"command_rate_hz": 5.0}})
    with pytest.raises(ConfigError, match="follow.speed"):
        config_from_dict({"follow": {"speed": 0.3}})


def test_arc_of_5_m_radius_followed_by_the_line_rate_feed_forward():
    arc = polyline((0.0, 0.0), 0.0, [(0.0, 2.0)] + [(0.02, 0.1)] * 120)
    run = simulate(arc, np.array([1.0, 0.0]), 0.0, 40.0)
    xt = np.array([cross_track(arc, p)[0] for p in run.pos])
    steady = (run.t > 15.0) & (run.t < 38.0)
    assert xt[steady].max() < 0.01
    # the feed-forward turns with the line, so the heading error stays small and the
    # speed is kept (P alone: 11 mm and 0.25 m/s, docs/decisions.md)
    assert run.surge[steady].mean() > 0.28


def test_a_steady_sway_error_of_the_autopilot_is_integrated_away():
    # the vehicle drifts 1.5 cm/s to port of what it is told (its velocity estimate is off;
    # within offset_i_limit_mps, a trim since setup-autopilot's PSC_VELXY_FF/I)
    run = simulate(LINE, np.array([1.0, 0.0]), 0.0, 30.0, sway_bias=-0.015)
    xt, _, _ = truth(run)
    settled = run.t >= 20.0  # and before the bend (reached after ~33 s)
    assert xt[settled].max() < 0.005
    p_only = simulate(LINE, np.array([1.0, 0.0]), 0.0, 30.0, FollowParams(
        enabled=True, k_offset_i=0.0), sway_bias=-0.015)
    xt_p, _, _ = truth(p_only)
    assert xt_p[settled].mean() == pytest.approx(0.015 / 0.8, rel=0.2)  # e = d / k


def test_a_weak_sway_is_made_up_by_the_line_of_sight():
    # the autopilot makes only a fifth of the sway it is told (ArduSub SITL in GUIDED
    # before setup-autopilot set PSC_VELXY_FF/I: docs/follow.md "The sway")
    weak = (0.9, 0.2)
    run = simulate(LINE, np.array([1.0, -0.2]), 0.0, 20.0, velocity_gain=weak)
    xt, _, _ = truth(run)
    assert np.sqrt(np.mean(xt[run.t >= 8.0] ** 2)) < 0.008
    no_los = simulate(LINE, np.array([1.0, -0.2]), 0.0, 20.0, FollowParams(
        enabled=True, lookahead_m=0.0), velocity_gain=weak)
    xt_n, _, _ = truth(no_los)
    assert np.sqrt(np.mean(xt_n[no_los.t >= 8.0] ** 2)) > 0.015  # sway alone: slow


def test_end_ahead_is_the_last_patch_only_when_the_line_stops_in_view():
    from companion.vision.line_geometry import end_ahead

    ends = np.array([-0.5, 0.52])  # the fitted line meets the frame 0.52 m ahead
    running = np.arange(-0.45, 0.47, 0.09)  # patches up to the frame's edge
    assert end_ahead(ends, running, 0.09) == math.inf
    stopping = running[running < 0.2]
    assert end_ahead(ends, stopping, 0.09) == pytest.approx(stopping.max())
    assert end_ahead(ends, np.array([]), 0.09) == math.inf
