"""`companion run` end to end: synthetic source, a pymavlink peer in another process,
a real NOTIFY_SOCKET, SIGTERM, and the tlog read back with mavlogdump.py."""

from __future__ import annotations

import signal
import time

import numpy as np
from mav_peer import Peer, free_udp_port, wait_for
from service_harness import NotifySocket, ServiceProcess, mavlogdump, tlog_records


def rate(msgs: list[dict], t0: float, t1: float, name: str | None = None) -> float:
    times = [m["mono"] for m in msgs if t0 <= m["mono"] <= t1
             and (name is None or m["fields"].get("name") == name)]
    return len(times) / (t1 - t0)


def test_run_sends_every_message_at_its_rate_and_notifies_systemd(tmp_path, peers):
    port = free_udp_port()
    peer = Peer(tmp_path, "--udpin", f"127.0.0.1:{port}", "--attitude-hz", "50",
                "--yaw-deg", "0")
    peers.append(peer)
    notify = NotifySocket(tmp_path)
    tlog = tmp_path / "run.tlog"
    svc = ServiceProcess(
        tmp_path, "--source", "synthetic:clear", "--mavlink", f"udpout:127.0.0.1:{port}",
        "--tlog", str(tlog),
        env={"NOTIFY_SOCKET": notify.path, "WATCHDOG_USEC": "1000000"},
        config="[service]\nstatus_interval_s = 1.0\n",
    )
    try:
        assert wait_for(lambda: notify.states("READY=1"), 30.0), svc.stderr
        ready_t = notify.states("READY=1")[0]
        while time.monotonic() < ready_t + 6.0:
            notify.drain()  # as systemd does: its queue holds only a few datagrams
            time.sleep(0.05)
        code, took = svc.stop(signal.SIGTERM)
    finally:
        svc.stop(signal.SIGKILL)
    assert code == 0 and took < 2.0, svc.stderr

    t0, t1 = ready_t + 1.5, ready_t + 5.5
    hb = [m for m in peer.messages("HEARTBEAT") if m["src"][1] == 197]
    assert 0.7 <= rate(hb, t0, t1) <= 1.5
    assert hb[-1]["fields"]["type"] == 18  # MAV_TYPE_ONBOARD_CONTROLLER
    vse = peer.messages("VISION_SPEED_ESTIMATE")
    assert 15.0 <= rate(vse, t0, t1) <= 21.0
    xs = np.array([m["fields"]["x"] for m in vse])
    assert 0.15 < np.median(xs) < 0.45  # surge of the clear scenario, yaw 0 -> north
    assert all(len(m["fields"]["covariance"]) == 9 for m in vse)
    vpd = peer.messages("VISION_POSITION_DELTA")
    assert 12.0 <= rate(vpd, t0, t1) <= 19.0
    gaps = np.diff([m["mono"] for m in vpd if t0 <= m["mono"] <= t1])
    assert gaps.max() < 0.2  # EKF3 needs body odometry at least every 200 ms
    ds = peer.messages("DISTANCE_SENSOR")
    assert 9.0 <= rate(ds, t0, t1) <= 11.0
    cm = np.array([m["fields"]["current_distance"] for m in ds])
    assert 55 <= np.median(cm) <= 105  # the clear scenario flies at 0.6-1.0 m
    assert all(m["fields"]["orientation"] == 25 for m in ds)
    assert all(m["fields"]["signal_quality"] >= 90 for m in ds[len(ds) // 2:])
    nvf = peer.messages("NAMED_VALUE_FLOAT")
    for name in ("LINE_OFS", "LINE_ANG", "LINE_OK"):
        assert 8.0 <= rate(nvf, t0, t1, name) <= 11.0, name

    ready = notify.states("READY=1")
    dogs = notify.states("WATCHDOG=1")
    assert len(ready) == 1 and dogs and dogs[0] >= ready[0]
    assert len([t for t in dogs if t0 <= t <= t1]) >= 6  # every 0.5 s
    assert notify.states("STATUS=status fps=")
    assert notify.states("STOPPING=1")
    assert "status fps=" in svc.stderr

    n = tlog_records(tlog)
    assert n > 200 and tlog.stat().st_size > 0
    lines = mavlogdump(tlog)
    assert len(lines) == n  # mavlogdump reads every record to the end
    kinds = {line.split(": ", 1)[1].split(" ", 1)[0] for line in lines}
    assert {"VISION_SPEED_ESTIMATE", "VISION_POSITION_DELTA", "DISTANCE_SENSOR",
            "NAMED_VALUE_FLOAT", "HEARTBEAT", "ATTITUDE"} <= kinds


def test_frozen_source_stops_the_watchdog(tmp_path, peers):
    port = free_udp_port()
    notify = NotifySocket(tmp_path)
    svc = ServiceProcess(
        tmp_path, "--source", "synthetic:clear?faults=freeze@2", "--mavlink",
        f"udpout:127.0.0.1:{port}",
        env={"NOTIFY_SOCKET": notify.path, "WATCHDOG_USEC": "1000000"},
    )
    try:
        assert wait_for(lambda: notify.states("READY=1"), 30.0), svc.stderr
        ready_t = notify.states("READY=1")[0]
        while time.monotonic() < ready_t + 7.0:
            notify.drain()
            time.sleep(0.05)
        dogs = notify.states("WATCHDOG=1")
    finally:
        code, took = svc.stop(signal.SIGTERM)
    assert any(t < ready_t + 1.5 for t in dogs)  # pinged while frames flowed
    last = max(dogs)
    assert time.monotonic() - last > 3.0, "the watchdog kept being pinged by a frozen source"
    assert took < 2.5


def test_bad_source_exits_2_and_is_named(tmp_path):
    svc = ServiceProcess(tmp_path, "--source", "/nonexistent/video.avi")
    code = svc.proc.wait(30)
    assert code == 2 and "/nonexistent/video.avi" in svc.stderr
