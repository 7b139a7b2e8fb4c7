"""Body odometry's heave from the laser altitude rate, and the integrated position
(VISION_POSITION_ESTIMATE), against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.types import Attitude, Estimate
from companion.vision.camera import rotation_rpy
from mavlink_bridge import messages


def est(t, u, v, alt, dt=0.1, ok=True, reset=0) -> Estimate:
    return Estimate(index=0, t=t, dt=dt, u=u, v=v, altitude_m=alt, cov_uv=np.eye(2) * 1e-4,
                    var_altitude=1e-4, speed_ok=ok, altitude_ok=ok, altitude_quality=100,
                    line_ok=False, line_offset_m=math.nan, line_angle_rad=math.nan,
                    supervisor_ok=ok, reset_counter=reset, confidence=90)


def test_heave_from_the_altitude_rate():
    level = rotation_rpy(0.0, 0.0, 0.3)
    # 2 cm closer to the bed in 0.1 s, level: sinking at 0.2 m/s
    assert messages.body_heave(est(1.0, 0.0, 0.0, 0.98), 1.0, level) == pytest.approx(0.2)
    # nose 10° up at 0.3 m/s surge, depth constant: w = u tan 10° (the body x climbs)
    pitched = rotation_rpy(0.0, math.radians(10), 0.0)
    w = messages.body_heave(est(1.0, 0.3, 0.0, 1.0), 1.0, pitched)
    assert w == pytest.approx(0.3 * math.tan(math.radians(10)))
    assert messages.body_heave(est(1.0, 0.3, 0.0, 1.0, ok=False), 1.0, level) == 0.0
    assert messages.body_heave(est(1.0, 0.3, 0.0, 1.0), None, level) == 0.0


def test_position_delta_carries_heave_and_the_angle_change():
    yaws = {0.9: 0.0, 1.0: 0.0, 1.1: 0.05}
    at = lambda t: Attitude(t, 0.0, 0.0, yaws[round(t, 1)], 0.0, 0.0, 0.0)  # noqa: E731
    d = messages.PositionDelta()
    d.add(est(1.0, 0.3, 0.0, 1.00), at)
    d.add(est(1.1, 0.3, 0.0, 0.99), at)  # 1 cm down in 0.1 s
    msg = d.take()
    assert msg.position_delta[2] == pytest.approx(0.01, abs=1e-9)
    assert msg.angle_delta[2] == pytest.approx(0.05, abs=1e-9)
    assert msg.position_delta[0] == pytest.approx(0.06, abs=2e-3)


def test_integrated_position_in_ned():
    at = lambda t: Attitude(t, 0.0, 0.0, math.radians(90), 0.0, 0.0, 0.0)  # noqa: E731
    p = messages.PositionIntegrator()
    for k in range(10):  # 1 s east at 0.3 m/s, facing east
        p.add(est(1.0 + 0.1 * k, 0.3, 0.0, 1.0), at)
    p.add(est(2.1, 0.3, 0.0, 1.0, ok=False, reset=1), at)  # gate closed: holds
    msg = p.message()
    assert (msg.x, msg.y, msg.z) == (pytest.approx(0.0, abs=1e-9), pytest.approx(0.3),
                                     pytest.approx(0.0))
    assert msg.yaw == pytest.approx(math.radians(90))
    assert math.isnan(msg.covariance[0]) and msg.usec == 1_900_000
