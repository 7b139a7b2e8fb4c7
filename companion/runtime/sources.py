"""Frame sources: camera, stream, video file and the synthetic scene.

A source opens, reads one BGR image at a time (None when none came) and closes; it
stamps each image with its capture time (``last_t``). A video file plays at its own
frame rate, as a camera would deliver it, unless the service runs ``--fast``.

A network stream (``rtsp://``, an ``.sdp`` file of RTP/UDP, ``udp://``, ``http://`` but
MJPEG: :mod:`~companion.runtime.mjpeg_http`) goes through OpenCV's FFmpeg reader with
low-delay options (:func:`stream_options`): no input buffering of RTP and UDP, one
decoder thread where OpenCV 4.7+ allows it (FFmpeg's frame threads hold each frame back
by one interval per extra thread: 155 ms instead of 89 on a 15 frames/s RTSP stream with
two cores; see ``DECODER_FRAMES``), an SDP file's protocols allowed, and open and read
timeouts so that a vanished server is noticed and reopened within ``frame_timeout_s``
(FFmpeg's own wait is 30 s). ``rtspt://`` (TCP) and ``rtspu://`` (UDP), GStreamer's
spellings, choose RTSP's transport; plain ``rtsp://`` tries TCP first (OpenCV's default).
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from companion.runtime.frame_time import SourceClock
from companion.runtime.mjpeg_http import MjpegHttpSource
from companion.runtime.service_params import ServiceParams
from companion.vision.camera import CameraParams

log = logging.getLogger("companion.runtime.sources")

OPEN_TIMEOUT_S = 10.0  # a stream's connection and first frames (FFmpeg probes ~2 s)
_ENV = "OPENCV_FFMPEG_CAPTURE_OPTIONS"  # read by OpenCV at each open: set under a lock
_env_lock = threading.Lock()


class SourceError(RuntimeError):
    """A source that cannot be opened as given (a clear message for the user)."""


class FrameSource(Protocol):
    """``read`` returns the next image or None; ``last_t`` is that image's capture time
    on the monotonic clock (what attitude lookup and the MAVLink ``usec`` are made of),
    ``last_t_camera`` the same on the camera's own clock where it has one
    (:mod:`companion.runtime.frame_time`; the velocity's dt is made of it)."""

    name: str
    fps: float
    last_t: float
    last_t_camera: float

    def open(self) -> None: ...
    def read(self) -> np.ndarray | None: ...
    def close(self) -> None: ...


class FrameClock:
    """Capture times of a source that plays at its own frame rate (a file, the scene).

    Frame i is stamped ``t0 + i / fps`` — the time the camera would have taken it — and,
    when ``realtime``, delivered no earlier than that. A consumer that falls more than a
    second behind restarts the clock rather than being fed a backlog.
    """

    def __init__(self, fps: float, realtime: bool) -> None:
        self.fps = fps
        self.realtime = realtime
        self.start()

    def start(self) -> None:
        self.t0 = time.monotonic()
        self.i = 0

    def due(self) -> int:
        """Index of the frame a live camera would be delivering now."""
        return max(self.i, int((time.monotonic() - self.t0) * self.fps))

    def stamp(self, index: int) -> float:
        """Wait for frame ``index`` (when realtime) and return its capture time."""
        t = self.t0 + index / self.fps
        if self.realtime:
            delay = t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -1.0:
                self.t0, index = time.monotonic(), 0
                t = self.t0
        self.i = index + 1
        return t


def is_stream(spec: str) -> bool:
    """A network stream: a URL, or an SDP file describing an RTP stream."""
    return "://" in spec or spec.lower().endswith(".sdp")


def stream_options(spec: str, service: ServiceParams) -> tuple[str, str, list[int]]:
    """``(url, FFmpeg options, VideoCapture parameters)`` of a network stream: the URL
    FFmpeg opens (``rtspt://``/``rtspu://`` as ``rtsp://``), the low-delay options in
    OPENCV_FFMPEG_CAPTURE_OPTIONS's form (``key;value|key;value``; the user's own from
    the environment appended, so that theirs win) and the open parameters."""
    options = {}
    scheme, sep, rest = spec.partition("://")
    scheme = scheme.lower()
    sdp = spec.lower().endswith(".sdp")
    if sdp or scheme in ("rtsp", "rtspt", "rtspu", "rtp", "udp"):
        # the probe's packets not kept for the decoder: no backlog of ~2 s at each
        # (re)connection (over HTTP or TCP a file's first frames would be lost with them)
        options["fflags"] = "nobuffer"
    if sep and scheme in ("rtspt", "rtspu"):
        options["rtsp_transport"] = "tcp" if scheme == "rtspt" else "udp"
        spec = "rtsp://" + rest
    elif sep and scheme == "rtsp":
        options["rtsp_flags"] = "prefer_tcp"
    if sdp:
        options["protocol_whitelist"] = "file,udp,rtp"
    text = "|".join(f"{k};{v}" for k, v in options.items())
    user = os.environ.get(_ENV, "")
    params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, round(1e3 * OPEN_TIMEOUT_S),
              cv2.CAP_PROP_READ_TIMEOUT_MSEC, round(1e3 * service.frame_timeout_s)]
    if hasattr(cv2, "CAP_PROP_N_THREADS"):  # OpenCV 4.7+; Debian's 4.6 picks its own
        params += [cv2.CAP_PROP_N_THREADS, 1]
    return spec, f"{text}|{user}" if user else text, params


