"""Faults and bad input injected into the running service (project issue 7).

Each test runs `companion run` in another process with a synthetic source, a pymavlink
peer (tests/mav_peer.py) in a third process over loopback, and injects one family of
faults: camera (companion.runtime.faults plan), link, autopilot reboot, bytes, configuration,
storage, process signals. Every wait has a deadline; every process is killed in teardown.
"""

from __future__ import annotations

import math
import os
import re
import signal
import socket
import statistics
import struct
import subprocess
import sys
import threading
import time
from itertools import pairwise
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


def status_lines(svc: ServiceProcess) -> list[str]:
    return [line for line in svc.stderr.splitlines() if "status fps=" in line]


def status_value(line: str, key: str) -> str:
    return re.search(rf"\b{key}=(\S+)", line).group(1)


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def rss_peak_kb(pid: int, seconds: float) -> int:
    """The largest VmRSS over ``seconds``: the allocator returns freed frames in bursts,
    so one reading can sit anywhere in a sawtooth of ~10 MB."""
    peak, end = 0, time.monotonic() + seconds
    while time.monotonic() < end:
        peak = max(peak, rss_kb(pid))
        time.sleep(0.05)
    return peak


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
CLOSED_BY = {"vanish": "camera lost", "repeat": "gate closed (frozen)"}  # else corrupt
IN_FLIGHT = 3  # estimates of frames taken before a fault that may still go out after it
RESUME_FRAMES = 10  # the gate reopens within this many frames after a fault's last one
VISION_HZ, DELTA_HZ = 20.0, 1.0 / 0.055  # the bridge's caps on the two

EVENT = re.compile(
    r"fault (?P<fault>\w+)@\S+ (?P<what>began|ended)(?: at t=(?P<t>[\d.]+) \((?:frame "
    r"(?P<frame>\d+)|no frame after frame (?P<after>-?\d+))\)|: acted from t=(?P<t1>[\d.]+) "
    r"to (?P<t2>[\d.]+) on (?:frames (?P<f1>\d+)-(?P<f2>\d+) \((?P<n>\d+)\)|\d+ reads))"
    r"|gate (?P<gate>open|closed) at (?:frame (?P<index>\d+)|no frame) \(t=(?P<gt>[\d.]+)\), "
    r"reset_counter (?P<rc>\d+), after (?P<frames>\d+) frames \w+(?:: (?P<state>.*))?"
    r"|status fps=.* dropped=(?P<dropped>\d+)")


def service_events(stderr: str) -> list[dict]:
    """The fault source's and the service's event lines, in the order they were logged."""
    out = []
    for line in stderr.splitlines():
        m = EVENT.search(line)
        if m:
            out.append({k: v for k, v in m.groupdict().items() if v is not None})
    return out


def fault_windows(events: list[dict]) -> list[dict]:
    """Each fault as the frames saw it: its first and last faulted time (t_a, t_b) and
    frame (i_a, i_b; none for a vanish: i_b = i_a - 1), and where its lines were logged."""
    faults = []
    for pos, e in enumerate(events):
        if e.get("what") == "began":
            i_a = int(e["frame"]) if "frame" in e else int(e["after"]) + 1
            faults.append({"kind": e["fault"], "begin": pos, "t_a": float(e["t"]),
                           "i_a": i_a, "i_b": i_a - 1, "n": 0})
        elif e.get("what") == "ended":
            f = faults[-1]
            assert f["kind"] == e["fault"] and float(e["t1"]) == f["t_a"], (f, e)
            f.update(end=pos, t_b=float(e["t2"]))
            if "f1" in e:
                f.update(i_b=int(e["f2"]), n=int(e["n"]))
    return faults


def gate_events(events: list[dict]) -> list[dict]:
    out = []
    for pos, e in enumerate(events):
        if "gate" in e:
            out.append({"pos": pos, "open": e["gate"] == "open", "t": float(e["gt"]),
                        "index": int(e.get("index", -1)), "rc": int(e["rc"]),
                        "frames": int(e["frames"]), "state": e.get("state", "")})
    return out


def dropped_between(events: list[dict], pos0: int, pos1: int) -> int:
    """Frames the capture dropped between two logged events (bounded by the status lines
    around them; the last known count if none follows)."""
    before = [int(e["dropped"]) for e in events[:pos0] if "dropped" in e] or [0]
    after = [int(e["dropped"]) for e in events[pos1:] if "dropped" in e]
    return (after[0] if after else 10**6) - before[-1]


