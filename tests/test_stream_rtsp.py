"""H.264 over RTSP and over RTP/UDP with an SDP, as BlueOS's camera manager serves the
vehicle's camera, read as a live camera (project issue 31).

Real servers in other processes on loopback: GStreamer's RTSP server (the trials' relay,
companion/sitl_trials/rtsp_relay.py, under Debian's python3 with python3-gi; x264enc,
rtph264pay) and ffmpeg sending RTP to a UDP port with an SDP file; this file run as a
script feeds either. Both serve the project's
synthetic frames at 15 frames/s with each frame's number drawn into it as a pixel code
(tests/test_stream_mjpeg.py); frame k is taken at ``t0 + k / fps`` on the system-wide
monotonic clock and its RTP timestamp says so. Read back after decoding, the code gives
each frame's true capture time: the intervals, the true capture-to-processed latency,
the velocity against the same frames at their true times, and, through `companion run`
with a MAVLink peer, the gate across a server killed and restarted and a 3-s stall.
"""

from __future__ import annotations

import argparse
import functools
import os
import re
import select
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
DEBIAN_PYTHON = "/usr/bin/python3"
W, H = 640, 480
FPS = 15.0
GST_PACKAGES = ("python3-gi gir1.2-gst-rtsp-server-1.0 gstreamer1.0-rtsp "
                "gstreamer1.0-plugins-good gstreamer1.0-plugins-ugly")


@functools.cache
def gst_missing() -> str | None:
    """Why GStreamer's RTSP server cannot run here (one line), or None."""
    if not os.access(DEBIAN_PYTHON, os.X_OK):
        return f"no {DEBIAN_PYTHON} for GStreamer's RTSP server (apt-get install {GST_PACKAGES})"
    probe = ("import gi; gi.require_version('Gst', '1.0'); "
             "gi.require_version('GstRtspServer', '1.0'); "
             "from gi.repository import Gst, GstRtspServer; Gst.init(None); "
             "missing = [e for e in ('appsrc', 'videoconvert', 'x264enc', 'rtph264pay') "
             "if Gst.ElementFactory.find(e) is None]; print(' '.join(missing))")
    try:
        r = subprocess.run([DEBIAN_PYTHON, "-c", probe], capture_output=True, text=True,
                           timeout=60)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"GStreamer's RTSP server not usable ({e}): apt-get install {GST_PACKAGES}"
    if r.returncode != 0:
        return f"GStreamer's RTSP server not installed (apt-get install {GST_PACKAGES})"
    if r.stdout.strip():
        return f"GStreamer elements missing: {r.stdout.strip()} (apt-get install {GST_PACKAGES})"
    return None


def need(kind: str) -> None:
    if kind == "rtsp" and (why := gst_missing()):
        pytest.skip(why)
    if kind in ("rtp", "mpegts") and shutil.which("ffmpeg") is None:
        pytest.skip("no ffmpeg to send RTP/UDP with an SDP (apt-get install ffmpeg)")


def render_frames(path: Path, n: int, fps: float) -> None:
    """``n`` synthetic frames at ``fps`` (the 'clear' scene's motion), raw BGR."""
    from companion.sim import SyntheticScene

    scene = SyntheticScene("clear", seed=0)
    step = max(1, round(scene.fps / fps))
    with open(path, "wb") as f:
        for i in range(n):
            f.write(np.ascontiguousarray(scene.render(i * step)[0]).tobytes())


def truth_uv(k: np.ndarray, fps: float = FPS) -> np.ndarray:
    from companion.sim import SyntheticScene

    scene = SyntheticScene("clear", seed=0)
    step = max(1, round(scene.fps / fps))
    return np.array([(t.u, t.v) for t in (scene.truth(int(i) * step) for i in k)])


FRAMES_S = 32.0  # the served frames cover this much without repeating


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("stream") / "frames.bgr"
    render_frames(path, int(FRAMES_S * FPS), FPS)
    return path