def open_stream(spec: str, service: ServiceParams) -> cv2.VideoCapture:
    """A network stream opened with :func:`stream_options`."""
    url, options, params = stream_options(spec, service)
    with _env_lock:
        user = os.environ.get(_ENV)
        os.environ[_ENV] = options
        try:
            return cv2.VideoCapture(url, cv2.CAP_FFMPEG, params)
        finally:
            if user is None:
                del os.environ[_ENV]
            else:
                os.environ[_ENV] = user


class VideoCaptureSource:
    """A camera by index or device path, a stream URL, or a video file (cv2.VideoCapture).

    Files are played at their own frame rate when ``realtime`` (as a camera would deliver
    them), else as fast as they are read; at the end of a file ``read`` returns None
    and ``finished`` is set (or, with ``loop_video``, the file starts again, its frames'
    times going on).
    """

    def __init__(self, target: int | str, camera: CameraParams, service: ServiceParams,
                 is_file: bool = False, pixel_format: str = "") -> None:
        self.target = target
        self.name = f"camera:{target}" if isinstance(target, int) else str(target)
        self.pixel_format = pixel_format  # a V4L2 device's FOURCC (MJPG, YUYV), or the default
        self.camera = camera
        self.service = service
        self.is_file = is_file
        self.fps = camera.fps
        self.finished = False
        self.last_t = self.last_t_camera = 0.0
        self._cap: cv2.VideoCapture | None = None
        self._clock: FrameClock | None = None
        self._source_clock = SourceClock()
        self.judged_t = -math.inf  # frames from this capture time on carry the judged clock

    def open(self) -> None:
        if isinstance(self.target, str) and not self.is_file and is_stream(self.target):
            cap = open_stream(self.target, self.service)
        else:
            cap = cv2.VideoCapture(self.target)
        if not cap.isOpened():
            cap.release()
            raise SourceError(f"{self.name}: cannot be opened")
        if not self.is_file:
            if self.pixel_format:  # before the size: V4L2 sizes depend on the format
                cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*self.pixel_format))
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.camera.width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.camera.height)
            cap.set(cv2.CAP_PROP_FPS, self.camera.fps)
            if self.service.exposure >= 0:
                cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)
                cap.set(cv2.CAP_PROP_EXPOSURE, self.service.exposure)
        fps = cap.get(cv2.CAP_PROP_FPS)
        self.fps = fps if fps and 0 < fps < 1000 else self.camera.fps
        self._cap = cap
        self._clock = FrameClock(self.fps, self.service.realtime) if self.is_file else None
        # a reconnection to the same source keeps the judgement of its clock
        old = self._source_clock
        self._source_clock = SourceClock(old.clock if old.decided else None)

    def read(self) -> np.ndarray | None:
        if self._cap is None:
            return None
        ok, image = self._cap.read()
        if not ok and self.is_file and self.service.loop_video:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, image = self._cap.read()
        if not ok:
            if self.is_file:
                self.finished = True
            return None
        clock = self._clock
        if clock is not None:
            self.last_t = self.last_t_camera = clock.stamp(clock.i)
            return image
        # V4L2's buffer time or the stream's presentation time, in milliseconds
        sc = self._source_clock
        stamp = sc.stamp(1e-3 * self._cap.get(cv2.CAP_PROP_POS_MSEC), time.monotonic())
        self.last_t, self.last_t_camera = stamp.t, stamp.t_camera
        if sc.decided and self.judged_t == -math.inf:  # logged once
            self.judged_t = stamp.t
            log.info("%s: clock=%s: %s; frame times from %s", self.name, sc.clock,
                     "no timestamps" if math.isnan(sc.rate) else
                     f"its timestamps advance {1 / sc.rate:.4f} s per second of arrivals",
                     "its timestamps" if sc.clock == "source" else
                     f"the arrivals, filtered on their interval "
                     f"({1e3 * sc.filter.period:.1f} ms)")
        return image

    @property
    def clock(self) -> str:
        """``source`` (the camera's timestamps, a file's frame rate) or ``arrival``."""
        return "source" if self._clock is not None else self._source_clock.clock

    def judged(self, t: float) -> bool:
        """Whether the frame captured at ``t`` carries the judged clock (a file's frame
        rate always; a live source's from the frame its clock was judged on)."""
        return self._clock is not None or self._source_clock.decided and t >= self.judged_t

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class SyntheticSource:
    """The built-in synthetic scene as a live camera (companion.sim)."""

    def __init__(self, scenario: str, service: ServiceParams, seed: int = 0) -> None:
        from companion.sim import SCENARIOS, SyntheticScene
        from companion.sim.scenarios import MissingExtra

        if scenario not in SCENARIOS:
            raise SourceError(
                f"synthetic:{scenario}: unknown scenario; known: {', '.join(SCENARIOS)}"
            )
        try:
            self.scene = SyntheticScene(scenario, seed=seed)
        except MissingExtra as e:
            raise SourceError(f"synthetic:{scenario}: {e}") from None
        self.name = f"synthetic:{scenario}"
        self.fps = self.scene.fps
        self.finished = False
        self.last_t = self.last_t_camera = 0.0
        self._clock = FrameClock(self.fps, service.realtime)

    def open(self) -> None:
        self._clock.start()

    def read(self) -> np.ndarray | None:
        # Like a camera, the scene runs on while we are busy: render the frame that is
        # due now (skipping the ones missed), stamped with the time it was "taken".
        clock = self._clock
        index = clock.due() if clock.realtime else clock.i
        self.last_t = self.last_t_camera = clock.stamp(index)
        image, _ = self.scene.render(index)
        return image

    def close(self) -> None:
        pass


