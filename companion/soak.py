"""Soak test: run the service for a long time and watch for leaks, drift and exceptions.

``python -m companion.soak --minutes M [--source S] [--out FILE]`` runs ``companion run
--fast`` on a synthetic scene or a video file (looped) in a subprocess, against a small
autopilot peer (HEARTBEAT, ATTITUDE, SIM_STATE over loopback UDP) in this process, and samples its
resident memory (VmRSS, and RssAnon: the heap), open descriptors, frames/s and CPU time per
frame. After a warm-up (a fifth of the run, at least 10 s) it passes when the heap and the
descriptors do not grow (``--max-growth``; descriptors at most +2; file pages mapped in
late are no leak), VmRSS stays within ``--max-rss-mb``, the
least CPU time per frame of the second half stays within ``--max-drift`` of the first half's
(CPU, not wall time: on a shared machine frames/s measure the neighbours too), and the service
stays alive, logs no Traceback or ERROR and navigation messages keep arriving at the
peer. Exit status 0 on PASS, 1 otherwise.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

STATUS_INTERVAL_S = 1.0


@dataclass
class Sample:
    t: float  # seconds since the service started
    rss_kb: int
    fds: int
    fps: float  # mean of the status lines since the previous sample
    cpu_ms_per_frame: float
    nav: int  # navigation messages received by the peer since the previous sample
    anon_kb: int = 0  # RssAnon: the heap; VmRSS also holds mapped files (textures, libraries)


NAVIGATION = ("VISION_POSITION_ESTIMATE", "VISION_POSITION_DELTA")


class Peer(threading.Thread):
    """A minimal ArduSub SITL on loopback UDP: HEARTBEAT, ATTITUDE and SIM_STATE (a
    simulator shows itself by it; a synthetic or file source feeds nothing else) to whoever
    talks to it."""

    def __init__(self) -> None:
        super().__init__(name="soak-peer", daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.01)
        self.port = self.sock.getsockname()[1]
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.received: dict[str, int] = {}
        self.stop = threading.Event()

    def navigation(self) -> int:
        """Navigation messages received so far: VISION_POSITION_ESTIMATE (the default set)
        or VISION_POSITION_DELTA (body odometry)."""
        return sum(self.received.get(k, 0) for k in NAVIGATION)

    def run(self) -> None:
        t0 = time.monotonic()
        next_hb = next_att = next_sim = t0
        peer = None
        while not self.stop.is_set():
            try:
                data, peer = self.sock.recvfrom(65536)
                for m in self.mav.parse_buffer(data) or []:
                    self.received[m.get_type()] = self.received.get(m.get_type(), 0) + 1
            except TimeoutError:
                pass
            now = time.monotonic()
            if peer is None:
                continue
            out = []
            if now >= next_hb:
                next_hb += 1.0
                out.append(mavlink2.MAVLink_heartbeat_message(
                    mavlink2.MAV_TYPE_SUBMARINE, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                    mavlink2.MAV_STATE_ACTIVE, 3))
            if now >= next_att:
                next_att = max(next_att + 0.02, now)
                out.append(mavlink2.MAVLink_attitude_message(
                    int((now - t0) * 1000), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
            if now >= next_sim:
                next_sim = max(next_sim + 0.2, now)
                out.append(mavlink2.MAVLink_sim_state_message(
                    1, 0, 0, 0, 0, 0, 0, 0, 0, -9.81, 0, 0, 0, 0, 0, -2.0, 0, 0, 0, 0, 0, 0, 0))
            for msg in out:
                try:
                    self.sock.sendto(msg.pack(self.mav), peer)
                except OSError:
                    pass


def stop(proc: subprocess.Popen, peer: Peer) -> None:
    """SIGTERM the service (SIGKILL after 10 s), then stop the peer."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    peer.stop.set()
    peer.join(2)


