"""An RTSP server of H.264 as BlueOS's camera manager serves it (GStreamer's RTSP server,
rtph264pay), for tests/test_stream_rtsp.py.

Run under Debian's ``/usr/bin/python3`` (python3-gi is Debian's; the project's venv has
no GObject bindings) and needs nothing else from Python: the frames come pre-rendered
as raw BGR in ``--frames`` (``N * width * height * 3`` bytes), frame ``k`` is ``k % N``
with its number ``k`` drawn into it as a pixel code (tests/test_stream_mjpeg.py's
``write_code``: 16 blocks of 16x16 px along the top, white for a 1 bit). Frame ``k`` is
taken at ``t0 + k / fps`` on CLOCK_MONOTONIC (system-wide; GStreamer's system clock is
that clock) and its buffer time, hence its RTP timestamp, is exactly that: the stream
carries the camera's true clock. A client that connects gets the frame due then and
every one after it; a late server (a stall) goes on with the frame due, skipping the
ones missed, as a camera does. ``t0`` is given so that a restarted server goes on with
the same numbering.

Prints ``READY <port>`` once listening; runs until killed or its stdin closes.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

import gi

gi.require_version("Gst", "1.0")
gi.require_version("GstRtspServer", "1.0")
from gi.repository import GLib, Gst, GstRtspServer  # noqa: E402

CODE_BITS, CODE_PX = 16, 16


def write_code(buf: bytearray, width: int, k: int) -> None:
    stride = width * 3
    for b in range(CODE_BITS):
        block = (b"\xff" if k >> b & 1 else b"\x00") * (CODE_PX * 3)
        for row in range(CODE_PX):
            i = row * stride + b * CODE_PX * 3
            buf[i:i + CODE_PX * 3] = block


class Feeder:
    """Pushes frame k into one media's appsrc at its time, stamped with it."""

    def __init__(self, appsrc: Gst.Element, a: argparse.Namespace, frames: bytes) -> None:
        self.appsrc, self.a, self.frames = appsrc, a, frames
        self.size = a.width * a.height * 3
        self.n = len(frames) // self.size
        threading.Thread(target=self.run, daemon=True).start()

    def run(self) -> None:
        a, src = self.a, self.appsrc
        while src.get_state(0.1 * Gst.SECOND)[1] != Gst.State.PLAYING:
            if src.get_state(0)[1] == Gst.State.NULL and src.get_parent() is None:
                return
        base = src.get_base_time()
        k = max(0, int((time.monotonic() - a.t0) * a.fps) + 1)
        while True:
            t = a.t0 + k / a.fps
            delay = t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.5 / a.fps:  # late: the frame due now, as a camera would
                k = int((time.monotonic() - a.t0) * a.fps)
                t = a.t0 + k / a.fps
            j = k % self.n
            image = bytearray(self.frames[j * self.size:(j + 1) * self.size])
            write_code(image, a.width, k)
            buf = Gst.Buffer.new_wrapped(bytes(image))
            buf.pts = max(0, int(round(t * Gst.SECOND)) - base)
            buf.duration = int(Gst.SECOND / a.fps)
            if src.emit("push-buffer", buf) != Gst.FlowReturn.OK:
                return  # the client went away: this media is torn down
            k += 1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", required=True)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--fps", type=float, default=15.0)
    ap.add_argument("--t0", type=float, required=True)
    ap.add_argument("--port", type=int, default=0)
    ap.add_argument("--path", default="/video_stream__dev_video2")
    ap.add_argument("--kbps", type=int, default=3000)
    a = ap.parse_args()
    with open(a.frames, "rb") as f:
        frames = f.read()
    Gst.init(None)
    fps = f"{round(a.fps * 1000)}/1000"
    launch = (
        f"( appsrc name=src is-live=true format=time do-timestamp=false min-latency=0 "
        f"caps=video/x-raw,format=BGR,width={a.width},height={a.height},framerate={fps} "
        f"! videoconvert ! video/x-raw,format=I420 "
        f"! x264enc tune=zerolatency speed-preset=ultrafast key-int-max={round(a.fps)} "
        f"bitrate={a.kbps} threads=1 "
        f"! video/x-h264,profile=constrained-baseline "
        f"! rtph264pay name=pay0 pt=96 config-interval=-1 )"
    )
    server = GstRtspServer.RTSPServer()
    server.set_address("127.0.0.1")
    server.set_service(str(a.port))
    factory = GstRtspServer.RTSPMediaFactory()
    factory.set_launch(launch)
    factory.set_shared(False)
    factory.set_latency(0)
    factory.connect("media-configure", lambda _f, media: Feeder(
        media.get_element().get_by_name_recurse_up("src"), a, frames))
    server.get_mount_points().add_factory(a.path, factory)
    if server.attach(None) == 0:
        sys.exit("cannot listen")
    print(f"READY {server.get_bound_port()}", flush=True)
    loop = GLib.MainLoop()
    threading.Thread(target=lambda: (sys.stdin.read(), loop.quit()), daemon=True).start()
    loop.run()


if __name__ == "__main__":
    main()
