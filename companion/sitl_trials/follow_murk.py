"""Follow through a passing sediment cloud (the murk_passing world: murk for 5 s from the
vehicle's entry, 9.25 m ahead of the anchor): holds in it, resumes by itself, and still
meets the follow trial's track targets."""

from __future__ import annotations

from pathlib import Path

from companion.sitl_trials import follow
from companion.sitl_trials.harness import TrialResult


def run(ardusub: Path, out: Path, message_set: str = "odometry", instance: int = 5,
        **options: object) -> TrialResult:
    return follow.run(ardusub, out, message_set=message_set, instance=instance,
                      world="murk_passing", **options)
