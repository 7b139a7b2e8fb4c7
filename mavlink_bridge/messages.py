"""Encoding an Estimate into the MAVLink messages ArduPilot reads (SI in, MAVLink units out).

Only this module knows MAVLink units (µs, ms, cm, cm², %). See DESIGN.md "What goes to the
autopilot" for why each field is what it is.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion.types import Attitude, Estimate, LocalPosition, SimState
from companion.vision.camera import rotation_rpy

# EKF3 drops external-nav samples (VISION_SPEED_ESTIMATE) closer than 20 ms
# (extNavIntervalMin_ms), by their timestamps.
MIN_SAMPLE_INTERVAL_S = 0.02
# EKF3's writeBodyFrameOdom drops body odometry arriving less than 50 ms after the previous
# one (sensorIntervalMin_ms, timestamped on arrival by AP_VisualOdom): keep 5 ms of margin
# for link jitter, so VISION_POSITION_DELTA goes out at most every 55 ms (~18 Hz).
BODY_ODOM_MIN_INTERVAL_S = 0.055

UINT16_MAX = 65535


def usec(t: float) -> int:
    return max(0, int(round(t * 1e6)))


def heartbeat(system_status: int) -> mavlink2.MAVLink_message:
    """HEARTBEAT of an onboard controller, not an autopilot."""
    return mavlink2.MAVLink_heartbeat_message(
        mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
        system_status, 3,
    )


def statustext(severity: int, text: str) -> mavlink2.MAVLink_message:
    return mavlink2.MAVLink_statustext_message(
        severity, text.encode("ascii", "replace")[:50], 0, 0
    )


def set_message_interval(target: tuple[int, int], msg_id: int, rate_hz: float):
    """COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL: stream ``msg_id`` at ``rate_hz``."""
    return mavlink2.MAVLink_command_long_message(
        target[0], target[1], mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
        float(msg_id), 1e6 / rate_hz, 0, 0, 0, 0, 0,
    )


def velocity_ned(est: Estimate, att: Attitude, heave_var: float):
    """NED velocity and its covariance from the body (u, v, 0) and the attitude.

    v_ned = R (u, v, 0)ᵀ and Σ_ned = R Σ_b Rᵀ with Σ_b = [[cov_uv, 0], [0, heave_var]],
    R the ZYX body-to-NED rotation of (roll, pitch, yaw).
    """
    R = rotation_rpy(att.roll, att.pitch, att.yaw)
    vel = R @ np.array([est.u, est.v, 0.0])
    cov_b = np.zeros((3, 3))
    cov_b[:2, :2] = est.cov_uv
    cov_b[2, 2] = heave_var
    return vel, R @ cov_b @ R.T


def speed_estimate(est: Estimate, att: Attitude, heave_var: float):
    """VISION_SPEED_ESTIMATE (103): NED velocity, row-major 3x3 covariance, reset_counter.

    ``usec`` is the frame capture time on the monotonic clock. A covariance that is not
    finite is sent as unknown (NaN first element), as the MAVLink spec asks.
    """
    vel, cov = velocity_ned(est, att, heave_var)
    flat = [float(c) for c in cov.ravel()]
    if not all(math.isfinite(c) for c in flat):
        flat = [math.nan] + [0.0] * 8
    return mavlink2.MAVLink_vision_speed_estimate_message(
        usec(est.t), float(vel[0]), float(vel[1]), float(vel[2]), flat, est.reset_counter % 256
    )


def distance_sensor(est: Estimate, time_boot_ms: int, limits_cm: tuple[int, int],
                    orientation: int):
    """DISTANCE_SENSOR (132) of the laser altitude.

    signal_quality is estimate.altitude_quality (clamped to 1..100) when altitude_ok and 1
    ("invalid") otherwise: never 0, which means "unknown" and which ArduSub trusts. A bad
    reading is still sent so that the rangefinder stays alive but untrusted; without a
    finite altitude, current_distance is max_distance + 1 (out of range).
    covariance = var_altitude in cm², UINT8_MAX if unknown.
    """
    lo, hi = limits_cm
    alt = est.altitude_m
    if math.isfinite(alt):
        current = min(UINT16_MAX, max(0, int(round(alt * 100.0))))
    else:
        current = min(UINT16_MAX, hi + 1)
    quality = min(100, max(1, int(est.altitude_quality))) if est.altitude_ok else 1
    var = est.var_altitude * 1e4
    covariance = min(254, max(0, int(round(var)))) if math.isfinite(var) else 255
    return mavlink2.MAVLink_distance_sensor_message(
        time_boot_ms & 0xFFFFFFFF, lo, hi, current, mavlink2.MAV_DISTANCE_SENSOR_LASER, 0,
        orientation, covariance, 0.0, 0.0, [0.0, 0.0, 0.0, 0.0], quality,
    )


def named_value(time_boot_ms: int, name: str, value: float):
    return mavlink2.MAVLink_named_value_float_message(
        time_boot_ms & 0xFFFFFFFF, name.encode("ascii"), float(value)
    )


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """Axis-angle vector (rad) of rotation matrix ``R``."""
    c = max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0))
    angle = math.acos(c)
    skew = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-6:
        return skew / 2.0
    return skew * (angle / (2.0 * math.sin(angle)))


def body_heave(est: Estimate, altitude_prev: float | None, R: np.ndarray | None) -> float:
    """Body heave speed w from the laser altitude's rate, for a level seabed.

    The vertical NED speed is ``vd = −d(altitude)/dt``; with R the body-to-NED rotation,
    ``vd = R₂₀ u + R₂₁ v + R₂₂ w`` gives w. Zero when the altitude or attitude is missing.
    """
    if (R is None or altitude_prev is None or not est.altitude_ok or est.dt <= 0.0
            or not math.isfinite(est.altitude_m) or abs(R[2, 2]) < 0.5):
        return 0.0
    vd = -(est.altitude_m - altitude_prev) / est.dt
    return float((vd - R[2, 0] * est.u - R[2, 1] * est.v) / R[2, 2])


class PositionDelta:
    """Accumulates body-frame displacement between two VISION_POSITION_DELTA (11011).

    Every gated frame adds (u·dt, v·dt, w·dt), w from the laser altitude's rate
    (:func:`body_heave`: a zero heave while the vehicle dives breaks ArduSub's depth hold,
    since EKF3 fuses all three axes of body odometry); what was accumulated before is first rotated
    into the current body frame (R_nowᵀ R_prev) when both attitudes are known, as the
    message's position_delta is "rotated to the current MAV_FRAME_BODY_FRD". So a rate
    limit on sending loses no displacement. time_delta_usec is the summed dt of the frames
    taken, angle_delta the rotation vector of R_startᵀ R_now (zeros without attitudes).
    A closed gate (speed_ok false) or a new reset_counter restarts the accumulation.
    """

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.disp = np.zeros(3)
        self.dt_sum = 0.0
        self.t_last: float | None = None
        self.R_last: np.ndarray | None = None
        self.R_start: np.ndarray | None = None
        self.reset_counter: int | None = None
        self.confidence = 0
        self.altitude_prev: float | None = None

    def add(self, est: Estimate, attitude_at: Callable[[float], Attitude | None]) -> None:
        if not (est.speed_ok and math.isfinite(est.u) and math.isfinite(est.v)
                and math.isfinite(est.dt) and est.dt >= 0.0):
            self.reset()
            return
        if est.reset_counter != self.reset_counter:
            self.reset()
            self.reset_counter = est.reset_counter
        att = attitude_at(est.t)
        R_now = None if att is None else rotation_rpy(att.roll, att.pitch, att.yaw)
        if self.t_last is None:
            start = attitude_at(est.t - est.dt)
            self.R_start = None if start is None else rotation_rpy(start.roll, start.pitch,
                                                                   start.yaw)
        elif self.R_last is not None and R_now is not None:
            self.disp = R_now.T @ self.R_last @ self.disp
        w = body_heave(est, self.altitude_prev, R_now)
        self.altitude_prev = est.altitude_m if est.altitude_ok else None
        self.disp += (est.u * est.dt, est.v * est.dt, w * est.dt)
        self.dt_sum += est.dt
        self.t_last = est.t
        self.R_last = R_now
        self.confidence = min(100, max(0, int(est.confidence)))

    def ready(self) -> bool:
        return self.t_last is not None and self.dt_sum >= MIN_SAMPLE_INTERVAL_S

    def take(self):
        """The message for what was accumulated (call when ready()); starts a new interval."""
        if self.R_start is not None and self.R_last is not None:
            angle = rotation_vector(self.R_start.T @ self.R_last)
        else:
            angle = np.zeros(3)
        msg = mavlink2.MAVLink_vision_position_delta_message(
            usec(self.t_last), usec(self.dt_sum), [float(a) for a in angle],
            [float(d) for d in self.disp], float(self.confidence),
        )
        self.disp = np.zeros(3)
        self.dt_sum = 0.0
        self.R_start = self.R_last
        return msg


def sim_state(msg, arrival: float) -> SimState:
    """SIM_STATE (108) in SI units.

    ArduPilot's SITL fills ``lat_int``/``lon_int`` (degE7); its float ``lat``/``lon``
    carry degE7 too in 4.7 (and degrees in the spec) and lose ~0.4 m to float32, so the
    integers are used when present.
    """
    lat_i, lon_i = getattr(msg, "lat_int", 0), getattr(msg, "lon_int", 0)
    if lat_i or lon_i:
        lat, lon = lat_i * 1e-7, lon_i * 1e-7
    else:
        scale = 1e-7 if abs(msg.lat) > 180.0 or abs(msg.lon) > 360.0 else 1.0
        lat, lon = msg.lat * scale, msg.lon * scale
    return SimState(arrival, lat, lon, float(msg.alt), float(msg.roll), float(msg.pitch),
                    float(msg.yaw), float(msg.vn), float(msg.ve), float(msg.vd),
                    float(msg.xgyro), float(msg.ygyro), float(msg.zgyro))


def local_position(msg, arrival: float) -> LocalPosition:
    """LOCAL_POSITION_NED (32): already SI (m, m/s)."""
    return LocalPosition(arrival, int(msg.time_boot_ms), float(msg.x), float(msg.y),
                         float(msg.z), float(msg.vx), float(msg.vy), float(msg.vz))


class PositionIntegrator:
    """The NED position integrated from the gated body velocity (u, v, w) and the attitude,
    for VISION_POSITION_ESTIMATE (102).

    The position holds through a closed gate (the EKF is told by reset_counter, which
    follows the estimate's); its origin is where the companion started.
    """

    def __init__(self) -> None:
        self.position = np.zeros(3)
        self.t: float | None = None
        self.attitude: Attitude | None = None
        self.reset_counter = 0
        self.altitude_prev: float | None = None

    def add(self, est: Estimate, attitude_at: Callable[[float], Attitude | None]) -> None:
        att = attitude_at(est.t)
        if not (est.speed_ok and math.isfinite(est.u) and math.isfinite(est.v)) or att is None:
            self.altitude_prev = None
            return
        R = rotation_rpy(att.roll, att.pitch, att.yaw)
        w = body_heave(est, self.altitude_prev, R)
        self.altitude_prev = est.altitude_m if est.altitude_ok else None
        self.position += R @ np.array([est.u, est.v, w]) * est.dt
        self.t = est.t
        self.attitude = att
        self.reset_counter = est.reset_counter

    def message(self):
        """VISION_POSITION_ESTIMATE: covariance unknown (NaN first), so that ArduPilot uses
        VISO_POS_M_NSE / VISO_YAW_M_NSE."""
        a = self.attitude
        return mavlink2.MAVLink_vision_position_estimate_message(
            usec(self.t), *(float(x) for x in self.position), a.roll, a.pitch, a.yaw,
            [math.nan] + [0.0] * 20, self.reset_counter % 256)