class Server:
    """A stream server in another process (its own process group); frame k captured at
    ``t0 + k / fps``. ``kill`` and ``start`` again keep ``t0`` and the address (the
    numbering goes on); ``stall`` stops it for a while (SIGSTOP), as a frozen server."""

    def __init__(self, kind: str, frames: Path, tmp: Path, fps: float = FPS) -> None:
        self.kind, self.frames, self.fps = kind, frames, fps
        self.t0 = time.monotonic() + 0.3
        self.port = 0
        self.sdp = tmp / "stream.sdp"
        self.proc: subprocess.Popen | None = None
        self.start()

    def start(self) -> None:
        if not self.port and self.kind != "rtsp":
            from mav_peer import free_udp_port

            self.port = free_udp_port()
        cmd = [sys.executable, __file__, "--frames", str(self.frames), "--fps",
               str(self.fps), "--t0", repr(self.t0), "--port", str(self.port),
               "--sdp", str(self.sdp), "--mux", "rtp" if self.kind == "rtp" else self.kind]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True, start_new_session=True)
        ready, _, _ = select.select([self.proc.stdout], [], [], 60.0)
        line = self.proc.stdout.readline() if ready else ""
        if not line.startswith("READY"):
            self.kill()
            raise RuntimeError(f"{self.kind} server did not start: {line!r}")
        self.port = int(line.split()[1])

    def url(self, transport: str = "") -> str:
        if self.kind == "rtp":
            return str(self.sdp)
        if self.kind == "mpegts":
            return f"udp://127.0.0.1:{self.port}"
        return f"rtsp{transport}://127.0.0.1:{self.port}/video_stream__dev_video2"

    def kill(self) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)
        self.proc.stdin.close()
        self.proc.stdout.close()
        self.proc = None

    def stall(self, seconds: float) -> tuple[float, float]:
        os.killpg(self.proc.pid, signal.SIGSTOP)
        a = time.monotonic()
        time.sleep(seconds)
        b = time.monotonic()
        os.killpg(self.proc.pid, signal.SIGCONT)
        return a, b


def _codes(images: list[np.ndarray]) -> np.ndarray:
    from test_stream_mjpeg import read_code

    return np.array([read_code(im) for im in images])


@pytest.mark.parametrize("kind,transport", [("rtsp", "u"), ("rtp", ""), ("mpegts", "")],
                         ids=["rtsp-udp", "rtp-sdp", "mpegts-udp"])
