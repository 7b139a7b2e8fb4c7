"""Faults and bad input injected into the running service (project issue 7).

Each test runs `companion run` in another process with a synthetic source, a pymavlink
peer (tests/mav_peer.py) in a third process over loopback, and injects one family of
faults: camera (companion.faults plan), link, autopilot reboot, bytes, configuration,
storage, process signals. Every wait has a deadline; every process is killed in teardown.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mav_peer import Peer, free_udp_port, wait_for
from service_harness import NotifySocket, ServiceProcess, mavlogdump, tlog_records

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

MAV_STATE_ACTIVE = 4
STATUS = "[service]\nstatus_interval_s = 1.0\n"


@pytest.fixture
def procs():
    """Everything a test starts (services, peers, senders): killed in teardown."""
    started: list = []
    yield started
    for p in reversed(started):
        if isinstance(p, ServiceProcess):
            p.stop(signal.SIGKILL, timeout=5)
        elif isinstance(p, Peer):
            p.stop()
        else:
            if p.poll() is None:
                p.kill()
            p.wait(5)


def peer(tmp: Path, procs: list, port: int, *args: str, name: str = "peer") -> Peer:
    p = Peer(tmp, "--udpin", f"127.0.0.1:{port}", "--duration", "300", *args, name=name)
    procs.append(p)
    return p


def service(tmp: Path, procs: list, *args: str, config: str = STATUS, **kw) -> ServiceProcess:
    s = ServiceProcess(tmp, *args, config=config, **kw)
    procs.append(s)
    return s


def stop_cleanly(svc: ServiceProcess) -> None:
    """SIGTERM: a clean exit (code 0) within 2 s, and no traceback ever."""
    assert svc.proc.poll() is None, f"the service exited by itself:\n{svc.stderr[-3000:]}"
    code, took = svc.stop(signal.SIGTERM)
    assert code == 0 and took < 2.0, (code, took, svc.stderr[-3000:])
    assert "Traceback" not in svc.stderr, svc.stderr[-3000:]


def between(msgs: list[dict], t0: float, t1: float) -> list[dict]:
    return [m for m in msgs if t0 <= m["mono"] <= t1]


def status_lines(svc: ServiceProcess) -> list[str]:
    return [line for line in svc.stderr.splitlines() if "status fps=" in line]


def status_value(line: str, key: str) -> str:
    return re.search(rf"\b{key}=(\S+)", line).group(1)


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def sleep_until(t: float, svc: ServiceProcess, notify: NotifySocket | None = None) -> None:
    while time.monotonic() < t:
        assert svc.proc.poll() is None, svc.stderr[-3000:]
        if notify is not None:
            notify.drain()
        time.sleep(0.05)


def wait_started(svc: ServiceProcess, peer_: Peer | None = None, kind: str = "HEARTBEAT",
                 timeout: float = 40.0) -> None:
    """Until the first status line (and, with a peer, a first ``kind`` at it)."""
    ok = wait_for(lambda: svc.proc.poll() is not None or (
        status_lines(svc) and (peer_ is None or peer_.messages(kind))), timeout, 0.1)
    assert ok and svc.proc.poll() is None, svc.stderr[-3000:]


# --- camera --------------------------------------------------------------------------

# (kind, start, end) in seconds since the source opened; 1.5 s between windows to recover
CAMERA_PLAN = [
    ("vanish", 3.0, 5.0), ("empty", 7.0, 8.0), ("truncated", 9.5, 10.5),
    ("wrongsize", 12.0, 13.0), ("grey", 14.5, 15.5), ("float", 17.0, 18.0),
    ("black", 19.5, 20.5), ("white", 22.0, 23.0), ("repeat", 24.5, 25.5),
]
CORRUPT = {"empty", "truncated", "wrongsize", "grey", "float", "black", "white"}
IN_FLIGHT_S = 0.15  # a frame captured just before a window may still go out
RESUME_S = 1.2  # the gate reopens within this after a window ends (reopen: + backoff)


def test_camera_faults_close_the_gate_and_estimates_resume(tmp_path, procs):
    port = free_udp_port()
    pr = peer(tmp_path, procs, port, "--attitude-hz", "50")
    plan = ",".join(f"{k}@{a:g}-{b:g}" for k, a, b in CAMERA_PLAN)
    svc = service(tmp_path, procs, "--source", f"synthetic:clear?faults={plan}",
                  "--mavlink", f"udpout:127.0.0.1:{port}",
                  config=STATUS + "frame_timeout_s = 0.5\nreopen_backoff_max_s = 0.5\n")
    armed = wait_for(lambda: re.search(r"fault plan armed at monotonic ([\d.]+)", svc.stderr),
                     40.0, 0.1)
    assert armed, svc.stderr[-3000:]
    t0 = float(armed.group(1))
    end = t0 + CAMERA_PLAN[-1][2] + 2.0
    sleep_until(end, svc)
    assert svc.proc.poll() is None, "the process exited during the faults"
    stop_cleanly(svc)

    vse, vpd = pr.messages("VISION_SPEED_ESTIMATE"), pr.messages("VISION_POSITION_DELTA")
    ds = pr.messages("DISTANCE_SENSOR")
    hb = [m for m in pr.messages("HEARTBEAT") if m["src"][1] == 197]
    hb_in_windows = 0
    resets = []
    ok_before = t0 + 1.5  # the gate is open 1.5 s after the source opened
    for kind, a, b in CAMERA_PLAN:
        wa, wb = t0 + a + IN_FLIGHT_S, t0 + b
        # the gate was open and delivering before the window, with one reset_counter
        gap = between(vse, ok_before, t0 + a)
        assert len(gap) >= 10, (kind, len(gap))
        assert len(between(vpd, ok_before, t0 + a)) >= 8, kind
        resets.append({m["fields"]["reset_counter"] for m in gap})
        # closed while the fault lasts
        assert not between(vse, wa, wb), kind
        assert not between(vpd, wa, wb), kind
        assert all(m["fields"]["signal_quality"] == 1 for m in between(ds, wa, wb)), kind
        if kind == "vanish":  # no frame: "lost" once frame_timeout_s has passed
            wa += 0.5
        in_window = between(hb, wa, wb)
        hb_in_windows += len(in_window)
        assert all(m["fields"]["system_status"] != MAV_STATE_ACTIVE for m in in_window), kind
        ok_before = t0 + b + RESUME_S
    gap = between(vse, ok_before, end)
    assert len(gap) >= 10
    resets.append({m["fields"]["reset_counter"] for m in gap})
    assert hb_in_windows >= 6  # HEARTBEAT said "not delivering" during the windows
    # one reset_counter per stretch of delivery, exactly one more after each gap
    assert all(len(r) == 1 for r in resets), resets
    values = [r.pop() for r in resets]
    assert values == list(range(values[0], values[0] + len(values))), values

    lines = status_lines(svc)
    skipped = int(status_value(lines[-1], "skipped"))
    corrupt_s = sum(b - a for k, a, b in CAMERA_PLAN if k in CORRUPT)
    assert 0.6 * 30 * corrupt_s <= skipped <= 30 * corrupt_s + 5, skipped
    assert any(status_value(line, "camera") == "lost" for line in lines)
    assert status_value(lines[-1], "camera") == "ok"
    texts = {m["fields"]["text"] for m in pr.messages("STATUSTEXT")}
    assert "camera lost" in texts
    assert {"gate closed (corrupt: empty)", "gate closed (corrupt: dtype float32)"} <= texts
    assert "reopened" in svc.stderr
