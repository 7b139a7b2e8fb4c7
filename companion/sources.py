"""Frame sources (camera, stream, video file, synthetic scene) and the capture thread.

The capture thread keeps only the newest frame ("latest wins"), so a slow pipeline drops
frames instead of building a queue and the latency stays one frame. A source that stops
delivering is closed and reopened with exponential backoff; the thread never exits on
its own. A source stuck inside a blocking read stops the thread's ``alive`` clock, which
the service uses to stop the systemd watchdog.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from companion.camera import CameraParams
from companion.service_params import ServiceParams
from companion.types import Frame

log = logging.getLogger("companion.sources")


class SourceError(RuntimeError):
    """A source that cannot be opened as given (a clear message for the user)."""


class FrameSource(Protocol):
    """``read`` returns the next image or None; ``last_t`` is that image's capture time
    on the monotonic clock (what the velocity's dt and the MAVLink ``usec`` are made of)."""

    name: str
    fps: float
    last_t: float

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


class VideoCaptureSource:
    """A camera by index or device path, a stream URL, or a video file (cv2.VideoCapture).

    Files are played at their own frame rate when ``realtime`` (as a camera would deliver
    them), else as fast as they are read; at the end of a file ``read`` returns None
    and ``finished`` is set.
    """

    def __init__(self, target: int | str, camera: CameraParams, service: ServiceParams,
                 is_file: bool = False) -> None:
        self.target = target
        self.name = f"camera:{target}" if isinstance(target, int) else str(target)
        self.camera = camera
        self.service = service
        self.is_file = is_file
        self.fps = camera.fps
        self.finished = False
        self.last_t = 0.0
        self._cap: cv2.VideoCapture | None = None
        self._clock: FrameClock | None = None

    def open(self) -> None:
        cap = cv2.VideoCapture(self.target)
        if not cap.isOpened():
            cap.release()
            raise SourceError(f"{self.name}: cannot be opened")
        if not self.is_file:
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

    def read(self) -> np.ndarray | None:
        if self._cap is None:
            return None
        ok, image = self._cap.read()
        if not ok:
            if self.is_file:
                self.finished = True
            return None
        clock = self._clock
        self.last_t = time.monotonic() if clock is None else clock.stamp(clock.i)
        return image

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class SyntheticSource:
    """The built-in synthetic scene as a live camera (companion.sim)."""

    def __init__(self, scenario: str, service: ServiceParams, seed: int = 0) -> None:
        from companion.sim import SCENARIOS, SyntheticScene

        if scenario not in SCENARIOS:
            raise SourceError(
                f"synthetic:{scenario}: unknown scenario; known: {', '.join(SCENARIOS)}"
            )
        self.scene = SyntheticScene(scenario, seed=seed)
        self.name = f"synthetic:{scenario}"
        self.fps = self.scene.fps
        self.finished = False
        self.last_t = 0.0
        self._clock = FrameClock(self.fps, service.realtime)

    def open(self) -> None:
        self._clock.start()

    def read(self) -> np.ndarray | None:
        # Like a camera, the scene runs on while we are busy: render the frame that is
        # due now (skipping the ones missed), stamped with the time it was "taken".
        clock = self._clock
        index = clock.due() if clock.realtime else clock.i
        self.last_t = clock.stamp(index)
        image, _ = self.scene.render(index)
        return image

    def close(self) -> None:
        pass


def open_source(spec: str, camera: CameraParams, service: ServiceParams) -> FrameSource:
    """A source from its command-line spelling (DESIGN.md ``--source``).

    ``SOURCE?faults=PLAN`` wraps the source in :class:`companion.faults.FaultySource`
    (fault injection for tests and for rehearsing failures on the bench).
    """
    spec, _, plan = spec.partition("?faults=")
    source = _open_plain(spec, camera, service)
    if plan:
        from companion.faults import FaultySource

        return FaultySource(source, plan)
    return source


def _open_plain(spec: str, camera: CameraParams, service: ServiceParams) -> FrameSource:
    if spec == "synthetic" or spec.startswith("synthetic:"):
        return SyntheticSource(spec.partition(":")[2] or "clear", service)
    if spec.startswith("camera:"):
        index = spec.partition(":")[2]
        if not index.isdigit():
            raise SourceError(f"{spec}: camera index must be a number, e.g. camera:0")
        return VideoCaptureSource(int(index), camera, service)
    if spec.startswith("/dev/"):
        return VideoCaptureSource(spec, camera, service)
    if "://" in spec:
        return VideoCaptureSource(spec, camera, service)
    if not Path(spec).is_file():
        raise SourceError(f"{spec}: no such video file (or use camera:N, /dev/videoN, a "
                          "stream URL or synthetic[:SCENARIO])")
    return VideoCaptureSource(spec, camera, service, is_file=True)


def frame_problem(image: object, width: int, height: int) -> str | None:
    """Why a delivered image cannot be processed, or None if it can."""
    if not isinstance(image, np.ndarray) or image.size == 0:
        return "empty"
    if image.dtype != np.uint8:
        return f"dtype {image.dtype}"
    if image.ndim != 3 or image.shape[2] != 3:
        return f"shape {image.shape}"
    if image.shape[:2] != (height, width):
        return f"size {image.shape[1]}x{image.shape[0]}"
    return None


@dataclass
class CaptureStats:
    frames: int = 0
    dropped: int = 0
    failed_reads: int = 0
    reopens: int = 0
    lost: bool = True
    finished: bool = False


class Capture:
    """Runs a source in its own thread; the consumer takes the newest frame."""

    def __init__(self, source: FrameSource, service: ServiceParams, *,
                 lossless: bool = False) -> None:
        self.source = source
        self.service = service
        self.lossless = lossless  # hand over every frame (as-fast-as-possible file play)
        self.stats = CaptureStats()
        self._deadline = time.monotonic() + 5.0
        self._cond = threading.Condition()
        self._frame: Frame | None = None
        self._taken = True
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="capture", daemon=True)
        self._index = 0

    def start(self) -> None:
        self._thread.start()

    def alive(self, now: float) -> bool:
        """False once the thread overstays a read or a wait: a source stuck in the driver."""
        return now <= self._deadline

    def _expect(self, seconds: float) -> None:
        self._deadline = time.monotonic() + seconds + 1.0

    def stop(self, timeout: float = 1.0) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        self._thread.join(timeout)
        self.source.close()

    def latest(self, timeout: float) -> Frame | None:
        """The newest frame not yet taken, waiting up to ``timeout`` seconds."""
        with self._cond:
            if self._taken:
                self._cond.wait_for(lambda: not self._taken or self._stop.is_set(), timeout)
            if self._taken:
                return None
            self._taken = True
            self._cond.notify_all()
            return self._frame

    def _publish(self, image: np.ndarray) -> None:
        frame = Frame(index=self._index, t=self.source.last_t, image=image)
        self._index += 1
        with self._cond:
            if self.lossless:
                self._cond.wait_for(lambda: self._taken or self._stop.is_set())
            elif not self._taken:
                self.stats.dropped += 1
            self._frame = frame
            self._taken = False
            self.stats.frames += 1
            self._cond.notify_all()

    def _run(self) -> None:
        backoff = self.service.reopen_backoff_min_s
        opened = False
        last_frame_t = time.monotonic()
        while not self._stop.is_set():
            if not opened:
                self._expect(self.service.frame_timeout_s + 5.0)
                try:
                    self.source.open()
                    opened = True
                    last_frame_t = time.monotonic()
                    if self.stats.reopens:
                        log.info("%s: reopened", self.source.name)
                    backoff = self.service.reopen_backoff_min_s
                except Exception as e:  # noqa: BLE001 - any driver error means "not now"
                    if self.stats.reopens == 0 or backoff >= self.service.reopen_backoff_max_s:
                        log.warning("%s: %s; retrying every %.1f s at most",
                                    self.source.name, e, self.service.reopen_backoff_max_s)
                    self.stats.reopens += 1
                    self.stats.lost = True
                    self._expect(backoff)
                    self._stop.wait(backoff)
                    backoff = min(backoff * 2, self.service.reopen_backoff_max_s)
                    continue
            self._expect(self.service.frame_timeout_s + 1.0 / self.source.fps)
            try:
                image = self.source.read()
            except Exception as e:  # noqa: BLE001
                log.warning("%s: read failed: %s", self.source.name, e)
                image = None
            now = time.monotonic()
            if image is not None:
                self.stats.lost = False
                last_frame_t = now
                self._expect(self.service.frame_timeout_s + 1.0 / self.source.fps)
                self._publish(image)
                continue
            if getattr(self.source, "finished", False):
                self.stats.finished = True
                self._expect(0.05)
                self._stop.wait(0.05)
                continue
            self.stats.failed_reads += 1
            if now - last_frame_t > self.service.frame_timeout_s:
                if not self.stats.lost:
                    log.warning("%s: no frame for %.1f s; reopening", self.source.name,
                                now - last_frame_t)
                self.stats.lost = True
                self.source.close()
                opened = False
                self.stats.reopens += 1
            else:
                self._expect(0.01)
                self._stop.wait(0.01)
