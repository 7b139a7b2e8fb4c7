"""The attitude as an autopilot gives it (issue 32 item 3): ATTITUDE late, noisy, biased.

From a scene's exact attitude and rates: messages at ``rate_hz``, each measured at
``t_k = t_0 + k / rate_hz``, stamped ``time_boot_ms = floor(1000 (t_k + boot_s))`` and
arriving ``latency_s + U(0, jitter_s)`` after ``t_k``; its angles carry an EKF's error,
small and slow (first-order Gauss-Markov, ``angle_noise_rad``, ``angle_tau_s``: ``e' =
phi e + sigma sqrt(1 - phi^2) n``, ``phi = exp(-dt / tau)``), its rates white noise
(``rate_noise_rps``) on a gyro bias that starts at ``N(0, bias_rps^2)`` and walks
(``bias_walk``, rad/s per sqrt(s)). :class:`AutopilotLink` hands the messages that have
arrived by a time to a real :class:`mavlink_bridge.attitude.AttitudeHistory`, so the
pipeline sees what the service's would: stamps ``time_boot + min(arrival - time_boot)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from companion.types import Attitude
from mavlink_bridge.attitude import AttitudeHistory


@dataclass(frozen=True)
class AutopilotAttitudeParams:
    rate_hz: float = 25.0  # ATTITUDE stream rate
    latency_s: float = 0.02  # age of a message on arrival, at least
    jitter_s: float = 0.04  # ... plus uniform 0..jitter_s (20-60 ms)
    angle_noise_rad: float = math.radians(0.3)  # std of the EKF's angle error
    angle_tau_s: float = 1.0  # its correlation time; 0: white
    rate_noise_rps: float = math.radians(0.5)  # white noise on each message's rates
    bias_rps: float = math.radians(0.1)  # std of the gyro bias at the start, per axis
    bias_walk: float = math.radians(0.02)  # its random walk, rad/s per sqrt(s)
    boot_s: float = 123.4567  # the autopilot's boot clock minus the companion's
    lead_s: float = 2.0  # messages start this long before t = 0


@dataclass(frozen=True)
class AttitudeMessage:
    """One ATTITUDE as the companion receives it."""

    time_boot_ms: int
    arrival: float  # companion's monotonic clock, s
    t_true: float  # when it was measured (the scene's clock)
    rpy: tuple[float, float, float]
    pqr: tuple[float, float, float]
    bias: tuple[float, float, float]  # the gyro bias in its rates (for the tests)


def autopilot_stream(truth: Callable[[float], Attitude], duration_s: float,
                     params: AutopilotAttitudeParams = AutopilotAttitudeParams(),
                     seed: int = 0) -> list[AttitudeMessage]:
    """The messages measured over ``[-lead_s, duration_s + 1]``, in arrival order."""
    p = params
    rng = np.random.default_rng([seed, 32])
    dt = 1.0 / p.rate_hz
    t0 = -p.lead_s + rng.uniform(0.0, dt)
    n = int((duration_s + 1.0 + p.lead_s) / dt) + 1
    phi = math.exp(-dt / p.angle_tau_s) if p.angle_tau_s > 0 else 0.0
    angle_err = rng.normal(0.0, p.angle_noise_rad, 3)
    bias = rng.normal(0.0, p.bias_rps, 3)
    out = []
    for k in range(n):
        t = t0 + k * dt
        if k:
            angle_err = phi * angle_err + p.angle_noise_rad * math.sqrt(1.0 - phi * phi) \
                * rng.normal(0.0, 1.0, 3)
            bias = bias + p.bias_walk * math.sqrt(dt) * rng.normal(0.0, 1.0, 3)
        a = truth(t)
        rpy = np.array((a.roll, a.pitch, a.yaw)) + angle_err
        rpy[2] = (rpy[2] + math.pi) % (2.0 * math.pi) - math.pi
        pqr = np.array((a.p, a.q, a.r)) + bias + rng.normal(0.0, p.rate_noise_rps, 3)
        arrival = t + p.latency_s + rng.uniform(0.0, p.jitter_s)
        out.append(AttitudeMessage(int(math.floor(1000.0 * (t + p.boot_s))), arrival, t,
                                   tuple(rpy.tolist()), tuple(pqr.tolist()),
                                   tuple(bias.tolist())))
    out.sort(key=lambda m: m.arrival)
    return out


class AutopilotLink:
    """The service's ATTITUDE history, fed with the messages as they arrive."""

    def __init__(self, messages: list[AttitudeMessage]) -> None:
        self.messages = messages
        self.history = AttitudeHistory()
        self._next = 0

    def advance(self, now: float) -> AttitudeHistory:
        """Deliver every message that has arrived by ``now``; the history then."""
        msgs = self.messages
        while self._next < len(msgs) and msgs[self._next].arrival <= now:
            m = msgs[self._next]
            self.history.add(m.time_boot_ms, m.arrival, m.rpy, m.pqr)
            self._next += 1
        return self.history
