"""Kalman fusion of token velocity, line-template velocity and laser altitude, and the gate.

State ``x = [u, v, a_u, a_v, h, h_dot]``: body-frame surge and sway (m/s) and their
rates (m/s^2), altitude above the seabed (m) and its rate (m/s, positive up). Process
model: constant acceleration for (u, v) driven by white jerk, constant velocity for h
driven by white vertical acceleration, predicted with the real interval between frames.

The token and line-template velocities are displacements over the frame interval
divided by it, i.e. the *mean* velocity over [t - dt, t]; with constant acceleration that
is ``u - a_u dt / 2``, which is the measurement row used, so the fused velocity is the
one at the frame's time, without the half-frame lag of the raw channels.

Each channel is an optional measurement on any frame and is gated on its innovation's
Mahalanobis distance before the update — the paper's "maximum difference" filter (seed
000 section V-C) done with the covariance instead of a fixed bound. A channel rejected
``max_rejections`` times in a row is taken as the truth that moved, and its part of the
state is re-initialised from it.

The gate (DESIGN.md): speed is sent only while the image is usable, a velocity
measurement arrived within ``max_gap_s`` and the velocity's standard deviation is below
``max_speed_sigma_mps``; when it reopens after a gap the velocity is re-initialised from
the first measurement and ``reset_counter`` increases by one. Altitude likewise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter

from companion.params import param
from companion.types import Estimate, Measurement

H_ALT = np.array([[0.0, 0.0, 0.0, 0.0, 1.0, 0.0]])
VEL, ACC, ALT = slice(0, 2), slice(2, 4), slice(4, 6)


def h_mean_velocity(dt: float) -> np.ndarray:
    """Measurement matrix of the mean velocity over the last interval dt."""
    H = np.zeros((2, 6))
    H[0, 0] = H[1, 1] = 1.0
    H[0, 2] = H[1, 3] = -dt / 2.0
    return H


@dataclass(frozen=True)
class FusionParams:
    jerk_noise_mps3: float = param(
        0.1, "horizontal jerk noise of the process model, m/s^3 per sqrt(s)",
        lo=1e-4, hi=1000,
    )
    vertical_accel_noise_mps2: float = param(
        0.2, "vertical acceleration noise of the altitude model, m/s^2 per sqrt(s)",
        lo=1e-4, hi=100,
    )
    token_sigma_floor_mps: float = param(
        0.003, "smallest standard deviation accepted from the token velocity, m/s",
        lo=1e-5, hi=10,
    )
    use_line_rate: bool = param(True, "fuse the line-template velocity")
    line_rate_sigma_mps: float = param(
        0.01, "standard deviation of the line-template velocity, m/s", lo=1e-4, hi=10
    )
    altitude_sigma_m: float = param(
        0.002, "standard deviation of a laser altitude of quality 100, m (grows as "
        "100/quality)", lo=1e-5, hi=1,
    )
    gate_probability: float = param(
        0.999, "innovation gate: probability of accepting a correct measurement",
        lo=0.5, hi=0.999999,
    )
    max_rejections: int = param(
        8, "consecutive gate rejections of a channel before it re-initialises the state",
        lo=1, hi=1000,
    )
    max_gap_s: float = param(
        0.5, "seconds without a measurement before the speed or altitude gate closes",
        lo=0.01, hi=60,
    )
    max_speed_sigma_mps: float = param(
        0.15, "speed gate: largest velocity standard deviation that is still sent, m/s",
        lo=1e-4, hi=10,
    )
    max_altitude_sigma_m: float = param(
        0.05, "altitude gate: largest altitude standard deviation that is still sent, m",
        lo=1e-5, hi=10,
    )


def chi2_quantile(p: float, dof: int) -> float:
    """Chi-square quantile for 1 or 2 degrees of freedom (closed forms, no scipy)."""
    if dof == 2:
        return -2.0 * math.log(1.0 - p)
    if dof == 1:  # x = z^2 with P(|z| < z_p) = p; solve erf(z/sqrt2) = p by bisection
        lo, hi = 0.0, 40.0
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if math.erf(mid / math.sqrt(2.0)) < p else (lo, mid)
        return lo * lo
    raise ValueError("dof must be 1 or 2")


class Fusion:
    """The filter and the gate; one :meth:`update` per processed frame."""

    def __init__(self, params: FusionParams) -> None:
        self.params = params
        self._gate = {1: chi2_quantile(params.gate_probability, 1),
                      2: chi2_quantile(params.gate_probability, 2)}
        self.kf = KalmanFilter(dim_x=6, dim_z=2)
        self.reset_counter = 0
        self._t: float | None = None
        self._vel_t: float | None = None  # time of the last accepted velocity update
        self._alt_t: float | None = None
        self._vel_ever_open = False
        self._rejections = {"tokens": 0, "line_rate": 0, "altitude": 0}
        self._accepted_t: dict[str, float] = {}
        self.channels_to_reset: set[str] = set()  # estimators the caller should restart
        self.last_quality = 0
        self.nis: dict[str, float] = {}

    # -- filter steps -------------------------------------------------------------
    def _predict(self, dt: float) -> None:
        block = np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
        F = np.eye(6)
        F[0, 2] = F[1, 3] = F[4, 5] = dt
        Q = np.zeros((6, 6))
        qj = self.params.jerk_noise_mps3**2
        for i in (0, 1):  # (u, a_u) and (v, a_v)
            idx = np.ix_([i, i + 2], [i, i + 2])
            Q[idx] = qj * block
        Q[ALT, ALT] = self.params.vertical_accel_noise_mps2**2 * block
        self.kf.predict(F=F, Q=Q)

    def _init_velocity(self, z: np.ndarray, R: np.ndarray) -> None:
        self.kf.x[0:4, 0] = (z[0], z[1], 0.0, 0.0)
        self.kf.P[0:4, :] = 0.0
        self.kf.P[:, 0:4] = 0.0
        self.kf.P[VEL, VEL] = R
        self.kf.P[ACC, ACC] = np.eye(2) * 0.25  # (0.5 m/s^2)^2: unknown at start

    def _init_altitude(self, h: float, var: float) -> None:
        self.kf.x[4:6, 0] = (h, 0.0)
        self.kf.P[ALT, :] = 0.0
        self.kf.P[:, ALT] = 0.0
        self.kf.P[4, 4] = var
        self.kf.P[5, 5] = 0.25  # (0.5 m/s)^2: the altitude rate is unknown at start

    def _gated_update(self, channel: str, z: np.ndarray, R: np.ndarray, H: np.ndarray,
                      t: float) -> bool:
        """Kalman update if the innovation passes the chi-square gate.

        A channel rejected ``max_rejections`` times in a row is re-initialised: when another
        channel kept the state supported meanwhile, the channel's own estimator is at
        fault and is named in :attr:`channels_to_reset`; when nothing else supported it,
        the truth moved away from the model and the state restarts from this channel.
        """
        y = z - (H @ self.kf.x)[:, 0]
        S = H @ self.kf.P @ H.T + R
        d2 = float(y @ np.linalg.solve(S, y))
        self.nis[channel] = d2
        if d2 <= self._gate[len(z)]:
            self.kf.update(z.reshape(-1, 1), R=R, H=H)
            self._rejections[channel] = 0
            self._accepted_t[channel] = t
            return True
        self._rejections[channel] += 1
        if self._rejections[channel] < self.params.max_rejections:
            return False
        self._rejections[channel] = 0
        others = [c for c, ct in self._accepted_t.items()
                  if c != channel and c != "altitude" and channel != "altitude"
                  and t - ct <= self.params.max_gap_s]
        if others:
            self.channels_to_reset.add(channel)
            return False
        if channel == "altitude":
            self._init_altitude(float(z[0]), float(R[0, 0]))
        else:
            self._init_velocity(z, R)
            self.reset_counter += 1
        self._accepted_t[channel] = t
        return True

    def _velocity_channels(self, m: Measurement) -> list[tuple[str, np.ndarray, np.ndarray]]:
        p = self.params
        out = []
        if m.tokens.ok:
            cov = np.asarray(m.tokens.cov, float)
            if not np.all(np.isfinite(cov)):
                cov = np.eye(2) * p.line_rate_sigma_mps**2
            out.append(("tokens", np.array([m.tokens.u, m.tokens.v]),
                        cov + np.eye(2) * p.token_sigma_floor_mps**2))
        if p.use_line_rate and m.rate.ok and m.verdict.pattern_present:
            out.append(("line_rate", np.array([m.rate.u, m.rate.v]),
                        np.eye(2) * p.line_rate_sigma_mps**2))
        return [c for c in out if np.all(np.isfinite(c[1]))]

    # -- per frame ------------------------------------------------------------------
    def update(self, m: Measurement) -> Estimate:
        """Predict to the frame's time, update with what it measured, apply the gate."""
        p = self.params
        self.channels_to_reset = set()
        if self._t is not None and m.t > self._t:
            self._predict(m.t - self._t)
        self._t = m.t
        usable = m.verdict.image_usable
        if not usable:
            self._vel_t = None  # a gap: the next velocity restarts the estimate
        else:
            H = h_mean_velocity(m.dt)
            for channel, z, R in self._velocity_channels(m):
                if self._vel_t is None or m.t - self._vel_t > p.max_gap_s:
                    self._init_velocity(z, R)
                    if self._vel_ever_open:
                        self.reset_counter += 1
                    self._rejections[channel] = 0
                    self._accepted_t[channel] = self._vel_t = m.t
                elif self._gated_update(channel, z, R, H, m.t):
                    self._vel_t = m.t
            alt = m.altimeter
            if alt.ok and np.isfinite(alt.altitude_m) and alt.quality > 0:
                var = (p.altitude_sigma_m * 100.0 / alt.quality) ** 2
                z = np.array([alt.altitude_m])
                if self._alt_t is None or m.t - self._alt_t > p.max_gap_s:
                    self._init_altitude(alt.altitude_m, var)
                    self._alt_t = m.t
                elif self._gated_update("altitude", z, np.array([[var]]), H_ALT, m.t):
                    self._alt_t = m.t
                self.last_quality = alt.quality

        speed_ok = usable and self._speed_open(m.t)
        self._vel_ever_open |= speed_ok
        altitude_ok = (
            usable and self._alt_t is not None and m.t - self._alt_t <= p.max_gap_s
            and math.sqrt(self.kf.P[4, 4]) <= p.max_altitude_sigma_m
        )
        x = self.kf.x[:, 0]
        cov_uv = self.kf.P[VEL, VEL].copy()
        sigma = math.sqrt(max(np.linalg.eigvalsh(cov_uv).max(), 0.0))
        confidence = round(100 * max(0.0, 1 - sigma / p.max_speed_sigma_mps)) if speed_ok else 0
        line_ok = bool(usable and m.verdict.pattern_present and m.line.ok)
        return Estimate(
            index=m.index, t=m.t, dt=m.dt,
            u=float(x[0]), v=float(x[1]), altitude_m=float(x[4]),
            cov_uv=cov_uv, var_altitude=float(self.kf.P[4, 4]),
            speed_ok=bool(speed_ok), altitude_ok=bool(altitude_ok),
            altitude_quality=int(min(max(self.last_quality, 1), 100)),
            line_ok=line_ok,
            line_offset_m=m.line.offset_m if line_ok else float("nan"),
            line_angle_rad=m.line.angle_rad if line_ok else float("nan"),
            supervisor_ok=bool(usable and m.verdict.pattern_present),
            reset_counter=self.reset_counter, confidence=int(confidence),
        )

    def _speed_open(self, t: float) -> bool:
        if self._vel_t is None or t - self._vel_t > self.params.max_gap_s:
            return False
        sigma2 = float(np.linalg.eigvalsh(self.kf.P[VEL, VEL]).max())
        return sigma2 <= self.params.max_speed_sigma_mps**2

    @property
    def speed_initialised(self) -> bool:
        return self._vel_t is not None

    @property
    def altitude_rate(self) -> float | None:
        """Fused altitude rate (m/s, up positive), None before the first altitude."""
        return None if self._alt_t is None else float(self.kf.x[5, 0])

    @property
    def altitude(self) -> float | None:
        return None if self._alt_t is None else float(self.kf.x[4, 0])
