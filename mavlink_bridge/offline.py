"""What the bridge would send, written straight to a tlog: for `companion replay --tlog`.

No link and no autopilot: each estimate is encoded with the same functions as the live
bridge (:mod:`mavlink_bridge.messages`) and the same per-type rate limits, on the
replayed frames' own clock, so ``mavlogdump.py`` shows a replayed dive as it would have
gone to the autopilot. VISION_SPEED_ESTIMATE needs the attitude of a recording's sidecar;
without one only the body-frame messages are written.
"""

from __future__ import annotations

import time
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion.types import Attitude, Estimate
from mavlink_bridge import messages
from mavlink_bridge.config import MavlinkParams
from mavlink_bridge.tlog import TlogWriter


class OfflineRecorder:
    def __init__(self, params: MavlinkParams, tlog_path: Path,
                 distance_limits_m: tuple[float, float]) -> None:
        self.params = params
        self.mav = mavlink2.MAVLink(None, srcSystem=params.source_system or 1,
                                    srcComponent=params.source_component)
        self.tlog = TlogWriter(tlog_path, params.tlog_max_bytes, params.tlog_max_total_bytes)
        self._limits_cm = tuple(int(round(x * 100)) for x in distance_limits_m)
        self._delta = messages.PositionDelta()
        self._last: dict[str, float] = {}
        self._t0: float | None = None
        self._epoch = time.time()
        self._attitude: Attitude | None = None

    def _due(self, kind: str, t: float, hz: float) -> bool:
        if t - self._last.get(kind, -1e9) < 1.0 / hz:
            return False
        self._last[kind] = t
        return True

    def _write(self, msg, t: float) -> None:
        self.tlog.write(msg.pack(self.mav), unix_time=self._epoch + t - self._t0)
        self.mav.seq = (self.mav.seq + 1) % 256

    def record(self, est: Estimate, attitude: Attitude | None) -> None:
        p, t = self.params, est.t
        if self._t0 is None:
            self._t0 = t
        self._attitude = attitude
        boot_ms = int((t - self._t0) * 1000)
        if self._due("heartbeat", t, p.heartbeat_rate_hz):
            status = mavlink2.MAV_STATE_ACTIVE if est.speed_ok else mavlink2.MAV_STATE_CRITICAL
            self._write(messages.heartbeat(status), t)
        if p.send_speed_estimate and est.speed_ok and attitude is not None and \
                self._due("speed", t, p.vision_rate_hz):
            self._write(messages.speed_estimate(est, attitude, p.heave_sigma_mps**2), t)
        if p.send_position_delta:
            self._delta.add(est, lambda _t: self._attitude)
            if self._delta.ready() and self._due(
                    "delta", t, min(p.vision_rate_hz, 1.0 / messages.BODY_ODOM_MIN_INTERVAL_S)):
                self._write(self._delta.take(), t)
        if p.send_distance_sensor and self._due("distance", t, p.distance_rate_hz):
            self._write(messages.distance_sensor(est, boot_ms, self._limits_cm,
                                                 p.rangefinder_orientation), t)
        if p.send_line_errors and self._due("named", t, p.named_rate_hz):
            if est.line_ok:
                self._write(messages.named_value(boot_ms, p.name_line_offset,
                                                 est.line_offset_m), t)
                self._write(messages.named_value(boot_ms, p.name_line_angle,
                                                 est.line_angle_rad), t)
            self._write(messages.named_value(boot_ms, p.name_line_ok, float(est.line_ok)), t)
        self.tlog.maybe_flush()

    def close(self) -> None:
        self.tlog.close()
