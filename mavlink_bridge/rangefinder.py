"""The autopilot's rangefinder (an echo sounder) and its attitude, read from a tlog.

For the laser calibration against the vehicle's own altimeter (Caccia section 7: "the
scene depth was measured by the ROV acoustic altimeter"). ArduPilot reports a downward
rangefinder as DISTANCE_SENSOR (orientation 25, cm, ``time_boot_ms``) and as RANGEFINDER
(m, no time): RANGEFINDER samples are put on the boot clock by their arrival time minus
the smallest arrival - ``time_boot`` of the ATTITUDE messages (the fastest-travelling one).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mavlink_bridge.tlog import TlogWriter

DOWN = mavlink2.MAV_SENSOR_ROTATION_PITCH_270


class RangeLogError(ValueError):
    """The reference cannot be read or holds no usable rangefinder data."""


@dataclass(frozen=True)
class RangeLog:
    """Attitude and rangefinder samples on the autopilot's boot clock (s)."""

    attitude_boot_s: np.ndarray  # (N,)
    attitude: np.ndarray  # (N, 3) roll, pitch, yaw, rad
    range_boot_s: np.ndarray  # (M,)
    range_m: np.ndarray  # (M,)
    kind: str  # "DISTANCE_SENSOR" or "RANGEFINDER"


class _Collector:
    def __init__(self, own_component: int) -> None:
        self.own = own_component
        self.att: list[tuple[float, float, float, float]] = []
        self.offsets: list[float] = []
        self.ds: list[tuple[float, float]] = []
        self.rf: list[tuple[float, float]] = []

    def add(self, msg, arrival: float) -> None:
        kind = msg.get_type()
        if kind == "ATTITUDE":
            boot = msg.time_boot_ms * 1e-3
            self.att.append((boot, msg.roll, msg.pitch, msg.yaw))
            self.offsets.append(arrival - boot)
        elif (kind == "DISTANCE_SENSOR" and msg.get_srcComponent() != self.own
              and msg.orientation == DOWN and msg.min_distance <= msg.current_distance
              <= msg.max_distance):
            self.ds.append((msg.time_boot_ms * 1e-3, msg.current_distance * 0.01))
        elif kind == "RANGEFINDER" and msg.distance > 0:
            self.rf.append((arrival, float(msg.distance)))

    def result(self, where: str) -> RangeLog:
        if not self.att:
            raise RangeLogError(f"{where}: no ATTITUDE messages (needed to match the video)")
        if not self.ds and not self.rf:
            raise RangeLogError(f"{where}: no downward DISTANCE_SENSOR or RANGEFINDER "
                                "messages from the autopilot")
        att = np.array(sorted(self.att))
        if self.ds:
            ds = np.array(sorted(self.ds))
            kind = "DISTANCE_SENSOR"
        else:
            ds = np.array(sorted(self.rf))
            ds[:, 0] -= min(self.offsets)
            kind = "RANGEFINDER"
        return RangeLog(att[:, 0], att[:, 1:], ds[:, 0], ds[:, 1], kind)


def read_tlog(path: Path, own_component: int = 197) -> RangeLog:
    """Rangefinder and attitude from a tlog (DISTANCE_SENSOR preferred over RANGEFINDER);
    messages from ``own_component`` (the companion's own laser altitude) are skipped."""
    if not path.is_file():
        raise RangeLogError(f"{path}: no such tlog")
    col = _Collector(own_component)
    try:
        log = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
        while (msg := log.recv_match(type=["ATTITUDE", "DISTANCE_SENSOR", "RANGEFINDER"])):
            col.add(msg, msg._timestamp)
        log.close()
    except (OSError, ValueError) as e:
        raise RangeLogError(f"{path}: cannot be read as a tlog ({e})") from None
    return col.result(str(path))


def write_route_tlog(path: Path, attitude: list[tuple[float, ...]],
                     sonar: list[tuple[float, float]], unix_minus_boot: float,
                     delay_s: float = 0.0, system: int = 1, component: int = 1) -> None:
    """A tlog as an autopilot with an echo sounder would leave it (for the simulator).

    ``attitude``: (time_boot s, roll, pitch, yaw, p, q, r); ``sonar``: (time_boot s,
    distance m), sent as DISTANCE_SENSOR (ULTRASOUND, looking down, whole cm). Each record
    is stamped ``time_boot + unix_minus_boot + delay_s``.
    """
    mav = mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)
    msgs = [(b, mavlink2.MAVLink_attitude_message(int(round(b * 1000)), *map(float, v)))
            for b, *v in attitude]
    msgs += [(b, mavlink2.MAVLink_distance_sensor_message(
        int(round(b * 1000)), 20, 5000, int(round(d * 100)),
        mavlink2.MAV_DISTANCE_SENSOR_ULTRASOUND, 0, DOWN, 255)) for b, d in sonar]
    tlog = TlogWriter(path, max_bytes=1 << 30, max_total_bytes=1 << 31)
    for b, msg in sorted(msgs, key=lambda m: m[0]):
        tlog.write(msg.pack(mav), unix_time=b + unix_minus_boot + delay_s)
        mav.seq = (mav.seq + 1) % 256
    tlog.close()
    if not tlog.enabled:
        raise OSError(tlog.error)
