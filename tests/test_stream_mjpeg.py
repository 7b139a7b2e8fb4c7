"""MJPEG over HTTP (multipart/x-mixed-replace, as mjpg-streamer and IP cameras serve it)
read as a live camera (project issue 31).

Such a stream carries no timestamps; FFmpeg numbers its frames at 25 per second whatever
their rate. Served here at 15 frames/s by a real HTTP server in another process (this
file run as a script), the project's synthetic frames with each frame's number written
into it as a pixel code: the source must find that its clock is not the camera's
(``clock=arrival``), give the true intervals and keep the latency bounded.
"""

from __future__ import annotations

import argparse
import re
import select
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

CODE_BITS, CODE_PX = 16, 16  # the frame number: 16 blocks of 16x16 px along the top


def write_code(image: np.ndarray, k: int) -> None:
    for b in range(CODE_BITS):
        image[:CODE_PX, b * CODE_PX:(b + 1) * CODE_PX] = 255 if k >> b & 1 else 0


def read_code(image: np.ndarray) -> int:
    c = CODE_PX // 2
    return sum(1 << b for b in range(CODE_BITS)
               if image[c, b * CODE_PX + c].mean() > 128)


def serve(fps: float, scenario: str, frames: int) -> None:
    """Serve ``/video.mjpg`` with the trials' camera server's HTTP part
    (:class:`companion.sitl_trials.camera_server.MjpegServer`): frame k is taken at
    ``t0 + k / fps`` (monotonic) and published then or, when this process is late, as soon
    as it can; a client gets the newest frame and every one after it (the code in each
    frame keeps the tests' truth whole)."""
    import threading

    from companion.sim import SyntheticScene
    from companion.sitl_trials import camera_server

    scene = SyntheticScene(scenario, seed=0)
    step = max(1, round(scene.fps / fps))  # the scene's motion at the served rate
    images = [scene.render(i * step)[0] for i in range(frames)]
    out = camera_server.MjpegServer(0)
    t0 = time.monotonic() + 0.2

    def publish() -> None:
        k = 0
        while True:
            delay = t0 + k / fps - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            image = images[k % frames].copy()
            write_code(image, k)
            out.publish(k, t0 + k / fps, image)
            k += 1

    threading.Thread(target=publish, daemon=True).start()
    print(f"READY {out.url} {t0!r}", flush=True)
    sys.stdin.read()  # until the test closes our stdin (or dies)


class MjpegServer:
    """This file as a script in another process: ``url``; frame k captured at
    ``t0 + k / fps`` on the (system-wide) monotonic clock."""

    def __init__(self, fps: float = 15.0, scenario: str = "clear", frames: int = 60) -> None:
        self.fps = fps
        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--fps", str(fps), "--scenario", scenario,
             "--frames", str(frames)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            text=True)
        ready, _, _ = select.select([self.proc.stdout], [], [], 120.0)
        line = self.proc.stdout.readline() if ready else ""
        if not line.startswith("READY"):
            self.stop()
            raise RuntimeError(f"MJPEG server did not start: {line!r}")
        _, self.url, t0 = line.split()
        self.t0 = float(t0)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(5)
        self.proc.stdin.close()
        self.proc.stdout.close()


