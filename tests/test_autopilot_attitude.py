"""The autopilot's ATTITUDE model, the match of a frame to its capture time, the latency
fit and the gyro's bias (issue 32 item 3)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from companion.sim import SyntheticScene
from companion.sim.autopilot_attitude import (
    AutopilotAttitudeParams,
    AutopilotLink,
    autopilot_stream,
)
from companion.types import Attitude
from companion.vision.attitude_match import GyroBias, LatencyFit, match

LEVEL = Attitude(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def _level(t: float) -> Attitude:
    return replace(LEVEL, t=t)


def test_stream_has_the_configured_rate_latency_noise_and_bias():
    p = AutopilotAttitudeParams(rate_hz=20.0, latency_s=0.03, jitter_s=0.02,
                                angle_noise_rad=math.radians(0.4), angle_tau_s=0.5,
                                rate_noise_rps=math.radians(0.3), bias_rps=math.radians(0.1),
                                bias_walk=math.radians(0.05))
    msgs = sorted(autopilot_stream(_level, 400.0, p, seed=3), key=lambda m: m.t_true)
    t = np.array([m.t_true for m in msgs])
    assert np.allclose(np.diff(t), 0.05)
    age = np.array([m.arrival - m.t_true for m in msgs])
    assert age.min() >= 0.03 and age.max() <= 0.05
    assert age.mean() == pytest.approx(0.04, abs=1e-3)
    # time_boot_ms: the measurement time on the autopilot's clock, whole milliseconds
    boot = np.array([m.time_boot_ms for m in msgs]) * 1e-3
    assert np.all((t + p.boot_s - boot >= 0) & (t + p.boot_s - boot < 1e-3))
    rpy = np.array([m.rpy for m in msgs])
    assert rpy.std() == pytest.approx(math.radians(0.4), rel=0.1)
    lag = int(0.5 * 20)  # one correlation time: exp(-1) of the angle error remains
    r = np.mean([np.corrcoef(rpy[:-lag, k], rpy[lag:, k])[0, 1] for k in range(3)])
    assert r == pytest.approx(math.exp(-1.0), abs=0.05)
    bias = np.array([m.bias for m in msgs])
    noise = np.array([m.pqr for m in msgs]) - bias
    assert noise.std() == pytest.approx(math.radians(0.3), rel=0.03)
    steps = np.diff(bias, axis=0)
    assert steps.std() == pytest.approx(math.radians(0.05) * math.sqrt(0.05), rel=0.03)


def test_service_stamps_are_time_boot_plus_the_fastest_delay():
    """What the service's AttitudeHistory makes of the stream: a message's stamp is its
    measurement time plus the smallest delay seen (the latency the stamps do not show)."""
    p = AutopilotAttitudeParams(latency_s=0.035, jitter_s=0.02)
    link = AutopilotLink(autopilot_stream(_level, 20.0, p, seed=1))
    history = link.advance(20.0)
    assert history.offset() == pytest.approx(0.035 - p.boot_s, abs=1.5e-3)


@pytest.mark.parametrize("rate_hz", [10.0, 50.0])
def test_match_at_capture_time_against_the_exact_attitude(rate_hz):
    """The wobble scene (3 degrees of roll and pitch at 0.5 Hz), a noise-free autopilot
    50 ms late: matched at each capture from what has arrived by then (carried on past the
    latest message), angles within 1 mrad, rates within 12 mrad/s (the held slope over up
    to 150 ms: 1.6 rad/s^3); interpolated, once the messages after it have arrived, within
    0.7 mrad and 2.5 mrad/s (linear between 10 Hz samples: w'' h^2 / 8)."""
    scene = SyntheticScene("wobble", seed=0)
    p = AutopilotAttitudeParams(rate_hz=rate_hz, latency_s=0.05, jitter_s=0.0,
                                angle_noise_rad=0.0, rate_noise_rps=0.0, bias_rps=0.0,
                                bias_walk=0.0)
    link = AutopilotLink(autopilot_stream(scene.attitude, 10.0, p))
    late, carried, interpolated = [], [], []
    for t in np.arange(1.0, 9.0, 1 / 30):
        history = link.advance(t)
        truth = scene.attitude(t)
        got = match(history, t, 0.05, 0.5)
        late.append(history.at(t, 0.5).p - truth.p)  # as the service did: 50 ms late
        carried.append(_errors(got.attitude, truth))
        assert got.age_s > 0.049
    for t in np.arange(1.0, 8.0, 1 / 30):
        got = match(link.advance(9.0), t, 0.05, 0.5)
        assert got.age_s == 0.0
        interpolated.append(_errors(got.attitude, scene.attitude(t)))
    carried, interpolated = np.abs(carried).max(axis=0), np.abs(interpolated).max(axis=0)
    assert np.max(np.abs(late)) > 0.02  # the lag this removes
    assert carried[0] < 1e-3 and carried[1] < 0.012
    assert interpolated[0] < 7e-4 and interpolated[1] < 2.5e-3


def _errors(a: Attitude, truth: Attitude) -> tuple[float, float]:
    """Largest angle error and largest rate error."""
    return (max(abs(a.roll - truth.roll), abs(a.pitch - truth.pitch),
                abs(a.yaw - truth.yaw)),
            max(abs(a.p - truth.p), abs(a.q - truth.q), abs(a.r - truth.r)))


def test_latency_fit_finds_a_known_delay():
    """yaw_turns' rates as the image would see them (1 mrad/s noise) against an
    autopilot 50 ms late (0.5 deg/s noise, a bias): the fitted delay within 10 ms."""
    scene = SyntheticScene("yaw_turns", seed=0)
    p = AutopilotAttitudeParams(latency_s=0.05, jitter_s=0.02)
    link = AutopilotLink(autopilot_stream(scene.attitude, 20.0, p, seed=2))
    fit = LatencyFit()
    R = scene.model.R_body_cam
    rng = np.random.default_rng(5)
    dt = 1 / scene.fps
    for k in range(1, int(20 * scene.fps)):
        t = k * dt
        a = scene.attitude(t - 0.5 * dt)
        rate = R.T @ np.array([a.p, a.q, a.r]) + rng.normal(0, 1e-3, 3)
        fit.add(t - 0.5 * dt, dt, rate, np.full(3, 1e-6), link.advance(t), R, 0.5)
    assert fit.latency == pytest.approx(0.05, abs=0.01)


def test_latency_fit_stays_silent_without_turns():
    """A vehicle that does not turn tells no delay: the configured one stays."""
    link = AutopilotLink(autopilot_stream(_level, 20.0, AutopilotAttitudeParams()))
    fit = LatencyFit()
    rng = np.random.default_rng(0)
    for k in range(1, 600):
        t = k / 30
        fit.add(t - 1 / 60, 1 / 30, rng.normal(0, 1e-3, 3), np.full(3, 1e-6),
                link.advance(t), np.eye(3), 0.5)
    assert fit.latency is None


def test_gyro_bias_is_learned_from_the_image_turn():
    """A gyro 0.2 deg/s off on each axis, the image's turn beyond it 4 mrad/s noisy per
    frame: after 20 s the bias is known within 0.3 mrad/s."""
    bias = np.radians([0.2, -0.2, 0.2])
    est = GyroBias(math.radians(0.1), math.radians(0.01))
    rng = np.random.default_rng(1)
    dt = 1 / 30
    for _ in range(600):
        theta = -(bias - est.b) * dt + rng.normal(0, 4e-3 * dt, 3)
        est.update(theta, np.full(3, (4e-3 * dt) ** 2), dt, math.radians(0.3) ** 2)
    assert np.abs(est.b - bias).max() < 3e-4
