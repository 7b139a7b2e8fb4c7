"""Serve raw frames from stdin as RTSP H.264, as BlueOS's camera manager serves a camera.

GStreamer's RTSP server (appsrc ! x264enc tune=zerolatency ! rtph264pay). Runs under
Debian's ``/usr/bin/python3`` (python3-gi, gir1.2-gst-rtsp-server-1.0; the project's venv
has no GObject bindings) and imports nothing of the project: the trials' camera server
(:mod:`companion.sitl_trials.camera_server`) writes, per frame, its capture time (float64,
CLOCK_MONOTONIC, little-endian) then ``width * height * 3`` bytes of BGR. Each frame's
buffer time is its capture time (GStreamer's system clock is CLOCK_MONOTONIC), so the RTP
timestamps carry the camera's true clock. A client gets the newest frame and every one
after it. Prints ``READY <port>`` once listening; ends when stdin closes.
"""

from __future__ import annotations

import argparse
import struct
import sys
import threading

import gi

gi.require_version("Gst", "1.0")
gi.require_version("GstRtspServer", "1.0")
from gi.repository import GLib, Gst, GstRtspServer  # noqa: E402

HEADER = struct.Struct("<d")


class Frames:
    """The newest frame read from stdin, and a condition to wait for the next."""

    def __init__(self, size: int) -> None:
        self.size = size
        self.cond = threading.Condition()
        self.latest: tuple[int, float, bytes] | None = None  # (number, time, BGR)
        self.ended = False

    def read(self, stream) -> None:
        k = 0
        while True:
            head = stream.read(HEADER.size)
            data = stream.read(self.size) if len(head) == HEADER.size else b""
            with self.cond:
                if len(data) < self.size:
                    self.ended = True
                    self.cond.notify_all()
                    return
                self.latest = (k, HEADER.unpack(head)[0], data)
                k += 1
                self.cond.notify_all()

    def after(self, k: int) -> tuple[int, float, bytes] | None:
        """The newest frame numbered above ``k``, waiting for one; None at the end."""
        with self.cond:
            self.cond.wait_for(lambda: self.ended or (self.latest and self.latest[0] > k))
            return None if self.ended else self.latest


def feed(appsrc: Gst.Element, frames: Frames, fps: float) -> None:
    """Push each new frame into one client's appsrc, stamped with its capture time."""
    while appsrc.get_state(0.1 * Gst.SECOND)[1] != Gst.State.PLAYING:
        if appsrc.get_state(0)[1] == Gst.State.NULL and appsrc.get_parent() is None:
            return
    base = appsrc.get_base_time()
    k = -1
    while (got := frames.after(k)) is not None:
        k, t, data = got
        buf = Gst.Buffer.new_wrapped(data)
        buf.pts = max(0, round(t * Gst.SECOND) - base)
        buf.duration = int(Gst.SECOND / fps)
        if appsrc.emit("push-buffer", buf) != Gst.FlowReturn.OK:
            return  # the client went away: its media is torn down


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--fps", type=float, default=15.0)
    ap.add_argument("--port", type=int, default=8554)
    ap.add_argument("--path", default="/video_stream__dev_video2")
    ap.add_argument("--kbps", type=int, default=3000)
    a = ap.parse_args()
    Gst.init(None)
    frames = Frames(a.width * a.height * 3)
    threading.Thread(target=frames.read, args=(sys.stdin.buffer,), daemon=True).start()
    rate = f"{round(a.fps * 1000)}/1000"
    launch = (
        f"( appsrc name=src is-live=true format=time do-timestamp=false min-latency=0 "
        f"caps=video/x-raw,format=BGR,width={a.width},height={a.height},framerate={rate} "
        f"! videoconvert ! video/x-raw,format=I420 "
        f"! x264enc tune=zerolatency speed-preset=ultrafast key-int-max={round(a.fps)} "
        f"bitrate={a.kbps} threads=1 ! video/x-h264,profile=constrained-baseline "
        f"! rtph264pay name=pay0 pt=96 config-interval=-1 )"
    )
    server = GstRtspServer.RTSPServer()
    server.set_address("127.0.0.1")
    server.set_service(str(a.port))
    factory = GstRtspServer.RTSPMediaFactory()
    factory.set_launch(launch)
    factory.set_shared(False)
    factory.set_latency(0)
    factory.connect("media-configure", lambda _f, media: threading.Thread(
        target=feed, args=(media.get_element().get_by_name_recurse_up("src"), frames, a.fps),
        daemon=True).start())
    server.get_mount_points().add_factory(a.path, factory)
    if server.attach(None) == 0:
        sys.exit(f"rtsp_relay: cannot listen on port {a.port}")
    print(f"READY {server.get_bound_port()}", flush=True)
    loop = GLib.MainLoop()

    def stop_at_end() -> None:
        with frames.cond:
            frames.cond.wait_for(lambda: frames.ended)
        loop.quit()

    threading.Thread(target=stop_at_end, daemon=True).start()
    loop.run()


if __name__ == "__main__":
    main()