def _unwrapped(source: object) -> object:
    """The source a FaultySource (companion.runtime.faults) wraps, or the source."""
    return getattr(source, "inner", source)


def clock_of(source: object) -> str:
    """What a source's frame times come from: ``arrival`` for a live stream whose own
    clock is not the camera's (:mod:`companion.runtime.frame_time`), else ``source``."""
    source = _unwrapped(source)
    return getattr(source, "clock", "source")


def clock_judged(source: object, t: float) -> bool:
    """Whether the frame captured at ``t`` carries a judged clock: always but for a live
    stream's first seconds, until :class:`SourceClock` has judged its clock (the gate is
    held closed meanwhile: the frames may carry a made-up one)."""
    source = _unwrapped(source)
    judged = getattr(source, "judged", None)
    return judged is None or judged(t)


# What a frame's time (the least-delay mapping, the arrival filter) leaves out of the true
# capture-to-message latency, measured on loopback (docs/decisions.md, issue 31): FFmpeg's
# H.264 parser closes a frame when the next one begins (one interval), then transport and
# decoding (5-22 ms: ffmpeg's RTP sender, GStreamer's RTSP server); MJPEG over HTTP ~3 ms.
# MPEG-TS over UDP 72 ms (ffmpeg's muxer and FFmpeg's demuxer, 15 frames/s).
# A camera's own encoder adds its delay to these; V4L2's buffer time is the capture's.
H264_HIDDEN_S = 0.02
MPEGTS_HIDDEN_S = 0.072
MJPEG_HIDDEN_S = 0.003
# Frames the H.264 decoder holds: one with a single decoder thread (OpenCV 4.7+'s
# CAP_PROP_N_THREADS); OpenCV 4.6 (Debian's, the vehicle's) gives FFmpeg one frame thread
# per CPU, each holding a frame one interval more, and takes no option against it
# (measured on 2 cores: RTSP p50 174 ms against 106-128 with one thread).
DECODER_FRAMES = 1 if hasattr(cv2, "CAP_PROP_N_THREADS") else min(os.cpu_count() or 1, 16)