def frame_t(m: dict) -> float:
    """The time of the frame a VISION_* message was made from (monotonic, s)."""
    return m["fields"]["usec" if m["type"] == "VISION_SPEED_ESTIMATE" else "time_usec"] * 1e-6


def delivered_spans(stderr: str, vse: list[dict], vpd: list[dict] = ()) -> list[dict]:
    """Each span the gate was open (from the service's gate lines, in frame times): the
    frames it took, and the VISION_SPEED_ESTIMATE / VISION_POSITION_DELTA of those frames."""
    gates = gate_events(service_events(stderr))
    stopped = int(re.search(r"stopped after (\d+) frames", stderr).group(1))
    out = []
    for g, h in pairwise([*gates, None]):
        if not g["open"]:
            continue
        t1 = h["t"] if h else math.inf
        mine = [m for m in vse if g["t"] - 1e-6 <= frame_t(m) < t1 - 1e-6]
        out.append({
            "t": g["t"], "rc": g["rc"],
            "taken": h["frames"] if h else stopped - sum(x["frames"] for x in gates),
            "span": (h["t"] if h else max((frame_t(m) for m in mine), default=g["t"])) - g["t"],
            "vse": len(mine),
            "vpd": len([m for m in vpd if g["t"] - 1e-6 <= frame_t(m) < t1 - 1e-6]),
            "reset_counters": [m["fields"]["reset_counter"] for m in mine],
        })
    return out