def _recording(folder: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame numbers read back from a `companion run --record` recording (lossless) and
    the frames' ``t``, ``t_camera`` from its sidecar."""
    import csv

    import cv2

    video = next(folder.glob("*.avi"))
    cap = cv2.VideoCapture(str(video))
    codes = []
    while True:
        ok, image = cap.read()
        if not ok:
            break
        codes.append(read_code(image))
    cap.release()
    with open(video.with_suffix(".frames.csv"), newline="") as f:
        rows = list(csv.DictReader(f))
    n = min(len(codes), len(rows))
    return (np.array(codes[:n]), np.array([float(r["t"]) for r in rows[:n]]),
            np.array([float(r["t_camera"]) for r in rows[:n]]))


def _status(stderr: str) -> list[tuple[str, float, float]]:
    """(clock, latency p50, p99) of each status line."""
    return [(m[3], float(m[1]), float(m[2])) for m in re.finditer(
        r"status fps=\S+ latency_ms_p50=(\S+) latency_ms_p99=(\S+) .*?clock=(\w+)", stderr)]


@pytest.mark.parametrize("fps", [10.0, 30.0])
def test_mjpeg_over_http_source_gives_the_cameras_intervals(fps):
    """The source alone (companion.runtime.sources, as `companion run` opens it), every
    frame read: judged ``arrival`` within ~4 s, then each interval within 2 ms of the
    camera's (FFmpeg's own numbering would be 40 ms)."""
    from companion.runtime.service_params import ServiceParams
    from companion.runtime.sources import clock_of, open_source
    from companion.vision.camera import CameraParams

    server = MjpegServer(fps)
    try:
        src = open_source(server.url, CameraParams(), ServiceParams())
        src.open()
        k, t, cam = [], [], []
        end = time.monotonic() + 14.0
        while time.monotonic() < end:
            image = src.read()
            assert image is not None
            k.append(read_code(image))
            t.append(src.last_t)
            cam.append(src.last_t_camera)
        src.close()
    finally:
        server.stop()
    assert clock_of(src) == "arrival"
    k, t, cam = np.array(k), np.array(t), np.array(cam)
    assert np.all(np.diff(k) == 1)  # every frame, in order
    settled = t > t[0] + 8.0
    err_ms = 1e3 * (np.diff(cam) - np.diff(k) / fps)[settled[1:]]
    print(f"\nMJPEG/HTTP {fps:g} frames/s: interval error max {np.abs(err_ms).max():.2f} ms")
    assert np.abs(err_ms).max() < 2.0, err_ms
    offset = (t - (server.t0 + k / fps))[settled]
    assert 0.0 < np.median(offset) < 0.05 and np.ptp(offset) < 0.03, offset


def test_mjpeg_over_http_through_companion_run(tmp_path):
    """`companion run --source http://.../video.mjpg`, 15 frames/s: the made-up clock is
    found out and logged once, the status line says ``clock=arrival``, the frames'
    intervals are the camera's (read back from the recording's pixel codes) and the
    latency stays put (before issue 31: +0.4 s every second)."""
    from mav_peer import free_udp_port, wait_for
    from service_harness import ServiceProcess

    server = MjpegServer(15.0)
    rec = tmp_path / "rec"
    svc = ServiceProcess(tmp_path, "--source", server.url, "--record", str(rec),
                         "--mavlink", f"udpout:127.0.0.1:{free_udp_port()}",
                         config="[service]\nstatus_interval_s = 1.0\n")
    try:
        # 25 status lines once the clock is judged (a few seconds in), ~28 s in all
        ok = wait_for(lambda: svc.proc.poll() is not None or
                      sum(c == "arrival" for c, _, _ in _status(svc.stderr)) >= 25, 240.0, 0.5)
        assert ok and svc.proc.poll() is None, svc.stderr[-3000:]
    finally:
        code, _ = svc.stop()
        server.stop()
    err = svc.stderr
    assert code == 0 and "Traceback" not in err, err[-3000:]
    # FFmpeg's 25/s numbering (PyPI's OpenCV 5), or no timestamps at all (Debian's 4.6)
    decisions = re.findall(r"clock=(\w+): (?:its timestamps advance (\S+) s per second|"
                           r"no timestamps)", err)
    assert len(decisions) == 1, err[-3000:]
    assert decisions[0][0] == "arrival"
    assert not decisions[0][1] or abs(float(decisions[0][1]) - 0.6) < 0.01
    status = _status(err)
    after = [s for s in status if s[0] == "arrival"]
    assert status[-len(after):] == after  # once judged, always arrival
    p50 = np.array([s[1] for s in after[1:]])  # the first straddles the switch
    p99 = np.array([s[2] for s in after[1:]])
    assert p50.max() < 200.0, p50
    assert np.median(p50[-5:]) < np.median(p50[:5]) + 100.0, p50  # no growth

    k, t, cam = _recording(rec)
    capture = server.t0 + k / server.fps
    settled = t > t[0] + 8.0  # judged within ~4 s; the grid then settles
    assert settled.sum() > 100
    err_ms = 1e3 * (np.diff(cam) - np.diff(capture))[settled[1:]]
    offset_ms = 1e3 * (t - capture)[settled]  # transport and decoding, less jitter
    print(f"\nMJPEG/HTTP 15 frames/s, {settled.sum()} frames: interval error max "
          f"{np.abs(err_ms).max():.2f} ms, rms {np.sqrt(np.mean(err_ms ** 2)):.2f} ms; "
          f"t - capture p50 {np.median(offset_ms):.1f} ms, max {offset_ms.max():.1f} ms; "
          f"status latency p50 {np.median(p50):.1f} ms (first {p50[0]:.1f}, last "
          f"{p50[-1]:.1f}), p99 {np.median(p99):.1f} ms; p50s {p50.round().tolist()}")
    assert np.all(np.diff(k) > 0)
    assert np.abs(err_ms).max() < 2.0, err_ms
    assert 0.0 < np.median(offset_ms) < 50.0 and np.ptp(offset_ms) < 30.0, offset_ms


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--fps", type=float, default=15.0)
    ap.add_argument("--scenario", default="clear")
    ap.add_argument("--frames", type=int, default=60, help="rendered once, served in a loop")
    a = ap.parse_args()
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    serve(a.fps, a.scenario, a.frames)
