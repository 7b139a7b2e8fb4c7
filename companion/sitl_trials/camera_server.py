"""The trials' network camera: the SITL world rendered in a process of its own and served
as a vehicle's camera is (issue 31 item 5).

``python -m companion.sitl_trials.camera_server --mavlink tcp:127.0.0.1:5813 --config
companion.toml --world default --serve mjpeg|rtsp --port N --csv NAME.sitl.csv``

It takes SIM_STATE from its own link to SITL (50 Hz), renders each frame as ``--source
sitl`` would (:class:`~companion.runtime.sitl_source.SitlSource`) and serves it: ``mjpeg``,
multipart JPEG over HTTP at ``/video.mjpg`` (no timestamps, as mjpg-streamer); ``rtsp``,
H.264 at ``/video_stream__dev_video2`` through GStreamer's RTSP server under Debian's
python3 (:mod:`companion.sitl_trials.rtsp_relay`), RTP stamped with the capture times, as
BlueOS's camera manager. The companion reads it as a real camera, its CPU quota without
the renderer; the CSV gets each rendered frame's truth. Prints ``READY <url>``.
"""

from __future__ import annotations

import argparse
import http.server
import logging
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
from pymavlink import mavutil

from companion.config import load_config
from companion.runtime.service import closed_estimate
from companion.runtime.sitl_source import SitlSource
from companion.types import SimState
from mavlink_bridge import messages

log = logging.getLogger("companion.sitl_trials.camera_server")

DEBIAN_PYTHON = "/usr/bin/python3"  # has python3-gi for the RTSP relay
RTSP_PATH = "/video_stream__dev_video2"  # BlueOS camera manager's name for a camera
SIM_STATE_ID, SIM_STATE_HZ = 108, 50.0


class SimStateLink:
    """The newest SIM_STATE from a MAVLink connection to SITL, read by a thread."""

    def __init__(self, connection: str) -> None:
        self.m = mavutil.mavlink_connection(connection, source_system=254,
                                            source_component=100, autoreconnect=True)
        self.state: SimState | None = None
        threading.Thread(target=self._rx, daemon=True).start()

    def _rx(self) -> None:
        asked = 0.0
        while True:
            now = time.monotonic()
            if self.state is None or now - self.state.t > 1.0:
                if now - asked > 1.0:  # (again after an autopilot reboot)
                    asked = now
                    self.m.mav.command_long_send(1, 1, 511, 0, SIM_STATE_ID,
                                                 1e6 / SIM_STATE_HZ, 0, 0, 0, 0, 0)
            msg = self.m.recv_match(type="SIM_STATE", blocking=True, timeout=0.2)
            if msg is not None:
                self.state = messages.sim_state(msg, time.monotonic())


JPEG_QUALITY = 80  # a BlueOS camera's MJPEG is ~75-80; decoding q90 costs 1.16x q80's


class MjpegServer:
    """``/video.mjpg``: each client gets every new frame once, as it is published."""

    def __init__(self, port: int) -> None:
        self.cond = threading.Condition()
        self.frame: tuple[int, bytes] = (-1, b"")
        server = self

        class Handler(http.server.BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.0"

            def log_message(self, *args: object) -> None:
                pass

            def do_GET(self) -> None:  # noqa: N802 - http.server's name
                if self.path != "/video.mjpg":
                    self.send_error(404)
                    return
                self.send_response(200)
                self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
                self.end_headers()
                k = -1
                try:
                    while True:
                        k, jpeg = server.after(k)
                        self.wfile.write(b"--frame\r\nContent-Type: image/jpeg\r\n"
                                         + f"Content-Length: {len(jpeg)}\r\n\r\n".encode()
                                         + jpeg + b"\r\n")
                except (BrokenPipeError, ConnectionResetError):
                    return

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", port), Handler)
        self.httpd.daemon_threads = True
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()
        self.url = f"http://127.0.0.1:{self.httpd.server_port}/video.mjpg"

    def after(self, k: int) -> tuple[int, bytes]:
        """The newest frame numbered above ``k``, waiting for one."""
        with self.cond:
            self.cond.wait_for(lambda: self.frame[0] > k)
            return self.frame

    def publish(self, k: int, t: float, image: np.ndarray) -> None:
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if ok:
            with self.cond:
                self.frame = (k, buf.tobytes())
                self.cond.notify_all()


class RtspServer:
    """Frames piped to :mod:`companion.sitl_trials.rtsp_relay` under Debian's python3."""

    def __init__(self, port: int, width: int, height: int, fps: float) -> None:
        if shutil.which(DEBIAN_PYTHON) is None:
            raise RuntimeError(f"{DEBIAN_PYTHON} (with python3-gi) is needed for rtsp")
        relay = Path(__file__).with_name("rtsp_relay.py")
        self.proc = subprocess.Popen(
            [DEBIAN_PYTHON, str(relay), "--port", str(port), "--width", str(width),
             "--height", str(height), "--fps", f"{fps:g}", "--path", RTSP_PATH],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        ready = self.proc.stdout.readline().decode().split()
        if len(ready) != 2 or ready[0] != "READY":
            raise RuntimeError(f"rtsp_relay did not start: {ready}")
        self.url = f"rtsp://127.0.0.1:{ready[1]}{RTSP_PATH}"

    def publish(self, k: int, t: float, image: np.ndarray) -> None:
        self.proc.stdin.write(np.float64(t).tobytes() + np.ascontiguousarray(image).tobytes())
        self.proc.stdin.flush()


def serve(args: argparse.Namespace) -> None:
    config = load_config(args.config)
    svc = config.service
    link = SimStateLink(args.mavlink)
    source = SitlSource(f"sitl:{args.world}", config.camera, config.lasers, svc,
                        lambda: link.state, Path(args.csv) if args.csv else None)
    cam = config.camera
    if args.serve == "mjpeg":
        out = MjpegServer(args.port)
    else:
        out = RtspServer(args.port, cam.width, cam.height, cam.fps)
    print(f"READY {out.url}", flush=True)
    source.open()
    k = 0
    try:
        while True:
            image = source.read()
            if image is None:
                time.sleep(0.5 / cam.fps)  # no pose yet (or stale): nothing to see
                continue
            t = source.last_t
            out.publish(k, t, image)
            source.log_estimate(t, closed_estimate(t, k, 0), None)
            k += 1
    finally:
        source.close()
        source.close_log()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m companion.sitl_trials.camera_server",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--mavlink", required=True, help="SITL serial port for SIM_STATE")
    ap.add_argument("--config", help="the companion's TOML ([camera], [lasers])")
    ap.add_argument("--world", default="default")
    ap.add_argument("--serve", choices=("mjpeg", "rtsp"), default="mjpeg")
    ap.add_argument("--port", type=int, default=0, help="0: any free port (mjpeg)")
    ap.add_argument("--csv", help="the truth of every rendered frame")
    args = ap.parse_args(argv)
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # the CSV is closed then
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        serve(args)
    except (RuntimeError, OSError) as e:
        print(f"camera_server: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
