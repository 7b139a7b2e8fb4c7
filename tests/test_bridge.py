"""The MAVLink bridge against a real pymavlink peer in another process (loopback only)."""

from __future__ import annotations

import logging
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from mav_peer import Peer, free_udp_port, wait_for
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion.types import Estimate
from mavlink_bridge import MavlinkBridge, MavlinkConfigError, MavlinkParams
from mavlink_bridge import messages as msgs
from mavlink_bridge.attitude import AttitudeHistory
from mavlink_bridge.tlog import TlogWriter

REPO = Path(__file__).resolve().parents[1]
MAVLOGDUMP = Path(sys.executable).parent / "mavlogdump.py"
COV_UV = np.diag([0.01, 0.04])
# These tests check the speed and body-odometry messages (the default sends the speed and
# the integrated position instead).
BOTH = {"send_speed_estimate": True, "send_position_delta": True}


def estimate(t: float, dt: float, **kw) -> Estimate:
    values = dict(index=0, t=t, dt=dt, u=0.30, v=0.0, altitude_m=0.85, cov_uv=COV_UV,
                  var_altitude=0.0004, speed_ok=True, altitude_ok=True, altitude_quality=95,
                  line_ok=True, line_offset_m=0.12, line_angle_rad=-0.2, supervisor_ok=True,
                  reset_counter=3, confidence=80)
    values.update(kw)
    return Estimate(**values)


def feed(bridge: MavlinkBridge, seconds: float, fps: float = 30.0, **kw):
    """Submit estimates at ``fps`` like the vision loop; (frame times, submit durations)."""
    times, durations = [], []
    t_prev = time.monotonic()
    end = t_prev + seconds
    while (t := time.monotonic()) < end:
        e = estimate(t, t - t_prev, **kw)
        s = time.perf_counter()
        bridge.submit(e)
        durations.append(time.perf_counter() - s)
        times.append(t)
        t_prev = t
        time.sleep(1.0 / fps)
    return times, durations


def mavlogdump(path: Path, types: str) -> Counter:
    out = subprocess.run([sys.executable, str(MAVLOGDUMP), "--types", types, str(path)],
                         capture_output=True, text=True, timeout=60, check=True).stdout
    return Counter(line.split(": ", 1)[1].split(" ", 1)[0] for line in out.splitlines()
                   if ": " in line)


