"""MJPEG over HTTP read without FFmpeg: only the frames the pipeline takes are decoded
(issue 34), parts with or without Content-Length, other servers left to FFmpeg."""

from __future__ import annotations

import http.server
import threading
import time

import cv2
import numpy as np

from companion.runtime.capture import Capture
from companion.runtime.mjpeg_http import MjpegHttpSource
from companion.runtime.service_params import ServiceParams
from companion.runtime.sources import open_source
from companion.sitl_trials.camera_server import MjpegServer
from companion.vision.camera import CameraParams


def _image(k: int) -> np.ndarray:
    """A frame whose grey level tells its number (JPEG keeps a flat field's level)."""
    return np.full((48, 64, 3), 10 + 8 * (k % 30), np.uint8)


def test_a_slow_taker_has_only_its_frames_decoded():
    """30 frames/s served, a frame taken every 0.1 s: the capture thread reads every part
    (the others are counted dropped) and decodes none; the taker decodes what it takes,
    the newest part each time, stamped on the arrivals' 30/s grid."""
    server = MjpegServer(0)
    stop = threading.Event()

    def publish() -> None:
        t0, k = time.monotonic(), 0
        while not stop.is_set():
            server.publish(k, t0 + k / 30.0, _image(k))
            k += 1
            time.sleep(max(0.0, t0 + k / 30.0 - time.monotonic()))

    threading.Thread(target=publish, daemon=True).start()
    source = open_source(server.url, CameraParams(width=64, height=48), ServiceParams())
    assert isinstance(source, MjpegHttpSource)
    decoded = []
    plain = source.decode
    source.decode = lambda jpeg: decoded.append(len(jpeg)) or plain(jpeg)
    capture = Capture(source, ServiceParams())
    capture.start()
    taken = []
    try:
        deadline = time.monotonic() + 4.0
        while time.monotonic() < deadline:
            frame = capture.latest(timeout=1.0)
            if frame is not None:
                taken.append(frame)
            time.sleep(0.1)
    finally:
        stop.set()
        capture.stop()
        server.httpd.shutdown()
    assert len(taken) >= 25
    assert len(decoded) == len(taken)  # nothing decoded for the dropped frames
    read = capture.stats.frames + source.skipped  # parts read: a part a newer one
    assert read > 2.5 * len(taken) and capture.stats.dropped > 0  # replaced is skipped
    for frame in taken:
        assert frame.image.shape == (48, 64, 3)
        level = float(frame.image.mean())
        assert abs((level - 10) / 8 - round((level - 10) / 8)) < 0.2  # one of the levels
    steps = np.diff([f.t for f in taken[5:]]) * 30.0
    assert np.all(steps > 0.5)


class _NoLength(http.server.BaseHTTPRequestHandler):
    """Parts without Content-Length, delimited by the boundary alone."""

    def log_message(self, *args: object) -> None:
        pass

    def do_GET(self) -> None:  # noqa: N802 - http.server's name
        self.send_response(200)
        self.send_header("Content-Type", 'multipart/x-mixed-replace; boundary="--cam"')
        self.end_headers()
        for k in range(3):
            jpeg = cv2.imencode(".jpg", _image(k))[1].tobytes()
            self.wfile.write(b"----cam\r\nContent-Type: image/jpeg\r\n\r\n" + jpeg + b"\r\n")
            time.sleep(0.05)  # a camera's interval: each part read on its own
            if k == 1:  # a broken part: no frame, the stream goes on
                self.wfile.write(b"----cam\r\nContent-Type: image/jpeg\r\n\r\nnot a jpeg\r\n")
                time.sleep(0.05)
        self.wfile.write(b"----cam\r\n")


def test_parts_delimited_by_the_boundary_alone():
    """Parts delimited by their boundary ("--" + the header's, itself "--cam"); a part
    that is no JPEG gives no image, the next one is read."""
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _NoLength)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        source = open_source(f"http://127.0.0.1:{server.server_address[1]}/",
                             CameraParams(width=64, height=48), ServiceParams())
        source.open()
        assert source.encoded
        images = [source.read() for _ in range(4)]
        assert images[2] is None  # the broken part
        levels = [float(images[k].mean()) for k in (0, 1, 3)]
        assert source.read() is None  # the stream ended: closed, to be opened again
        source.close()
    finally:
        server.shutdown()
    np.testing.assert_allclose(levels, [10, 18, 26], atol=1.5)


class _Backlog(http.server.BaseHTTPRequestHandler):
    """Five parts at once (a backlog, as a process that waited for the CPU finds it)."""

    def log_message(self, *args: object) -> None:
        pass

    def do_GET(self) -> None:  # noqa: N802 - http.server's name
        self.send_response(200)
        self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
        self.end_headers()
        parts = b""
        for k in range(5):
            jpeg = cv2.imencode(".jpg", _image(k))[1].tobytes()
            parts += (b"--frame\r\nContent-Type: image/jpeg\r\n"
                      + f"Content-Length: {len(jpeg)}\r\n\r\n".encode() + jpeg + b"\r\n")
        self.wfile.write(parts)
        time.sleep(1.0)


def test_a_backlog_is_skipped_to_the_newest_part():
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Backlog)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        source = open_source(f"http://127.0.0.1:{server.server_address[1]}/",
                             CameraParams(width=64, height=48), ServiceParams())
        source.open()
        time.sleep(0.3)  # all five have arrived
        image = source.read()
        source.close()
    finally:
        server.shutdown()
    assert abs(float(image.mean()) - (10 + 8 * 4)) < 1.5  # the fifth
    assert source.skipped == 4
