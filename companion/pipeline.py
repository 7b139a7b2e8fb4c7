"""The vision sensor and the fusion for one frame: what `run` and `replay` share."""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import replace

import numpy as np

from companion.config import Config
from companion.fusion import Fusion
from companion.types import (
    AltimeterFix,
    Attitude,
    Estimate,
    Frame,
    LineFix,
    LineRate,
    Measurement,
    SupervisorVerdict,
    TokenVelocity,
)
from companion.vision.attitude_match import AttitudeSource, LatencyFit, match
from companion.vision.camera import CameraModel
from companion.vision.footprint_parallax import FootprintParallax
from companion.vision.interest_areas import TokenTracker
from companion.vision.laser_triangulation import LaserAltimeter
from companion.vision.line_geometry import LineDetector
from companion.vision.line_rate import LineRateEstimator
from companion.vision.supervisor import Supervisor
from companion.vision.token_motion import MotionEstimator, plane_depth_rate, rotation_matrix

DEFAULT_ALTITUDE_M = 1.0  # used for the line geometry only until the lasers give one


class VisionSensor:
    """Supervisor, line (seed 000) and lasers + tokens + motion (seed 001) on one frame."""

    def __init__(self, config: Config) -> None:
        self.config = config
        self.camera = CameraModel(config.camera)
        self.supervisor = Supervisor(config.supervisor)
        self.line = LineDetector(config.line, self.camera)
        self.rate = LineRateEstimator(config.rate, self.camera)
        self.altimeter = LaserAltimeter(config.altimeter, self.camera, config.lasers)
        self.tokens = TokenTracker(config.tokens, self.camera)
        self.motion = MotionEstimator(config.motion, self.camera)
        self.stage_seconds: dict[str, float] = defaultdict(float)
        self._t: float | None = None
        self._pattern_was_present = False
        self._rates_prev: tuple[float, float, float] | None = None
        self._t_prev: float | None = None  # the last frame's capture time (Frame.t)
        self.token_pairs = np.zeros((0, 2, 2))  # last frame's matched tokens (previous, now)
        # tokens', from the image (or fused with the matched gyro's)
        self._image_rates: tuple[float, float, float] | None = None
        self.shed_rate = False  # the line template's velocity not computed (load shedding)
        self.line_every = 1  # the line found on every n-th usable frame, held between (ditto)
        self.line_held = False  # whether this frame's line is the last one found, held
        self._line_found: LineFix | None = None  # ... that line, and the frames since
        self._line_age = 0
        self.latency = LatencyFit()  # of the ATTITUDE history's stamps behind the image
        self.attitude: Attitude | None = None  # the last frame's, as matched
        self._heave_w: float | None = None  # the last frame's token heave (body w), m/s
        self.parallax = FootprintParallax(self.camera,
                                          config.fusion.footprint_parallax_min_flow_px)

    def _timed(self, stage: str, fn, *args, **kwargs):
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        self.stage_seconds[stage] += time.perf_counter() - t0
        return out

    def measure(self, frame: Frame, *, altitude_prior: float | None,
                heave_w: float | None, attitude: Attitude | None,
                history: AttitudeSource | None = None,
                velocity: tuple[float, float] | None = None) -> Measurement:
        """One frame; the attitude either given at its time (``attitude``), or matched to
        its capture time from the autopilot's ATTITUDE ``history``
        (:mod:`companion.vision.attitude_match`); ``velocity`` the fused body (u, v), for
        the lasers' odometry (with the last frame's token heave)."""
        mp = self.config.motion
        rates_var = None
        if history is not None:
            latency = mp.attitude_latency_s if self.latency.latency is None \
                else self.latency.latency
            matched = match(history, frame.t, latency, mp.attitude_max_age_s)
            attitude = None if matched is None else matched.attitude
            if matched is not None:
                rates_var = matched.rates_var(mp.rate_noise_rps**2)
        self.attitude = attitude
        t = frame.t if frame.t_camera is None else frame.t_camera
        dt = 0.0 if self._t is None else max(t - self._t, 0.0)
        self._t = t
        problem = frame_problem(frame.image, self.config.camera.width,
                                self.config.camera.height)
        if problem is not None:
            return self._unusable(frame, dt, f"corrupt: {problem}")
        image = frame.image
        # An unusable image (murk, frozen, ...) is told apart first: the lasers and the
        # line would be wasted on it (its measurements are discarded).
        if self._timed("supervisor", self.supervisor.image_verdict, image) is not None:
            verdict = self.supervisor.update(image, None)
            return self._unusable(frame, dt, verdict.reason, verdict)

        odometry = None if velocity is None or self._heave_w is None else \
            (*velocity, self._heave_w)
        alt = self._timed("lasers", self.altimeter.update, image, attitude, t, odometry)
        altitude = alt.plane_altitude_m if alt.ok else (altitude_prior or DEFAULT_ALTITUDE_M)
        self.line_held = self._line_found is not None and self._line_age + 1 < self.line_every
        if self.line_held:
            line, self._line_age = self._line_found, self._line_age + 1
        else:
            line = self._timed("line", self.line.update, image, altitude, attitude=attitude,
                               plane=alt.plane if alt.ok and alt.tilt_known else None)
            self._line_found, self._line_age = line, 0
        verdict = self._timed("supervisor", self.supervisor.update, image, line)

        if verdict.pattern_present and not self._pattern_was_present:
            self.rate.reset()  # section VI: estimators restart once the pattern is found
        self._pattern_was_present = verdict.pattern_present
        fresh = attitude is not None and \
            abs(frame.t - attitude.t) <= self.config.motion.attitude_max_age_s
        rates = self._interval_rates(attitude if fresh else None)
        if rates is not None and history is not None and self._t_prev is not None:
            # the interval's start matched again: what has arrived since dates it better
            again = match(history, self._t_prev, latency, mp.attitude_max_age_s)
            if again is not None:
                a = again.attitude
                rates = tuple(0.5 * (x + y) for x, y in
                              zip((a.p, a.q, a.r), (attitude.p, attitude.q, attitude.r),
                                  strict=True))
        self._t_prev = frame.t
        # Camera-only, the line template is derotated by the turn the tokens measured on
        # the last frame (the tokens come after it; a turn changes little in a frame).
        # With the autopilot's history (noisy, late rates) likewise by the last frame's
        # turn fused from the gyro and the image.
        line_rates = self._image_rates if rates is None or (
            history is not None and self._image_rates is not None) else rates
        if verdict.pattern_present and not self.shed_rate:
            rate = self._timed("rate", self.rate.update, image, line, altitude, dt,
                               rates=line_rates)
        else:
            rate = LineRate(ok=False)
        if not verdict.pattern_present:
            line = LineFix(ok=False)

        exclude = [p for p in alt.spots_px if np.all(np.isfinite(p))]
        pairs = self._timed("tokens", self.tokens.update, image, exclude_px=exclude,
                            dt=dt)
        self.token_pairs = pairs
        tokens = self._timed(
            "motion", self.motion.update, pairs, dt,
            plane=alt.plane if alt.ok and alt.tilt_known else altitude, heave_w=heave_w,
            rates=rates, tilt=not self.tokens.caustics, tilt_var=alt.tilt_var,
            rates_var=rates_var, known_depth=self.altimeter.swept_depth,
        )
        self._heave_w = tokens.w if tokens.ok else None
        alt = self._timed("lasers", self._parallax_shift, image, alt, tokens, dt, velocity)
        self._image_rates = tokens.rates if tokens.ok and (
            tokens.rates_from_image or history is not None) else None
        turn = self.motion.image_turn
        if history is not None and mp.latency_estimate and turn is not None and dt > 0:
            self.latency.add(frame.t - 0.5 * dt, dt, *turn, history,
                             self.camera.R_body_cam, mp.attitude_max_age_s)
        return Measurement(frame.index, frame.t, dt, verdict, line, rate, alt, tokens,
                           frame.t_camera)

    def _parallax_shift(self, image: np.ndarray, alt: AltimeterFix, tokens: TokenVelocity,
                        dt: float, velocity: tuple[float, float] | None) -> AltimeterFix:
        """The footprint's shift over relief (:attr:`LaserAltimeter.level_rotation` set):
        the swept edges' blended with the image's parallax inside
        the footprint (:class:`FootprintParallax`) by ``footprint_parallax_weight``;
        elsewhere ``alt`` as it is. The parallax's motion is the tokens' rotation and
        heave, and the fused horizontal ``velocity`` (the last frame's; the tokens' own
        without it): a frame's token fit has the scale of the image's mean bed, the
        filter's is averaged over many frames' beds; its second scale is the spots'
        depths along their rays."""
        weight = self.config.fusion.footprint_parallax_weight
        R_level_cam = self.altimeter.level_rotation
        if weight <= 0 or not alt.ok or R_level_cam is None:
            self.parallax.reset()
            return alt
        motion = None
        if tokens.ok and dt > 0:
            R = self.camera.R_body_cam
            w_body = np.array(tokens.rates) * dt
            u, v = (tokens.u, tokens.v) if velocity is None else velocity
            # the translation in the previous frame's axes (the velocity is the interval's
            # middle's, turned half the interval on)
            d = R.T @ rotation_matrix(*(0.5 * w_body).tolist()) @ \
                (np.array((u, v, tokens.w)) * dt)
            motion = (rotation_matrix(*(R.T @ w_body).tolist()), d)
        got = self.parallax.update(image, alt.spots_px, motion, alt.plane, R_level_cam,
                                   self.altimeter.spot_depths)
        if got is None:
            return alt
        shift = (1.0 - weight) * alt.footprint_shift_m + weight * got.shift_m
        return replace(alt, altitude_m=alt.plane_altitude_m + shift, footprint_shift_m=shift)

    def _interval_rates(self, attitude: Attitude | None) -> tuple[float, float, float] | None:
        """Body rates over the frame interval: the mean of the rates at its two ends (the
        rotation to remove happened between the frames, not at the current one)."""
        now = None if attitude is None else (attitude.p, attitude.q, attitude.r)
        before, self._rates_prev = self._rates_prev, now
        if now is None or before is None:
            return now
        return tuple(0.5 * (a + b) for a, b in zip(before, now, strict=True))

    def _unusable(self, frame: Frame, dt: float, reason: str,
                  verdict: SupervisorVerdict | None = None) -> Measurement:
        self.tokens.reset()
        self.rate.reset()
        self.line.reset()
        self._line_found, self.line_held = None, False
        self._pattern_was_present = False
        self._rates_prev = None
        self._t_prev = None
        self.token_pairs = np.zeros((0, 2, 2))
        self._image_rates = None
        self._heave_w = None
        self.parallax.reset()
        verdict = verdict or SupervisorVerdict(False, False, reason)
        return Measurement(frame.index, frame.t, dt, verdict, LineFix(ok=False),
                           LineRate(ok=False), AltimeterFix(ok=False), TokenVelocity(ok=False),
                           frame.t_camera)


