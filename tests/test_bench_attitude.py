"""The bench with the exact attitude, the autopilot's (realistic) and none (issue 32)."""

from __future__ import annotations

import pytest

from companion.bench.report import attitude_table, metrics
from companion.bench.run import run_scenario
from companion.sim.autopilot_attitude import AutopilotAttitudeParams

FRAMES = 120


@pytest.mark.parametrize("name", ["fast", "snow_mjpeg"])
def test_realistic_attitude_within_1_5x_exact_and_not_above_camera_only(name):
    """ATTITUDE at 25 Hz, 20-60 ms late, 0.3 deg and 0.5 deg/s of noise, a drifting gyro
    bias: the fused velocity within 1.5x of its figure with the exact attitude, and not
    above camera-only's."""
    runs = {"exact": run_scenario(name, FRAMES),
            "realistic": run_scenario(name, FRAMES, realistic=AutopilotAttitudeParams()),
            "camera-only": run_scenario(name, FRAMES, camera_only=True)}
    fused = {k: metrics(r).velocity["ours"].rmse for k, r in runs.items()}
    assert fused["realistic"] <= 1.5 * fused["exact"]
    assert fused["realistic"] <= fused["camera-only"]
    text = attitude_table({k: [r] for k, r in runs.items()})
    assert "realistic <= 1.5x exact: 1 of 1 scenes pass" in text
    assert "realistic <= camera-only: 1 of 1 scenes pass" in text
