"""An MJPEG-over-HTTP camera (``multipart/x-mixed-replace``, as mjpg-streamer serves it)
read without FFmpeg, each JPEG decoded only when the pipeline takes it (issue 34).

FFmpeg decodes every frame it reads; a service that keeps up with 12 of 30 frames/s then
spends most of its decoding on frames it drops (at a 25 % quota, a quarter of the budget).
Here the capture thread receives whatever the socket holds in one call, keeps the newest
complete part (older ones are skipped: no backlog can build up in the socket while the
process waits for its turn) and stamps its arrival (:class:`~companion.runtime.frame_time.
SourceClock`, no timestamps: the arrivals' clock); :meth:`MjpegHttpSource.read_encoded`
hands the bytes over and :meth:`~MjpegHttpSource.decode` makes the BGR image in the
taker's thread. ``read`` decodes at once. A server that answers with anything else than
multipart JPEG over plain HTTP (or cannot be reached) is read by FFmpeg as before.
"""

from __future__ import annotations

import logging
import math
import socket
import time
import urllib.parse
from collections.abc import Callable
from typing import Protocol

import cv2
import numpy as np

from companion.runtime.frame_time import SourceClock
from companion.runtime.service_params import ServiceParams
from companion.vision.camera import CameraParams

log = logging.getLogger("companion.runtime.sources")

MULTIPART = "multipart/x-mixed-replace"
RECEIVE_BYTES = 1 << 20  # at most per receive: several 640x480 JPEGs
HEADER_BYTES = 1 << 16  # an HTTP response's header, at most


class FrameReader(Protocol):
    """:class:`~companion.runtime.sources.VideoCaptureSource`, as used here."""

    fps: float
    last_t: float
    last_t_camera: float
    clock: str

    def open(self) -> None: ...
    def read(self) -> np.ndarray | None: ...
    def judged(self, t: float) -> bool: ...
    def close(self) -> None: ...


def response_head(sock: socket.socket) -> tuple[int, dict[str, str], bytes]:
    """Status, headers (lower-case names) and the body's first bytes of an HTTP response."""
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(4096)
        if not chunk or len(data) > HEADER_BYTES:
            raise OSError("no HTTP response")
        data += chunk
    head, _, rest = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    parts = lines[0].split()
    status = int(parts[1]) if len(parts) > 1 and parts[1].isdigit() else 0
    headers = {}
    for line in lines[1:]:
        key, _, value = line.partition(":")
        headers[key.strip().lower()] = value.strip()
    return status, headers, rest