def hidden_delay_s(source: object) -> float:
    """The part of a source's capture-to-message latency its frame times leave out:
    ``VISO_DELAY_MS`` is the status line's ``latency_ms_p50`` plus this (``viso_delay_ms``)."""
    source = _unwrapped(source)
    target = getattr(source, "target", None)
    if not isinstance(target, str) or getattr(source, "is_file", True) or \
            not is_stream(target):
        return 0.0
    if target.lower().startswith(("http://", "https://")):
        return MJPEG_HIDDEN_S
    transport = MPEGTS_HIDDEN_S if target.lower().startswith("udp://") else H264_HIDDEN_S
    return DECODER_FRAMES / max(source.fps, 1.0) + transport


def is_simulated(spec: str) -> bool:
    """A source that is not a live camera: the synthetic scene, SITL, a video file."""
    spec = spec.partition("?faults=")[0]
    if spec.startswith(("synthetic", "sitl")):
        return True
    return not (spec.startswith(("camera:", "/dev/")) or is_stream(spec))


def open_source(spec: str, camera: CameraParams, service: ServiceParams) -> FrameSource:
    """A source from its command-line spelling (DESIGN.md ``--source``)."""
    if spec == "synthetic" or spec.startswith("synthetic:"):
        return SyntheticSource(spec.partition(":")[2] or "clear", service)
    if spec.startswith(("camera:", "/dev/")):
        device, _, fmt = spec.partition("?format=")
        if fmt and not (len(fmt) == 4 and fmt.isascii() and fmt.isalnum()):
            raise SourceError(f"{spec}: the pixel format is a V4L2 FOURCC, e.g. "
                              f"{device}?format=MJPG or ?format=YUYV")
        if device.startswith("/dev/"):
            return VideoCaptureSource(device, camera, service, pixel_format=fmt.upper())
        index = device.partition(":")[2]
        if not index.isdigit():
            raise SourceError(f"{spec}: camera index must be a number, e.g. camera:0")
        return VideoCaptureSource(int(index), camera, service, pixel_format=fmt.upper())
    if spec.lower().startswith(("http://", "https://")):  # MJPEG read here, else FFmpeg
        return MjpegHttpSource(spec, camera, service, OPEN_TIMEOUT_S,
                               lambda: VideoCaptureSource(spec, camera, service))
    if "://" in spec:
        return VideoCaptureSource(spec, camera, service)
    if spec.lower().endswith(".sdp"):
        if not Path(spec).is_file():
            raise SourceError(f"{spec}: no such SDP file (an RTP stream's description)")
        return VideoCaptureSource(spec, camera, service)
    if not Path(spec).is_file():
        raise SourceError(f"{spec}: no such video file (or use camera:N, /dev/videoN, a "
                          "stream URL, an .sdp file or synthetic[:SCENARIO])")
    return VideoCaptureSource(spec, camera, service, is_file=True)
