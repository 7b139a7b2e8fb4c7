"""Capture times of a live source: its own clock when it is the camera's, else the arrivals.

Arrivals carry a busy computer's scheduling and, after a (re)connection, the decoder's
backlog. A source's own timestamps (V4L2's buffer time, an RTP presentation time) keep the
true intervals and are mapped onto the monotonic clock by the least delay seen
(:class:`LeastDelayMap`). Some sources have no clock or a made-up one (FFmpeg numbers MJPEG
over HTTP at 25/s whatever the rate): :class:`SourceClock` judges the source's clock by
its rate against the arrivals over ``DECIDE_S`` after ``SETTLE_S``; one ``MAX_RATE_ERROR``
or more away is not the camera's, and the arrivals filtered on the frame interval
(:class:`ArrivalFilter`) take its place (``clock``: ``source`` or ``arrival``).

The rate is the slope of :func:`least_delay_line`, the linear-programming skew estimate of
Moon, Skelly & Towsley, "Estimation and removal of clock skew from network delay
measurements" (INFOCOM 1999): the line below every point that minimises the sum of the
delays above it. Jitter, a late frame and a backlog lie above it and move it not at all.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

MAX_DRIFT = 2e-4  # s/s: how fast the offset may rise (a camera clock drifts by <100 ppm)
MAX_GAP_S = 5.0  # a longer step of the source's clock, or one backwards, starts a new epoch
MAX_DISAGREE_S = 1.0  # ... as does a step this much longer or shorter than the arrivals'

SETTLE_S = 1.0  # the source's clock is judged after this much of the first arrivals
DECIDE_S = 3.0  # ... over this much more
DECIDE_FRAMES = 10  # ... and at least this many frames
MAX_RATE_ERROR = 0.01  # a source clock this far from the arrivals' rate is not the camera's
QUICK_RATE_ERROR = 0.1  # ... and one this far is found so after 1 s

FIT_S = 30.0  # the arrival filter's window
FIT_MIN_S = 1.0  # ... fitted once it spans this much
REFIT_S = 1.0  # ... and again after this long
STALL_S = 1.0  # no frame for this long: the arrival filter starts a new epoch
SLOT_SLACK = 0.15  # a frame up to (1 - SLOT_SLACK) periods late keeps its slot
SKIP_FRAMES = 5  # frames in a row as late as a period: the sender skipped frames
SKIP_S = 0.5  # ... for this long at least
MAX_SLEW_S = 0.001  # the grid's refits move a frame's time by at most this


@dataclass(frozen=True)
class FrameTime:
    """A frame's capture time, twice on the monotonic clock (seconds)."""

    t: float  # by the least delay: what attitude lookup and MAVLink ``usec`` use
    t_camera: float  # by the epoch's first delay: its differences are the true intervals


def least_delay_line(x: list[float], y: list[float]) -> tuple[float, float] | None:
    """``(slope, intercept)`` of the line below every point ``(x, y)`` that minimises the
    sum of the points' heights above it (Moon et al. 1999); None with fewer than two
    distinct ``x``. ``x`` must not decrease.

    The optimum is the edge of the lower convex hull above the mean of ``x`` (the sum of
    heights is linear in the line's value there, and the line must touch the hull).
    """
    hull: list[tuple[float, float]] = []
    for p in zip(x, y, strict=True):
        if hull and p[0] == hull[-1][0]:
            if p[1] >= hull[-1][1]:
                continue
            hull.pop()
        while len(hull) >= 2:
            (x1, y1), (x2, y2) = hull[-2], hull[-1]
            if (x2 - x1) * (p[1] - y1) - (y2 - y1) * (p[0] - x1) > 0:
                break
            hull.pop()
        hull.append(p)
    if len(hull) < 2:
        return None
    mean = sum(x) / len(x)
    i = next(i for i in range(1, len(hull)) if hull[i][0] >= mean)  # the last is >= mean
    (x1, y1), (x2, y2) = hull[i - 1], hull[i]
    slope = (y2 - y1) / (x2 - x1)
    return slope, y1 - slope * x1


