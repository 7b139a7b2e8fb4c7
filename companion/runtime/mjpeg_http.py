"""An MJPEG-over-HTTP camera (``multipart/x-mixed-replace``, as mjpg-streamer serves it)
read without FFmpeg, each JPEG decoded only when the pipeline takes it (issue 34).

FFmpeg decodes every frame it reads; a service that keeps up with 12 of 30 frames/s then
spends most of its decoding on frames it drops (at a 25 % quota, a quarter of the budget).
Here the capture thread reads each part's bytes and stamps its arrival
(:class:`~companion.runtime.frame_time.SourceClock`, no timestamps: the arrivals'
clock); :meth:`MjpegHttpSource.read_encoded` hands the bytes over and
:meth:`~MjpegHttpSource.decode` makes the BGR image in the taker's thread. ``read``
decodes at once (the plain :class:`~companion.runtime.sources.FrameSource`). A server
that answers with anything else than multipart JPEG is read by FFmpeg as before.
"""

from __future__ import annotations

import http.client
import logging
import math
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


class MjpegHttpSource:
    """``http(s)://...``: multipart JPEG parts read as bytes, else FFmpeg's reader."""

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
        self._conn: http.client.HTTPConnection | None = None
        self._resp: http.client.HTTPResponse | None = None
        self._boundary: tuple[bytes, ...] = ()
        self._in_part = False  # the next part's boundary line already read, ...
        self._next_arrival = math.nan  # ... at this time
        self._source_clock = SourceClock()
        self._open_ffmpeg = ffmpeg  # the same URL through FFmpeg (VideoCaptureSource)
        self._ffmpeg: FrameReader | None = None  # that, when the server is no MJPEG

    def open(self) -> None:
        """Connect; a server that cannot be reached, or answers with anything else than
        multipart JPEG, is opened by FFmpeg (which says why it cannot)."""
        u = urllib.parse.urlsplit(self.target)
        cls = http.client.HTTPSConnection if u.scheme.lower() == "https" else \
            http.client.HTTPConnection
        conn = cls(u.hostname or "", u.port, timeout=self.open_timeout_s)
        try:
            conn.request("GET", (u.path or "/") + (f"?{u.query}" if u.query else ""))
            resp = conn.getresponse()
            kind, _, params = (resp.getheader("Content-Type") or "").partition(";")
            boundary = params.strip().partition("boundary=")[2].strip('"')
            multipart = resp.status == 200 and kind.strip().lower() == MULTIPART
        except (OSError, http.client.HTTPException):
            multipart, boundary = False, ""
        if not multipart or not boundary:
            conn.close()
            self._ffmpeg = self._open_ffmpeg()
            self._ffmpeg.open()
            self.fps = self._ffmpeg.fps
            return
        if conn.sock is not None:
            conn.sock.settimeout(self.service.frame_timeout_s)
        self._conn, self._resp, self._in_part = conn, resp, False
        # RFC 2046's delimiter is "--" + boundary; some cameras write the boundary alone
        b = boundary.encode()
        self._boundary = (b"--" + b, b) if b.startswith(b"--") else (b"--" + b,)
        old = self._source_clock  # a reconnection keeps the judgement of its clock
        self._source_clock = SourceClock(old.clock if old.decided else None)

    @property
    def encoded(self) -> bool:
        """Whether :meth:`read_encoded` reads the stream (else FFmpeg, by :meth:`read`)."""
        return self._ffmpeg is None

    def read_encoded(self) -> bytes | None:
        """The next part's JPEG bytes (stamped), or None (closed: opened again by the
        capture's reopening)."""
        if self._resp is None:
            return None
        try:
            arrival, jpeg = self._part(self._resp)
        except (OSError, http.client.HTTPException, ValueError) as e:
            log.warning("%s: read failed: %s", self.name, e)
            arrival, jpeg = math.nan, None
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

    def _part(self, resp: http.client.HTTPResponse) -> tuple[float, bytes | None]:
        """One part: its arrival (when its first line came: one wait for the thread's
        turn, as FFmpeg's read has, not one per read of its body), its body
        (``Content-Length`` long, or up to the next boundary); None at the end."""
        if self._in_part:  # the last part's end was this one's boundary
            self._in_part, arrival = False, self._next_arrival
        else:
            line = resp.readline()
            arrival = time.monotonic()
            while line and not line.startswith(self._boundary):
                line = resp.readline()
                arrival = time.monotonic()
            if not line:
                return arrival, None
        length = None
        while True:
            line = resp.readline()
            if not line:
                return arrival, None
            if not line.strip():
                break
            key, _, value = line.decode("latin-1").partition(":")
            if key.strip().lower() == "content-length":
                length = int(value)
        if length is not None:
            body = resp.read(length)
            return arrival, body if len(body) == length else None
        chunks = []
        line = resp.readline()
        while line and not line.startswith(self._boundary):
            chunks.append(line)
            line = resp.readline()
        self._in_part, self._next_arrival = bool(line), time.monotonic()
        return arrival, b"".join(chunks).removesuffix(b"\r\n") if line else None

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
        if self._conn is not None:
            self._conn.close()
        self._conn = self._resp = None