def test_messages_fields_units_rates_and_tlog(tmp_path, peers):
    port = free_udp_port()
    # ATTITUDE does not stream until requested: the bridge must ask for it.
    peer = Peer(tmp_path, "--udpin", f"127.0.0.1:{port}", "--yaw-deg", "90", "--sysid", "7",
                "--hb-hz", "5")
    peers.append(peer)
    tlog = tmp_path / "run.tlog"
    bridge = MavlinkBridge(MavlinkParams(**BOTH), f"udpout:127.0.0.1:{port}",
                           tlog_path=tlog,
                           distance_limits_m=(0.2, 3.0))
    bridge.start()
    try:
        att = wait_for(lambda: bridge.attitude_at(time.monotonic()), 5.0)
        assert att is not None and att.yaw == pytest.approx(math.pi / 2, abs=1e-6)
        assert bridge.attitude_at(time.monotonic() - 30.0) is None  # stale
        bridge.set_health(True, "tracking")
        sent_t, _ = feed(bridge, 1.2)
        lost_from = time.monotonic()
        feed(bridge, 0.4, line_ok=False)
        time.sleep(0.2)
    finally:
        bridge.close()
    stats = bridge.stats()
    time.sleep(0.1)
    peer.stop()

    cmd = peer.messages("COMMAND_LONG")[0]["fields"]
    assert (cmd["command"], cmd["param1"], cmd["target_system"]) == (511, 30.0, 7)

    hbs = peer.messages("HEARTBEAT")
    assert all(h["fields"]["type"] == 18 and h["fields"]["autopilot"] == 8 for h in hbs)
    assert all(h["src"][1] == 197 for h in hbs) and hbs[-1]["src"][0] == 7  # autopilot's id
    assert hbs[-1]["fields"]["system_status"] == mavlink2.MAV_STATE_ACTIVE

    usecs = {round(t * 1e6) for t in sent_t}
    vse = peer.messages("VISION_SPEED_ESTIMATE")
    in_first = [m for m in vse if m["fields"]["usec"] in usecs]
    assert 15 <= len(in_first) <= 26  # 20 Hz cap over 1.2 s of 30 fps frames
    for m in in_first:
        f = m["fields"]
        assert m["magic"] == 253 and m["payload_len"] > 20  # MAVLink 2 with extensions
        assert (f["x"], f["y"], f["z"]) == pytest.approx((0.0, 0.30, 0.0), abs=1e-6)
        # yaw 90°: body x variance 0.01 becomes east's, body y's 0.04 north's; w: 0.3²
        assert f["covariance"] == pytest.approx([0.04, 0, 0, 0, 0.01, 0, 0, 0, 0.09], abs=1e-6)
        assert f["reset_counter"] == 3
    assert min(np.diff([m["fields"]["usec"] for m in vse])) >= 20_000  # ArduPilot's 20 ms

    # (feed() starts each run with dt = 0, so check within the first run)
    vpd = [m for m in peer.messages("VISION_POSITION_DELTA") if m["fields"]["time_usec"] in usecs]
    assert len(vpd) >= 12
    assert min(np.diff([m["mono"] for m in vpd])) > 0.045  # EKF3 drops odometry < 50 ms apart
    for prev, cur in zip(vpd, vpd[1:], strict=False):
        f = cur["fields"]
        assert f["time_usec"] - prev["fields"]["time_usec"] == pytest.approx(
            f["time_delta_usec"], abs=2)  # no displacement lost between two deltas
        dt = f["time_delta_usec"] * 1e-6
        assert f["position_delta"] == pytest.approx([0.30 * dt, 0.0, 0.0], abs=1e-6)
        assert f["angle_delta"] == pytest.approx([0, 0, 0], abs=1e-6)
        assert f["confidence"] == 80
        assert cur["mono"] - prev["mono"] < 0.2  # ArduPilot needs one every 200 ms

    ds = peer.messages("DISTANCE_SENSOR")
    assert len(ds) >= 10
    f = ds[0]["fields"]
    assert (f["current_distance"], f["orientation"], f["min_distance"], f["max_distance"]) == (
        85, 25, 20, 300)
    assert (f["type"], f["signal_quality"], f["covariance"]) == (0, 95, 4)

    nvf = peer.messages("NAMED_VALUE_FLOAT")
    named = {(m["fields"]["name"], round(m["fields"]["value"], 5)) for m in nvf
             if m["mono"] < lost_from}
    assert named == {("LINE_OFS", 0.12), ("LINE_ANG", -0.2), ("LINE_OK", 1.0), ("LINE_OK", 0.0)}
    zeros = [m for m in nvf if m["mono"] > lost_from and m["fields"]["name"] == "LINE_OK"
             and m["fields"]["value"] == 0.0]
    assert zeros and zeros[0]["mono"] - lost_from < 0.1  # the loss is told at once
    after = [m["fields"] for m in nvf if m["mono"] >= zeros[0]["mono"]]
    assert all(f["name"] == "LINE_OK" and f["value"] == 0.0 for f in after)

    # Everything sent and received is in the tlog, readable by mavlogdump.
    dumped = mavlogdump(tlog, "VISION_SPEED_ESTIMATE,DISTANCE_SENSOR,NAMED_VALUE_FLOAT,ATTITUDE")
    for kind in ("VISION_SPEED_ESTIMATE", "DISTANCE_SENSOR", "NAMED_VALUE_FLOAT"):
        assert dumped[kind] == stats["sent"][kind] == len(peer.messages(kind))
    assert dumped["ATTITUDE"] == stats["received"]["ATTITUDE"] > 10


