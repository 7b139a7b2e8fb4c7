"""Station keeping: POSHOLD for 60 s in a 0.2 m/s current (SIM_WIND_*, which the sub model
applies to the hull): truth drift RMS ≤ 5 cm, max ≤ 10 cm."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from companion.sitl_trials.harness import (
    Figure,
    Session,
    TrialResult,
    plot_track,
    prepare,
    window,
    write_samples,
)

HOLD_S = 60.0
CURRENT = {"SIM_WIND_SPD": 0.2, "SIM_WIND_DIR": 90.0}  # from the east (ArduPilot: from)


def run(ardusub: Path, out: Path, message_set: str = "position", instance: int = 5,
        **options: object) -> TrialResult:
    result = TrialResult(f"station[{message_set}]")
    with Session(ardusub, out, f"station-{message_set}", message_set=message_set,
                 instance=instance, **options) as s:
        readiness = prepare(s)
        g = s.gcs
        if not math.isfinite(readiness):
            result.notes.append("POSHOLD refused: no station keeping")
            result.figures.append(Figure("POSHOLD accepted", 0.0, 1.0, "", False))
            return result
        for k, v in CURRENT.items():
            g.set_param(k, v)
        time.sleep(10.0)  # the current takes hold, POSHOLD settles
        t0 = time.monotonic()
        time.sleep(HOLD_S)
        w = window(g.samples, t0, t0 + HOLD_S)
        d = np.array([math.hypot(x.north - w[0].north, x.east - w[0].east) for x in w])
        ekf = np.array([math.hypot(x.ekf[0] - w[0].ekf[0], x.ekf[1] - w[0].ekf[1])
                        for x in w if x.ekf is not None and w[0].ekf is not None])
        result.figures += [Figure("truth drift RMS", 100 * float(np.sqrt(np.mean(d ** 2))),
                                  5.0, "cm"),
                           Figure("truth drift max", 100 * float(d.max()), 10.0, "cm")]
        if ekf.size:
            result.notes.append(f"EKF's own drift RMS {100 * np.sqrt(np.mean(ekf ** 2)):.1f} cm"
                                f" (what POSHOLD sees), current 0.2 m/s, {len(w)} samples")
        result.notes.append(f"readiness {readiness:.1f} s; final depth {g.depth():.2f} m")
        result.files.append(write_samples(out / f"station-{message_set}.csv", w))
        png = plot_track(out / f"station-{message_set}.png", w, 0.0, f"station, {message_set}")
        result.files += [png] if png else []
    return result