def test_camera_faults_close_the_gate_and_estimates_resume(tmp_path, procs):
    """Every window is read from events, not from the wall clock (a busy machine reads,
    processes and sends later, and fewer frames): the fault source logs the frames each
    fault corrupted (or the reads it failed), the service each opening and closing of the
    gate with the frame that caused it; each VISION_* message carries its frame's time."""
    port = free_udp_port()
    pr = peer(tmp_path, procs, port, "--attitude-hz", "50")
    plan = ",".join(f"{k}@{a:g}-{b:g}" for k, a, b in CAMERA_PLAN)
    svc = service(tmp_path, procs, "--source", f"synthetic:clear?faults={plan}",
                  "--mavlink", f"udpout:127.0.0.1:{port}",
                  config=STATUS + "frame_timeout_s = 0.5\nreopen_backoff_max_s = 0.5\n"
                  "[mavlink]\nheartbeat_rate_hz = 4.0\n")
    last = CAMERA_PLAN[-1][0]
    # until the last fault is over and the gate reopened after it (or a minute passed)
    done = wait_for(lambda: svc.proc.poll() is not None or re.search(
        rf"fault {last}@\S+ ended(?s:.*)gate open at frame", svc.stderr), 120.0, 0.2)
    assert done and svc.proc.poll() is None, svc.stderr[-3000:]
    sleep_until(time.monotonic() + 1.5, svc)  # estimates after the last fault
    stop_cleanly(svc)

    events = service_events(svc.stderr)
    faults, gates = fault_windows(events), gate_events(events)
    assert [f["kind"] for f in faults] == [k for k, _, _ in CAMERA_PLAN], faults
    assert all("end" in f for f in faults), faults
    vse, vpd = pr.messages("VISION_SPEED_ESTIMATE"), pr.messages("VISION_POSITION_DELTA")
    ds = pr.messages("DISTANCE_SENSOR")
    hb = [m for m in pr.messages("HEARTBEAT") if m["src"][1] == 197]

    # The gate never delivers a frame it closed on: no VISION_* from a frame taken between
    # a closing and the next opening (frame times, exact to the microsecond).
    closed_spans = [(g["t"], h["t"] if h else math.inf) for g, h in
                    pairwise([*gates, None]) if not g["open"]]
    for m in vse + vpd:
        t = frame_t(m)
        assert not any(a - 1e-6 <= t < b - 1e-6 for a, b in closed_spans), (m, closed_spans)

    hb_closed, hb_expected, skipped_min, skipped_max = 0, 0.0, 0, 0
    for k, f in enumerate(faults):
        kind, t_a, t_b, i_a, i_b = f["kind"], f["t_a"], f["t_b"], f["i_a"], f["i_b"]
        # nothing delivered from a faulted frame, and the gate did not open on one. (Gate
        # and fault are ordered by frame, not by line: the capture thread logs a fault
        # while the service may still be on an earlier frame.)
        assert not [g for g in gates if g["open"] and (i_a <= g["index"] <= i_b
                                                       or t_a <= g["t"] <= t_b)], kind
        before = [g for g in gates if g["t"] < t_a - 1e-6]
        if before and before[-1]["open"]:
            # open when the fault began: closed by the first faulted frame the service took
            # (the frames before it the capture dropped), or, for a vanish, once
            # frame_timeout_s passed without a frame
            close = gates[gates.index(before[-1]) + 1]
            assert not close["open"], (kind, close)
            if kind == "vanish":
                assert close["state"] == CLOSED_BY[kind] and close["t"] > t_a, (kind, close)
            if kind in CORRUPT:
                assert close["state"].startswith("gate closed (corrupt"), (kind, close)
            if kind == "repeat" and close["state"] != CLOSED_BY[kind]:
                # the first repeat the service took, after the capture dropped the frame
                # it repeats, is a true pair of images (frozen from the next one on)
                assert close["index"] <= i_a + 1 + dropped_between(
                    events, f["begin"], close["pos"]), (kind, close)
            elif kind != "vanish":
                assert i_a <= close["index"] <= i_b, (kind, close, f)
                assert close["index"] - i_a <= dropped_between(events, f["begin"],
                                                               close["pos"]), (kind, close)
        else:  # closed already (a busy machine's frames too far apart, or too few)
            close = before[-1] if before else None
        # reopened after the fault's last frame, within RESUME_FRAMES, before the next one
        reopen = next((g for g in gates if g["open"] and g["index"] > i_b
                       and g["t"] > t_b), None)
        assert reopen is not None, (kind, f)
        assert reopen["index"] - i_b <= RESUME_FRAMES, (kind, reopen, f)
        if k + 1 < len(faults):
            assert reopen["index"] < faults[k + 1]["i_a"], (kind, reopen)
        delivered_from = close["t"] if kind == "repeat" and close else t_a
        assert not [m for m in vse + vpd
                    if delivered_from - 1e-6 <= frame_t(m) <= t_b + 1e-6], (kind, f)
        # exactly one reset_counter step across the fault (a velocity that restarted)
        if close is not None:
            assert reopen["rc"] - close["rc"] == 1, (kind, close, reopen)
        first_vse = [m for m in vse if frame_t(m) >= reopen["t"] - 1e-6]
        assert first_vse and first_vse[0]["fields"]["reset_counter"] == reopen["rc"] % 256
        # DISTANCE_SENSOR and HEARTBEAT said "untrusted" from the fault's first effect they
        # show (up to IN_FLIGHT of earlier frames before it) to its last faulted frame
        resumed = first_vse[0]["mono"]
        for msgs, bad, name in ((ds, lambda m: m["fields"]["signal_quality"] != 1, "DS"),
                                (hb, lambda m: m["fields"]["system_status"] == MAV_STATE_ACTIVE,
                                 "HEARTBEAT")):
            after = [m for m in msgs if m["mono"] >= t_a and m["mono"] <= resumed]
            first = next((j for j, m in enumerate(after) if not bad(m)), None)
            assert first is not None, (kind, name, "never untrusted")
            if name == "DS":
                assert first <= IN_FLIGHT, (kind, first)
            late = [m for m in after[first:] if m["mono"] <= t_b and bad(m)]
            assert not late, (kind, name, late[:3])
            if name == "HEARTBEAT":
                closed_hb = [m for m in after[first:] if not bad(m)]
                hb_closed += len(closed_hb)
                hb_expected += 4.0 * (closed_hb[-1]["mono"] - after[first]["mono"])
        if kind in CORRUPT:  # the faulted frames the service took (and skipped)
            skipped_max += f["n"]
            c_index = close["index"] if close is not None else 0  # where the closure began
            skipped_min += reopen["frames"] - max(0, i_a - c_index) - (reopen["index"] - 1 - i_b)
    # HEARTBEAT (4 Hz) went on saying "not delivering" while the gate was closed
    assert hb_closed >= 0.5 * hb_expected, (hb_closed, hb_expected)

    # While open, the gate delivered every frame it took, up to the bridge's caps
    # (20 Hz, 18 Hz); each span from an opening to the next closing, in frame times.
    for span in delivered_spans(svc.stderr, vse, vpd):
        assert span["vse"] >= 0.6 * min(span["taken"], VISION_HZ * span["span"]) - 1, span
        assert span["vpd"] >= 0.5 * min(span["taken"], DELTA_HZ * span["span"]) - 1, span
        # no reset of the velocity was hidden from the EKF: the counter only steps up
        rcs = span["reset_counters"]
        assert rcs == sorted(rcs) and (not rcs or rcs[0] == span["rc"] % 256), span
    # and the estimates that resume are right: the clear scenario's surge is 0.15-0.45 m/s
    t0 = faults[0]["t_a"] - CAMERA_PLAN[0][1]
    bad = [(round(m["mono"] - t0, 2), round(m["fields"]["x"], 2)) for m in vse
           if not 0.0 < m["fields"]["x"] < 0.8]
    assert not bad, f"implausible surge sent (s since plan start, m/s): {bad}"

    lines = status_lines(svc)
    skipped = int(status_value(lines[-1], "skipped"))
    # skipped: the corrupted frames the service took, no more than the source corrupted
    assert max(skipped_min, len(CORRUPT)) <= skipped <= skipped_max, \
        (skipped_min, skipped, skipped_max)
    assert any(status_value(line, "camera") == "lost" for line in lines)
    assert status_value(lines[-1], "camera") == "ok"
    texts = {m["fields"]["text"] for m in pr.messages("STATUSTEXT")}
    assert "camera lost" in texts
    assert {"gate closed (corrupt: empty)", "gate closed (corrupt: dtype float32)"} <= texts
    assert "reopened" in svc.stderr


