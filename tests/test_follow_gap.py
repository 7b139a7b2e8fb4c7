"""Gaps, crossings and other lines, closed around the kinematic ROV (issue 33).

A straight 12 m line north with a buried stretch from 5 m on (the camera does not see
it), a crossing line, a parallel one; truth cross-track is the distance to the line. The
pilot's texts go through the bridge's FollowGate (on the simulation's clock) and, once,
over MAVLink to a pymavlink peer.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from kinematic_rov import cross_track, polyline, simulate
from mav_peer import Peer, free_udp_port, wait_for

from companion.follow import FollowController, FollowParams
from companion.follow.line_memory import LineMemory
from companion.types import FollowInput
from mavlink_bridge import MavlinkBridge, MavlinkParams
from mavlink_bridge.follow import FollowGate

STRAIGHT = polyline((0.0, 0.0), 0.0, [(0.0, 12.0)])
GAP_START = 5.0
NARROW = dict(half_fov=(0.2, 0.267), min_visible_m=0.125)  # half the footprint: 0.5 m altitude


def pilot_texts(run) -> list[str]:
    """The STATUSTEXTs the bridge's gate makes of the run's commands, ticking at 15 Hz."""
    gate = FollowGate(15.0, 0.5, 3.0)
    gate.on_heartbeat(4, 128, 0.0)
    for cmd in run.commands:
        gate.last_heartbeat = cmd.t
        gate.due(cmd.t, (cmd.t, cmd))
    return gate.texts


def gap_run(length: float, seconds: float = 45.0, **kw):
    run = simulate(STRAIGHT, np.array([1.0, 0.0]), 0.0, seconds,
                   buried=[(GAP_START, GAP_START + length)], **kw)
    return run, run.pos[:, 0], np.abs(run.pos[:, 1])


@pytest.mark.parametrize("length, camera", [(0.5, NARROW), (1.0, {})])
def test_a_gap_of_up_to_gap_max_is_crossed_and_the_line_re_acquired(length, camera):
    run, x, xt = gap_run(length, **camera)
    gap_end = GAP_START + length
    lost = int(np.argmax(~run.line_seen & (x > GAP_START - 0.5)))
    back = lost + int(np.argmax(run.line_seen[lost:]))
    assert GAP_START < x[lost] < GAP_START + 0.3  # lost at the gap, its end seen
    assert x[back] - gap_end <= 0.3  # re-acquired (ahead of the camera, so before its end)
    assert xt[(x > GAP_START) & (x < gap_end)].max() < 0.01  # dead-reckoned
    assert xt[x > gap_end + 1.0].max() < 0.05
    assert x.max() > 11.0  # and on to the line's end
    looked = [c.t for c in run.commands if c.state == "hold" and c.t < 35.0]
    assert looked[-1] - looked[0] == pytest.approx(1.5, abs=0.05)  # gap_look_s, stopped
    assert {c.reason for c in run.commands if c.state == "hold"} == {"line's end, looking"}
    in_gap = run.surge[(x > GAP_START + 0.2) & (x < gap_end - 0.2)]
    assert in_gap.max() == pytest.approx(0.4 * 0.3, abs=0.01)  # gap_speed_fraction
    texts = pilot_texts(run)
    assert texts[:5] == ["follow: started (line in view)",
                         "follow: hold (line's end, looking)",
                         "follow: resumed (on along the line)",
                         "follow: gap ahead, going on along the line",
                         f"follow: line re-acquired {length - 0.1:.1f} m into the gap"]
    assert all(len(t) <= 50 for t in texts)


def test_a_half_metre_gap_shorter_than_the_view_is_not_even_lost():
    run, x, xt = gap_run(0.5)
    assert run.line_seen[x < 11.0].all()
    assert xt[x < 11.0].max() < 0.005


def test_no_line_within_gap_max_goes_back_to_the_end_and_holds():
    run, x, xt = gap_run(1.5, 45.0)
    assert GAP_START + 1.2 < x.max() < GAP_START + 1.35  # 1.0 + 0.25 m on, and no more
    assert abs(x[-1] - GAP_START) < 0.1  # back at the line's last seen end
    assert abs(run.surge[-30:]).max() < 0.01 and xt.max() < 0.02
    last = run.commands[-1]
    assert (last.state, last.reason) == ("hold", "at the line's end")
    assert abs(last.u) < 1e-9 and abs(last.v) < 1e-9
    back = [c.u for c in run.commands if c.reason == "back to the line's end"]
    assert min(back) == pytest.approx(-0.4 * 0.3, abs=1e-6)  # astern at the gap speed
    assert pilot_texts(run) == [
        "follow: started (line in view)", "follow: hold (line's end, looking)",
        "follow: resumed (on along the line)", "follow: gap ahead, going on along the line",
        "follow: no line within 1.0 m, back to its end", "follow: hold (at the line's end)"]


def test_the_real_end_of_the_line_is_a_gap_that_never_ends():
    line = polyline((0.0, 0.0), 0.0, [(0.0, 6.0)])
    run = simulate(line, np.array([1.0, 0.0]), 0.0, 45.0)
    x = run.pos[:, 0]
    assert x.max() - 6.0 < 1.35 and abs(x[-1] - 6.0) < 0.1
    assert run.commands[-1].reason == "at the line's end"


def test_an_unusable_image_in_a_gap_holds_at_once():
    # the gap is entered at 16.8 s, looked into until 18.3 s
    run, x, _ = gap_run(1.0, 30.0, blind=(19.5, 23.0))
    states = [(c.t, c.state, c.reason) for c in run.commands]
    assert any(r == "on along the line" for t, _, r in states if t < 19.5)
    first_hold = next(t for t, s, r in states if s == "hold" and r != "line's end, looking")
    assert first_hold == pytest.approx(19.5, abs=1.5 / 30.0)
    assert {r for t, _, r in states if 19.5 <= t < 23.0} == {"image unusable"}
    t = run.t
    assert np.abs(run.surge[(t > 21.0) & (t < 23.0)]).max() < 0.01  # stopped in the gap
    assert states[-1][1:] == ("hold", "line lost")  # no line in view when it clears
    assert x.max() < GAP_START + 0.5


def test_a_crossing_at_45_deg_is_not_taken_for_the_line():
    half = 2.0 / math.sqrt(2.0)
    crossing = polyline((GAP_START - half, -half), math.radians(45.0), [(0.0, 4.0)])
    run = simulate(STRAIGHT, np.array([1.0, 0.0]), 0.0, 45.0, others=[crossing],
                   report="longest")
    x, xt = run.pos[:, 0], np.abs(run.pos[:, 1])
    assert (run.reported == 1).sum() > 60  # the camera reported the crossing for 2 s+
    assert xt.max() < 0.02
    assert x.max() > 11.0
    assert pilot_texts(run)[1:3] == ["follow: another line in view, keeping to ours",
                                     "follow: line back after 0.8 m"]


def test_a_parallel_line_half_a_metre_away_over_a_buried_stretch_is_not_taken():
    parallel = polyline((3.0, 0.5), 0.0, [(0.0, 6.0)])
    run = simulate(STRAIGHT, np.array([1.0, 0.0]), 0.0, 45.0, others=[parallel],
                   buried=[(GAP_START, GAP_START + 0.8)])
    x, xt = run.pos[:, 0], np.abs(run.pos[:, 1])
    assert (run.reported == 1).sum() > 60  # the only line in view over the gap
    assert xt.max() < 0.01
    assert x.max() > 11.0


def test_a_90_deg_corner_is_a_new_leg_not_a_crossing():
    """The detector fits one leg at a time (``legs``) and holds the old one until 0.25 m of
    it is left in view, 0.15 m past the corner: the new leg, at 90 deg (its angle across
    the bow ambiguous), is taken through the corner, the way its patches run."""
    for turn, most in ((90.0, 0.21), (-90.0, 0.21), (30.0, 0.11)):
        line = polyline((0.0, 0.0), 0.0, [(0.0, 4.0), (math.radians(turn), 4.0)])
        run = simulate(line, np.array([1.0, 0.0]), 0.0, 25.0, legs=True)
        xt = np.array([cross_track(line, p)[0] for p in run.pos])
        assert xt.max() <= most, turn
        assert {c.reason for c in run.commands} == {"line in view"}
        assert math.degrees(run.heading[-1]) == pytest.approx(turn, abs=2.0)
        assert xt[run.t > 20.0].max() < 0.01


def test_a_new_leg_missed_for_a_while_after_the_corner_is_dead_reckoned():
    """The detector loses the new leg for 0.8 s just after taking it: the follower goes
    on along it (within gap_max_m of the corner) instead of holding 0.5 s into the loss."""
    line = polyline((0.0, 0.0), 0.0, [(0.0, 4.0), (math.radians(90.0), 4.0)])
    run = simulate(line, np.array([1.0, 0.0]), 0.0, 25.0, legs=True, dropout=(13.8, 14.6))
    xt = np.array([cross_track(line, p)[0] for p in run.pos])
    assert all(c.state == "following" for c in run.commands)
    assert xt.max() <= 0.25 and xt[run.t > 20.0].max() < 0.01
    assert pilot_texts(run)[1:] == ["follow: line lost again, going on along it",
                                    "follow: line back after 0.0 m"]


def test_curves_of_2_m_radius_both_ways_are_kept():
    s_curve = polyline((0.0, 0.0), 0.0, [(0.0, 2.0)] + [(0.05, 0.1)] * 31
                       + [(-0.05, 0.1)] * 31 + [(0.0, 2.0)])
    run = simulate(s_curve, np.array([1.0, 0.0]), 0.0, 28.0)
    xt = np.array([cross_track(s_curve, p)[0] for p in run.pos])
    assert xt.max() < 0.02
    assert {c.reason for c in run.commands} == {"line in view"}


def test_the_dead_reckoned_line_on_an_arc():
    """Anchored on the tangent of a 2 m-radius arc with its curvature, then moved 1 m
    along it by the odometry: the predicted errors are the arc's, within 1 mm, 0.1 deg."""
    radius, mem = 2.0, LineMemory()
    mem.accept(0.0, 0.0, math.inf)
    mem.kappa = 1.0 / radius
    u, r, dt = 0.3, 0.0, 0.01  # the vehicle drives straight on along the tangent
    for _ in range(int(1.0 / (u * dt))):
        mem.move(u, 0.0, r, dt)
    x, y = 1.0, 0.0  # where it is; the arc's centre at (0, radius)
    off_centre = math.hypot(x, y - radius)
    along = math.atan2(x, radius - y)  # the arc's turn at the vehicle's foot on it
    e, th = mem.predict()
    assert e == pytest.approx(off_centre - radius, abs=1e-3)
    assert th == pytest.approx(along, abs=math.radians(0.1))
    assert mem.past_end() == pytest.approx(radius * along, abs=1e-3)  # s from the anchor


