"""What the frame path hands the commissioning page: references, never copies or drawing.

The service (or replay) loop calls :meth:`WebHub.publish` once per processed frame; it
stores the newest :class:`Snapshot` (references to the frame, the Measurement, the
Estimate and the stages' last details) and appends one short row to the 60 s history.
Everything costly (overlays, JPEG, plots) happens in the web thread at the page's rate.
"""

from __future__ import annotations

import queue
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companion.config import Config
from companion.pipeline import Pipeline
from companion.types import Estimate, Frame, Measurement

HISTORY_S = 60.0
SHED_PAGE_HZ = 2.0
HISTORY_ROWS = 60 * 120  # enough for 60 s at 120 frames/s
# per-frame history columns; stage times are per frame, milliseconds
COLUMNS = ("t", "u", "v", "altitude", "line_offset", "line_angle", "latency_ms",
           "supervisor", "lasers", "line", "rate", "tokens", "motion", "fusion")
STAGES = COLUMNS[7:]


@dataclass(frozen=True)
class Snapshot:
    """One processed frame as the page sees it; the arrays are the pipeline's own."""

    frame: Frame
    m: Measurement
    est: Estimate
    latency_s: float
    line_centroids: np.ndarray  # undistorted pixels (LineDetector.centroids)
    line_flags: np.ndarray  # which centroids the fit used
    line_zone: Any  # LineDetector.zone (a Line in undistorted pixels) or None
    line_zone_half_px: float
    rate_search: tuple[np.ndarray, float] | None  # centre (px), radius (px)
    rate_template_px: float
    token_pairs: np.ndarray  # (N, 2, 2): previous, current pixel
    grey: np.ndarray | None  # the supervisor's thumbnail of a usable image


@dataclass
class Change:
    """A validated tuning change handed to the loop; ``done`` is set once it is applied."""

    config: Config
    apply: Callable[[Pipeline], None] | None  # swaps rebuilt stages in; None: at restart
    done: threading.Event = field(default_factory=threading.Event)


class WebHub:
    """Shared between the loop (writer) and the web thread (reader) by reference swaps."""

    def __init__(self, config: Config, *, source: str, mode: str) -> None:
        self.config = config
        self.source = source
        self.mode = mode  # "run" or "replay"
        self.latest: Snapshot | None = None
        self.history: deque[tuple[float, ...]] = deque(maxlen=HISTORY_ROWS)
        self.processed = 0
        self.state = "starting"
        # read by the web thread when a page asks (thread-safe callables, set by the loop)
        self.link_stats: Callable[[], dict] | None = None  # MavlinkBridge.stats
        self.status: Callable[[], dict] = dict  # the loop's counters: dropped, skipped, ...
        self.downloads: dict[str, Callable[[], Path | None]] = {}  # name -> latest file
        self.paused = threading.Event()  # replay only: the loop holds the current frame
        self.changes: queue.SimpleQueue[Change] = queue.SimpleQueue()
        # the loop sheds the page's cost first (companion.runtime.load_shed): images at
        # SHED_PAGE_HZ, without overlays
        self.shed_page = False
        self._stage_prev: dict[str, float] = {}

    # --- the loop's side --------------------------------------------------------------

    def publish(self, pipeline: Pipeline, frame: Frame, m: Measurement, est: Estimate,
                latency_s: float) -> None:
        """Record one processed frame: a few attribute reads and one history row."""
        s = pipeline.sensor
        stages = s.stage_seconds
        prev = self._stage_prev
        per = [1e3 * (stages.get(k, 0.0) - prev.get(k, 0.0)) for k in STAGES]
        self._stage_prev = dict(stages)
        self.history.append((frame.t, est.u, est.v, est.altitude_m, est.line_offset_m,
                             est.line_angle_rad, 1e3 * latency_s, *per))
        self.latest = Snapshot(
            frame, m, est, latency_s, s.line.centroids, s.line.flags, s.line.zone,
            s.line.zone_half_width, s.rate.search, s.rate.params.template_px,
            s.token_pairs, s.supervisor.last_grey,
        )
        self.processed += 1

    def apply_changes(self, pipeline: Pipeline) -> None:
        """Swap in the stages rebuilt by the web thread; called between frames."""
        while True:
            try:
                change = self.changes.get_nowait()
            except queue.Empty:
                return
            if change.apply is not None:
                change.apply(pipeline)
            self.config = change.config
            change.done.set()

    # --- the web thread's side --------------------------------------------------------

    def series(self, since_t: float | None = None) -> dict[str, list[float]]:
        """History columns of the last 60 s (after ``since_t`` when given)."""
        rows = self.history.copy()  # one C call: the loop may append meanwhile
        if not rows:
            return {k: [] for k in COLUMNS}
        t_end = rows[-1][0]
        lo = t_end - HISTORY_S if since_t is None else max(since_t, t_end - HISTORY_S)
        rows = [r for r in rows if r[0] > lo]
        cols = list(zip(*rows, strict=True)) if rows else [()] * len(COLUMNS)
        return {k: [_finite(x) for x in c] for k, c in zip(COLUMNS, cols, strict=True)}


def _finite(x: float) -> float | None:
    return float(x) if x == x and abs(x) != float("inf") else None