# --- link and autopilot --------------------------------------------------------------

def tlog_packets(path: Path) -> list[tuple[float, bytes]]:
    """(unix time, packet) of every complete record; stops at a torn last record."""
    data = path.read_bytes()
    out, i = [], 0
    while i + 8 + 12 <= len(data) and data[i + 8] == 0xFD:
        size = 12 + data[i + 9] + (13 if data[i + 10] & 0x01 else 0)
        if i + 8 + size > len(data):
            break
        out.append((struct.unpack(">Q", data[i:i + 8])[0] * 1e-6, data[i + 8:i + 8 + size]))
        i += 8 + size
    return out


def tlog_messages(path: Path) -> list[tuple[float, object]]:
    mav = mavlink2.MAVLink(None)
    mav.robust_parsing = True
    out = []
    for t, packet in tlog_packets(path):
        for m in mav.parse_buffer(packet) or []:
            out.append((t, m))
    return out


ATTITUDE_TIMEOUT_S = 0.2  # mavlink.attitude_timeout_s (default)


def unix_minus_monotonic() -> float:
    """CLOCK_REALTIME - CLOCK_MONOTONIC now (both system-wide): from the closest of a few
    readings, to well under a millisecond."""
    best = (math.inf, 0.0)
    for _ in range(20):
        m0, u, m1 = time.monotonic(), time.time(), time.monotonic()
        best = min(best, (m1 - m0, u - (m0 + m1) / 2))
    return best[1]


