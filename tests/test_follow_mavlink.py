"""Line following over MAVLink: a pymavlink peer in another process plays ArduSub.

The peer's HEARTBEAT carries the mode the test writes into its mode file (ArduSub
custom_mode, MAV_MODE_FLAG_SAFETY_ARMED), and it records every SET_POSITION_TARGET_LOCAL_NED
and STATUSTEXT it receives and every HEARTBEAT it sends, on the shared monotonic clock.
"""

from __future__ import annotations

import math
import os
import signal
import time

import numpy as np
import pytest
from mav_peer import Peer, free_udp_port, wait_for
from service_harness import ServiceProcess

from companion.follow import FollowController, FollowParams
from companion.types import FollowInput
from mavlink_bridge import MavlinkBridge, MavlinkParams
from mavlink_bridge.follow import (
    IGNORE_ACC,
    IGNORE_POS,
    IGNORE_VEL,
    IGNORE_YAW_RATE,
    YAW_LEAD_RAD,
)

ARMED = 128 | 1  # MAV_MODE_FLAG_SAFETY_ARMED | MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
GUIDED, MANUAL = 4, 19
FOLLOW_MASK = IGNORE_POS | IGNORE_ACC  # velocity + yaw + yaw rate used: 455
HOLD_MASK = FOLLOW_MASK | IGNORE_YAW_RATE  # velocity (zero) + yaw: 2503
POSITION_HOLD_MASK = IGNORE_VEL | IGNORE_ACC | IGNORE_YAW_RATE  # position + yaw: 3064
BODY_NED, LOCAL_NED = 8, 1
TARGET = "SET_POSITION_TARGET_LOCAL_NED"
YAW_DEG = 30.0


def set_mode(path, custom: int, armed: bool = True) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        f.write(f"{custom} {ARMED if armed else 1}\n")
    os.replace(tmp, path)


def start_peer(tmp_path, peers, mode: int, armed: bool = True, hb_hz: float = 1.0,
               *extra: str):
    mode_file = tmp_path / "mode"
    set_mode(mode_file, mode, armed)
    port = free_udp_port()
    peer = Peer(tmp_path, "--udpin", f"127.0.0.1:{port}", "--attitude-hz", "50",
                "--yaw-deg", str(YAW_DEG), "--hb-hz", str(hb_hz), "--sysid", "3",
                "--mode-file", str(mode_file), *extra)
    peers.append(peer)
    return peer, port, mode_file


def inp(t: float, **kw) -> FollowInput:
    values = dict(t=t, line_ok=True, line_offset_m=0.05, line_angle_rad=0.05, speed_ok=True,
                  u=0.2, v=0.0, altitude_ok=True, altitude_m=1.0, image_usable=True,
                  heading_rad=math.radians(YAW_DEG), yaw_rate_rps=0.0)
    values.update(kw)
    return FollowInput(**values)


def drive(bridge, ctrl, seconds: float, fps: float = 30.0, **kw) -> None:
    """Run the controller like the service loop: one frame every 1/fps s."""
    end = time.monotonic() + seconds
    while (now := time.monotonic()) < end:
        bridge.submit_follow(ctrl.update(inp(now, **kw), bridge.follow_engaged()))
        time.sleep(1.0 / fps)


def targets(peer, t0=-math.inf, t1=math.inf):
    return [m for m in peer.messages(TARGET) if t0 <= m["mono"] <= t1]


def texts(peer):
    return [m["fields"]["text"] for m in peer.messages("STATUSTEXT")
            if m["fields"]["text"].startswith("follow:")]


def first_heartbeat(peer, custom: int, base: int, after: float, bridge, ctrl) -> float:
    """Time of the peer's first HEARTBEAT in that mode, the vision loop running meanwhile."""
    def sent():
        drive(bridge, ctrl, 0.05)
        return next((m["mono"] for m in peer.messages("SENT_HEARTBEAT")
                     if m["mono"] > after and m["fields"]["custom_mode"] == custom
                     and m["fields"]["base_mode"] == base), None)
    return wait_for(sent, 5.0, step=0.0)


@pytest.fixture
def follow_bridge():
    made = []

    def make(port):
        bridge = MavlinkBridge(MavlinkParams(), f"udpout:127.0.0.1:{port}",
                               follow_rate_hz=10.0, follow_command_timeout_s=0.3)
        bridge.start()
        made.append(bridge)
        return bridge, FollowController(FollowParams(enabled=True))

    yield make
    for b in made:
        b.close()