def test_h264_stream_frame_times_latency_and_velocity(kind, transport, frames, tmp_path):
    """The source and the capture thread as `companion run` runs them, and the pipeline
    on each newest frame, for ~25 s: the stream's own clock kept (``clock=source``), each
    interval within 2 ms of the camera's, the true capture-to-processed latency bounded
    and not growing, and the velocity as good as on the same frames at their true times."""
    need(kind)
    from test_stream_mjpeg import read_code

    from companion.config import load_config
    from companion.pipeline import Pipeline
    from companion.runtime.capture import Capture
    from companion.runtime.service_params import ServiceParams
    from companion.runtime.sources import (
        clock_judged,
        clock_of,
        hidden_delay_s,
        open_source,
    )
    from companion.types import Frame

    server = Server(kind, frames, tmp_path)
    config = load_config(None)
    svc = ServiceParams()
    rows, kept = [], []  # (k, t, t_camera, processed at, u, v, speed_ok); (k, image)
    try:
        src = open_source(server.url(transport), config.camera, svc)
        capture = Capture(src, svc)
        pipeline = Pipeline(config)
        capture.start()
        end = time.monotonic() + 21.0
        while time.monotonic() < end:
            frame = capture.latest(timeout=1.0)
            if frame is None:
                continue
            k = read_code(frame.image)
            _, est = pipeline.process(frame)
            done = time.monotonic()
            rows.append((k, frame.t, frame.t_camera, done, est.u, est.v, est.speed_ok,
                         clock_judged(src, frame.t)))
            kept.append((k, frame.image))
        stats = capture.stats
        capture.stop(timeout=2.0)
    finally:
        server.kill()
    a = np.array(rows)
    k, t, cam, done = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    assert clock_of(src) == "source"
    assert np.all(np.diff(k) > 0), k  # in order; none decoded twice
    assert a[-1, 7] and not a[0, 7]  # judged after the first seconds, then for good
    capture_t = server.t0 + k / server.fps
    settled = t > t[0] + 5.0
    assert settled.sum() > 150, (len(k), stats)
    consecutive = (np.diff(k) == 1) & settled[1:]
    err_ms = 1e3 * (np.diff(cam) - np.diff(capture_t))[consecutive]
    latency = 1e3 * (done - capture_t)[settled]  # true capture to processed
    offset = 1e3 * (t - capture_t)[settled]  # what the frame time leaves out of it
    # the status line's viso_delay_ms: its latency (from the frame time) and the rest
    viso = np.median(1e3 * (done - t)[settled]) + 1e3 * hidden_delay_s(src)
    n = len(latency)
    first, last = latency[: n // 4], latency[-n // 4:]
    skipped = int(np.sum(np.diff(k[settled]) - 1))

    # the same frames at their true times (a file's frame clock), one pipeline each
    replay = Pipeline(config)
    ref = []
    for kk, image in kept:
        tt = kk / server.fps
        _, est = replay.process(Frame(index=int(kk), t=tt, image=image, t_camera=tt))
        ref.append((est.u, est.v, est.speed_ok))
    ref = np.array(ref)
    truth = truth_uv(k)
    both = settled & (a[:, 6] > 0) & (ref[:, 2] > 0)
    rmse = np.sqrt(np.mean(np.sum((a[both, 4:6] - truth[both]) ** 2, axis=1)))
    rmse_ref = np.sqrt(np.mean(np.sum((ref[both, :2] - truth[both]) ** 2, axis=1)))
    print(f"\n{kind}{transport and '-' + {'u': 'udp', 't': 'tcp'}[transport]} "
          f"{server.fps:g} frames/s, {n} frames ({skipped} skipped by latest-wins): interval "
          f"error max {np.abs(err_ms).max():.2f} ms rms {np.sqrt(np.mean(err_ms ** 2)):.2f}; "
          f"capture-to-processed p50 {np.median(latency):.1f} ms p99 "
          f"{np.percentile(latency, 99):.1f} max {latency.max():.1f} (first quarter p50 "
          f"{np.median(first):.1f}, last {np.median(last):.1f}); t - capture p50 "
          f"{np.median(offset):.1f} ms; viso_delay_ms {viso:.0f}; velocity rmse "
          f"{1e3 * rmse:.1f} mm/s vs "
          f"{1e3 * rmse_ref:.1f} at the true times ({both.sum()} frames)")
    assert np.abs(err_ms).max() < 2.0, err_ms
    assert np.median(latency) < 300.0 and np.percentile(latency, 99) < 600.0, latency
    assert np.median(last) < np.median(first) + 50.0, (first, last)  # no growth
    assert abs(viso - np.median(latency)) < 30.0, (viso, np.median(latency))
    assert both.sum() > 0.8 * settled.sum()
    assert rmse <= 1.1 * rmse_ref + 2e-3, (rmse, rmse_ref)


def _status_texts(peer) -> list[tuple[float, str]]:
    return [(m["mono"], m["fields"]["text"]) for m in peer.messages("STATUSTEXT")]


@pytest.mark.parametrize("kind,transport", [("rtsp", "t"), ("rtp", "")],
                         ids=["rtsp-tcp", "rtp-sdp"])
def test_companion_run_over_a_stream_server_killed_restarted_and_stalled(
        kind, transport, frames, tmp_path):
    """`companion run --source URL` with a MAVLink peer: the gate is held closed until
    the stream's clock is judged (once: a reconnection keeps it), opens, closes when the
    server is killed, the estimates resume with a new reset_counter when it is back (the
    source reconnects), and the same across a 3-s stall of the server."""
    need(kind)
    from mav_peer import Peer, free_udp_port, wait_for
    from service_harness import ServiceProcess

    server = Server(kind, frames, tmp_path)
    port = free_udp_port()
    peer = Peer(tmp_path, "--udpin", f"127.0.0.1:{port}", "--duration", "300",
                "--attitude-hz", "50")
    svc = ServiceProcess(tmp_path, "--source", server.url(transport), "--mavlink",
                         f"udpout:127.0.0.1:{port}",
                         config="[service]\nstatus_interval_s = 1.0\n")

    def vse() -> list[dict]:
        return peer.messages("VISION_SPEED_ESTIMATE")

    def delivering_after(t: float, seconds: float = 2.0) -> bool:
        """The estimates flow again after ``t`` (for ``seconds``), or the service died."""
        got = [m["mono"] for m in vse() if m["mono"] > t]
        return svc.proc.poll() is not None or bool(got) and got[-1] - got[0] >= seconds

    events = {}
    try:
        assert wait_for(lambda: delivering_after(0.0, 3.0), 90.0, 0.2), svc.stderr[-3000:]
        events["kill"] = time.monotonic()
        server.kill()
        time.sleep(2.5)
        server.start()
        events["restart"] = time.monotonic()
        assert wait_for(lambda: delivering_after(events["restart"], 3.0), 90.0, 0.2), \
            svc.stderr[-3000:]
        events["stall"], events["resume"] = server.stall(3.0)
        assert wait_for(lambda: delivering_after(events["resume"], 3.0), 90.0, 0.2), \
            svc.stderr[-3000:]
        assert svc.proc.poll() is None, svc.stderr[-3000:]
    finally:
        code, _ = svc.stop()
        server.kill()
        peer.stop()
    err = svc.stderr
    assert code == 0 and "Traceback" not in err, err[-3000:]
    msgs = vse()
    mono = np.array([m["mono"] for m in msgs])
    resets = np.array([m["fields"]["reset_counter"] for m in msgs])
    texts = _status_texts(peer)
    judging = [t for t, s in texts if s == "gate closed (judging the camera's clock)"]
    lost = [t for t, s in texts if s == "camera lost"]
    # held while judged: once, before anything was sent; the clock is the stream's own
    assert len(judging) == 1 and judging[0] < mono[0], (judging, mono[:1])
    assert len(re.findall(r"clock=source: its timestamps advance", err)) == 1, err[-3000:]
    # the gate closed (camera lost) after the kill and during the stall, and nothing was
    # sent between its closing and the return of the frames; a new reset_counter after
    gaps = []
    for a, b in (("kill", "restart"), ("stall", "resume")):
        closed = [t for t in lost if events[a] < t < events[b] + 5.0]
        assert closed, (a, texts)
        before, after = mono[mono < events[a]], mono[mono > closed[0]]
        assert len(after) and after[0] > events[b], (a, after[:3], events)
        gaps.append((after[0] - before[-1], closed[0] - events[a]))
        i = np.searchsorted(mono, closed[0])
        assert resets[i] > resets[i - 1], (a, resets[i - 3:i + 3])
    viso = [float(v) for v in re.findall(r"viso_delay_ms=(\d+)", err)]
    assert viso and min(viso) >= 1e3 / server.fps + 20.0, viso  # the stream's share in it
    reopened = len(re.findall(r"reopened", err))
    print(f"\n{kind}: 'camera lost' {gaps[0][1]:.2f} s after the kill, {gaps[1][1]:.2f} s into "
          f"the stall; estimates back after gaps of {gaps[0][0]:.1f} s and "
          f"{gaps[1][0]:.1f} s; reset_counter {sorted(set(resets.tolist()))}; "
          f"reopened {reopened} times; viso_delay_ms median {np.median(viso):.0f}")
    assert reopened >= 2


def serve(frames: str, fps: float, t0: float, port: int, sdp: str, mux: str = "rtp"
          ) -> None:
    """Feed frame k (with its code) at ``t0 + k / fps`` to a real server.

    ``rtsp``: GStreamer's RTSP server, the trials' relay
    (:class:`companion.sitl_trials.camera_server.RtspServer`, under Debian's python3),
    each buffer stamped with its capture time; a late feeder goes on with the frame due,
    skipping the ones missed, as a camera does. ``rtp``: ffmpeg sends H.264 over RTP to
    127.0.0.1:PORT and writes the SDP; ``mpegts``: MPEG-TS over UDP (as a hardware encoder
    or a topside relay sends it: its clock in the PES timestamps). ffmpeg numbers the raw
    frames at ``fps``, so a late frame is sent late and keeps its time."""
    from test_stream_mjpeg import write_code

    images = np.memmap(frames, np.uint8, "r").reshape(-1, H, W, 3)
    if mux == "rtsp":
        from companion.sitl_trials.camera_server import RtspServer

        relay = RtspServer(port, W, H, fps)
        print(f"READY {relay.url.split(':')[2].split('/')[0]}", flush=True)
    else:
        tmp = sdp + ".tmp"
        ff = subprocess.Popen(
            ["ffmpeg", "-hide_banner", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt",
             "bgr24", "-s", f"{W}x{H}", "-framerate", str(fps), "-i", "pipe:0", "-c:v",
             "libx264", "-preset", "ultrafast", "-tune", "zerolatency", "-threads", "1",
             "-pix_fmt", "yuv420p", "-profile:v", "baseline", "-g", str(round(fps)),
             "-b:v", "3M",
             *(["-flags:v", "+global_header", "-bsf:v", "dump_extra", "-f", "rtp",
                "-sdp_file", tmp, f"rtp://127.0.0.1:{port}?pkt_size=1200"] if mux == "rtp"
               else ["-f", "mpegts", "-mpegts_flags", "+resend_headers", "-muxdelay", "0",
                     f"udp://127.0.0.1:{port}?pkt_size=1316"])],
            stdin=subprocess.PIPE)

        def ready() -> None:
            while mux == "rtp" and not (os.path.exists(tmp) and os.path.getsize(tmp)):
                time.sleep(0.02)
            if mux == "rtp":
                os.replace(tmp, sdp)
            print(f"READY {port}", flush=True)

        threading.Thread(target=ready, daemon=True).start()
    k = max(0, int((time.monotonic() - t0) * fps) + 1)
    while True:
        delay = t0 + k / fps - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        elif mux == "rtsp" and delay < -0.5 / fps:
            k = int((time.monotonic() - t0) * fps)
        image = images[k % len(images)].copy()
        write_code(image, k)
        if mux == "rtsp":
            relay.publish(k, t0 + k / fps, image)
        else:
            ff.stdin.write(image.tobytes())
            ff.stdin.flush()
        k += 1


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", required=True)
    ap.add_argument("--fps", type=float, default=FPS)
    ap.add_argument("--t0", type=float, required=True)
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--sdp", required=True)
    ap.add_argument("--mux", choices=("rtp", "mpegts", "rtsp"), default="rtp")
    a = ap.parse_args()
    sys.path.insert(0, str(HERE.parent))
    sys.path.insert(0, str(HERE))
    serve(a.frames, a.fps, a.t0, a.port, a.sdp, a.mux)