def test_udp_peer_gone_10s_returns_as_rebooted_autopilot_then_sigkill(tmp_path, procs):
    """Link gone 10 s, autopilot back with a reset boot time and no ATTITUDE stream."""
    port = free_udp_port()
    p1 = peer(tmp_path, procs, port, "--attitude-hz", "50", "--boot-ms-start", "5000000")
    tlog = tmp_path / "run.tlog"
    svc = service(tmp_path, procs, "--source", "synthetic:clear", "--mavlink",
                  f"udpout:127.0.0.1:{port}", "--tlog", str(tlog))
    assert wait_for(lambda: len(p1.messages("VISION_SPEED_ESTIMATE")) > 40, 40.0, 0.1), \
        svc.stderr[-3000:]
    rss_before = rss_peak_kb(svc.proc.pid, 2.0)
    p1.stop()
    gone_unix, gone = time.time(), time.monotonic()
    sleep_until(gone + 8.0, svc)
    rss_gone = rss_peak_kb(svc.proc.pid, 2.0)
    # the autopilot rebooted: boot time back near 0, ATTITUDE only once requested, yaw 90
    p2 = peer(tmp_path, procs, port, "--attitude-hz", "0", "--yaw-deg", "90", name="peer2")
    back = time.monotonic()
    assert wait_for(lambda: len(p2.messages("VISION_SPEED_ESTIMATE")) > 20, 15.0, 0.1), \
        svc.stderr[-3000:]
    rss_back = rss_peak_kb(svc.proc.pid, 1.0)
    assert svc.proc.poll() is None
    kill_unix = time.time()
    code, _ = svc.stop(signal.SIGKILL)
    assert code == -signal.SIGKILL

    # streams re-requested from the rebooted autopilot, and nothing sent before its ATTITUDE
    requests = [m for m in p2.messages("COMMAND_LONG")
                if m["fields"]["command"] == 511 and int(m["fields"]["param1"]) == 30]
    assert requests, "SET_MESSAGE_INTERVAL(ATTITUDE) not sent again after the reboot"
    vse2 = p2.messages("VISION_SPEED_ESTIMATE")
    assert vse2[0]["mono"] > requests[0]["mono"]
    assert vse2[0]["mono"] - back < 8.0
    for m in vse2:  # rotated with the new yaw (90 deg: surge 0.2-0.4 m/s points east)
        assert abs(m["fields"]["x"]) < 0.35 and 0.1 < m["fields"]["y"] < 0.8, m["fields"]
    # in the tlog: no VISION_SPEED_ESTIMATE while no ATTITUDE was fresh. From the events
    # the tlog holds: the first autopilot's last ATTITUDE and the rebooted one's first; a
    # speed sent in between is of a frame (its usec, monotonic) within attitude_timeout_s
    # of that last ATTITUDE's arrival, however late a busy machine sent it.
    msgs = tlog_messages(tlog)
    atts = [t for t, m in msgs if m.get_type() == "ATTITUDE"]
    last_att1 = max(t for t in atts if t < gone_unix + 1.0)  # p1 was gone by then
    first_att2 = min(t for t in atts if t > last_att1 + 1.0)
    off = unix_minus_monotonic()
    stale = [(round(t - last_att1, 3), round(m.usec * 1e-6 + off - last_att1, 3))
             for t, m in msgs if m.get_type() == "VISION_SPEED_ESTIMATE"
             and last_att1 < t < first_att2
             and m.usec * 1e-6 + off > last_att1 + ATTITUDE_TIMEOUT_S + 0.01]
    assert not stale, f"VISION_SPEED_ESTIMATE (sent, frame; s after the last ATTITUDE) " \
        f"while ATTITUDE was absent: {stale}"
    # the link kept its memory bounded while nobody listened
    assert rss_gone - rss_before < 8_000 and rss_back - rss_before < 10_000, \
        (rss_before, rss_gone, rss_back)
    lines = status_lines(svc)
    assert any(status_value(line, "link") == "down" for line in lines)
    assert status_value(lines[-1], "link") == "up"
    assert "heartbeat lost" in svc.stderr and "attitude history cleared" in svc.stderr
    assert "Traceback" not in svc.stderr
    # SIGKILL: the tlog is readable to the end and misses at most the last second
    n = tlog_records(tlog)
    assert len(mavlogdump(tlog)) == n
    assert tlog_packets(tlog)[-1][0] > kill_unix - 1.0


def pty_peer(tmp: Path, procs: list, link: Path, name: str) -> Peer:
    p = Peer(tmp, "--pty", "--attitude-hz", "50", "--duration", "300", name=name)
    procs.append(p)
    tmp_link = link.with_suffix(".new")
    tmp_link.unlink(missing_ok=True)
    tmp_link.symlink_to(p.address)
    os.replace(tmp_link, link)  # the device path the service uses now names the new pty
    return p


def test_serial_pty_closed_and_reopened(tmp_path, procs):
    device = tmp_path / "ttyAP"
    p1 = pty_peer(tmp_path, procs, device, "pty1")
    svc = service(tmp_path, procs, "--source", "synthetic:clear", "--mavlink",
                  f"{device},115200")
    assert wait_for(lambda: len(p1.messages("VISION_SPEED_ESTIMATE")) > 20, 40.0, 0.1), \
        svc.stderr[-3000:]
    p1.stop()  # the autopilot's end of the cable goes away
    sleep_until(time.monotonic() + 3.0, svc)
    p2 = pty_peer(tmp_path, procs, device, "pty2")
    back = time.monotonic()
    assert wait_for(lambda: len(p2.messages("VISION_SPEED_ESTIMATE")) > 20, 15.0, 0.1), \
        svc.stderr[-3000:]
    assert p2.messages("VISION_SPEED_ESTIMATE")[0]["mono"] - back < 6.0
    assert p2.messages("DISTANCE_SENSOR") and p2.messages("HEARTBEAT")
    stop_cleanly(svc)
    assert "link" in svc.stderr and "down" in svc.stderr