def _rss_kb(pid: int, field: str = "VmRSS") -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return 0


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _fps_values(text: str) -> list[float]:
    return [float(v) for v in re.findall(r"status fps=([\d.]+)", text)]


def verdict(samples: list[Sample], stderr: str, alive: bool, duration_s: float,
            max_growth: float, max_drift: float, max_rss_mb: float = 0.0
            ) -> tuple[bool, list[str]]:
    """PASS/FAIL and one line per criterion."""
    warm = max(10.0, 0.2 * duration_s)
    after = [s for s in samples if s.t >= warm and s.fps > 0]
    notes: list[str] = []
    if len(after) < 4:
        return False, [f"FAIL: only {len(after)} samples after the {warm:.0f} s warm-up"]
    base = after[0]
    half = len(after) // 2
    # Growth of the heap (RssAnon), peak against peak: a leak raises the later peaks, while
    # the allocator's sawtooth (freed arrays given back in bursts) reaches the same peak in
    # both halves. Mapped files (libraries, page-ins through a mapping) are no leak.
    peak1 = max(s.anon_kb for s in after[:half])
    rss_growth = max(s.anon_kb for s in after[half:]) / max(peak1, 1) - 1.0
    fd_growth = max(s.fds for s in after) - base.fds
    # The lower envelope: a neighbour on a shared machine only adds to a sample's CPU time
    # (cache and memory contention), while work that grows with the run raises them all.
    first = min(s.cpu_ms_per_frame for s in after[:half])
    second = min(s.cpu_ms_per_frame for s in after[half:])
    drift = second / max(first, 1e-6) - 1.0
    fps1 = statistics.median(s.fps for s in after[:half])
    fps2 = statistics.median(s.fps for s in after[half:])
    errors = [line for line in stderr.splitlines() if "Traceback" in line or " ERROR " in line]
    checks = [
        (rss_growth <= max_growth, f"memory: RssAnon peak {peak1} kB in the first half, growth "
                                   f"{100 * rss_growth:+.1f} % (limit {100 * max_growth:.0f} %)"),
        (fd_growth <= 2, f"descriptors: {base.fds} after warm-up, growth {fd_growth:+d}"),
        (abs(drift) <= max_drift, f"frame time: {first:.2f} -> {second:.2f} CPU ms/frame, "
                                  f"drift {100 * drift:+.1f} % (limit {100 * max_drift:.0f} %); "
                                  f"{fps1:.1f} -> {fps2:.1f} frames/s"),
        (not errors, f"exceptions: {len(errors)} Traceback/ERROR lines"
                     + (f" (first: {errors[0][:120]})" if errors else "")),
        (not max_rss_mb or max(s.rss_kb for s in after) <= 1024 * max_rss_mb,
         f"resident memory: at most {max(s.rss_kb for s in after) / 1024:.0f} MB after warm-up"
         + (f" (limit {max_rss_mb:.0f} MB)" if max_rss_mb else "")),
        (alive, "service alive to the end" if alive else "service died"),
        (after[-1].nav > 0, f"peer: {after[-1].nav} navigation messages in the last sample"),
    ]
    for ok, text in checks:
        notes.append(("ok:   " if ok else "FAIL: ") + text)
    return all(ok for ok, _ in checks), notes


def soak(minutes: float, source: str, interval_s: float, max_growth: float,
         max_drift: float, out=sys.stdout, max_rss_mb: float = 0.0) -> bool:
    duration = minutes * 60.0
    peer = Peer()
    peer.start()
    with tempfile.TemporaryDirectory(prefix="soak-") as tmp:
        cfg = Path(tmp) / "soak.toml"
        cfg.write_text(f"[service]\nstatus_interval_s = {STATUS_INTERVAL_S}\n"
                       "loop_video = true\n")
        err_path = Path(tmp) / "service.stderr"
        with open(err_path, "w") as err:
            proc = subprocess.Popen(
                [sys.executable, "-m", "companion", "run", "--fast", "--config", str(cfg),
                 "--source", source, "--mavlink", f"udpout:127.0.0.1:{peer.port}",
                 "--tlog", str(Path(tmp) / "soak.tlog")],
                stdout=subprocess.DEVNULL, stderr=err,
            )
        samples: list[Sample] = []
        try:
            samples = _sample(proc, peer, err_path, duration, interval_s, out)
            alive = proc.poll() is None
        finally:
            stop(proc, peer)
        stderr = err_path.read_text()
    ok, notes = verdict(samples, stderr, alive, duration, max_growth, max_drift, max_rss_mb)
    for line in notes:
        print(line, file=out)
    print(f"verdict: {'PASS' if ok else 'FAIL'}", file=out)
    return ok


