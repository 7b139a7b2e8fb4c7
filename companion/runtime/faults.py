"""Fault injection into a frame source: ``--source SOURCE?faults=PLAN``.

PLAN is a comma-separated list of ``KIND@START[-END]``, times in seconds since the source
was first opened; without END a fault lasts to the end. Kinds:

- ``vanish``: the camera disappears (reads fail, reopening fails) and comes back at END;
- ``freeze``: the driver hangs inside ``read`` (never returns until END);
- ``empty``, ``truncated``, ``wrongsize``, ``grey``, ``float``: frames that are empty, cut
  short, of the wrong size, single-channel, or float with NaNs;
- ``black``, ``white``: all-black or saturated frames;
- ``repeat``: the same frame delivered again and again (a frozen sensor).

It rehearses on the bench what a cable fault does at sea, and the fault tests use it: the
plan's clock origin is logged as ``fault plan armed at monotonic T`` (seconds).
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


@dataclass(frozen=True)
class Fault:
    kind: str
    start_s: float
    end_s: float

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.end_s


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

    def open(self) -> None:
        if self._active("vanish"):
            raise SourceError(f"{self.inner.name}: no such device (fault injected)")
        self.inner.open()

    def read(self) -> np.ndarray | None:
        freeze = self._active("freeze")
        if freeze:
            time.sleep(min(freeze.end_s - self._t(), 3600.0))
        if self._active("vanish"):
            time.sleep(1.0 / self.fps)
            return None
        image = self.inner.read()
        if image is None:
            return None
        return self._corrupt(image)

    def _corrupt(self, image: np.ndarray) -> np.ndarray:
        t = self._t()
        kinds = {f.kind for f in self.faults if f.active(t)}
        if "repeat" in kinds and self._last is not None:
            return self._last.copy()
        self._last = image
        if "empty" in kinds:
            return np.zeros((0, 0, 3), np.uint8)
        if "truncated" in kinds:
            return image[: image.shape[0] // 3]
        if "wrongsize" in kinds:
            return np.ascontiguousarray(image[::2, ::2])
        if "grey" in kinds:
            return image[:, :, 1].copy()
        if "float" in kinds:
            out = image.astype(np.float32)
            out[::7, ::5] = np.nan
            return out
        if "black" in kinds:
            return np.zeros_like(image)
        if "white" in kinds:
            return np.full_like(image, 255)
        return image

    def close(self) -> None:
        self.inner.close()
