"""The ``[mavlink]`` configuration section (DESIGN.md "What goes to the autopilot")."""

from __future__ import annotations

from dataclasses import dataclass, fields

from companion.params import param


class MavlinkConfigError(ValueError):
    """A [mavlink] setting or the signing key file cannot be used."""


@dataclass(frozen=True)
class MavlinkParams:
    source_system: int = param(
        0, "our MAVLink system id; 0 = the autopilot's (from its HEARTBEAT), 1 until heard",
        lo=0, hi=255,
    )
    source_component: int = param(
        197, "our component id (197 = MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY)", lo=1, hi=255
    )
    send_speed_estimate: bool = param(
        False, "send VISION_SPEED_ESTIMATE (NED velocity). Off by default: with the body-"
        "odometry set-up (EK3_SRC1_VELXY=6) EKF3 fuses it as well as VISION_POSITION_DELTA, "
        "the same measurement twice, and before relative aiding starts it fights the "
        "constant-position mode (seen in ArduSub SITL: EKF unhealthy); turn it on for a "
        "velocity-only set-up")
    send_position_delta: bool = param(True, "send VISION_POSITION_DELTA (body odometry)")
    send_position_estimate: bool = param(
        False, "send VISION_POSITION_ESTIMATE of the position integrated from the fused "
        "velocity (with EK3_SRC1_POSXY=6; setup-autopilot --messages position)")
    send_distance_sensor: bool = param(True, "send DISTANCE_SENSOR (laser altitude)")
    send_line_errors: bool = param(True, "send the line errors as NAMED_VALUE_FLOAT")
    vision_rate_hz: float = param(
        20.0, "max rate of VISION_SPEED_ESTIMATE / VISION_POSITION_DELTA, Hz (EKF3 drops "
        "speed samples < 20 ms and body odometry < 50 ms apart: the delta is capped at ~18 Hz)",
        lo=10.0, hi=50.0,
    )
    distance_rate_hz: float = param(
        10.0, "max rate of DISTANCE_SENSOR, Hz (ArduPilot: lost after 500 ms)", lo=10.0, hi=50.0
    )
    named_rate_hz: float = param(10.0, "rate of the line NAMED_VALUE_FLOATs, Hz", lo=0.5, hi=50.0)
    line_lost_rate_hz: float = param(
        1.0, "rate of LINE_OK=0 while the line is lost (also sent at once on loss), Hz",
        lo=0.1, hi=10.0,
    )
    heartbeat_rate_hz: float = param(1.0, "HEARTBEAT rate, Hz", lo=0.2, hi=10.0)
    name_line_offset: str = param("LINE_OFS", "NAMED_VALUE_FLOAT name of line_offset_m (m)")
    name_line_angle: str = param("LINE_ANG", "NAMED_VALUE_FLOAT name of line_angle_rad (rad)")
    name_line_ok: str = param("LINE_OK", "NAMED_VALUE_FLOAT name of the line validity (0/1)")
    heave_sigma_mps: float = param(
        0.3, "standard deviation reported for the unmeasured heave speed w (covariance), m/s",
        lo=0.0, hi=10.0,
    )
    estimate_timeout_s: float = param(
        0.5, "an estimate older than this (since submit) is not sent any more, s", lo=0.05, hi=5.0
    )
    attitude_interval_hz: float = param(
        50.0, "ATTITUDE rate requested with MAV_CMD_SET_MESSAGE_INTERVAL when it streams "
        "slower; 0 = never request", lo=0.0, hi=200.0,
    )
    attitude_timeout_s: float = param(
        0.2, "attitude_at(t) is None when the nearest ATTITUDE is further than this from t, s",
        lo=0.01, hi=5.0,
    )
    heartbeat_timeout_s: float = param(
        3.0, "autopilot HEARTBEAT gap that counts as link lost / autopilot rebooted, s",
        lo=0.5, hi=60.0,
    )
    reconnect_min_s: float = param(
        0.1, "first reconnect delay after a link error, s", lo=0.01, hi=10
    )
    reconnect_max_s: float = param(1.0, "reconnect delay cap (doubling backoff), s", lo=0.05, hi=60)
    serial_write_timeout_s: float = param(
        0.05, "serial write timeout: a stalled port drops the message, s", lo=0.001, hi=1.0
    )
    signing_key_file: str = param(
        "", "MAVLink 2 signing key file ('' = off): 32 raw bytes, 64 hex digits, or a "
        "passphrase (SHA-256 of its first line); must not be readable by group/others",
    )
    tlog_max_bytes: int = param(
        50_000_000, "rotate the tlog past this size (name.tlog -> name.1.tlog ...), bytes",
        lo=10_000, hi=10**12,
    )
    tlog_max_total_bytes: int = param(
        500_000_000, "cap on the tlog and its rotated parts (oldest deleted), bytes",
        lo=10_000, hi=10**13,
    )
    rangefinder_orientation: int = param(
        25, "DISTANCE_SENSOR orientation (25 = MAV_SENSOR_ROTATION_PITCH_270, looking down); "
        "must equal RNGFND1_ORIENT", lo=0, hi=100,
    )

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name.startswith("name_"):
                value = getattr(self, f.name)
                if not (1 <= len(value) <= 10) or not value.isascii():
                    raise MavlinkConfigError(
                        f"[mavlink] {f.name} = {value!r}: a NAMED_VALUE_FLOAT name has 1 to 10 "
                        "ASCII characters"
                    )
        if self.reconnect_min_s > self.reconnect_max_s:
            raise MavlinkConfigError("[mavlink] reconnect_min_s must not exceed reconnect_max_s")
        if self.tlog_max_total_bytes < self.tlog_max_bytes:
            raise MavlinkConfigError("[mavlink] tlog_max_total_bytes must be >= tlog_max_bytes")
