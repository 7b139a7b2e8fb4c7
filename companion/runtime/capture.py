"""The capture thread: runs a frame source and hands the newest frame to the service.

The thread keeps only the newest frame ("latest wins"), so a slow pipeline drops frames
instead of building a queue and the latency stays one frame; a source that hands over
encoded frames (:mod:`companion.runtime.mjpeg_http`) has only the taken ones decoded, in
the taker's thread. A source that stops delivering is closed and reopened with
exponential backoff; the thread never exits on its own. A source stuck inside a blocking
read stops the thread's ``alive`` clock, which the service uses to stop the systemd
watchdog.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import numpy as np

from companion.runtime.service_params import ServiceParams
from companion.runtime.sources import FrameSource
from companion.types import Frame

log = logging.getLogger("companion.runtime.capture")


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
        self._encoded: bytes | None = None  # the newest frame's, when the source's are
        self._skipped = 0  # the source's own skipped frames, counted so far
        self._taken = True
        self.decode_s = 0.0  # the last frame taken's decode (the loop's work, not a wait)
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
            frame, encoded = self._frame, self._encoded
        self.decode_s = 0.0
        if encoded is None:
            return frame
        t0 = time.perf_counter()
        image = self.source.decode(encoded)
        self.decode_s = time.perf_counter() - t0
        if image is None:  # not a JPEG: as a failed read (FFmpeg skips such a frame)
            self.stats.failed_reads += 1
            return None
        return Frame(frame.index, frame.t, image, frame.t_camera)

    def _publish(self, image: np.ndarray | bytes) -> None:
        encoded = image if isinstance(image, bytes) else None
        frame = Frame(index=self._index, t=self.source.last_t,
                      image=None if encoded is not None else image,
                      t_camera=self.source.last_t_camera)
        self._index += 1
        with self._cond:
            if self.lossless:
                self._cond.wait_for(lambda: self._taken or self._stop.is_set())
            elif not self._taken:
                self.stats.dropped += 1
            self._frame, self._encoded = frame, encoded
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
                image = self.source.read_encoded() if getattr(self.source, "encoded", False) \
                    else self.source.read()
            except Exception as e:  # noqa: BLE001
                log.warning("%s: read failed: %s", self.source.name, e)
                image = None
            now = time.monotonic()
            skipped = getattr(self.source, "skipped", 0)  # parts a newer one replaced
            self.stats.dropped += skipped - self._skipped
            self._skipped = skipped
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