class TcpAutopilot:
    """A TCP server in the test: counts the MAVLink messages of each connection."""

    def __init__(self) -> None:
        self.port = 0
        self.conns: list[dict[str, int]] = []
        self.reading = threading.Event()
        self.reading.set()
        self._stop = threading.Event()
        self._conn: socket.socket | None = None
        self.listen()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def listen(self) -> None:
        self._srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._srv.bind(("127.0.0.1", self.port))
        self.port = self._srv.getsockname()[1]
        self._srv.listen(1)
        self._srv.settimeout(0.1)

    def unlisten(self) -> None:
        self._srv.close()

    def reset(self) -> None:
        """Abort the current connection with an RST."""
        conn, self._conn = self._conn, None
        if conn is not None:
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            conn.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            if self._conn is None:
                try:
                    conn, _ = self._srv.accept()
                except OSError:  # timeout, or not listening
                    time.sleep(0.05)
                    continue
                conn.settimeout(0.1)
                self._conn, counts = conn, {}
                mav = mavlink2.MAVLink(None)
                mav.robust_parsing = True
                self.conns.append(counts)
            if not self.reading.is_set():
                time.sleep(0.05)
                continue
            try:
                data = self._conn.recv(65536)
            except TimeoutError:
                continue
            except (OSError, AttributeError):
                self._conn = None
                continue
            if not data:
                self._conn = None
                continue
            for m in mav.parse_buffer(data) or []:
                counts[m.get_type()] = counts.get(m.get_type(), 0) + 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.reset()
        self._srv.close()


def test_tcp_reset_refused_and_stalled_reconnects_with_bounded_memory(tmp_path, procs):
    ap = TcpAutopilot()
    try:
        svc = service(tmp_path, procs, "--source", "synthetic:clear", "--mavlink",
                      f"tcp:127.0.0.1:{ap.port}")
        assert wait_for(lambda: ap.conns and ap.conns[0].get("DISTANCE_SENSOR", 0) > 10,
                        40.0, 0.1), svc.stderr[-3000:]
        rss0 = rss_peak_kb(svc.proc.pid, 2.0)  # peak to peak: see rss_peak_kb
        fps0 = statistics.median(float(status_value(line, "fps"))
                                 for line in status_lines(svc)[1:])
        ap.unlisten()
        ap.reset()  # connection reset by peer, and nobody listens for 3 s
        sleep_until(time.monotonic() + 3.0, svc)
        ap.listen()
        assert wait_for(lambda: len(ap.conns) >= 2 and ap.conns[1].get("DISTANCE_SENSOR", 0)
                        > 10, 10.0, 0.1), svc.stderr[-3000:]
        assert ap.conns[1].get("HEARTBEAT", 0) >= 1
        ap.reading.clear()  # the peer stops reading: the socket buffers fill up
        stalled_from = len(status_lines(svc))
        sleep_until(time.monotonic() + 2.0, svc)
        rss_stalled = rss_peak_kb(svc.proc.pid, 2.0)
        before = sum(ap.conns[-1].values())
        ap.reading.set()
        assert wait_for(lambda: sum(ap.conns[-1].values()) > before + 100, 10.0, 0.1)
        assert wait_for(lambda: ap.conns[-1].get("DISTANCE_SENSOR", 0) > 60, 10.0, 0.1)
        # The vision loop never waited on the socket: frames flowed through the stall as
        # before it (relative to the same run: this machine's speed is not the test's).
        stalled = [float(status_value(line, "fps")) for line in status_lines(svc)[stalled_from:]]
        assert stalled and min(stalled) > 0.4 * fps0, (fps0, stalled)
        stop_cleanly(svc)
    finally:
        ap.close()
    assert rss_stalled - rss0 < 8_000, (rss0, rss_stalled)
    assert "connection" in svc.stderr.lower()


# --- bytes ---------------------------------------------------------------------------

def packet(msg, seq: int = 0) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.seq = seq
    return bytes(msg.pack(mav))


