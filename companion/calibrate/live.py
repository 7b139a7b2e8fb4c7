"""Recording a laser-calibration route live: the camera, and the autopilot over MAVLink.

Writes what ``companion run --record --tlog`` would (video + ``.frames.csv`` + tlog) while
sending the autopilot only HEARTBEAT and MAV_CMD_SET_MESSAGE_INTERVAL for ATTITUDE,
DISTANCE_SENSOR and RANGEFINDER (no navigation message), so a calibration run cannot
disturb the vehicle's EKF. The recording then goes through the tlog route unchanged.
"""

from __future__ import annotations

import logging
import sys
import time
from collections import Counter, deque
from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion.calibrate.frames import CalibrationError
from companion.config import Config
from companion.runtime.capture import Capture
from companion.runtime.recording import Recorder
from companion.runtime.sources import SourceError, open_source
from mavlink_bridge import messages
from mavlink_bridge.attitude import AttitudeHistory
from mavlink_bridge.link import Link
from mavlink_bridge.tlog import TlogWriter
from mavlink_bridge.transport import LinkError, check_connection, open_transport

HEARTBEAT_WAIT_S = 5.0
REQUEST_PERIOD_S = 2.0  # the stream requests are repeated until the streams arrive
STREAMS_HZ = {mavlink2.MAVLINK_MSG_ID_ATTITUDE: 20.0,
              mavlink2.MAVLINK_MSG_ID_DISTANCE_SENSOR: 10.0,
              mavlink2.MAVLINK_MSG_ID_RANGEFINDER: 10.0}
ATTITUDE_WAIT_S = 0.3  # a frame waits this long for the ATTITUDE after it, then is written


@dataclass(frozen=True)
class LiveRecording:
    video: Path
    tlog: Path
    frames: int
    received: dict[str, int]


def is_live(reference: str) -> bool:
    """A connection string rather than a tlog: not an existing file, not ``*.tlog``."""
    if Path(reference).is_file() or reference.lower().endswith(".tlog"):
        return False
    try:
        check_connection(reference)
    except ValueError:
        return False
    return True


class _Autopilot:
    """The link's receiving side: HEARTBEAT target, ATTITUDE history, message counts."""

    def __init__(self, link: Link, own: tuple[int, int]) -> None:
        self.link, self.own = link, own
        self.target: tuple[int, int] | None = None
        self.history = AttitudeHistory()
        self.last_attitude_local = -1.0  # local time of the newest ATTITUDE sample
        self.counts: Counter[str] = Counter()
        self._next_hb = self._next_request = 0.0

    def poll(self, timeout: float) -> None:
        now = time.monotonic()
        self.link.ensure_open(now)
        if now >= self._next_hb:
            self.link.send(messages.heartbeat(mavlink2.MAV_STATE_ACTIVE))
            self._next_hb = now + 1.0
        if self.target is not None and now >= self._next_request and not (
                self.counts["ATTITUDE"] and (self.counts["DISTANCE_SENSOR"]
                                             or self.counts["RANGEFINDER"])):
            for msg_id, hz in STREAMS_HZ.items():
                self.link.send(messages.set_message_interval(self.target, msg_id, hz))
            self._next_request = now + REQUEST_PERIOD_S
        for msg in self.link.wait(timeout):
            self._on(msg, time.monotonic())
        if self.link.tlog is not None:
            self.link.tlog.maybe_flush()

    def _on(self, msg, arrival: float) -> None:
        if (msg.get_srcSystem(), msg.get_srcComponent()) == self.own:
            return
        kind = msg.get_type()
        self.counts[kind] += 1
        if (kind == "HEARTBEAT" and self.target is None
                and msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID):
            self.target = (msg.get_srcSystem(), msg.get_srcComponent())
        elif kind == "ATTITUDE":
            self.history.add(msg.time_boot_ms, arrival, (msg.roll, msg.pitch, msg.yaw),
                             (msg.rollspeed, msg.pitchspeed, msg.yawspeed))
            self.last_attitude_local = msg.time_boot_ms * 1e-3 + self.history.offset()