class LeastDelayMap:
    """Maps a source's timestamps to the monotonic clock, one ``stamp`` per frame.

    Notes
    -----
    The offset ``arrival - source`` of a frame is its delay plus the clocks' difference;
    the smallest offset so far is the difference (up to the least delay). It follows a
    smaller one at once and rises by at most ``MAX_DRIFT`` per second of source time, so
    that jitter never moves it but a drifting camera clock is tracked. Timestamps that go
    backwards, jump by more than ``MAX_GAP_S`` or step ``MAX_DISAGREE_S`` away from the
    arrivals' step (a clock set while running) start a new epoch (``new_epoch`` is then
    True). ``t_camera`` keeps the offset of the epoch's first frame, so that no change of
    the offset enters an interval.
    """

    def __init__(self) -> None:
        self._offset = self._epoch_offset = self._last = self._last_arrival = math.nan
        self.new_epoch = True

    def stamp(self, source_s: float, arrival: float) -> FrameTime:
        step = source_s - self._last
        delay = arrival - source_s
        # first frame (NaN: no epoch yet), restart, or a clock that is not the frames'
        self.new_epoch = not (0.0 < step <= MAX_GAP_S
                              and abs(step - (arrival - self._last_arrival)) <= MAX_DISAGREE_S)
        if self.new_epoch:
            self._offset = self._epoch_offset = delay
        else:
            self._offset = min(delay, self._offset + MAX_DRIFT * step)
        self._last, self._last_arrival = source_s, arrival
        return FrameTime(source_s + self._offset, source_s + self._epoch_offset)


class ArrivalFilter:
    """Capture times from the arrival times alone: frames on a grid of constant period,
    the grid fitted to the arrivals of the last ``FIT_S`` by their least delay.

    Notes
    -----
    Each frame takes the slot after the previous frame's. Every ``REFIT_S``, and when a
    frame comes before its slot, the grid is :func:`least_delay_line` of arrival against
    slot over the window (once it spans ``FIT_MIN_S``; until then a frame is stamped with
    its arrival), and a frame's time is the grid at its slot: the arrival less the
    scheduling jitter, on the sender's own rate (``period``, the line's slope). The edge
    of the hull under a few seconds of jittered arrivals tilts by milliseconds from one
    frame to the next; a long window, a grid held between refits and a refit taken in at
    ``MAX_SLEW_S`` per frame keep the intervals within a millisecond of the period (a
    time may then be that much after its arrival). A late frame, as a busy computer or
    sender makes it, lies above the grid and keeps its slot. Only when the frames of
    ``SKIP_S`` (``SKIP_FRAMES`` at least) all come at the sender's pace ``1 - SLOT_SLACK``
    periods or more after their slots has the sender skipped frames: the slots missed
    are added then, so that a slot is never taken for a frame merely late. Nothing for
    ``STALL_S`` starts a new epoch (a sender restarted with another phase; ``new_epoch``
    is then True).
    """

    def __init__(self) -> None:
        self.period = math.nan
        self._slot: deque[int] = deque()
        self._arrival: deque[float] = deque()
        self._line: tuple[float, float] | None = None  # (period, intercept) of the grid
        self._fitted = math.nan  # the arrival at which it was fitted
        self._t = math.nan
        self._late: list[float] = []  # how late the frames in a row were past their slots
        self.new_epoch = True

    def stamp(self, arrival: float) -> float:
        last = self._arrival[-1] if self._arrival else -math.inf
        self.new_epoch = arrival - last > STALL_S
        if self.new_epoch:
            self._slot.clear()
            self._arrival.clear()
            self._line, self.period, self._late = None, math.nan, []
            slot = 0
        else:
            arrival = max(arrival, last)
            slot = self._slot[-1] + 1
        if self._line is not None:
            period, intercept = self._line
            late = arrival - intercept - period * slot
            at_pace = arrival - last >= 0.5 * period
            self._late = [*self._late, late] if late >= (1 - SLOT_SLACK) * period and \
                at_pace else []
            if len(self._late) >= max(SKIP_FRAMES, SKIP_S / period):
                slot += math.floor(min(self._late) / period + SLOT_SLACK)
                self._late = []
        self._slot.append(slot)
        self._arrival.append(arrival)
        while arrival - self._arrival[0] > FIT_S:
            self._slot.popleft()
            self._arrival.popleft()
        early = self._line is not None and arrival < self._line[1] + self._line[0] * slot
        due = early or not arrival - self._fitted < REFIT_S  # (NaN: never fitted)
        if due and arrival - self._arrival[0] >= FIT_MIN_S:
            line = least_delay_line(self._slot, self._arrival)
            if line is not None and line[0] > 0.0:  # not a backlog
                self._line, self.period, self._fitted = line, line[0], arrival
        if self._line is None:
            self._t = arrival
            return arrival
        period, intercept = self._line
        step = period * (slot - self._slot[-2]) if len(self._slot) > 1 else period
        t = intercept + period * slot
        self._t = min(max(t, self._t + step - MAX_SLEW_S), self._t + step + MAX_SLEW_S)
        return self._t


