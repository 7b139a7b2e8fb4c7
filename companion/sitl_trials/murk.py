"""Murk: a 5 s sediment cloud (the murk world's 1.5 m patch) in the middle of a 20 m
transect: the gate closes, reset_counter rises on re-acquisition, the EKF recovers with
no position jump over 10 cm."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from companion.sitl_trials.altitude import altitude_rows
from companion.sitl_trials.harness import (
    Figure,
    Session,
    TrialResult,
    ekf_in_true_north,
    fly_transect,
    prepare,
    window,
    write_samples,
    yaw_offset,
)

DISTANCE_M = 20.0


def run(ardusub: Path, out: Path, message_set: str = "position", instance: int = 5,
        **options: object) -> TrialResult:
    result = TrialResult(f"murk[{message_set}]")
    with Session(ardusub, out, f"murk-{message_set}", world="murk", message_set=message_set,
                 instance=instance, **options) as s:
        prepare(s)
        g = s.gcs
        time.sleep(2.0)
        t0, t1 = fly_transect(g, DISTANCE_M)
        time.sleep(5.0)
        samples = [x for x in window(g.samples, t0, t1 + 5.0) if x.ekf is not None]
        csv_path = s.sitl_csv
    rows = altitude_rows(csv_path, t0, t1 + 5.0)
    cloud = [r for r in rows if r["in_cloud"] == "1"]
    if not cloud:
        result.notes.append("the vehicle never reached the cloud")
        result.figures.append(Figure("cloud frames", 0.0, 1.0, "", False))
        return result
    c0, c1 = float(cloud[0]["time_s"]), float(cloud[-1]["time_s"])
    gate_open = sum(r["speed_ok"] == "1" for r in cloud)
    before = [int(r["reset_counter"]) for r in rows if float(r["time_s"]) < c0]
    after = [int(r["reset_counter"]) for r in rows if float(r["time_s"]) > c1 + 1.0]
    psi = yaw_offset(samples)
    err = []
    for x in samples:
        n, e, _, _ = ekf_in_true_north(x, psi)
        err.append((x.t, n - x.north, e - x.east))
    err = np.array(err)
    k0, k1 = (int(np.searchsorted(err[:, 0], c)) for c in (c0, c1))
    # The jump is what the EKF's error does once the view is back (the recovery); what it
    # did while blind is its inertial drift, reported beside it.
    span = (err[:, 0] >= c1) & (err[:, 0] <= c1 + 5.0)
    jump = np.hypot(err[span, 1] - err[k1, 1], err[span, 2] - err[k1, 2])
    drift = np.hypot(err[k1, 1] - err[k0, 1], err[k1, 2] - err[k0, 2])
    result.figures += [
        Figure("cloud frames with the gate open", float(gate_open), 0.0, ""),
        Figure("reset_counter rise after the cloud",
               float(after[-1] - before[-1]) if before and after else 0.0, 1.0, "", False),
        Figure("EKF position jump (re-acquisition → +5 s)", 100 * float(jump.max()), 10.0,
               "cm"),
    ]
    modes = sorted({x.mode for x in samples if c0 <= x.t <= c1})
    result.notes.append(f"cloud {c1 - c0:.1f} s ({len(cloud)} frames); modes meanwhile "
                        f"{modes}; EKF error grew {100 * drift:.1f} cm while blind")
    result.files += [csv_path, write_samples(out / f"murk-{message_set}.csv", samples, psi)]
    return result