def test_the_gap_texts_reach_the_pilot_over_mavlink(tmp_path, peers):
    """A real bridge and a pymavlink peer in GUIDED: the end seen, then no line, then the
    line again where the dead-reckoned one lies."""
    mode = tmp_path / "mode"
    mode.write_text("4 129\n")
    port = free_udp_port()
    peer = Peer(tmp_path, "--udpin", f"127.0.0.1:{port}", "--attitude-hz", "50",
                "--hb-hz", "5", "--sysid", "3", "--mode-file", str(mode))
    peers.append(peer)
    bridge = MavlinkBridge(MavlinkParams(), f"udpout:127.0.0.1:{port}", follow_rate_hz=10.0,
                           follow_command_timeout_s=0.3)
    bridge.start()
    try:
        ctrl = FollowController(FollowParams(enabled=True))
        assert wait_for(bridge.follow_engaged, 5.0)

        def drive(seconds, **kw):
            end = time.monotonic() + seconds
            while (now := time.monotonic()) < end:
                inp = FollowInput(**{**dict(
                    t=now, line_ok=True, line_offset_m=0.0, line_angle_rad=0.0,
                    speed_ok=True, u=0.12, v=0.0, altitude_ok=True, altitude_m=1.0,
                    image_usable=True, heading_rad=0.0, yaw_rate_rps=0.0), **kw})
                bridge.submit_follow(ctrl.update(inp, bridge.follow_engaged()))
                time.sleep(1.0 / 30.0)

        drive(1.0, line_end_ahead_m=0.0)
        drive(2.5, line_ok=False, line_offset_m=math.nan, line_angle_rad=math.nan)
        drive(1.0)
        want = ["follow: started (line in view)", "follow: hold (line's end, looking)",
                "follow: resumed (on along the line)",
                "follow: gap ahead, going on along the line",
                "follow: line re-acquired 0.3 m into the gap"]

        def texts():
            return [m["fields"]["text"] for m in peer.messages("STATUSTEXT")
                    if m["fields"]["text"].startswith("follow:")]
        assert wait_for(lambda: texts()[:5] == want, 3.0), texts()
    finally:
        bridge.close()


def test_the_old_leg_behind_a_corner_is_no_new_leg():
    """At a 90 deg corner both legs pass through the corner: the old one, taken the way
    from the corner toward its patches, runs back the way the line came in (SITL: the
    vehicle turned on past the new leg and followed the old one home). Before and after
    the new leg is taken, only a leg back the way the line came in is refused."""
    mem = LineMemory()
    mem.accept(0.0, 0.0, 0.3)  # the line ahead (north), its end 0.3 m on
    assert mem.backwards(math.pi) and not mem.backwards(math.pi / 2)
    assert not mem.backwards(-math.pi / 2) and not mem.backwards(0.0)
    mem.move(0.3, 0.0, 0.0, 1.0)  # at the corner
    mem.accept(0.0, math.pi / 2, math.inf, new_leg=True)  # the new leg, east
    assert mem.backwards(math.pi)  # south: the old leg, backwards
    assert mem.backwards(-math.pi / 2)  # west: the new leg, backwards
    assert not mem.backwards(math.pi / 2) and not mem.backwards(0.0)
