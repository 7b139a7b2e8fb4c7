"""Kalman fusion of token velocity, line-template velocity and laser altitude, and the gate.

Velocity ``[u, v, a_u, a_v, j_u, j_v]`` (body frame) is an IMM (companion.kalman) of a
quiet constant-jerk and a manoeuvre constant-acceleration model (no single process noise
fits both a smooth sway and a thruster's step). Altitude ``[h, h_dot]`` is a constant-
velocity ``KalmanFilter`` of the lasers and the tokens' heave. A frame pair measures the
mean velocity over [t - dt, t], hence the row ``u - a_u dt/2 + j_u dt^2/6``: the fused
velocity is the frame's. Both velocity channels are rescaled from the frame's laser
altitude to the fused one; frames an H.264 keyframe starved are predicted through.
Measurements are gated on their innovation's Mahalanobis distance from the model that
explains them best (seed 000 §V-C's "maximum difference" filter) and count as lying on the
gate beyond it; a channel rejected ``max_rejections`` times running is re-initialised, one
whose innovations outgrow its covariance scaled up. The gate (DESIGN.md): speed goes out
while the image is usable, data fresher than ``max_gap_s``, sigma below ``max_speed_sigma_mps``,
from a restart's ``restart_frames``-th frame; reopening bumps ``reset_counter``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from companion.kalman import IMMEstimator, KalmanFilter, quadratic_logdet
from companion.params import param
from companion.types import Estimate, Measurement

H_ALT = np.array([[1.0, 0.0]])
H_RATE = np.array([[0.0, 1.0]])
FOOTPRINT_RATE_S = 0.3  # the footprint shift's rate is averaged over about this long, s


@dataclass(frozen=True)
class FusionParams:
    snap_noise_mps4: float = param(
        0.3, "horizontal snap (rate of jerk) noise of the quiet constant-jerk model, m/s^4 "
        "per sqrt(s)", lo=1e-4, hi=1000,
    )
    maneuver_jerk_noise_mps3: float = param(
        1.0, "horizontal jerk noise of the manoeuvre model, m/s^3 per sqrt(s)", lo=1e-4,
        hi=1000,
    )
    maneuver_switch_probability: float = param(
        0.005, "probability per frame of switching between the quiet and manoeuvre models",
        lo=1e-6, hi=0.5,
    )
    vertical_accel_noise_mps2: float = param(
        0.2, "vertical acceleration noise of the altitude model, m/s^2 per sqrt(s)",
        lo=1e-4, hi=100,
    )
    token_sigma_floor_mps: float = param(
        0.00035, "smallest standard deviation accepted from the token velocity, m/s",
        lo=1e-5, hi=10,
    )
    use_line_rate: bool = param(True, "fuse the line-template velocity")
    line_rate_sigma_mps: float = param(
        0.01, "standard deviation of the line-template velocity, m/s", lo=1e-4, hi=10
    )
    heave_sigma_mps: float = param(
        0.015, "standard deviation of the altitude rate the tokens' heave gives (eq. 17), "
        "m/s; 0 = not fused", lo=0.0, hi=10,
    )
    altitude_sigma_m: float = param(
        0.002, "standard deviation of a laser altitude of quality 100, m (grows as "
        "100/quality)", lo=1e-5, hi=1,
    )
    gate_probability: float = param(
        0.999, "innovation gate: probability of accepting a correct measurement",
        lo=0.5, hi=0.999999,
    )
    consistency_window: int = param(
        20, "updates over which each velocity channel's normalised innovation is averaged "
        "for covariance matching (0 = off)", lo=0, hi=10000,
    )
    max_rejections: int = param(
        8, "consecutive gate rejections of a channel before it is re-initialised",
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
    restart_frames: int = param(
        3, "speed gate: a velocity restarted from one frame pair (after a gap, or a "
        "channel re-initialised) is sent from this many frames on (the first pairs' "
        "errors are one measurement's, not yet averaged)", lo=1, hi=100,
    )
    footprint_parallax_weight: float = param(
        0.75, "over relief, the weight of the image's parallax (companion.vision."
        "footprint_parallax) in the footprint's mean bed against the spots' swept edges; "
        "0 = the edges alone", lo=0.0, hi=1.0,
    )
    footprint_parallax_min_flow_px: float = param(
        15.0, "... used only while the translation moves the footprint's bed by this much "
        "from frame to frame, pixels (the relief's share of the flow is that times dZ/Z)",
        lo=0.0, hi=1000.0,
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


def laser_altitude(m: Measurement) -> float | None:
    """The frame's laser altitude (m) where the altimeter gave a usable one, else None:
    its spots' plane's, the depth scale of the tokens and the template (not shifted to
    the footprint's swept mean bed, ``footprint_shift_m``)."""
    a = m.altimeter
    h = a.plane_altitude_m
    ok = a.ok and a.quality > 0 and math.isfinite(h) and h > 0
    return h if ok else None


def mahalanobis2(y: np.ndarray, S: np.ndarray) -> float:
    """``y^T S^-1 y`` (closed form for the fusion's one or two components)."""
    return quadratic_logdet(y, S)[0]


def max_eigenvalue2(C: np.ndarray) -> float:
    """Largest eigenvalue of a symmetric 2 x 2 ``C``, in closed form."""
    (a, b), (_, c) = C.tolist()
    return 0.5 * (a + c) + math.hypot(0.5 * (a - c), b)


def white_jerk_q(dt: float, q: float) -> np.ndarray:
    """Discrete process noise of a (value, rate) pair driven by white noise of density q."""
    return q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])


