"""The autopilot's attitude at a frame's capture time: matched, its latency, its gyro bias.

The service dates each ATTITUDE by ``time_boot + min(arrival - time_boot)``
(:mod:`mavlink_bridge.attitude`), which leaves out what the fastest message was late by: a
latency ``L``. A frame captured at ``t`` is matched to the history at ``t + L``,
interpolated; newer than the latest message, the angles are carried on by the rates
(Euler kinematics), the rates held, and the age reported. ``L`` is configured, or fitted:
``L = argmin_tau sum_k w_k |w_img,k - g(t_k + tau) - mean|^2`` over a grid of delays,
``w_img`` the image's own turn rate of frame interval ``k`` (``t_k`` its middle), ``g``
the gyro's (camera frame), the mean (the bias) removed per delay, refined by the
parabola through the best three. The gyro's bias is a per-axis Kalman estimate from the
image's own turn: ``b <- b - K theta_img / dt``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from companion.types import Attitude

BIAS_GATE = 3.0  # sigma: an image turn further from the gyro's is no news of its bias
LATENCY_GRID_S = tuple(0.02 * k for k in range(8))  # candidate delays, 0-140 ms
LATENCY_WINDOW_S = 30.0  # forgetting time of the delay fit
LATENCY_MIN_FRAMES = 60  # intervals before the fit may speak
LATENCY_CONTRAST = 1.0  # (worst - best) / best the delays' misfits must reach


class AttitudeSource(Protocol):
    """The service's ATTITUDE history (:class:`mavlink_bridge.attitude.AttitudeHistory`)."""

    def at(self, t: float, timeout: float) -> Attitude | None: ...


SLOPE_BASE_S = 0.08  # the rates' slope for carrying them on: over this much history


@dataclass(frozen=True)
class MatchedAttitude:
    attitude: Attitude  # at the frame's capture time
    age_s: float  # how far it was carried on past the latest message (0: interpolated)
    slope: tuple[float, float, float] = (0.0, 0.0, 0.0)  # the rates' used for it, rad/s^2

    def rates_var(self, noise_var: float) -> float:
        """Variance of the rates so carried on: the noise of the two samples the slope
        came from over ``age / SLOPE_BASE_S``, and half the slope's change unmodelled."""
        k = self.age_s / SLOPE_BASE_S
        g2 = max(c * c for c in self.slope)
        return noise_var * (1.0 + 2.0 * k * k) + 0.25 * (self.age_s ** 2) * g2


def carried_on(a: Attitude, t: float, slope: tuple[float, float, float] = (0.0, 0.0, 0.0)
               ) -> Attitude:
    """``a`` carried on to time ``t``: the rates along ``slope``, the angles by their mean
    (Euler kinematics)."""
    h = t - a.t
    rates = [w + g * h for w, g in zip((a.p, a.q, a.r), slope, strict=True)]
    a = Attitude(a.t, a.roll, a.pitch, a.yaw, *(0.5 * (w + r) for w, r in
                                                zip((a.p, a.q, a.r), rates, strict=True)))
    sr, cr = math.sin(a.roll), math.cos(a.roll)
    cp = max(math.cos(a.pitch), 1e-6)
    tp = math.sin(a.pitch) / cp
    roll = a.roll + h * (a.p + (a.q * sr + a.r * cr) * tp)
    pitch = a.pitch + h * (a.q * cr - a.r * sr)
    yaw = a.yaw + h * (a.q * sr + a.r * cr) / cp
    yaw = (yaw + math.pi) % (2.0 * math.pi) - math.pi
    return Attitude(t, roll, pitch, yaw, *rates)


def match(history: AttitudeSource, t: float, latency: float, timeout: float
          ) -> MatchedAttitude | None:
    """The attitude at capture time ``t``: the history's at ``t + latency``."""
    tq = t + latency
    a = history.at(tq, timeout)
    if a is None:
        return None
    age = tq - a.t
    slope = (0.0, 0.0, 0.0)
    if age > 1e-9:
        b = history.at(a.t - SLOPE_BASE_S, timeout)
        if b is not None and a.t - b.t > 1e-3:
            h = a.t - b.t
            slope = ((a.p - b.p) / h, (a.q - b.q) / h, (a.r - b.r) / h)
        a = carried_on(a, tq, slope)
    return MatchedAttitude(Attitude(t, a.roll, a.pitch, a.yaw, a.p, a.q, a.r), max(age, 0.0),
                           slope)


