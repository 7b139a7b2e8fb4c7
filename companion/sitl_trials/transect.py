"""Transect: 20 m at 0.3 m/s by MANUAL_CONTROL in ALT_HOLD, then stop (POSHOLD): EKF
position error ≤ 1 % of the distance, EKF velocity RMSE ≤ 2 cm/s, both after removing the
rotation between the EKF's (magnetic, without GPS) north and true north."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from companion.sitl_trials.harness import (
    Figure,
    Session,
    TrialResult,
    ekf_in_true_north,
    fly_transect,
    plot_track,
    prepare,
    window,
    write_samples,
    yaw_offset,
)

DISTANCE_M = 20.0


def figures(samples, t0: float, t1: float, distance: float, result: TrialResult) -> float:
    """Adds the position and velocity figures over [t0, t1]; returns the yaw offset."""
    w = [s for s in window(samples, t0, t1) if s.ekf is not None]
    psi = yaw_offset(w)
    a, b = w[0], w[-1]
    ea, eb = ekf_in_true_north(a, psi), ekf_in_true_north(b, psi)
    err = math.hypot((eb[0] - ea[0]) - (b.north - a.north), (eb[1] - ea[1]) - (b.east - a.east))
    raw = math.hypot((b.ekf[0] - a.ekf[0]) - (b.north - a.north),
                     (b.ekf[1] - a.ekf[1]) - (b.east - a.east))
    moving = [s for s in w if math.hypot(s.vn, s.ve) > 0.05]
    dv = np.array([math.hypot(ekf_in_true_north(s, psi)[2] - s.vn,
                              ekf_in_true_north(s, psi)[3] - s.ve) for s in moving])
    result.figures += [
        Figure("EKF position error / distance", 100 * err / distance, 1.0, "%"),
        Figure("EKF velocity RMSE", 100 * float(np.sqrt(np.mean(dv ** 2))), 2.0, "cm/s"),
    ]
    result.notes += [f"distance {math.hypot(b.north - a.north, b.east - a.east):.2f} m, "
                     f"EKF error {100 * err:.1f} cm after removing {math.degrees(psi):.1f}° "
                     f"(EKF north vs true north); {100 * raw:.1f} cm without"]
    return psi


def run(ardusub: Path, out: Path, message_set: str = "position", instance: int = 5,
        **options: object) -> TrialResult:
    result = TrialResult(f"transect[{message_set}]")
    with Session(ardusub, out, f"transect-{message_set}", message_set=message_set,
                 instance=instance, **options) as s:
        prepare(s)
        g = s.gcs
        time.sleep(3.0)
        t0, t1 = fly_transect(g, DISTANCE_M)
        time.sleep(8.0)
        psi = figures(g.samples, t0 - 1.0, t1 + 8.0, DISTANCE_M, result)
        w = window(g.samples, t0 - 1.0, t1 + 8.0)
        result.files.append(write_samples(out / f"transect-{message_set}.csv", w, psi))
        png = plot_track(out / f"transect-{message_set}.png", w, psi,
                         f"transect, {message_set}")
        result.files += [png] if png else []
    return result
