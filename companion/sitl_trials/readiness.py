"""Readiness: from arming to a position estimate that POSHOLD accepts (target ≤ 5 s)."""

from __future__ import annotations

import math
from pathlib import Path

from companion.sitl_trials.harness import Figure, Session, TrialResult, prepare, write_samples

TARGET_S = 5.0


def run(ardusub: Path, out: Path, message_set: str = "position", instance: int = 5,
        **options: object) -> TrialResult:
    result = TrialResult(f"readiness[{message_set}]")
    with Session(ardusub, out, f"readiness-{message_set}", message_set=message_set,
                 instance=instance, **options) as s:
        readiness = prepare(s, poshold_wait_s=60.0)
        shown = readiness if math.isfinite(readiness) else 999.0  # never accepted
        result.figures.append(Figure("arming → POSHOLD accepted", shown, TARGET_S, "s"))
        result.files.append(write_samples(out / f"readiness-{message_set}.csv", s.gcs.samples))
        result.notes += [t for _, t in s.gcs.texts if "EKF" in t or "PosHold" in t][:8]
    return result