class GyroBias:
    """Per-axis Kalman estimate of the gyro's bias (camera frame, rad/s)."""

    def __init__(self, sigma0: float, walk: float) -> None:
        self.b = np.zeros(3)
        self.P = np.full(3, sigma0 * sigma0)
        self.walk2 = walk * walk

    def update(self, theta_img: np.ndarray, var_img: np.ndarray, dt: float,
               noise_var: float) -> None:
        """One interval's image-alone rotation ``theta_img`` beyond the derotation by
        ``gyro - b`` (variances ``var_img``, inf: not seen): it measures the bias's error,
        ``-theta / dt``; an axis whose innovation exceeds 3 sigma is left out (a turn the
        image mistook)."""
        self.P += self.walk2 * dt
        R = var_img / (dt * dt) + noise_var
        nu = theta_img / dt
        use = nu * nu <= BIAS_GATE**2 * (self.P + R)
        K = np.where(use, self.P / (self.P + R), 0.0)
        self.b -= K * nu
        self.P *= 1.0 - K


class LatencyFit:
    """The delay of the gyro's stamps behind the image (module docstring)."""

    def __init__(self) -> None:
        grid = len(LATENCY_GRID_S)
        self._pending: deque[tuple[float, float, np.ndarray, np.ndarray]] = deque()
        self._sw = np.zeros(3)
        self._sd = np.zeros((grid, 3))
        self._sdd = np.zeros((grid, 3))
        self._n = 0
        self.latency: float | None = None  # the fitted delay, None while not told

    def add(self, t_mid: float, dt: float, rate_img: np.ndarray, var_rate: np.ndarray,
            history: AttitudeSource, R_body_cam: np.ndarray, timeout: float) -> None:
        """Queue one interval's (middle ``t_mid``, length ``dt``) image turn rate (camera
        frame, its variances); fold in the queued ones the history now covers at every
        delay."""
        self._pending.append((t_mid, dt, rate_img, 1.0 / np.maximum(var_rate, 1e-12)))
        tmax = LATENCY_GRID_S[-1]
        while self._pending:
            t, dt_k, rate, w = self._pending[0]
            last = history.at(t + tmax, timeout)
            if last is not None and last.t < t + tmax - 1e-9:
                break  # not arrived yet
            self._pending.popleft()
            if last is None:
                continue  # a gap in the history: never covered
            gyro = []
            for tau in LATENCY_GRID_S:
                a = history.at(t + tau, timeout)
                gyro.append((a.p, a.q, a.r) if a is not None else (math.nan,) * 3)
            d = rate - np.asarray(gyro) @ R_body_cam  # (grid, 3): camera frame
            if not np.all(np.isfinite(d)):
                continue
            keep = math.exp(-dt_k / LATENCY_WINDOW_S)
            self._sw = keep * self._sw + w
            self._sd = keep * self._sd + w * d
            self._sdd = keep * self._sdd + w * d * d
            self._n += 1
        self._solve()

    def _solve(self) -> None:
        if self._n < LATENCY_MIN_FRAMES:
            return
        sse = (self._sdd - self._sd**2 / np.maximum(self._sw, 1e-300)).sum(axis=1)
        j = int(np.argmin(sse))
        best, worst = float(sse[j]), float(sse.max())
        if not best > 0 or (worst - best) / best < LATENCY_CONTRAST:
            return
        step = LATENCY_GRID_S[1] - LATENCY_GRID_S[0]
        tau = LATENCY_GRID_S[j]
        if 0 < j < len(sse) - 1:
            a, b, c = sse[j - 1], sse[j], sse[j + 1]
            curv = a - 2.0 * b + c
            if curv > 0:
                tau += 0.5 * step * (a - c) / curv
        self.latency = float(tau)