class MjpegHttpSource:
    """``http://...``: multipart JPEG parts read as bytes, else FFmpeg's reader."""

    def __init__(self, url: str, camera: CameraParams, service: ServiceParams,
                 open_timeout_s: float, ffmpeg: Callable[[], FrameReader]) -> None:
        self.target = self.name = url
        self.camera = camera
        self.service = service
        self.open_timeout_s = open_timeout_s
        self.is_file = False
        self.fps = camera.fps
        self.finished = False
        self.last_t = self.last_t_camera = 0.0
        self.judged_t = -math.inf
        self.skipped = 0  # complete parts left for a newer one in the same receive
        self._sock: socket.socket | None = None
        self._buf = bytearray()
        self._delimiter = b""
        self._arrival = math.nan  # when the last receive returned
        self._start_t = math.nan  # ... the one that brought the next part's first line
        self._source_clock = SourceClock()
        self._open_ffmpeg = ffmpeg  # the same URL through FFmpeg (VideoCaptureSource)
        self._ffmpeg: FrameReader | None = None  # that, when the server is no MJPEG

    def open(self) -> None:
        """Connect; a server that cannot be reached, or answers with anything else than
        multipart JPEG, is opened by FFmpeg (which says why it cannot)."""
        u = urllib.parse.urlsplit(self.target)
        sock, boundary = None, ""
        if u.scheme.lower() == "http" and u.hostname:
            try:
                sock = socket.create_connection((u.hostname, u.port or 80),
                                                timeout=self.open_timeout_s)
                path = (u.path or "/") + (f"?{u.query}" if u.query else "")
                sock.sendall(f"GET {path} HTTP/1.0\r\nHost: {u.netloc}\r\n\r\n".encode())
                status, headers, rest = response_head(sock)
                kind, _, params = headers.get("content-type", "").partition(";")
                if status == 200 and kind.strip().lower() == MULTIPART and \
                        "chunked" not in headers.get("transfer-encoding", "").lower():
                    boundary = params.strip().partition("boundary=")[2].strip('"')
            except OSError:
                boundary = ""
        if not boundary:
            if sock is not None:
                sock.close()
            self._ffmpeg = self._open_ffmpeg()
            self._ffmpeg.open()
            self.fps = self._ffmpeg.fps
            return
        sock.settimeout(self.service.frame_timeout_s)
        self._sock, self._buf = sock, bytearray(rest)
        # RFC 2046's delimiter is "--" + boundary; some cameras write the boundary alone
        # (then it begins with "--"): either is found by looking for the boundary itself.
        b = boundary.encode()
        self._delimiter = b if b.startswith(b"--") else b"--" + b
        self._arrival = time.monotonic()
        self._start_t = self._arrival if self._delimiter in self._buf else math.nan
        old = self._source_clock  # a reconnection keeps the judgement of its clock
        self._source_clock = SourceClock(old.clock if old.decided else None)

    @property
    def encoded(self) -> bool:
        """Whether :meth:`read_encoded` reads the stream (else FFmpeg, by :meth:`read`)."""
        return self._ffmpeg is None

    def read_encoded(self) -> bytes | None:
        """The newest complete part's JPEG bytes (stamped), or None (closed: opened again
        by the capture's reopening)."""
        if self._sock is None:
            return None
        try:
            arrival, jpeg = self._newest_part()
            while jpeg is None:
                data = self._sock.recv(RECEIVE_BYTES)
                if not data:
                    break
                self._arrival = time.monotonic()
                self._buf += data
                if math.isnan(self._start_t) and self._delimiter in self._buf:
                    self._start_t = self._arrival
                arrival, jpeg = self._newest_part()
        except (OSError, ValueError) as e:
            log.warning("%s: read failed: %s", self.name, e)
            jpeg = None
        if jpeg is None:
            self.close()
            return None
        sc = self._source_clock
        stamp = sc.stamp(math.nan, arrival)
        self.last_t, self.last_t_camera = stamp.t, stamp.t_camera
        if sc.decided and self.judged_t == -math.inf:  # logged once
            self.judged_t = stamp.t
            log.info("%s: clock=%s: no timestamps; frame times from the arrivals, "
                     "filtered on their interval (%.1f ms)", self.name, sc.clock,
                     1e3 * sc.filter.period)
        return jpeg

    def _newest_part(self) -> tuple[float, bytes | None]:
        """The arrival and body of the newest complete part in the buffer
        (``Content-Length`` long, or up to the next delimiter), the buffer left from its
        end; None if none is. A part arrived with its first line: the receives that
        complete a long one each wait for the thread's turn, which is not the camera's."""
        buf, newest, arrival = self._buf, None, math.nan
        while True:
            i = buf.find(self._delimiter)
            if i < 0:
                break
            j = buf.find(b"\r\n\r\n", i)
            if j < 0:
                break
            length = None
            for line in bytes(buf[i:j]).split(b"\r\n")[1:]:
                key, _, value = line.decode("latin-1").partition(":")
                if key.strip().lower() == "content-length":
                    length = int(value)
            start = j + 4
            if length is not None:
                end = start + length
                if len(buf) < end:
                    break
                body = bytes(buf[start:end])
            else:
                end = buf.find(self._delimiter, start)
                if end < 0:
                    break
                body = bytes(buf[start:end]).removesuffix(b"\r\n")
            self.skipped += newest is not None
            newest, arrival = body, self._start_t
            del buf[:end]
            self._start_t = self._arrival if self._delimiter in buf else math.nan
        return arrival, newest

    @staticmethod
    def decode(jpeg: bytes) -> np.ndarray | None:
        """The BGR image of one part (None: not a JPEG)."""
        return cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)

    def read(self) -> np.ndarray | None:
        if self._ffmpeg is not None:
            image = self._ffmpeg.read()
            self.last_t, self.last_t_camera = self._ffmpeg.last_t, self._ffmpeg.last_t_camera
            return image
        jpeg = self.read_encoded()
        return None if jpeg is None else self.decode(jpeg)

    @property
    def clock(self) -> str:
        return self._ffmpeg.clock if self._ffmpeg is not None else self._source_clock.clock

    def judged(self, t: float) -> bool:
        if self._ffmpeg is not None:
            return self._ffmpeg.judged(t)
        return self._source_clock.decided and t >= self.judged_t

    def close(self) -> None:
        if self._ffmpeg is not None:
            self._ffmpeg.close()
            self._ffmpeg = None
        if self._sock is not None:
            self._sock.close()
        self._sock = None
        self._buf = bytearray()
