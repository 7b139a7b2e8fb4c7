"""The autopilot's ATTITUDE history, on the companion's monotonic clock.

Each ATTITUDE carries the autopilot's ``time_boot_ms``. A sample's local time is
``time_boot + offset``, with ``offset`` the smallest ``arrival - time_boot`` seen over the
last ``OFFSET_WINDOW_S`` (the sample that travelled fastest bounds the transport delay
best), so the history is free of the link's jitter and latency. ``at(t)`` interpolates
linearly between the two samples around ``t`` (yaw unwrapped) and refuses to answer when
the nearest sample is further than the timeout from ``t``. ``time_boot_ms`` going backwards
(by more than ``REBOOT_TOLERANCE_MS``, to ignore reordered datagrams) means the autopilot
rebooted: the history is cleared. ``journal`` (if set) is told every change, so that a
recording can replay the history exactly; ``snapshot()`` is a frozen copy and the number
of changes it holds.
"""

from __future__ import annotations

import bisect
import copy
import math
import threading
from collections import deque
from collections.abc import Callable

from companion.types import Attitude

OFFSET_WINDOW_S = 10.0
REBOOT_TOLERANCE_MS = 100
MAX_SAMPLES = 1024


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class AttitudeHistory:
    def __init__(self) -> None:
        self._lock = threading.RLock()  # re-entrant: a change and its journal entry as one
        self._boot: deque[float] = deque(maxlen=MAX_SAMPLES)  # time_boot, seconds, sorted
        self._values: deque[tuple[float, ...]] = deque(maxlen=MAX_SAMPLES)
        # (arrival, arrival - time_boot) of the window, kept only while no later one is lower
        self._offsets: deque[tuple[float, float]] = deque()
        self._last_boot_ms: int | None = None
        self._offset = 0.0  # min(arrival - time_boot) over _offsets, while there are some
        self.changes = 0  # calls of add, check_boot_time and clear so far
        # told each call: ("add", time_boot_ms, arrival, *rpy, *pqr), ("boot", time_boot_ms)
        # or ("clear",); None: nobody
        self.journal: Callable[[tuple], None] | None = None

    def _note(self, entry: tuple) -> None:
        """Count and journal one change (under the lock, with the change)."""
        self.changes += 1
        if self.journal is not None:
            self.journal(entry)

    def snapshot(self) -> AttitudeHistory:
        """A frozen copy (its ``changes`` says how many calls made it)."""
        with self._lock:
            out = AttitudeHistory()
            out._boot, out._values = copy.copy(self._boot), copy.copy(self._values)
            out._offsets, out._last_boot_ms = copy.copy(self._offsets), self._last_boot_ms
            out._offset = self._offset
            out.changes = self.changes
        return out

    def clear(self) -> None:
        with self._lock:
            self._note(("clear",))
            self._boot.clear()
            self._values.clear()
            self._offsets.clear()
            self._last_boot_ms = None

    def check_boot_time(self, time_boot_ms: int) -> bool:
        """True (and the history cleared) if ``time_boot_ms`` went backwards: a reboot."""
        with self._lock:
            self._note(("boot", time_boot_ms))
            return self._check_boot_time(time_boot_ms)

    def _check_boot_time(self, time_boot_ms: int) -> bool:
        with self._lock:
            last = self._last_boot_ms
            if last is not None and time_boot_ms + REBOOT_TOLERANCE_MS < last:
                self._boot.clear()
                self._values.clear()
                self._offsets.clear()
                self._last_boot_ms = time_boot_ms
                return True
            if last is None or time_boot_ms > last:
                self._last_boot_ms = time_boot_ms
            return False

    def add(self, time_boot_ms: int, arrival: float, rpy: tuple[float, float, float],
            pqr: tuple[float, float, float]) -> bool:
        """Store one ATTITUDE received at ``arrival`` (monotonic s). True if it shows a reboot."""
        with self._lock:
            self._note(("add", time_boot_ms, arrival, *rpy, *pqr))
            return self._add(time_boot_ms, arrival, rpy, pqr)

    def _add(self, time_boot_ms: int, arrival: float, rpy: tuple[float, float, float],
             pqr: tuple[float, float, float]) -> bool:
        rebooted = self._check_boot_time(time_boot_ms)
        boot = time_boot_ms * 1e-3
        with self._lock:
            offsets = self._offsets  # increasing offsets: the window's minimum first
            while offsets and offsets[-1][1] >= arrival - boot:
                offsets.pop()  # never the minimum again while this sample is in the window
            offsets.append((arrival, arrival - boot))
            while offsets and offsets[0][0] < arrival - OFFSET_WINDOW_S:
                offsets.popleft()
            self._offset = offsets[0][1]
            if self._boot and boot <= self._boot[-1]:
                return rebooted  # duplicate or reordered sample
            self._boot.append(boot)
            self._values.append((*rpy, *pqr))
        return rebooted

    def offset(self) -> float | None:
        """Local monotonic time minus autopilot boot time, seconds (None before a sample)."""
        with self._lock:
            return self._offset if self._offsets else None

    def at(self, t: float, timeout: float) -> Attitude | None:
        """Attitude at local time ``t``, or None if no sample lies within ``timeout`` of it."""
        with self._lock:
            if not self._boot:
                return None
            offset = self._offset
            b = t - offset
            boot = self._boot
            i = bisect.bisect_left(boot, b)
            if i == 0 or i == len(boot):
                j = 0 if i == 0 else len(boot) - 1
                if abs(boot[j] - b) > timeout:
                    return None
                return Attitude(boot[j] + offset, *self._values[j])
            b0, b1 = boot[i - 1], boot[i]
            if min(b - b0, b1 - b) > timeout:
                return None
            v0, v1 = self._values[i - 1], self._values[i]
        w = (b - b0) / (b1 - b0)
        roll = v0[0] + w * (v1[0] - v0[0])
        pitch = v0[1] + w * (v1[1] - v0[1])
        yaw = _wrap(v0[2] + w * _wrap(v1[2] - v0[2]))
        rates = [v0[k] + w * (v1[k] - v0[k]) for k in (3, 4, 5)]
        return Attitude(t, roll, pitch, yaw, *rates)


def replay_journal(history: AttitudeHistory, entry: tuple) -> None:
    """Apply one ``journal`` entry to ``history`` (a recording's replay)."""
    kind = entry[0]
    if kind == "add":
        history.add(int(entry[1]), float(entry[2]), tuple(entry[3:6]), tuple(entry[6:9]))
    elif kind == "boot":
        history.check_boot_time(int(entry[1]))
    elif kind == "clear":
        history.clear()