HEARTBEAT = packet(mavlink2.MAVLink_heartbeat_message(12, 3, 0, 0, 4, 3))  # ArduSub
GCS_HEARTBEAT = packet(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
ATTITUDE = packet(mavlink2.MAVLink_attitude_message(1000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))

FLOOD = r"""
import os, random, socket, sys, time
port, seconds, rate = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
good = bytes.fromhex(sys.argv[4])
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
rnd = random.Random(7)
kinds = [good, good[:7], good[:-1] + bytes([good[-1] ^ 0xFF]), b"\xfd\xff" + os.urandom(300)]
t0 = time.monotonic(); sent = 0
while time.monotonic() - t0 < seconds:
    for _ in range(rate // 100):
        k = rnd.randrange(5)
        data = kinds[k] if k < 4 else os.urandom(rnd.randrange(1, 600))
        try:
            sock.sendto(data, ("127.0.0.1", port)); sent += 1
        except OSError:
            pass
    time.sleep(max(0.0, t0 + sent / rate - time.monotonic()))
print(sent, time.monotonic() - t0)
"""


def mavlink_like():
    """Byte strings near MAVLink: frames cut short or padded, bad CRCs, wrong lengths."""
    base = st.sampled_from([HEARTBEAT, ATTITUDE, GCS_HEARTBEAT])
    cut = st.tuples(base, st.integers(0, 40)).map(lambda t: t[0][:t[1]])
    padded = st.tuples(base, st.binary(min_size=1, max_size=400)).map(lambda t: t[0] + t[1])
    bad_crc = st.tuples(base, st.integers(1, 255)).map(
        lambda t: t[0][:-1] + bytes([t[0][-1] ^ t[1]]))
    bad_len = st.tuples(base, st.integers(0, 255)).map(
        lambda t: t[0][:1] + bytes([t[1]]) + t[0][2:])
    oversized = st.binary(min_size=0, max_size=300).map(lambda b: b"\xfd\xff\x00\x00" + b * 3)
    return st.one_of(st.binary(max_size=2000), cut, padded, bad_crc, bad_len, oversized,
                     st.lists(base, min_size=2, max_size=30).map(b"".join))


def test_garbage_bad_frames_and_a_flood_at_the_input_port(tmp_path, procs):
    port = free_udp_port()
    svc = service(tmp_path, procs, "--verbose", "--source", "synthetic:clear", "--mavlink",
                  f"udpin:127.0.0.1:{port}")
    wait_started(svc)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.2)

    @settings(max_examples=300, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(data=mavlink_like())
    def send(data: bytes) -> None:
        sock.sendto(data, ("127.0.0.1", port))
        assert svc.proc.poll() is None

    send()
    rss0, cpu0, t0 = rss_kb(svc.proc.pid), cpu_s(svc.proc.pid), time.monotonic()
    flood = subprocess.Popen([sys.executable, "-c", FLOOD, str(port), "3", "10000",
                              GCS_HEARTBEAT.hex()], stdout=subprocess.PIPE, text=True)
    procs.append(flood)
    out, _ = flood.communicate(timeout=30)
    cpu = (cpu_s(svc.proc.pid) - cpu0) / (time.monotonic() - t0)
    rss1 = rss_kb(svc.proc.pid)
    sent, took = out.split()
    assert int(sent) / float(took) > 7000  # the sender kept ~10 000 packets/s
    # still talking: an autopilot HEARTBEAT now gets the sensor's HEARTBEAT back
    got = set()
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and 197 not in got:
        sock.sendto(HEARTBEAT, ("127.0.0.1", port))
        try:
            data = sock.recv(65536)
        except TimeoutError:
            continue
        mav = mavlink2.MAVLink(None)
        got |= {m.get_srcComponent() for m in mav.parse_buffer(data) or []}
    sleep_until(time.monotonic() + 1.5, svc)  # one more status line after the flood
    stop_cleanly(svc)
    sock.close()
    assert 197 in got, "no answer after the flood"
    assert cpu < 1.6, f"service used {cpu:.2f} cores under the flood"
    assert rss1 - rss0 < 20_000, (rss0, rss1)
    last = status_lines(svc)[-1]
    counts = {k: int(v) for k, v in re.findall(r"'(parse_errors|bad_bytes)': (\d+)", last)}
    assert counts.get("parse_errors", 0) > 1000 and counts.get("bad_bytes", 0) > 10_000, last
    assert "ERROR" not in svc.stderr


# --- configuration -------------------------------------------------------------------

def _key_file(tmp: Path, mode: int) -> Path:
    f = tmp / f"key{mode:o}"
    f.write_text("a passphrase\n")
    f.chmod(mode)
    return f


CONFIG_CASES = {  # name: (config text, extra arguments, what the one line must name)
    "name_length": ('[mavlink]\nname_line_ok = "LINE_OK_FLAG"\n', [], "name_line_ok"),
    "name_ascii": ('[mavlink]\nname_line_angle = "WINKEL\u00b0"\n', [], "name_line_angle"),
    "vision_rate": ("[mavlink]\nvision_rate_hz = 5.0\n", [], "mavlink.vision_rate_hz"),
    "reconnect": ("[mavlink]\nreconnect_min_s = 5.0\nreconnect_max_s = 1.0\n", [],
                  "reconnect_min_s"),
    "tlog_total": ("[mavlink]\ntlog_max_bytes = 100000\ntlog_max_total_bytes = 20000\n", [],
                   "tlog_max_total_bytes"),
    "backoff": ("[service]\nreopen_backoff_min_s = 5.0\nreopen_backoff_max_s = 1.0\n", [],
                "reopen_backoff_max_s"),
    "no_port": ("", ["--mavlink", "udpout:127.0.0.1"], "udpout:127.0.0.1"),
    "tcp_port": ("", ["--mavlink", "tcp:localhost:http"], "tcp:localhost:http"),
    "baud": ("", ["--mavlink", "/dev/ttyACM0,fast"], "/dev/ttyACM0,fast"),
    "scenario": ("", ["--source", "synthetic:lagoon"], "lagoon"),
    "fault_kind": ("", ["--source", "synthetic:clear?faults=melt@1-2"], "melt@1-2"),
    "fault_times": ("", ["--source", "synthetic:clear?faults=black@5-2"], "black@5-2"),
    "fault_number": ("", ["--source", "synthetic:clear?faults=black@soon"], "black@soon"),
    "missing_file": (None, ["--config", "{tmp}/missing.toml"], "missing.toml"),
    "key_0644": ('[mavlink]\nsigning_key_file = "{key644}"\n', [], "{key644}"),
    "key_missing": ('[mavlink]\nsigning_key_file = "{tmp}/nokey"\n', [], "{tmp}/nokey"),
}


def test_bad_configuration_exits_2_with_one_line_naming_it(tmp_path):
    subs = {"tmp": str(tmp_path), "key644": str(_key_file(tmp_path, 0o644))}
    running = {}
    for name, (text, args, _) in CONFIG_CASES.items():
        cmd = [sys.executable, "-m", "companion", "run", "--source", "synthetic",
               "--mavlink", "udpout:127.0.0.1:9"]
        if text is not None:
            cfg = tmp_path / f"{name}.toml"
            cfg.write_text(text.format(**subs))
            cmd += ["--config", str(cfg)]
        cmd += [a.format(**subs) for a in args]
        running[name] = subprocess.Popen(cmd, stdout=subprocess.DEVNULL,
                                         stderr=subprocess.PIPE, text=True)
    failures = []
    try:
        for name, proc in running.items():
            try:
                _, err = proc.communicate(timeout=90)
            except subprocess.TimeoutExpired:
                proc.kill()
                _, err = proc.communicate()
            lines = err.strip().splitlines()
            named = CONFIG_CASES[name][2].format(**subs)
            if proc.returncode != 2 or len(lines) != 1 or named not in lines[0]:
                failures.append((name, proc.returncode, err[-500:]))
    finally:
        for proc in running.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)
    assert not failures, failures