class SourceClock:
    """A source's frame times: its own clock until judged, then that or the arrivals.

    ``stamp(source_s, arrival)`` per frame, ``source_s`` the source's timestamp (0 or not
    finite: none). Until judged, frames are stamped by :class:`LeastDelayMap` (a frame
    without a timestamp by the arrival filter). After ``SETTLE_S`` and ``DECIDE_S`` more
    of arrivals (``DECIDE_FRAMES`` at least; 1 s for a rate ``QUICK_RATE_ERROR`` off),
    ``decided`` is set, once: ``clock`` is ``arrival`` when most frames had no timestamp
    or the least-delay line of arrival against source time has a slope (``rate``: 25/15
    for 15 frames/s numbered at 25/s) ``MAX_RATE_ERROR`` or more from 1, else
    ``source``. The arrival filter runs on every frame, so that it is settled when it
    takes over; ``t_camera`` goes on across a switch without a jump, and ``t`` is never
    after the arrival. ``decided``: the judgement of an earlier connection, kept.
    """

    def __init__(self, decided: str | None = None) -> None:
        self.clock = decided or "source"
        self.decided = decided is not None
        self.rate = math.nan
        self.filter = ArrivalFilter()
        self._map = LeastDelayMap()
        self._source: list[float] = []  # the judged epoch's timestamps and arrivals
        self._arrivals: list[float] = []
        self._first = math.nan
        self._frames = self._missing = 0
        self._shift = math.nan  # t_camera - filtered while the filter stamps, else NaN
        self._last = FrameTime(math.nan, math.nan)
        self._filtered = math.nan

    def stamp(self, source_s: float, arrival: float) -> FrameTime:
        filtered = self.filter.stamp(arrival)
        has_time = math.isfinite(source_s) and source_s > 0.0
        mapped = self._map.stamp(source_s, arrival) if has_time else None
        if not self.decided:
            self._judge(source_s if has_time else None, arrival)
        if self.clock == "source" and mapped is not None:
            out, self._shift = mapped, math.nan
        else:
            if math.isnan(self._shift):  # from the source's clock: t_camera goes on
                last = self._last.t_camera - self._filtered
                self._shift = 0.0 if math.isnan(last) else last
            out = FrameTime(min(filtered, arrival), filtered + self._shift)
        self._last, self._filtered = out, filtered
        return out

    def _judge(self, source_s: float | None, arrival: float) -> None:
        if math.isnan(self._first):
            self._first = arrival
        if arrival - self._first < SETTLE_S:
            return  # a (re)connection's backlog: frames come faster than their clock
        self._frames += 1
        if source_s is None:
            self._missing += 1
        elif self._map.new_epoch or not self._source:  # first, or the clock restarted
            self._source, self._arrivals = [source_s], [arrival]
        else:
            self._source.append(source_s)
            self._arrivals.append(arrival)
        if self._frames < DECIDE_FRAMES:
            return
        if 2 * self._missing >= self._frames:
            self.clock = "arrival"
        else:
            span = self._arrivals[-1] - self._arrivals[0]
            line = least_delay_line(self._source, self._arrivals) if span >= 1.0 else None
            error = abs(line[0] - 1.0) if line is not None else 0.0
            if span < DECIDE_S and error < QUICK_RATE_ERROR:
                return
            self.rate = line[0]
            self.clock = "source" if error < MAX_RATE_ERROR else "arrival"
        self.decided = True
