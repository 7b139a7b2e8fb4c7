"""Capture times of a live source from its own clock (V4L2 buffer time, a stream's PTS).

A frame's arrival in this process carries the scheduling of a busy computer and, after a
stream (re)connects, the decoder's backlog: twenty frames may come within a millisecond.
The source's own timestamps keep the true intervals; they are mapped onto the monotonic
clock by the least delay seen, the offset that a frame delayed by nothing but transport
would give.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

MAX_DRIFT = 2e-4  # s/s: how fast the offset may rise (a camera clock drifts by <100 ppm)
MAX_GAP_S = 5.0  # a longer step of the source's clock, or one backwards, starts a new epoch
MAX_DISAGREE_S = 1.0  # ... as does a step this much longer or shorter than the arrivals'


@dataclass(frozen=True)
class FrameTime:
    """A frame's capture time, twice on the monotonic clock (seconds)."""

    t: float  # by the least delay: what attitude lookup and MAVLink ``usec`` use
    t_camera: float  # by the epoch's first delay: its differences are the true intervals


class SourceClock:
    """Maps a source's timestamps to the monotonic clock, one ``stamp`` per frame.

    Notes
    -----
    The offset ``arrival - source`` of a frame is its delay plus the clocks' difference;
    the smallest offset so far is the difference (up to the least delay). It follows a
    smaller one at once and rises by at most ``MAX_DRIFT`` per second of source time, so
    that jitter never moves it but a drifting camera clock is tracked. Timestamps that are
    missing (0, not finite), go backwards, jump by more than ``MAX_GAP_S`` or step
    ``MAX_DISAGREE_S`` away from the arrivals' step (a clock set while running) start a
    new epoch; a missing one falls back to the arrival time. ``t_camera`` keeps the offset of
    the epoch's first frame, so that no change of the offset enters an interval.
    """

    def __init__(self) -> None:
        self._offset = self._epoch_offset = self._last = self._last_arrival = math.nan

    def stamp(self, source_s: float, arrival: float) -> FrameTime:
        if not (math.isfinite(source_s) and source_s > 0.0):
            self._offset = self._epoch_offset = self._last = math.nan
            return FrameTime(arrival, arrival)
        step = source_s - self._last
        delay = arrival - source_s
        # first frame (NaN: no epoch yet), restart, or a clock that is not the frames'
        if not (0.0 < step <= MAX_GAP_S
                and abs(step - (arrival - self._last_arrival)) <= MAX_DISAGREE_S):
            self._offset = self._epoch_offset = delay
        else:
            self._offset = min(delay, self._offset + MAX_DRIFT * step)
        self._last, self._last_arrival = source_s, arrival
        return FrameTime(source_s + self._offset, source_s + self._epoch_offset)