class Pipeline:
    """VisionSensor followed by Fusion: one Estimate per frame."""

    def __init__(self, config: Config) -> None:
        self.sensor = VisionSensor(config)
        self.fusion = Fusion(config.fusion)
        self._last_plane: tuple[float, float, float] | None = None

    def process(self, frame: Frame, attitude: Attitude | None = None,
                history: AttitudeSource | None = None) -> tuple[Measurement, Estimate]:
        """One frame, with its ``attitude``, or the ATTITUDE ``history`` to match it from."""
        m = self.sensor.measure(
            frame, altitude_prior=self.fusion.altitude, heave_w=self._heave(),
            attitude=attitude, history=history,
            velocity=tuple(self.fusion.velocity.x[:2].tolist())
            if self.fusion.speed_initialised else None,
        )
        t0 = time.perf_counter()
        estimate = self.fusion.update(m)
        self.sensor.stage_seconds["fusion"] += time.perf_counter() - t0
        if "line_rate" in self.fusion.channels_to_reset:
            self.sensor.rate.reset()
        if "tokens" in self.fusion.channels_to_reset:
            self.sensor.tokens.reset()
        self._last_plane = m.altimeter.plane if m.altimeter.ok else None
        return m, estimate

    def _heave(self) -> float | None:
        """Camera-z speed w from the altitude rate: the inverse of
        :func:`plane_depth_rate`, w = a u_c + b v_c - dc/dt (level: w ~ -dZ/dt)."""
        rate = self.fusion.altitude_rate
        if rate is None:
            return None
        plane = self._last_plane
        if plane is None or not self.fusion.speed_initialised:
            return -rate
        u, v = self.fusion.velocity.x[:2]
        vc = self.sensor.camera.R_body_cam.T @ np.array([u, v, 0.0])
        return plane_depth_rate(plane, vc) - rate


def frame_problem(image: object, width: int, height: int) -> str | None:
    """Why a delivered image cannot be processed, or None if it can."""
    if not isinstance(image, np.ndarray) or image.size == 0:
        return "empty"
    if image.dtype != np.uint8:
        return f"dtype {image.dtype}"
    if image.ndim != 3 or image.shape[2] != 3:
        return f"shape {image.shape}"
    if image.shape[:2] != (height, width):
        return f"size {image.shape[1]}x{image.shape[0]}"
    return None