def test_guided_gets_body_velocity_at_10_hz_and_any_other_mode_stops_it(
        tmp_path, peers, follow_bridge):
    peer, port, mode_file = start_peer(tmp_path, peers, GUIDED)
    bridge, ctrl = follow_bridge(port)
    assert wait_for(bridge.follow_engaged, 5.0)
    assert wait_for(lambda: bridge.attitude_at(time.monotonic()), 5.0)
    t0 = time.monotonic()
    drive(bridge, ctrl, 3.0)
    msgs = targets(peer, t0 + 1.0, t0 + 3.0)
    assert len(msgs) / 2.0 >= 9.5  # >= 10 Hz within a message
    gaps = np.diff([m["mono"] for m in msgs])
    assert gaps.max() < 0.25  # far inside ArduSub's 3 s velocity timeout
    f = msgs[-1]["fields"]
    assert (f["target_system"], f["coordinate_frame"], f["type_mask"]) == (3, 8, FOLLOW_MASK)
    # line 5 cm to starboard and turning 3 deg to starboard: sway and yaw to starboard
    assert 0.05 < f["vx"] <= 0.3 and 0.0 < f["vy"] <= 0.2 and f["vz"] == pytest.approx(0.0)
    assert f["yaw_rate"] > 0.0
    assert math.degrees(f["yaw"]) == pytest.approx(YAW_DEG + math.degrees(YAW_LEAD_RAD),
                                                    abs=0.01)
    assert texts(peer) == ["follow: started (line in view)"]

    set_mode(mode_file, MANUAL)
    t_hb = first_heartbeat(peer, MANUAL, ARMED, time.monotonic(), bridge, ctrl)
    drive(bridge, ctrl, 1.5)
    assert t_hb is not None
    assert targets(peer, t_hb - 1.0, t_hb)  # was sending up to the mode change
    assert not targets(peer, t_hb + 0.05)  # and stopped within 50 ms of the HEARTBEAT
    assert wait_for(lambda: "follow: stopped (mode MANUAL)" in texts(peer), 2.0)

    set_mode(mode_file, GUIDED)
    t_hb = first_heartbeat(peer, GUIDED, ARMED, time.monotonic(), bridge, ctrl)
    drive(bridge, ctrl, 1.5)
    assert len(targets(peer, t_hb)) >= 9
    set_mode(mode_file, GUIDED, armed=False)
    t_hb = first_heartbeat(peer, GUIDED, 1, time.monotonic(), bridge, ctrl)
    drive(bridge, ctrl, 1.2)
    assert not targets(peer, t_hb + 0.05)
    assert texts(peer)[-2:] == ["follow: started (line in view)", "follow: stopped (disarmed)"]


def test_nothing_is_sent_in_the_pilots_modes(tmp_path, peers, follow_bridge):
    # STABILIZE, ALT_HOLD, AUTO, POSHOLD, MANUAL, SURFTRAK armed; GUIDED disarmed
    peer, port, mode_file = start_peer(tmp_path, peers, 0, hb_hz=5.0)
    bridge, ctrl = follow_bridge(port)
    for mode, armed in [(0, True), (2, True), (3, True), (16, True), (19, True),
                        (21, True), (GUIDED, False)]:
        set_mode(mode_file, mode, armed)
        first_heartbeat(peer, mode, ARMED if armed else 1, time.monotonic(), bridge, ctrl)
        drive(bridge, ctrl, 0.6)
    assert not targets(peer)
    assert not texts(peer)
    set_mode(mode_file, GUIDED)  # the peer and the bridge did talk: GUIDED is heard
    assert wait_for(lambda: (drive(bridge, ctrl, 0.2), targets(peer))[1], 5.0)


def test_line_lost_holds_after_half_a_second_murk_at_once_and_both_resume(
        tmp_path, peers, follow_bridge):
    peer, port, _ = start_peer(tmp_path, peers, GUIDED)
    bridge, ctrl = follow_bridge(port)
    assert wait_for(bridge.follow_engaged, 5.0)
    assert wait_for(lambda: bridge.attitude_at(time.monotonic()), 5.0)
    drive(bridge, ctrl, 2.0)
    t_lost = time.monotonic()
    drive(bridge, ctrl, 1.5, line_ok=False, line_offset_m=math.nan, line_angle_rad=math.nan,
          u=0.0)  # the vehicle has stopped: the hold sends exactly zero
    t_back = time.monotonic()
    drive(bridge, ctrl, 1.5)
    t_murk = time.monotonic()
    drive(bridge, ctrl, 1.0, image_usable=False, line_ok=False, speed_ok=False)
    t_clear = time.monotonic()
    drive(bridge, ctrl, 1.0)

    grace = targets(peer, t_lost + 0.05, t_lost + 0.45)
    assert grace and all(m["fields"]["type_mask"] == FOLLOW_MASK for m in grace)
    vx = [m["fields"]["vx"] for m in grace]
    assert vx[-1] < vx[0]  # braking toward zero while the line may come back
    held = targets(peer, t_lost + 0.5 + 0.3, t_back)
    assert len(held) >= 6
    for m in held:
        f = m["fields"]
        assert f["type_mask"] == HOLD_MASK
        assert (f["vx"], f["vy"], f["vz"]) == (0.0, 0.0, 0.0)
        assert math.degrees(f["yaw"]) == pytest.approx(YAW_DEG, abs=0.01)
    assert all(m["fields"]["type_mask"] == FOLLOW_MASK
               for m in targets(peer, t_back + 0.3, t_murk))
    murk = targets(peer, t_murk + 0.3, t_clear)
    assert murk and all(m["fields"]["type_mask"] == HOLD_MASK for m in murk)
    assert all(m["fields"]["type_mask"] == FOLLOW_MASK
               for m in targets(peer, t_clear + 0.3))
    assert texts(peer) == [
        "follow: started (line in view)", "follow: hold (line lost)",
        "follow: resumed (line in view)", "follow: hold (image unusable)",
        "follow: resumed (line in view)"]