def test_serial_over_pty_and_unwritable_tlog(tmp_path, peers, caplog):
    peer = Peer(tmp_path, "--pty", "--yaw-deg", "45", "--attitude-hz", "25")
    peers.append(peer)
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("")
    bridge = MavlinkBridge(MavlinkParams(**BOTH), f"{peer.address},115200",
                           tlog_path=blocker / "x.tlog")
    with caplog.at_level(logging.ERROR, logger="mavlink_bridge"):
        bridge.start()
        try:
            att = wait_for(lambda: bridge.attitude_at(time.monotonic()), 5.0)
            assert att is not None and att.yaw == pytest.approx(math.radians(45), abs=1e-6)
            feed(bridge, 0.6)
            assert wait_for(lambda: peer.messages("VISION_SPEED_ESTIMATE"), 2.0)
        finally:
            bridge.close()
    f = peer.messages("VISION_SPEED_ESTIMATE")[-1]["fields"]
    s = 0.30 / math.sqrt(2.0)
    assert (f["x"], f["y"]) == pytest.approx((s, s), abs=1e-6)
    assert peer.messages("DISTANCE_SENSOR") and peer.messages("HEARTBEAT")
    stats = bridge.stats()
    assert stats["tlog"]["enabled"] is False
    assert len([r for r in caplog.records if "tlog" in r.getMessage()]) == 1


def test_peer_restart_resumes_and_submit_never_waits(tmp_path, peers, caplog):
    port = free_udp_port()
    args = ("--udpin", f"127.0.0.1:{port}", "--attitude-hz", "25", "--hb-hz", "5")
    peer = Peer(tmp_path, *args, name="first")
    peers.append(peer)
    params = MavlinkParams(**BOTH, heartbeat_timeout_s=1.0)
    bridge = MavlinkBridge(params, f"udpout:127.0.0.1:{port}")
    bridge.start()
    try:
        assert wait_for(lambda: bridge.attitude_at(time.monotonic()), 5.0)
        feed(bridge, 0.3)
        assert wait_for(lambda: peer.messages("VISION_SPEED_ESTIMATE"), 2.0)
        peer.stop()
        with caplog.at_level(logging.INFO, logger="mavlink_bridge"):
            _, durations = feed(bridge, 1.5)
            assert max(durations) < 0.008 and float(np.median(durations)) < 0.0005
            assert bridge.attitude_at(time.monotonic()) is None  # nothing fresh: not sent
            assert bridge.stats()["link_errors"] >= 1
            restarted = time.monotonic()
            again = Peer(tmp_path, *args, name="second")
            peers.append(again)
            first = None
            while time.monotonic() - restarted < 4.0 and first is None:
                feed(bridge, 0.1)
                got = again.messages("VISION_SPEED_ESTIMATE")
                first = got[0]["mono"] if got else None
        assert first is not None and first - restarted < 2.0
    finally:
        bridge.close()
    stats = bridge.stats()
    assert stats["link_up"] is False  # closed
    downs = [r for r in caplog.records if "down" in r.getMessage()]
    assert len(downs) == 1  # logged once per outage, not per message


def test_garbage_and_truncated_packets_are_counted(tmp_path):
    port = free_udp_port()
    bridge = MavlinkBridge(MavlinkParams(**BOTH), f"udpin:127.0.0.1:{port}")
    bridge.start()
    assert wait_for(lambda: bridge.stats()["link_open"], 3.0)  # bound before we send
    ap = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = msgs.mavlink2.MAVLink_heartbeat_message(12, 3, 0, 0, 4, 3).pack(ap)
    att = msgs.mavlink2.MAVLink_attitude_message(1000, 0, 0, 1.0, 0, 0, 0).pack(ap)
    rng = np.random.default_rng(0)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for _ in range(20):
                s.sendto(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8)
                         .tobytes(), ("127.0.0.1", port))
            s.sendto(hb[:7], ("127.0.0.1", port))  # truncated
            s.sendto(hb[:-1] + bytes([hb[-1] ^ 0xFF]), ("127.0.0.1", port))  # bad CRC
            s.sendto(b"\xfd" + bytes(5), ("127.0.0.1", port))
            s.sendto(hb + att, ("127.0.0.1", port))
            assert wait_for(lambda: bridge.stats()["received"].get("ATTITUDE"), 3.0)
            s.settimeout(3.0)
            reply = s.recv(300)  # the bridge still talks to us
    finally:
        bridge.close()
    st = bridge.stats()
    assert st["received"]["HEARTBEAT"] == 1 and st["parse_errors"] >= 3
    assert st["bad_bytes"] > 1000
    assert mavlink2.MAVLink(None).parse_buffer(reply)[0].get_type() in ("HEARTBEAT",
                                                                        "STATUSTEXT")