# --- storage -------------------------------------------------------------------------

def test_full_disk_and_unwritable_directory_stop_logging_not_sensing(tmp_path, procs):
    port = free_udp_port()
    pr = peer(tmp_path, procs, port, "--attitude-hz", "50")
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    svc = service(tmp_path, procs, "--source", "synthetic:clear", "--mavlink",
                  f"udpout:127.0.0.1:{port}", "--tlog", "/dev/full",
                  "--record", str(blocker / "recordings"))
    assert wait_for(lambda: "tlog /dev/full disabled" in svc.stderr, 40.0, 0.1), \
        svc.stderr[-3000:]
    # sensing after the failures: until 20 speeds were sent (not a span of the clock)
    sent = wait_for(lambda: svc.proc.poll() is not None
                    or len(pr.messages("VISION_SPEED_ESTIMATE")) >= 20, 60.0, 0.1)
    assert sent, svc.stderr[-3000:]
    stop_cleanly(svc)
    errors = [line for line in svc.stderr.splitlines() if "ERROR" in line]
    assert len([e for e in errors if "tlog" in e]) == 1, errors
    assert "No space left on device" in errors[0] or "No space" in svc.stderr
    assert len([e for e in errors if "recording" in e and str(blocker) in e]) == 1, errors
    assert len(errors) == 2, errors
    # Sensing went on after logging stopped (both fail at their first write, at the
    # start): every frame the gate let through was sent, up to the bridge's caps,
    # whatever this machine's frame rate (the spans from the service's gate lines).
    vse, ds = pr.messages("VISION_SPEED_ESTIMATE"), pr.messages("DISTANCE_SENSOR")
    opens = delivered_spans(svc.stderr, vse)
    assert opens and sum(s["taken"] for s in opens) >= 20, opens
    for s in opens:
        assert s["vse"] >= 0.6 * min(s["taken"], VISION_HZ * s["span"]) - 1, s
    frames = int(re.search(r"stopped after (\d+) frames", svc.stderr).group(1))
    span = ds[-1]["mono"] - ds[0]["mono"]
    assert len(ds) >= 0.6 * min(frames, 10.0 * span) - 1, (len(ds), frames, span)
