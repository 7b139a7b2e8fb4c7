"""The rangefinder's distance at each frame of a recording, matched by the attitude.

A recording's ``.frames.csv`` holds each frame's time on the companion's monotonic clock
and the attitude the service interpolated for it from ATTITUDE; the tlog holds the same
ATTITUDE on the autopilot's boot clock, and the rangefinder on that clock. The offset
between the clocks is the one that makes the two attitude series agree (a 1-D search).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.calibrate.frames import CalibrationError
from companion.runtime.recording import read_sidecar, sidecar_path
from mavlink_bridge.rangefinder import RangeLog

COARSE_STEP_S = 0.02
FINE_STEP_S = 0.0005
MIN_ATTITUDE_SPREAD_RAD = 2e-3  # below it the attitude series cannot be told apart in time
MAX_GAP_S = 0.5  # no distance is interpolated across a longer gap in the rangefinder


def frame_clock(video: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Frame times (K,) and attitudes (K, 3) or None, from the recording's sidecar."""
    rows = read_sidecar(video)
    if rows is None:
        raise CalibrationError(
            f"{video}: no {sidecar_path(video).name} beside it; --reference needs a recording "
            "made with `companion run --record` (its frame times and attitude)")
    t = np.array([r.t for r in rows])
    if any(r.attitude is None for r in rows):
        return t, None
    return t, np.array([(r.attitude.roll, r.attitude.pitch, r.attitude.yaw) for r in rows])


def _series(log: RangeLog) -> np.ndarray:
    att = log.attitude.copy()
    att[:, 2] = np.unwrap(att[:, 2])
    return att


def clock_offset(t: np.ndarray, attitude: np.ndarray, log: RangeLog) -> float:
    """``offset`` such that a frame at local time ``t`` lies at boot time ``t - offset``.

    Minimizes the squared difference between the frames' attitudes and the tlog's
    ATTITUDE interpolated at ``t - offset`` (yaw unwrapped), on a 20 ms grid over every
    offset that overlaps the two series by half, then on a 0.5 ms grid around the best.
    """
    if attitude is None:
        raise CalibrationError("the recording's sidecar has no attitude (no autopilot was "
                               "heard); give --time-offset")
    side = attitude.copy()
    side[:, 2] = np.unwrap(side[:, 2])
    if float(side.std(axis=0).max()) < MIN_ATTITUDE_SPREAD_RAD:
        raise CalibrationError("the attitude hardly changed during the recording, so the "
                               "video cannot be matched to the tlog in time; give "
                               "--time-offset")
    ref, b = _series(log), log.attitude_boot_s
    step = max(1, len(t) // 400)
    ts, side = t[::step], side[::step]
    span = ts[-1] - ts[0]

    def cost(offset: float) -> float:
        tb = ts - offset
        inside = (tb >= b[0]) & (tb <= b[-1])
        if inside.sum() < 0.5 * len(ts):
            return np.inf
        d = np.column_stack([np.interp(tb[inside], b, ref[:, k]) for k in range(3)])
        diff = d - side[inside]
        diff[:, 2] -= 2 * np.pi * np.round(np.median(diff[:, 2]) / (2 * np.pi))
        return float((diff**2).mean())

    lo, hi = ts[0] - b[-1] + 0.5 * span, ts[-1] - b[0] - 0.5 * span
    coarse = np.arange(lo, hi + COARSE_STEP_S, COARSE_STEP_S)
    costs = np.array([cost(o) for o in coarse])
    if not np.isfinite(costs).any():
        raise CalibrationError("the tlog's ATTITUDE does not overlap the recording in time")
    best = coarse[int(np.argmin(costs))]
    fine = np.arange(best - COARSE_STEP_S, best + COARSE_STEP_S, FINE_STEP_S)
    fcost = np.array([cost(o) for o in fine])
    offset = float(fine[int(np.argmin(fcost))])
    if np.sqrt(fcost.min()) > 0.25 * float(side.std(axis=0).max()):
        raise CalibrationError("the recording's attitude does not match the tlog's ATTITUDE "
                               "at any time offset (another dive's tlog?); give --time-offset")
    return offset


def distances_at(boot_s: np.ndarray, log: RangeLog) -> np.ndarray:
    """The rangefinder interpolated at ``boot_s``; NaN outside it or across gaps."""
    rb, rd = log.range_boot_s, log.range_m
    z = np.interp(boot_s, rb, rd, left=np.nan, right=np.nan)
    i = np.clip(np.searchsorted(rb, boot_s), 1, len(rb) - 1)
    z[(rb[i] - rb[i - 1]) > MAX_GAP_S] = np.nan
    return z
