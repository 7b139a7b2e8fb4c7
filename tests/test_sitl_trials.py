"""The closed-loop trials against ArduSub SITL (ARDUSUB_SITL = path of the ardusub binary;
skipped without it, as in CI). Each trial takes 2-4 minutes."""

from __future__ import annotations

import importlib
import os
from pathlib import Path

import pytest

from companion.sitl_trials import TRIALS

ARDUSUB = os.environ.get("ARDUSUB_SITL")

pytestmark = [
    pytest.mark.sitl,
    pytest.mark.skipif(not ARDUSUB, reason="ARDUSUB_SITL (path of the ardusub binary) unset"),
]


@pytest.mark.parametrize("name", TRIALS)
def test_trial_meets_its_targets(tmp_path: Path, name: str):
    result = importlib.import_module(f"companion.sitl_trials.{name}").run(
        Path(ARDUSUB), tmp_path, message_set="position", instance=7)
    print(result.report())
    assert result.ok, result.report()