def _sample(proc: subprocess.Popen, peer: Peer, err_path: Path, duration: float,
            interval_s: float, out) -> list[Sample]:
    t0 = time.monotonic()
    samples: list[Sample] = []
    print(f"{'t_s':>7} {'rss_kB':>8} {'fds':>4} {'fps':>6} {'cpu_ms/frame':>12} {'nav':>5} "
          f"{'anon_kB':>8}",
          file=out, flush=True)
    seen_lines = 0
    cpu_prev, t_prev, nav_prev = _cpu_s(proc.pid), time.monotonic(), 0
    while time.monotonic() - t0 < duration and proc.poll() is None:
        time.sleep(min(interval_s, max(0.0, duration - (time.monotonic() - t0))))
        if proc.poll() is not None:
            break
        now = time.monotonic()
        cpu = _cpu_s(proc.pid)
        fps_all = _fps_values(err_path.read_text())
        fps_new = fps_all[seen_lines:]
        seen_lines = len(fps_all)
        fps = statistics.fmean(fps_new) if fps_new else 0.0
        frames = fps * (now - t_prev)
        nav = peer.navigation()
        s = Sample(
            t=now - t0, rss_kb=_rss_kb(proc.pid), fds=len(os.listdir(f"/proc/{proc.pid}/fd")),
            fps=fps, cpu_ms_per_frame=1e3 * (cpu - cpu_prev) / frames if frames else 0.0,
            nav=nav - nav_prev, anon_kb=_rss_kb(proc.pid, "RssAnon"),
        )
        cpu_prev, t_prev, nav_prev = cpu, now, nav
        samples.append(s)
        print(f"{s.t:7.1f} {s.rss_kb:8d} {s.fds:4d} {s.fps:6.1f} {s.cpu_ms_per_frame:12.2f} "
              f"{s.nav:5d} {s.anon_kb:8d}", file=out, flush=True)
    return samples


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m companion.soak", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--out", help="also write the table and the verdict to this file")
    ap.add_argument("--source", default="synthetic:clear")
    ap.add_argument("--interval", type=float, default=None,
                    help="seconds between samples (default: 2 s up to 2 minutes, else 10 s)")
    ap.add_argument("--max-growth", type=float, default=0.05)
    ap.add_argument("--max-drift", type=float, default=0.15)
    ap.add_argument("--max-rss-mb", type=float, default=None,
                    help="largest resident memory after warm-up (default: 200 MB for a camera "
                    "or file source, no limit for the synthetic scene, whose textures add "
                    "~120 MB)")
    a = ap.parse_args(argv)
    interval = a.interval or (2.0 if a.minutes <= 2 else 10.0)

    class Tee:
        def __init__(self, *streams):
            self.streams = streams

        def write(self, text):
            for s in self.streams:
                s.write(text)

        def flush(self):
            for s in self.streams:
                s.flush()

    with open(a.out, "w") if a.out else open(os.devnull, "w") as f:
        limit = a.max_rss_mb if a.max_rss_mb is not None else (
            0.0 if a.source.startswith("synthetic") else 200.0)
        ok = soak(a.minutes, a.source, interval, a.max_growth, a.max_drift,
                  out=Tee(sys.stdout, f), max_rss_mb=limit)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