def record(source: str, connection: str, config: Config, duration_s: float,
           out_dir: Path) -> LiveRecording:
    """Record ``duration_s`` of ``source`` and of the autopilot at ``connection``.

    Notes
    -----
    The capture starts once the autopilot's HEARTBEAT and first ATTITUDE are heard; each
    frame is written with the attitude interpolated at its capture time (as the service's
    recorder does), once an ATTITUDE after that time has come (or ``ATTITUDE_WAIT_S``).
    """
    mav = config.mavlink
    out_dir.mkdir(parents=True, exist_ok=True)
    key = None
    if mav.signing_key_file:
        from mavlink_bridge.signing import load_signing_key

        try:
            key = load_signing_key(mav.signing_key_file)
        except (OSError, ValueError) as e:
            raise CalibrationError(f"signing key: {e}") from None
    try:  # a port that cannot be opened at all is a one-line error, not a retry loop
        open_transport(connection, mav.serial_write_timeout_s).close()
    except LinkError as e:
        raise CalibrationError(f"--reference {connection}: {e}") from None
    # the link's own warnings ("down, reconnecting") would break the one-line message and
    # the progress line: what matters is reported by the errors below
    bridge_log = logging.getLogger("mavlink_bridge")
    level = bridge_log.level
    bridge_log.setLevel(logging.ERROR)
    try:
        return _record_route(source, connection, config, duration_s, out_dir, key)
    finally:
        bridge_log.setLevel(level)


def _record_route(source: str, connection: str, config: Config, duration_s: float,
                  out_dir: Path, key: bytes | None) -> LiveRecording:
    mav = config.mavlink
    tlog = TlogWriter(out_dir / "calibration.tlog", max_bytes=1 << 31, max_total_bytes=1 << 32)
    link = Link(connection, source_system=mav.source_system,
                source_component=mav.source_component, signing_key=key, tlog=tlog,
                reconnect_min_s=mav.reconnect_min_s, reconnect_max_s=mav.reconnect_max_s)
    ap = _Autopilot(link, (mav.source_system, mav.source_component))
    try:
        try:
            src = open_source(source, config.camera, config.service)
        except SourceError as e:
            raise CalibrationError(str(e)) from None
        _wait_for_autopilot(ap, connection)
        rec = Recorder(out_dir, config)
        capture = Capture(src, config.service)
        try:
            n = _record(ap, capture, rec, duration_s, mav.attitude_timeout_s)
        finally:
            capture.stop()
            rec.close()
    finally:
        link.close()
        tlog.close()
    if not tlog.enabled:
        raise CalibrationError(f"tlog {tlog.path}: {tlog.error}")
    if n == 0:
        raise CalibrationError(f"{source}: no frame with the autopilot's attitude in "
                               f"{duration_s:g} s (camera lost, or ATTITUDE stopped?)")
    return LiveRecording(rec.video_path, tlog.path, n, dict(ap.counts))


def _wait_for_autopilot(ap: _Autopilot, connection: str) -> None:
    end = time.monotonic() + HEARTBEAT_WAIT_S
    while time.monotonic() < end and not (ap.target and ap.counts["ATTITUDE"]):
        ap.poll(0.05)
    if ap.target is None:
        raise CalibrationError(f"--reference {connection}: no autopilot HEARTBEAT in "
                               f"{HEARTBEAT_WAIT_S:g} s (check the connection and that the "
                               "autopilot streams to it)")
    if not ap.counts["ATTITUDE"]:
        raise CalibrationError(f"--reference {connection}: the autopilot sends no ATTITUDE "
                               f"(requested at {STREAMS_HZ[mavlink2.MAVLINK_MSG_ID_ATTITUDE]:g} "
                               "Hz)")


def _record(ap: _Autopilot, capture: Capture, rec: Recorder, duration_s: float,
            attitude_timeout_s: float) -> int:
    pending: deque = deque()
    written = 0
    capture.start()
    start = time.monotonic()
    next_line = start
    while True:
        now = time.monotonic()
        done = now - start >= duration_s or capture.stats.finished
        ap.poll(0.005)
        frame = capture.latest(0.0)
        if frame is not None and not done:
            pending.append(frame)
        while pending and (done or pending[0].t <= ap.last_attitude_local
                           or time.monotonic() - pending[0].t > ATTITUDE_WAIT_S):
            f = pending.popleft()
            att = ap.history.at(f.t, attitude_timeout_s)
            if att is not None:
                rec.write(f, att)
                written += 1
        if now >= next_line or done:
            c = ap.counts
            sys.stderr.write(f"\rcompanion: recording {min(now - start, duration_s):.0f}/"
                             f"{duration_s:g} s: {written} frames, {c['ATTITUDE']} ATTITUDE, "
                             f"{c['DISTANCE_SENSOR'] + c['RANGEFINDER']} rangefinder")
            sys.stderr.flush()
            next_line = now + 1.0
        if done:
            sys.stderr.write("\n")
            return written