def test_with_the_autopilots_position_a_hold_is_a_fixed_position_target(
        tmp_path, peers, follow_bridge):
    """The peer moves north at 0.3 m/s in its LOCAL_POSITION_NED; each hold holds the
    position of its first moment (MAV_FRAME_LOCAL_NED), which does not move with the
    vehicle, and following goes back to body velocities."""
    peer, port, _ = start_peer(tmp_path, peers, GUIDED, True, 1.0,
                               "--local-position-vn", "0.3")
    bridge, ctrl = follow_bridge(port)
    assert wait_for(bridge.follow_engaged, 5.0)
    assert wait_for(bridge.local_position, 5.0)
    drive(bridge, ctrl, 1.5)
    t_murk = time.monotonic()
    drive(bridge, ctrl, 1.5, image_usable=False, line_ok=False, speed_ok=False)
    t_clear = time.monotonic()
    drive(bridge, ctrl, 1.0)

    held = targets(peer, t_murk, t_clear + 0.05)
    held = [m["fields"] for m in held if m["fields"]["coordinate_frame"] == LOCAL_NED]
    assert len(held) >= 12  # 1.5 s at 10 Hz, the first within a tick of the murk
    sent = [(m["mono"], m["fields"]) for m in peer.messages("SENT_LOCAL_POSITION")]
    at_start = [f for t, f in sent if t <= t_murk + 0.15][-1]
    for f in held:
        assert f["type_mask"] == POSITION_HOLD_MASK
        assert (f["x"], f["y"], f["z"]) == pytest.approx(
            (at_start["x"], 2.0, 5.0), abs=0.3 * 0.15 + 1e-3)
        assert f["x"] == held[0]["x"]  # fixed, while the peer's position runs on
        assert math.degrees(f["yaw"]) == pytest.approx(YAW_DEG, abs=0.01)
    assert [f for t, f in sent if t <= t_clear][-1]["x"] - held[0]["x"] > 0.3
    after = targets(peer, t_clear + 0.3)
    assert after and all(m["fields"]["coordinate_frame"] == BODY_NED
                         and m["fields"]["type_mask"] == FOLLOW_MASK for m in after)


def test_a_stalled_vision_loop_becomes_a_hold_and_a_close_sends_zero(
        tmp_path, peers, follow_bridge):
    peer, port, _ = start_peer(tmp_path, peers, GUIDED)
    bridge, ctrl = follow_bridge(port)
    assert wait_for(bridge.follow_engaged, 5.0)
    drive(bridge, ctrl, 1.5)
    t_stall = time.monotonic()
    time.sleep(1.5)  # no more commands from the vision loop
    held = targets(peer, t_stall + 0.3 + 0.15)
    assert len(held) >= 6
    assert all(m["fields"]["type_mask"] & FOLLOW_MASK == FOLLOW_MASK
               and (m["fields"]["vx"], m["fields"]["vy"]) == (0.0, 0.0) for m in held)
    assert "follow: hold (vision stalled)" in texts(peer)
    t_close = time.monotonic()
    bridge.close()
    last = wait_for(lambda: targets(peer, t_close), 2.0)
    assert last and all(m["fields"]["vx"] == 0.0 for m in last)
    assert wait_for(lambda: texts(peer)[-1] == "follow: stopped (companion stopping)", 2.0)


def test_the_service_follows_in_guided_and_stops_the_vehicle_on_sigterm(tmp_path, peers):
    peer, port, _ = start_peer(tmp_path, peers, GUIDED)
    svc = ServiceProcess(tmp_path, "--source", "synthetic:clear", "--mavlink",
                         f"udpout:127.0.0.1:{port}", config="[follow]\nenabled = true\n")
    try:
        following = wait_for(lambda: [m for m in targets(peer)
                                      if m["fields"]["type_mask"] == FOLLOW_MASK], 60.0)
        assert following, svc.stderr
        time.sleep(2.0)
        t_term = time.monotonic()
        code, took = svc.stop(signal.SIGTERM)
    finally:
        if svc.proc.poll() is None:
            svc.stop(signal.SIGKILL)
    assert code == 0 and took < 3.0
    msgs = targets(peer)
    running = [m for m in msgs if m["mono"] < t_term]
    recent = [m["mono"] for m in running if m["mono"] > t_term - 2.0]
    assert len(recent) / 2.0 >= 10.0
    assert any(m["fields"]["vx"] > 0.05 for m in running)  # it did drive along the line
    after = [m for m in msgs if m["mono"] >= t_term]
    assert after and after[-1]["fields"]["vx"] == after[-1]["fields"]["vy"] == 0.0
    assert after[-1]["fields"]["type_mask"] == HOLD_MASK
    assert texts(peer)[0] == "follow: started (line in view)"
    assert wait_for(lambda: texts(peer)[-1] == "follow: stopped (companion stopping)", 2.0)