def white_snap_q(dt: float, q: float) -> np.ndarray:
    """Discrete process noise of (value, rate, rate of rate) driven by white noise of
    density q on the last (Bar-Shalom et al. 2001, 6.3.3, one order up)."""
    return q * np.array([[dt**5 / 20, dt**4 / 8, dt**3 / 6],
                         [dt**4 / 8, dt**3 / 3, dt**2 / 2],
                         [dt**3 / 6, dt**2 / 2, dt]])


def h_mean_velocity(dt: float) -> np.ndarray:
    """Measurement matrix of the mean velocity over the last interval dt."""
    H = np.zeros((2, 6))
    H[0, 0] = H[1, 1] = 1.0
    H[0, 2] = H[1, 3] = -dt / 2.0
    H[0, 4] = H[1, 5] = dt * dt / 6.0
    return H


@functools.lru_cache(maxsize=16)
def velocity_models(dt: float, q_snap: float, q_jerk: float
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``F``, ``Q`` of the quiet constant-jerk and the manoeuvre constant-acceleration
    model (jerk held at zero) of ``[u, v, a_u, a_v, j_u, j_v]``: each one-axis model on
    both axes (``np.kron`` with the 2 x 2 identity). Cached, as read-only arrays: the frame
    interval repeats."""
    eye2 = np.eye(2)
    F3 = np.array([[1.0, dt, dt * dt / 2.0], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    F3m = np.array([[1.0, dt, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    Q3m = np.zeros((3, 3))
    Q3m[:2, :2] = white_jerk_q(dt, q_jerk)
    models = (np.kron(F3, eye2), np.kron(white_snap_q(dt, q_snap), eye2), np.kron(F3m, eye2),
              np.kron(Q3m, eye2))
    for m in models:
        m.flags.writeable = False
    return models


class VelocityFilter:
    """IMM of a constant-jerk (quiet) and a constant-acceleration (manoeuvre) model of
    (u, v).

    Notes
    -----
    A constant-acceleration quiet model lags a sway's or a turn's steadily changing
    acceleration; one order up it follows it, while a thruster's step in acceleration
    still needs the manoeuvre model, whose jerk is not a state (held at zero).
    """

    def __init__(self, params: FusionParams) -> None:
        self.params = params
        self.filters = [KalmanFilter(dim_x=6, dim_z=2) for _ in range(2)]
        p = params.maneuver_switch_probability
        self.imm = IMMEstimator(self.filters, mu=np.array([0.9, 0.1]),
                                M=np.array([[1 - p, p], [p, 1 - p]]))

    @property
    def x(self) -> np.ndarray:
        return self.imm.x[:, 0]

    @property
    def P(self) -> np.ndarray:
        return self.imm.P

    def init(self, z: np.ndarray, R: np.ndarray) -> None:
        for f in self.filters:
            f.x = np.zeros((6, 1))
            f.x[:2, 0] = z
            f.P = np.zeros((6, 6))
            f.P[:2, :2] = R
            f.P[2:4, 2:4] = np.eye(2) * 0.04  # (0.2 m/s^2)^2: a third of a thruster step
            f.P[4:, 4:] = np.eye(2) * 0.04  # (0.2 m/s^3)^2: a sway's
        self.imm.mu = np.array([0.9, 0.1])
        self.imm.x, self.imm.P = self.filters[0].x.copy(), self.filters[0].P.copy()

    def predict(self, dt: float) -> None:
        (self.filters[0].F, self.filters[0].Q, self.filters[1].F,
         self.filters[1].Q) = velocity_models(dt, self.params.snap_noise_mps4**2,
                                              self.params.maneuver_jerk_noise_mps3**2)
        self.imm.predict()

    def update(self, z: np.ndarray, R: np.ndarray, H: np.ndarray) -> None:
        for f in self.filters:
            f.H, f.R = H, R
        self.imm.update(z.reshape(-1, 1))

    def distance(self, z: np.ndarray, R: np.ndarray, H: np.ndarray) -> float:
        """Squared Mahalanobis distance of ``z`` from the model that explains it best.

        Notes
        -----
        A thruster step's first innovation is far for the quiet model and the mixture, near
        for the manoeuvre model: gated on the mixture, it was bounded, and the IMM, seeing
        it with the bound's inflated covariance, could not switch. Only a measurement no
        model explains is an outlier.
        """
        return min(mahalanobis2(z - np.dot(H, f.x)[:, 0], np.dot(np.dot(H, f.P), H.T) + R)
                   for f in self.filters)


class AltitudeFilter:
    """Constant-velocity model of the altitude and its rate."""

    def __init__(self, params: FusionParams) -> None:
        self.params = params
        self.kf = KalmanFilter(dim_x=2, dim_z=1)
        self.kf.H = H_ALT

    @property
    def x(self) -> np.ndarray:
        return self.kf.x[:, 0]

    @property
    def P(self) -> np.ndarray:
        return self.kf.P

    def init(self, h: float, var: float) -> None:
        self.kf.x = np.array([[h], [0.0]])
        self.kf.P = np.diag([var, 0.25])  # (0.5 m/s)^2: the altitude rate is unknown

    def predict(self, dt: float) -> None:
        self.kf.predict(F=np.array([[1.0, dt], [0.0, 1.0]]),
                        Q=white_jerk_q(dt, self.params.vertical_accel_noise_mps2**2))

    def update(self, z: np.ndarray, R: np.ndarray, H: np.ndarray) -> None:
        self.kf.update(z.reshape(-1, 1), R=R, H=H)

    def distance(self, z: np.ndarray, R: np.ndarray, H: np.ndarray) -> float:
        """Squared Mahalanobis distance of ``z`` from the prediction."""
        return mahalanobis2(z - np.dot(H, self.kf.x)[:, 0],
                            np.dot(np.dot(H, self.kf.P), H.T) + R)


class Fusion:
    """The filters and the gate; one :meth:`update` per processed frame."""

    def __init__(self, params: FusionParams) -> None:
        self.params = params
        self._gate = {1: chi2_quantile(params.gate_probability, 1),
                      2: chi2_quantile(params.gate_probability, 2)}
        self.velocity = VelocityFilter(params)
        self.alt = AltitudeFilter(params)
        # the altitude reported: the lasers' at the footprint's swept mean bed, once it
        # has shifted from the spots' plane (else ``alt`` itself)
        self.footprint = AltitudeFilter(params)
        self._footprint_on = False
        self._shift: float | None = None  # the last frame's footprint shift, m
        self._shift_rate2 = 0.0  # running mean square of its rate, (m/s)^2
        self.reset_counter = 0
        self._t: float | None = None
        self._vel_t: float | None = None  # time of the last accepted velocity update
        self._vel_frames = 0  # frames that updated the velocity since its restart
        self._alt_t: float | None = None
        self._vel_ever_open = False
        self._rejections = {"tokens": 0, "line_rate": 0, "altitude": 0}
        self._streak_t: dict[str, float] = {}
        self._accepted_t: dict[str, float] = {}
        self._nis_mean: dict[str, float] = {}
        self._inflation: dict[str, float] = {}
        self.channels_to_reset: set[str] = set()  # estimators the caller should restart
        self.last_quality = 0
        self.nis: dict[str, float] = {}

    # -- measurement updates --------------------------------------------------------
    def _gated_update(self, channel: str, model, z: np.ndarray, R: np.ndarray,
                      H: np.ndarray, t: float) -> bool:
        """Update ``model`` if the innovation passes the chi-square gate (else a bounded
        update); True if the channel supported the state on this frame."""
        if channel != "altitude":
            y = z - np.dot(H, model.x)
            S = np.dot(np.dot(H, model.P), H.T) + R
            self._track_consistency(channel, mahalanobis2(y, S) / len(z))
            R = R * self._inflation.get(channel, 1.0)
        d2 = model.distance(z, R, H)
        self.nis[channel] = d2
        gate = self._gate[len(z)]
        if d2 <= gate:
            model.update(z, R, H)
            self._rejections[channel] = 0
            self._accepted_t[channel] = t
            return True
        if self._rejections[channel] == 0:
            self._streak_t[channel] = t
        self._rejections[channel] += 1
        if self._rejections[channel] < self.params.max_rejections:
            model.update(z, R * (d2 / gate), H)  # as if the innovation lay on the gate
            return False
        self._rejections[channel] = 0
        supported = any(ct >= self._streak_t[channel] for c, ct in self._accepted_t.items()
                        if c not in (channel, "altitude"))
        if supported and channel != "altitude":
            self.channels_to_reset.add(channel)
            return False
        model.init(*((float(z[0]), float(R[0, 0])) if channel == "altitude" else (z, R)))
        if channel != "altitude":
            self.reset_counter += 1
            self._vel_frames = 0  # (the caller counts this frame)
        self._accepted_t[channel] = t
        return True

    def _track_consistency(self, channel: str, nis_per_dof: float) -> None:
        """Covariance matching: the running mean of a channel's normalised innovation per
        degree of freedom is 1 when its covariance is honest. What one channel shows
        beyond the other (tokens dragged by caustics, a template on the wrong patch) is
        that channel's own error and scales its R; what both show alike is the process
        model's business (the IMM's manoeuvre model)."""
        n = self.params.consistency_window
        if n == 0:
            return
        beta = 1.0 - 1.0 / n
        mean = beta * self._nis_mean.get(channel, 1.0) + (1 - beta) * min(nis_per_dof, 100.0)
        self._nis_mean[channel] = mean
        common = min(self._nis_mean.values())
        for c, v in self._nis_mean.items():
            self._inflation[c] = max(1.0, v / max(common, 1.0))

    def _velocity_channels(self, m: Measurement) -> list[tuple[str, np.ndarray, np.ndarray]]:
        p = self.params
        out = []
        tok, rate = m.tokens, m.rate
        if tok.ok and math.isfinite(tok.u) and math.isfinite(tok.v):
            (a, b), (c, d) = np.asarray(tok.cov, float).tolist()
            if not all(map(math.isfinite, (a, b, c, d))):
                a, b, c, d = p.line_rate_sigma_mps**2, 0.0, 0.0, p.line_rate_sigma_mps**2
            floor = p.token_sigma_floor_mps**2
            out.append(("tokens", [tok.u, tok.v], [[a + floor, b], [c, d + floor]]))
        if p.use_line_rate and rate.ok and m.verdict.pattern_present and \
                math.isfinite(rate.u) and math.isfinite(rate.v):
            var = p.line_rate_sigma_mps**2
            out.append(("line_rate", [rate.u, rate.v], [[var, 0.0], [0.0, var]]))
        return [(c, *self._to_fused_altitude(m, z, R)) for c, z, R in out]

    def _to_fused_altitude(self, m: Measurement, z: list[float], R: list[list[float]]
                           ) -> tuple[np.ndarray, np.ndarray]:
        """A velocity measured at the frame's laser altitude, at the fused one instead.

        Notes
        -----
        Eqs. 11-17 are linear in the depths: the plane scaled by ``s`` scales the
        translation by ``s``, and so does the template's metres per pixel. The laser
        altitude of one frame is noisy where the spots are (compressed video smears them
        along the motion); the fused one averages it. The fused altitude's own error is
        left out of R: it is slow and common to both channels, which white noise in R
        would not model but only make the filter lag.
        """
        h, laser = self.altitude, laser_altitude(m)
        s = 1.0 if h is None or laser is None else h / laser
        s2 = s * s
        return (np.array([z[0] * s, z[1] * s]),
                np.array([[R[0][0] * s2, R[0][1] * s2], [R[1][0] * s2, R[1][1] * s2]]))

    # -- per frame ------------------------------------------------------------------
    def update(self, m: Measurement) -> Estimate:
        """Predict to the frame's time, update with what it measured, apply the gate."""
        p = self.params
        self.channels_to_reset = set()
        t = m.t if m.t_camera is None else m.t_camera
        if self._t is not None and t > self._t:
            dt = t - self._t
            if self._vel_t is not None:
                self.velocity.predict(dt)
            if self._alt_t is not None:
                self.alt.predict(dt)
                if self._footprint_on:
                    self.footprint.predict(dt)
        self._t = t
        usable = m.verdict.image_usable
        if not usable:
            self._vel_t = None  # a gap: the next velocity restarts the estimate
        elif not m.verdict.settling:  # a starved frame's motion is the encoder's: predicted
            pair_ok = not m.verdict.after_settling  # nor is a pair with one trusted
            self._update_altitude(m, heave=pair_ok)
            H = h_mean_velocity(m.dt)
            updated = False
            for channel, z, R in self._velocity_channels(m) if pair_ok else ():
                if self._vel_t is None or m.t - self._vel_t > p.max_gap_s:
                    self.velocity.init(z, R)
                    self._vel_frames = 0
                    if self._vel_ever_open:
                        self.reset_counter += 1
                    self._rejections[channel] = 0
                    self._accepted_t[channel] = self._vel_t = m.t
                    updated = True
                elif self._gated_update(channel, self.velocity, z, R, H, m.t):
                    self._vel_t = m.t
                    updated = True
            self._vel_frames += updated

        speed_ok = usable and self._speed_open(m.t)
        self._vel_ever_open |= speed_ok
        altitude_ok = (
            usable and self._alt_t is not None and m.t - self._alt_t <= p.max_gap_s
            and math.sqrt(self.alt.P[0, 0]) <= p.max_altitude_sigma_m
        )
        x = self.velocity.x
        cov_uv = self.velocity.P[:2, :2] + self._scale_covariance(x[:2])
        reported = self.footprint if self._footprint_on else self.alt
        sigma = math.sqrt(max(max_eigenvalue2(cov_uv), 0.0))
        confidence = round(100 * max(0.0, 1 - sigma / p.max_speed_sigma_mps)) if speed_ok else 0
        line_ok = bool(usable and m.verdict.pattern_present and m.line.ok)
        return Estimate(
            index=m.index, t=m.t, dt=m.dt,
            u=float(x[0]), v=float(x[1]), altitude_m=float(reported.x[0]),
            cov_uv=cov_uv, var_altitude=float(reported.P[0, 0]),
            speed_ok=bool(speed_ok), altitude_ok=bool(altitude_ok),
            altitude_quality=int(min(max(self.last_quality, 1), 100)),
            line_ok=line_ok,
            line_offset_m=m.line.offset_m if line_ok else float("nan"),
            line_angle_rad=m.line.angle_rad if line_ok else float("nan"),
            supervisor_ok=bool(usable and m.verdict.pattern_present),
            reset_counter=self.reset_counter, confidence=int(confidence),
        )

    def _scale_covariance(self, uv: np.ndarray) -> np.ndarray:
        """The velocity's covariance from the fused altitude's: ``uv uv^T var_h / h^2``.

        Notes
        -----
        Both channels measure an angular rate scaled by the fused altitude
        (:meth:`_to_fused_altitude`), so its error scales the velocity. Slow and common to
        the channels, it is left out of their R; it belongs in the covariance reported.
        """
        h = self.altitude
        if h is None or h <= 0:
            return np.zeros((2, 2))
        k = float(self.alt.P[0, 0]) / (h * h)
        u, v = uv.tolist()
        return np.array([[u * u * k, u * v * k], [u * v * k, v * v * k]])

    def _update_altitude(self, m: Measurement, heave: bool) -> None:
        a = m.altimeter
        laser = laser_altitude(m)
        if laser is None:
            return
        var = (self.params.altitude_sigma_m * 100.0 / a.quality) ** 2
        if self._alt_t is None or m.t - self._alt_t > self.params.max_gap_s:
            self.alt.init(laser, var)
            self._alt_t = m.t
            self._footprint_on, self._shift, self._shift_rate2 = False, None, 0.0
        elif self._gated_update("altitude", self.alt, np.array([laser]),
                                np.array([[var]]), H_ALT, m.t):
            self._alt_t = m.t
        self.last_quality = a.quality
        rate = self._update_altitude_rate(m, laser) if heave else None
        self._update_footprint(m, var, rate)

    def _update_footprint(self, m: Measurement, var: float,
                          rate: tuple[np.ndarray, np.ndarray] | None) -> None:
        """The reported altitude over relief: a second filter of the lasers shifted to the
        footprint's swept mean bed (``footprint_shift_m``), with the tokens' ``rate`` (the
        large-scale plane's, which knows nothing of the bed's relief under the footprint)
        weighed less by the mean square of the shift's own rate (the relief's). Until a
        frame is shifted it is ``alt`` itself (flat beds: the same figures)."""
        shift = m.altimeter.footprint_shift_m
        if self._shift is not None and m.dt > 0:
            a = min(m.dt / FOOTPRINT_RATE_S, 1.0)
            self._shift_rate2 += a * (((shift - self._shift) / m.dt) ** 2 - self._shift_rate2)
        self._shift = shift
        if not self._footprint_on:
            if shift == 0.0:
                return
            self._footprint_on = True
            self.footprint.kf.x = self.alt.kf.x.copy()
            self.footprint.kf.P = self.alt.kf.P.copy()
        z = np.array([m.altimeter.altitude_m])
        R = np.array([[var]])
        d2 = self.footprint.distance(z, R, H_ALT)
        gate = self._gate[1]
        self.footprint.update(z, R * max(1.0, d2 / gate), H_ALT)
        if rate is not None:
            z, R = rate
            R = R + self._shift_rate2
            if self.footprint.distance(z, R, H_RATE) <= gate:
                self.footprint.update(z, R, H_RATE)

    def _update_altitude_rate(self, m: Measurement, laser: float
                              ) -> tuple[np.ndarray, np.ndarray] | None:
        """The tokens' heave as a measurement of the altitude's rate (eq. 17's dz).

        Notes
        -----
        The laser altitude of compressed video wanders by millimetres over tens of frames;
        the image's divergence measures the rate directly and lets the filter average the
        lasers over longer. Eq. 17 holds its heave with this filter's rate as a prior; the
        rate fused here is the tokens' divergence alone
        (:func:`~companion.vision.token_motion.tokens_alone_dz`), lest the filter count its
        own prediction again. That variance and the plane's tilt's (its ``a u + b v``,
        large while the tilt filter is young) join R (``altitude_rate_var``).
        Like the velocity it is rescaled to the fused altitude; an innovation beyond the
        gate is left out. Returns the measurement and its R (None: none).
        """
        sigma = self.params.heave_sigma_mps
        rate, var_tilt = m.tokens.altitude_rate, m.tokens.altitude_rate_var
        if sigma <= 0 or not m.tokens.ok or not math.isfinite(rate + var_tilt):
            return None
        scale = self.alt.x[0] / laser
        z = np.array([rate * scale])
        R = np.array([[sigma**2 + var_tilt * scale**2]])
        if self.alt.distance(z, R, H_RATE) <= self._gate[1]:
            self.alt.update(z, R, H_RATE)
        return z, R

    def _speed_open(self, t: float) -> bool:
        if self._vel_t is None or t - self._vel_t > self.params.max_gap_s:
            return False
        if self._vel_frames < self.params.restart_frames:
            return False
        sigma2 = max_eigenvalue2(self.velocity.P[:2, :2])
        return sigma2 <= self.params.max_speed_sigma_mps**2

    @property
    def speed_initialised(self) -> bool:
        return self._vel_t is not None

    @property
    def altitude_rate(self) -> float | None:
        """Fused altitude rate (m/s, up positive), None before the first altitude."""
        return None if self._alt_t is None else float(self.alt.x[1])

    @property
    def altitude(self) -> float | None:
        return None if self._alt_t is None else float(self.alt.x[0])