def test_tcp_client_reconnects_after_reset():
    server = socket.create_server(("127.0.0.1", 0))
    server.settimeout(5.0)
    port = server.getsockname()[1]
    bridge = MavlinkBridge(MavlinkParams(**BOTH, heartbeat_rate_hz=10.0),
                           f"tcp:127.0.0.1:{port}")
    bridge.start()
    try:
        for _ in range(2):
            conn, _ = server.accept()
            conn.settimeout(3.0)
            parser = mavlink2.MAVLink(None)
            got = []
            while not got:
                got = [m for m in parser.parse_buffer(conn.recv(1000)) or []
                       if m.get_type() == "HEARTBEAT"]
            assert got[0].type == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\0\0\0\0\0\0\0")
            conn.close()  # RST: the bridge must notice and connect again
    finally:
        bridge.close()
        server.close()
    assert bridge.stats()["reconnects"] >= 1


BRIDGE_CHILD = """
import sys, time
import numpy as np
from companion.types import Estimate
from mavlink_bridge import MavlinkBridge, MavlinkParams
p = MavlinkParams(send_speed_estimate=True, send_position_delta=True)
b = MavlinkBridge(p, sys.argv[1], tlog_path=sys.argv[2])
b.start()
tp = time.monotonic()
while True:
    t = time.monotonic()
    b.submit(Estimate(0, t, t - tp, 0.3, 0.0, 0.85, np.eye(2) * 0.01, 1e-4, True, True, 95,
                      True, 0.1, 0.0, True, 0, 80))
    tp = t
    time.sleep(1 / 30)
"""


def test_tlog_readable_after_sigkill(tmp_path, peers):
    port = free_udp_port()
    peer = Peer(tmp_path, "--udpin", f"127.0.0.1:{port}", "--attitude-hz", "25")
    peers.append(peer)
    tlog = tmp_path / "killed.tlog"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    child = subprocess.Popen([sys.executable, "-c", BRIDGE_CHILD, f"udpout:127.0.0.1:{port}",
                              str(tlog)], cwd=REPO, env=env)
    try:
        assert wait_for(lambda: len(peer.messages("VISION_SPEED_ESTIMATE")) >= 30, 10.0)
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(5)
    time.sleep(0.1)
    dumped = mavlogdump(tlog, "VISION_SPEED_ESTIMATE,DISTANCE_SENSOR,NAMED_VALUE_FLOAT")
    for kind, rate in (("VISION_SPEED_ESTIMATE", 20), ("DISTANCE_SENSOR", 10),
                       ("NAMED_VALUE_FLOAT", 30)):
        received = len(peer.messages(kind))
        assert received > 0
        assert received - rate * 0.6 <= dumped[kind] <= received  # at most ~0.5 s lost


def test_signing_refuses_open_key_file_and_ignores_unsigned(tmp_path, peers):
    key = bytes(range(32))
    loose = tmp_path / "loose.key"
    loose.write_bytes(key)
    loose.chmod(0o644)
    with pytest.raises(MavlinkConfigError, match=str(loose)):
        MavlinkBridge(MavlinkParams(signing_key_file=str(loose)), "udpout:127.0.0.1:9")
    keyfile = tmp_path / "signing.key"
    keyfile.write_text(key.hex() + "\n")
    keyfile.chmod(0o600)
    port = free_udp_port()
    unsigned = Peer(tmp_path, "--udpin", f"127.0.0.1:{port}", "--attitude-hz", "25",
                    "--hb-hz", "5", name="unsigned")
    peers.append(unsigned)
    bridge = MavlinkBridge(MavlinkParams(**BOTH, signing_key_file=str(keyfile)),
                           f"udpout:127.0.0.1:{port}")
    bridge.start()
    try:
        assert wait_for(lambda: bridge.stats().get("signature_rejected", 0) > 10, 3.0)
        assert bridge.stats()["received"] == {} and bridge.attitude_at(time.monotonic()) is None
        unsigned.stop()
        signed = Peer(tmp_path, "--udpin", f"127.0.0.1:{port}", "--attitude-hz", "25",
                      "--hb-hz", "5", "--signing-key-hex", key.hex(), name="signed")
        peers.append(signed)
        assert wait_for(lambda: bridge.attitude_at(time.monotonic()), 5.0)
    finally:
        bridge.close()
    out = signed.messages()
    assert out and all(m["signed_flag"] and m["verified"] for m in out)


