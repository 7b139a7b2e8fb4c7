"""Fault injection into a frame source: ``--source SOURCE?faults=PLAN``.

PLAN is a comma-separated list of ``KIND@START[-END]``, seconds since the source was first
opened (no END: to the end). Kinds: ``vanish`` (reads and reopening fail until END),
``freeze`` (the driver hangs inside ``read``), ``empty``, ``truncated``, ``wrongsize``,
``grey``, ``float`` (empty, cut short, wrong size, single-channel, float with NaNs),
``black``, ``white``, ``repeat`` (the same frame again and again: a frozen sensor).

It rehearses on the bench what a cable fault does at sea. The plan's origin is logged as
``fault plan armed at monotonic T``, and each fault as the frames saw it (the windows are
wall-clock; a busy machine reads fewer frames in them), one line when it first acts and
one when it is over: ``fault empty@7-8 began at t=T (frame N)``, ``fault empty@7-8 ended:
acted from t=T1 to T2 on frames N1-N2 (30)``; a vanish names the reads and opens it failed
(``no frame after frame N``). ``t`` is monotonic: the frame's capture time, or the failed
read's; N is the capture's frame index, which the service logs.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from companion.runtime.service_params import ServiceParams
from companion.runtime.sources import FrameSource, SourceError, open_source
from companion.vision.camera import CameraParams

log = logging.getLogger("companion.runtime.faults")

KINDS = ("vanish", "freeze", "empty", "truncated", "wrongsize", "grey", "float", "black",
         "white", "repeat")


@dataclass
class _Acted:
    """What one fault did: first and last time it acted, on which frames, how often."""

    first_t: float
    last_t: float
    first_frame: int | None
    last_frame: int | None
    count: int = 1


@dataclass(frozen=True)
class Fault:
    kind: str
    start_s: float
    end_s: float

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.end_s


def _float_nan(image: np.ndarray) -> np.ndarray:
    out = image.astype(np.float32)
    out[::7, ::5] = np.nan
    return out


# What each fault on frames makes of a frame (and of the last good one), in precedence order
CORRUPTIONS = {
    "repeat": lambda image, last: last.copy(),
    "empty": lambda image, last: np.zeros((0, 0, 3), np.uint8),
    "truncated": lambda image, last: image[: image.shape[0] // 3],
    "wrongsize": lambda image, last: np.ascontiguousarray(image[::2, ::2]),
    "grey": lambda image, last: image[:, :, 1].copy(),
    "float": lambda image, last: _float_nan(image),
    "black": lambda image, last: np.zeros_like(image),
    "white": lambda image, last: np.full_like(image, 255),
}


def parse_plan(plan: str) -> list[Fault]:
    faults = []
    for item in filter(None, (p.strip() for p in plan.split(","))):
        kind, sep, span = item.partition("@")
        if kind not in KINDS or not sep:
            raise SourceError(f"faults: {item!r}: expected KIND@START[-END], KIND one of "
                              f"{', '.join(KINDS)}")
        start, _, end = span.partition("-")
        try:
            fault = Fault(kind, float(start), float(end) if end else float("inf"))
        except ValueError:
            raise SourceError(f"faults: {item!r}: times must be seconds") from None
        if fault.end_s <= fault.start_s:
            raise SourceError(f"faults: {item!r}: END must be after START")
        faults.append(fault)
    return faults


def open_planned_source(spec: str, camera: CameraParams,
                        service: ServiceParams) -> FrameSource:
    """``SOURCE[?faults=PLAN]``: the source, wrapped in :class:`FaultySource` with a plan."""
    spec, _, plan = spec.partition("?faults=")
    source = open_source(spec, camera, service)
    return FaultySource(source, plan) if plan else source


class FaultySource:
    """Wraps a source and corrupts, drops or stalls its frames as the plan says."""

    def __init__(self, inner: FrameSource, plan: str) -> None:
        self.inner = inner
        self.faults = parse_plan(plan)
        self.name = f"{inner.name}?faults={plan}"
        self.fps = inner.fps
        self._t0: float | None = None
        self._last: np.ndarray | None = None
        self._frames = 0  # frames returned: the index of the next one
        self._acted: dict[int, _Acted] = {}  # by position in the plan, while its window lasts

    @property
    def last_t(self) -> float:
        return self.inner.last_t

    @property
    def last_t_camera(self) -> float:
        return self.inner.last_t_camera

    @property
    def finished(self) -> bool:
        return getattr(self.inner, "finished", False)

    def _t(self) -> float:
        if self._t0 is None:
            self._t0 = time.monotonic()
            # CLOCK_MONOTONIC is system-wide: a test places the windows on its own clock
            log.warning("fault plan armed at monotonic %.6f: %s", self._t0,
                        ", ".join(f"{f.kind}@{f.start_s:g}-{f.end_s:g}" for f in self.faults))
        return time.monotonic() - self._t0

    def _active(self, kind: str) -> Fault | None:
        t = self._t()
        return next((f for f in self.faults if f.kind == kind and f.active(t)), None)

    def _name(self, fault: Fault) -> str:
        return f"{fault.kind}@{fault.start_s:g}-{fault.end_s:g}"

    def _act(self, fault: Fault, t: float, frame: int | None) -> None:
        """``fault`` acted at ``t`` (on ``frame``, or on a read or open without one)."""
        i = self.faults.index(fault)
        acted = self._acted.get(i)
        if acted is None:
            self._acted[i] = _Acted(t, t, frame, frame)
            log.info("fault %s began at t=%.6f (%s)", self._name(fault), t,
                     f"frame {frame}" if frame is not None
                     else f"no frame after frame {self._frames - 1}")
            return
        acted.last_t, acted.count = t, acted.count + 1
        if frame is not None:
            acted.last_frame = frame
            if acted.first_frame is None:
                acted.first_frame = frame

    def _settle(self) -> None:
        """One line for each fault whose window is over, saying what it did."""
        t = self._t()
        for i in [i for i in self._acted if not self.faults[i].active(t)]:
            a = self._acted.pop(i)
            on = (f"frames {a.first_frame}-{a.last_frame} ({a.count})"
                  if a.first_frame is not None else f"{a.count} reads and opens, no frame")
            log.info("fault %s ended: acted from t=%.6f to %.6f on %s",
                     self._name(self.faults[i]), a.first_t, a.last_t, on)

    def open(self) -> None:
        self._settle()
        vanish = self._active("vanish")
        if vanish:
            self._act(vanish, time.monotonic(), None)
            raise SourceError(f"{self.inner.name}: no such device (fault injected)")
        self.inner.open()

    def read(self) -> np.ndarray | None:
        self._settle()
        freeze = self._active("freeze")
        if freeze:
            self._act(freeze, time.monotonic(), None)
            time.sleep(min(freeze.end_s - self._t(), 3600.0))
        vanish = self._active("vanish")
        if vanish:
            self._act(vanish, time.monotonic(), None)
            time.sleep(1.0 / self.fps)
            return None
        image = self.inner.read()
        if image is None:
            return None
        image = self._corrupt(image)
        self._frames += 1
        return image

    def _corrupt(self, image: np.ndarray) -> np.ndarray:
        t = self._t()
        active = {f.kind: f for f in reversed(self.faults) if f.active(t)}
        kind = next((k for k in CORRUPTIONS if k in active
                     and (k != "repeat" or self._last is not None)), None)
        if kind != "repeat":
            self._last = image
        if kind is None:
            return image
        self._act(active[kind], self.inner.last_t, self._frames)
        return CORRUPTIONS[kind](image, self._last)

    def close(self) -> None:
        self.inner.close()
