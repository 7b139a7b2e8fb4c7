"""Altitude: SURFTRAK (ArduSub mode 21, rangefinder hold on DISTANCE_SENSOR) over the
10° slope world at 0.3 m/s: truth altitude error RMS ≤ 5 cm."""

from __future__ import annotations

import csv
import time
from pathlib import Path

import numpy as np

from companion.sitl_trials.harness import Figure, Session, TrialResult, fly_transect, prepare

DISTANCE_M = 12.0


def altitude_rows(path: Path, t0: float, t1: float) -> list[dict]:
    with open(path) as f:
        return [r for r in csv.DictReader(f) if t0 <= float(r["time_s"]) <= t1]


def run(ardusub: Path, out: Path, message_set: str = "position", instance: int = 5,
        **options: object) -> TrialResult:
    result = TrialResult(f"altitude[{message_set}]")
    with Session(ardusub, out, f"altitude-{message_set}", world="slope",
                 message_set=message_set, instance=instance, **options) as s:
        prepare(s)
        g = s.gcs
        if not g.set_mode("SURFTRAK", timeout=5.0):
            result.notes.append("SURFTRAK refused")
            result.figures.append(Figure("SURFTRAK accepted", 0.0, 1.0, "", False))
            return result
        time.sleep(3.0)
        t_engaged = time.monotonic()
        t0, t1 = fly_transect(g, DISTANCE_M, mode="SURFTRAK")
        time.sleep(2.0)
        csv_path = s.sitl_csv
    rows = altitude_rows(csv_path, t_engaged - 0.5, t1)
    alt = np.array([float(r["altitude_m"]) for r in rows])
    target = float(np.median(alt[:8]))  # the altitude SURFTRAK took at engagement
    moving = np.array([float(r["time_s"]) >= t0 for r in rows])
    err = alt[moving] - target
    result.figures.append(Figure("altitude error RMS", 100 * float(np.sqrt(np.mean(err ** 2))),
                                 5.0, "cm"))
    depth = [float(r["depth_m"]) for r in rows]
    result.notes.append(f"target altitude {target:.3f} m; depth {depth[0]:.2f} → "
                        f"{depth[-1]:.2f} m over {DISTANCE_M:g} m of 10° slope; max error "
                        f"{100 * float(np.abs(err).max()):.1f} cm")
    result.files.append(csv_path)
    return result