# --- pure parts -------------------------------------------------------------------------


def test_distance_sensor_bad_reading_is_quality_one_never_zero():
    bad = estimate(1.0, 0.03, altitude_ok=False, altitude_quality=0)
    m = msgs.distance_sensor(bad, 10, (20, 300), 25)
    assert (m.signal_quality, m.current_distance) == (1, 85)
    m = msgs.distance_sensor(estimate(1.0, 0.03, altitude_m=math.nan, altitude_ok=False,
                                      var_altitude=math.nan), 10, (20, 300), 25)
    assert (m.signal_quality, m.current_distance, m.covariance) == (1, 301, 255)


def test_position_delta_rotates_into_current_body_frame():
    """Yawing 90° while moving forward: the earlier displacement is expressed in the new frame."""
    yaw = {1.0: 0.0, 2.0: math.pi / 2}

    def att(t):
        from companion.types import Attitude
        return Attitude(t, 0.0, 0.0, yaw.get(round(t, 6), 0.0), 0.0, 0.0, 0.0)

    acc = msgs.PositionDelta()
    acc.add(estimate(1.0, 1.0), att)  # start of the interval at t=0, yaw 0
    acc.add(estimate(2.0, 1.0), att)
    m = acc.take()
    # first 0.3 m forward at yaw 0 lies on the new frame's -y (port) side
    assert m.position_delta == pytest.approx([0.3, -0.3, 0.0], abs=1e-6)
    assert m.angle_delta == pytest.approx([0.0, 0.0, math.pi / 2], abs=1e-6)
    assert m.time_delta_usec == 2_000_000
    acc.add(estimate(2.1, 0.1, speed_ok=False), att)
    assert not acc.ready()


def test_attitude_history_interpolates_maps_clock_and_detects_reboot():
    h = AttitudeHistory()
    # arrivals jitter by up to 8 ms; the smallest delay (2 ms) defines the clock offset
    yaws = [3.10, 3.12, 3.14, 3.16 - 2 * math.pi, 3.18 - 2 * math.pi]  # crosses ±π
    for k, jitter in enumerate([0.002, 0.008, 0.004, 0.002, 0.006]):
        h.add(1000 + 20 * k, 50.0 + 0.02 * k + jitter, (0.0, 0.01 * k, yaws[k]), (0, 0, 1))
    assert h.offset() == pytest.approx(49.002)
    a = h.at(49.002 + 1.05, timeout=0.1)  # halfway between samples 2 and 3
    assert a.yaw == pytest.approx(3.15 - 2 * math.pi, abs=1e-9)
    assert a.pitch == pytest.approx(0.025, abs=1e-9) and a.r == pytest.approx(1.0)
    assert h.at(49.002 + 1.5, timeout=0.1) is None  # stale
    assert h.add(200, 60.0, (0, 0, 0), (0, 0, 0)) is True  # time_boot_ms went backwards
    assert h.at(49.002 + 1.05, timeout=0.1) is None


def test_tlog_rotation_cap_and_disk_full(tmp_path, caplog):
    ap = mavlink2.MAVLink(None, srcSystem=1, srcComponent=197)
    pkt = msgs.named_value(1, "LINE_OK", 1.0).pack(ap)
    w = TlogWriter(tmp_path / "r.tlog", max_bytes=10_000, max_total_bytes=30_000)
    for _ in range(3000):
        w.write(pkt)
    w.close()
    parts = sorted(tmp_path.glob("r*.tlog"))
    assert tmp_path / "r.1.tlog" in parts and sum(p.stat().st_size for p in parts) <= 30_000
    assert all(p.stat().st_size <= 10_000 for p in parts)
    assert mavlogdump(tmp_path / "r.1.tlog", "NAMED_VALUE_FLOAT")["NAMED_VALUE_FLOAT"] == (
        (tmp_path / "r.1.tlog").stat().st_size // (8 + len(pkt)))
    full = TlogWriter("/dev/full", 10**6, 10**7)
    with caplog.at_level(logging.ERROR, logger="mavlink_bridge"):
        for _ in range(3000):
            full.write(pkt)  # never raises
        full.close()
    assert full.enabled is False and len(caplog.records) == 1
