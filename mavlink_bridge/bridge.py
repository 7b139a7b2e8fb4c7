"""The MAVLink bridge: what the service loop hands estimates to and asks attitude from.

``submit()`` only appends to a bounded queue and pokes the I/O thread, so a stalled link
never delays the vision loop. The I/O thread owns the :class:`Link`: it reads, drains the
queue (VISION_POSITION_DELTA accumulates every frame, otherwise the newest estimate wins)
and sends each message type once its minimum interval has elapsed (VISION_SPEED_ESTIMATE
at once, its rate a budget, :class:`_Budget`). The autopilot is the first HEARTBEAT not
from a GCS, onboard controller, gimbal or ADS-B unit nor with MAV_AUTOPILOT_INVALID.
A HEARTBEAT gap or time_boot_ms going backwards (a reboot) clears
the attitude history; ATTITUDE is re-requested while it arrives at under half the rate.
With ``sim_state_hz`` it also requests SIM_STATE (only a simulator sends it) and
LOCAL_POSITION_NED; with ``require_simulator`` (a simulated camera) no VISION_* or
DISTANCE_SENSOR goes out before a SIM_STATE, and an autopilot that sends none within
``simulator_wait_s`` is refused, saying why. system_status: STANDBY before the first
delivery, ACTIVE while healthy, CRITICAL after; a new health text goes out as STATUSTEXT.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
from collections import deque
from dataclasses import replace
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion.types import Attitude, Estimate, FollowCommand, LocalPosition, SimState
from mavlink_bridge import messages
from mavlink_bridge.attitude import AttitudeHistory
from mavlink_bridge.config import MavlinkConfigError, MavlinkParams
from mavlink_bridge.follow import FollowGate, position_target
from mavlink_bridge.link import Link
from mavlink_bridge.signing import load_signing_key
from mavlink_bridge.tlog import TlogWriter
from mavlink_bridge.transport import check_connection

log = logging.getLogger("mavlink_bridge")

_NOT_AUTOPILOT_TYPES = {
    mavlink2.MAV_TYPE_GCS, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_TYPE_GIMBAL,
    mavlink2.MAV_TYPE_ADSB,
}
ATTITUDE_REQUEST_PERIOD_S = 2.0
STATUSTEXT_PERIOD_S = 1.0
QUEUE_LEN = 256
AUTOPILOT_TEXTS = 50  # the autopilot's last STATUSTEXTs kept for stats() (the web page)
# EKF3's texts once it fuses VISION_POSITION_DELTA (AP_NavEKF3: "EKF3 IMU0 fusing
# odometry", then "EKF3 IMU0 started relative aiding"), matched case-insensitively.
ODOMETRY_TEXTS = ("fusing odometry", "started relative aiding")
HOUSEKEEPING_S = 0.1
STARTING = "starting"  # the health text before the first frame
# ArduPilot sends the streams due in one pass of its GCS loop back to back: a SIM_STATE
# arriving this close to an ATTITUDE was sent in the same millisecond.
SAME_PASS_S = 0.003
SIM_OFFSET_WINDOW_S = 1.0
LOCAL_POSITION_HZ = 10.0  # the autopilot's position, to resume the integrated one from
REFUSAL_PERIOD_S = 10.0  # how often the refusal STATUSTEXT is repeated
REFUSAL_TEXT = "companion: no SIM_STATE: sim camera not sent"


class _Rate:
    """Minimum interval between two sends of one message type."""

    def __init__(self, hz: float) -> None:
        self.period = 1.0 / hz
        self.last = -math.inf

    def ready(self, now: float) -> bool:
        return now - self.last >= self.period

    def next(self) -> float:
        return self.last + self.period


class _Budget:
    """At most ``hz`` sends a second on average (a credit of two at most), spent the
    moment a fresh estimate comes: it goes out at once or not at all (the next one
    supersedes it), never held back to a deadline, which would add up to a frame interval
    to its latency (25 frames/s under a 20 Hz cap: 0-40 ms)."""

    BURST = 2.0

    def __init__(self, hz: float) -> None:
        self.hz = hz
        self.credit = self.BURST
        self.t = -math.inf

    def take(self, now: float) -> bool:
        if self.t > -math.inf:
            self.credit = min(self.BURST, self.credit + (now - self.t) * self.hz)
        self.t = now
        if self.credit < 1.0:
            return False
        self.credit -= 1.0
        return True


class MavlinkBridge:
    def __init__(self, params: MavlinkParams, connection: str = "udpout:127.0.0.1:14550",
                 tlog_path: Path | str | None = None,
                 distance_limits_m: tuple[float, float] = (0.2, 3.0), *,
                 sim_state_hz: float = 0.0, require_simulator: bool = False,
                 simulator_wait_s: float = 5.0, follow_rate_hz: float | None = None,
                 follow_command_timeout_s: float = 0.3) -> None:
        try:
            check_connection(connection)
        except ValueError as e:
            raise MavlinkConfigError(str(e)) from None
        lo, hi = distance_limits_m
        if not 0.0 <= lo < hi <= 655.0:
            raise MavlinkConfigError(f"distance limits {distance_limits_m} m: need 0 <= min < max")
        self.params = params
        self.connection = connection
        self.tlog_path = None if tlog_path is None else Path(tlog_path)
        self._key = load_signing_key(params.signing_key_file) if params.signing_key_file else None
        self._limits_cm = (int(round(lo * 100)), int(round(hi * 100)))
        self._t0 = time.monotonic()
        self._lock = threading.Lock()
        self._queue: deque[tuple[float, Estimate]] = deque(maxlen=QUEUE_LEN)
        self._submitted = 0
        self._health = (False, STARTING)
        self._attitude = AttitudeHistory()
        self._stop = threading.Event()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._thread: threading.Thread | None = None
        self._link: Link | None = None
        self._tlog: TlogWriter | None = None
        self._stats: dict[str, int] = {}
        self._target: tuple[int, int] | None = None
        self._autopilot_lost = False
        self._link_up = False
        self._texts_rx: deque[tuple[float, int, str]] = deque(maxlen=AUTOPILOT_TEXTS)
        self._odometry_text: str | None = None  # the last EKF text on odometry fusion
        self._autopilot_hb: dict = {}
        self._follow = None if follow_rate_hz is None else FollowGate(
            follow_rate_hz, follow_command_timeout_s, params.heartbeat_timeout_s)
        self._follow_latest: tuple[float, FollowCommand] | None = None
        # A simulated camera asks for SIM_STATE at least slowly, to tell a simulator.
        self._sim_state_hz = float(sim_state_hz) if sim_state_hz > 0 else (
            1.0 if require_simulator else 0.0)
        self._require_simulator = bool(require_simulator)
        self._simulator_wait_s = float(simulator_wait_s)
        self._sim_state: SimState | None = None
        self._local_position: LocalPosition | None = None
        self._refused = False

    # --- the vision loop's side -------------------------------------------------------

    def start(self) -> None:
        """Start the I/O thread; the link is opened there, so this returns at once."""
        if self._thread is not None:
            return
        self._thread = threading.Thread(target=self._run, name="mavlink_bridge", daemon=True)
        self._thread.start()

    def submit(self, estimate: Estimate) -> None:
        """Hand over one estimate; never blocks on the link."""
        with self._lock:
            if len(self._queue) == QUEUE_LEN:
                self._stats["queue_overflows"] = self._stats.get("queue_overflows", 0) + 1
            self._queue.append((time.monotonic(), estimate))
            self._submitted += 1
        self._wake()

    def submit_follow(self, command: FollowCommand) -> None:
        """Hand over the line-following targets of one frame; never blocks."""
        with self._lock:
            self._follow_latest = (time.monotonic(), command)
        self._wake()

    def follow_engaged(self) -> bool:
        """The autopilot's last HEARTBEAT said armed in GUIDED (and is fresh)."""
        return self._follow is not None and self._follow.engaged(time.monotonic())

    def set_health(self, delivering: bool, text: str) -> None:
        """The health for HEARTBEAT and STATUSTEXT; the I/O thread is woken only when it
        changed (each wake costs the loop a switch to that thread and back)."""
        health = (bool(delivering), str(text))
        with self._lock:
            changed, self._health = health != self._health, health
        if changed:
            self._wake()

    @property
    def attitude_history(self) -> AttitudeHistory:
        """The ATTITUDE history itself: the pipeline matches each frame from a snapshot."""
        return self._attitude

    def attitude_at(self, t: float) -> Attitude | None:
        """The autopilot's attitude at monotonic time ``t``; None if none or stale."""
        return self._attitude.at(t, self.params.attitude_timeout_s)

    def sim_state(self) -> SimState | None:
        """The newest SIM_STATE from the simulator (None before one came)."""
        with self._lock:
            return self._sim_state

    def local_position(self) -> LocalPosition | None:
        """The newest LOCAL_POSITION_NED from the autopilot (None before one came)."""
        with self._lock:
            return self._local_position

    def refused(self) -> bool:
        """True once navigation messages are withheld from an autopilot that is not a
        simulator (require_simulator)."""
        return self._refused

    def nav_allowed(self) -> bool:
        """False while navigation messages are withheld: a simulated camera before the
        first SIM_STATE, or refused by an autopilot that is not a simulator."""
        return self._nav_allowed()

    def stats(self) -> dict:
        link = self._link.snapshot() if self._link is not None else {"sent": {}, "received": {}}
        with self._lock:
            own = dict(self._stats)
            submitted = self._submitted
            health = self._health
        return {
            "link_open": self._link is not None and self._link.is_open,
            "link_up": self._link_up,
            "autopilot": self._target,
            "submitted": submitted,
            "delivering": health[0],
            "status_text": health[1],
            **own,
            **link,
            "tlog": self._tlog.state() if self._tlog is not None else {"enabled": False},
            "autopilot_heartbeat": dict(self._autopilot_hb),
            "autopilot_texts": list(self._texts_rx),
            "ekf_odometry": self._odometry_text,
        }

    def close(self, timeout: float = 1.0) -> None:
        """Stop the I/O thread and flush the tlog, within ``timeout`` seconds."""
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        else:
            self._shutdown()
        for s in (self._wake_r, self._wake_w):
            try:
                s.close()
            except OSError:
                pass

    def _wake(self) -> None:
        try:
            self._wake_w.send(b"\0")
        except OSError:
            pass  # already woken (buffer full) or closed

    def _bump(self, key: str) -> None:
        with self._lock:
            self._stats[key] = self._stats.get(key, 0) + 1

    # --- the I/O thread ---------------------------------------------------------------

    def _run(self) -> None:
        p = self.params
        if self.tlog_path is not None:
            self._tlog = TlogWriter(self.tlog_path, p.tlog_max_bytes, p.tlog_max_total_bytes)
        self._link = Link(
            self.connection, source_system=p.source_system or 1,
            source_component=p.source_component, write_timeout_s=p.serial_write_timeout_s,
            reconnect_min_s=p.reconnect_min_s, reconnect_max_s=p.reconnect_max_s,
            signing_key=self._key, tlog=self._tlog,
        )
        self._rates = {
            "heartbeat": _Rate(p.heartbeat_rate_hz), "speed": _Budget(p.vision_rate_hz),
            "delta": _Rate(min(p.vision_rate_hz, 1.0 / messages.BODY_ODOM_MIN_INTERVAL_S)),
            "distance": _Rate(p.distance_rate_hz), "position": _Rate(p.vision_rate_hz),
            "named": _Rate(p.named_rate_hz), "line_lost": _Rate(p.line_lost_rate_hz),
            "statustext": _Rate(1.0 / STATUSTEXT_PERIOD_S),
        }
        self._delta = messages.PositionDelta()
        self._position = messages.PositionIntegrator()
        self._position_sent_t = -math.inf
        self._latest: tuple[float, Estimate] | None = None
        self._fresh = {"speed": False, "distance": False, "named": False}
        self._last_speed_t = -math.inf
        self._line_seen = False
        self._ever_delivered = False
        self._sent_text = ""
        self._last_hb_rx = -math.inf
        self._first_hb_rx = -math.inf
        self._attitude_rx: deque[float] = deque(maxlen=512)
        self._last_att_request = -math.inf
        self._stream_rx: dict[int, deque[float]] = {
            mavlink2.MAVLINK_MSG_ID_SIM_STATE: deque(maxlen=512),
            mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: deque(maxlen=512),
        }
        self._last_stream_request = -math.inf
        self._last_att_rx = (0, -math.inf)
        self._sim_pending: SimState | None = None
        self._sim_offsets: deque[tuple[float, float]] = deque()
        self._last_refusal_text = -math.inf
        try:
            while not self._stop.is_set():
                self._step()
            self._follow_stop()
        except Exception:  # the thread must not die silently
            log.exception("MAVLink bridge I/O thread failed")
        finally:
            self._shutdown()

    def _follow_stop(self) -> None:
        """On a clean stop while following: zero velocity now, not after ArduSub's 3 s."""
        gate = self._follow
        if gate is None or not gate.sending_state or self._target is None:
            return
        now = time.monotonic()
        hold = FollowCommand(now, "hold", "companion stopping")
        att = self._attitude.at(now, self.params.attitude_timeout_s)
        for _ in range(3):  # datagrams may be lost; ArduSub takes the last one
            self._send(position_target(self._target, hold, self._time_boot_ms(now),
                                       math.nan if att is None else att.yaw))
        gate.stop("companion stopping")
        self._send_follow_texts()

    def _shutdown(self) -> None:
        self._link_up = False
        if self._link is not None:
            self._link.close()
        if self._tlog is not None:
            self._tlog.close()

    def _step(self) -> None:
        link = self._link
        now = time.monotonic()
        link.ensure_open(now)
        timeout = max(0.0, min(self._next_deadline(now), now + HOUSEKEEPING_S) - now)
        for msg in link.wait(timeout, self._wake_r.fileno()):
            self._handle(msg)
        try:
            while self._wake_r.recv(4096):
                pass
        except OSError:
            pass
        now = time.monotonic()
        self._check_autopilot(now)
        self._drain(now)
        self._send_due(now)
        if self._tlog is not None:
            self._tlog.maybe_flush()

    def _next_deadline(self, now: float) -> float:
        r = self._rates
        deadline = r["heartbeat"].next()
        pending = [self._delta.ready() and "delta",
                   self._fresh["distance"] and "distance", self._fresh["named"] and "named"]
        for name in filter(None, pending):
            deadline = min(deadline, r[name].next())
        if self._follow is not None and self._follow.engaged(now):
            deadline = min(deadline, self._follow.last_sent + self._follow.period)
        return deadline

    # --- incoming ---------------------------------------------------------------------

    def _handle(self, msg) -> None:
        now = time.monotonic()
        kind = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "HEARTBEAT":
            self._on_heartbeat(msg, src, now)
        elif self._target is not None and src[0] != self._target[0]:
            return
        elif kind == "ATTITUDE":
            if self._attitude.add(msg.time_boot_ms, now, (msg.roll, msg.pitch, msg.yaw),
                                  (msg.rollspeed, msg.pitchspeed, msg.yawspeed)):
                self._on_reboot("ATTITUDE time_boot_ms went backwards")
            self._attitude_rx.append(now)
            self._last_att_rx = (msg.time_boot_ms, now)
            pending = self._sim_pending
            if pending is not None and now - pending.t < SAME_PASS_S:
                self._publish_sim(pending, msg.time_boot_ms)
        elif kind == "SIM_STATE":
            state = messages.sim_state(msg, now)
            boot_ms, at = self._last_att_rx
            self._publish_sim(state, boot_ms if now - at < SAME_PASS_S else None)
            self._stream_rx[mavlink2.MAVLINK_MSG_ID_SIM_STATE].append(now)
            if self._refused:
                log.info("SIM_STATE arrived: a simulator after all, sending")
                self._refused = False
        elif kind == "LOCAL_POSITION_NED":
            with self._lock:
                self._local_position = messages.local_position(msg, now)
            self._stream_rx[mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED].append(now)
        elif kind == "SYSTEM_TIME":
            if self._attitude.check_boot_time(msg.time_boot_ms):
                self._on_reboot("SYSTEM_TIME time_boot_ms went backwards")
        elif kind == "STATUSTEXT":
            level = logging.WARNING if msg.severity <= mavlink2.MAV_SEVERITY_WARNING else (
                logging.INFO)
            log.log(level, "autopilot: %s", msg.text)
            self._texts_rx.append((time.time(), int(msg.severity), str(msg.text)))
            if any(k in msg.text.lower() for k in ODOMETRY_TEXTS):
                self._odometry_text = str(msg.text)
        elif kind == "COMMAND_ACK" and msg.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._bump("attitude_request_acks")

    def _ekf_position(self) -> tuple[float, float, float] | None:
        """The autopilot's LOCAL_POSITION_NED if under 0.5 s old (None otherwise)."""
        lp = self._local_position
        if lp is None or time.monotonic() - lp.t > 0.5:
            return None
        return (lp.x, lp.y, lp.z)

    def _publish_sim(self, state: SimState, boot_ms: int | None) -> None:
        """Keep the newest SIM_STATE, timed by the autopilot's clock when it came with an
        ATTITUDE (SIM_STATE has no time field; its arrival time carries the link's and this
        thread's jitter, which the renderer would turn into velocity noise)."""
        if boot_ms is not None:
            # The offset over the last second only: SITL under load runs a few % slower
            # than the wall clock, and a longer window would date every state too early.
            offsets = self._sim_offsets
            offsets.append((state.t, state.t - boot_ms * 1e-3))
            while offsets[0][0] < state.t - SIM_OFFSET_WINDOW_S:
                offsets.popleft()
            offset = min(o for _, o in offsets)
            state = replace(state, t=boot_ms * 1e-3 + offset)
            self._sim_pending = None
            self._bump("sim_state_timed")
        else:
            self._sim_pending = state
        with self._lock:
            self._sim_state = state

    def _on_heartbeat(self, msg, src: tuple[int, int], now: float) -> None:
        if msg.type in _NOT_AUTOPILOT_TYPES or msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID:
            return
        if self._target is None:
            self._target = src
            if self.params.source_system == 0:
                self._link.mav.srcSystem = src[0]
            log.info("autopilot: system %d component %d", *src)
        elif src != self._target:
            return
        if self._autopilot_lost or now - self._last_hb_rx > self.params.heartbeat_timeout_s:
            if self._last_hb_rx > -math.inf:
                self._on_reboot("heartbeat gap")
            self._first_hb_rx = now
            if self._autopilot_lost:
                log.info("autopilot heartbeat back")
            self._autopilot_lost = False
        self._last_hb_rx = now
        self._link_up = True
        self._autopilot_hb = {
            "type": int(msg.type), "autopilot": int(msg.autopilot),
            "system_status": int(msg.system_status),
            "armed": bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED),
            "custom_mode": int(msg.custom_mode),
        }
        if self._follow is not None:
            self._follow.on_heartbeat(msg.custom_mode, msg.base_mode, now)

    def _on_reboot(self, why: str) -> None:
        log.warning("autopilot restarted or link gap (%s): attitude history cleared", why)
        self._bump("autopilot_resets")
        self._attitude.clear()
        self._attitude_rx.clear()
        self._last_att_request = -math.inf

    def _check_autopilot(self, now: float) -> None:
        if not self._link.is_open:
            self._link_up = False
        if self._target is None or self._autopilot_lost:
            return
        if now - self._last_hb_rx > self.params.heartbeat_timeout_s:
            log.warning("autopilot heartbeat lost for %.1f s", now - self._last_hb_rx)
            self._autopilot_lost = True
            self._link_up = False
            self._attitude.clear()
            self._attitude_rx.clear()
            return
        if now - self._first_hb_rx < 1.0:
            return
        hz = self.params.attitude_interval_hz
        rx = self._attitude_rx  # the arrival times of the last period: trimmed, counted
        while rx and rx[0] <= now - ATTITUDE_REQUEST_PERIOD_S:
            rx.popleft()
        recent = len(rx)
        if (hz > 0 and recent < 0.5 * hz * ATTITUDE_REQUEST_PERIOD_S
                and now - self._last_att_request >= ATTITUDE_REQUEST_PERIOD_S):
            self._last_att_request = now
            if self._link.send(messages.set_message_interval(
                    self._target, mavlink2.MAVLINK_MSG_ID_ATTITUDE, hz)):
                self._bump("attitude_requests")
        self._check_simulator(now)  # after ATTITUDE, which everything else needs first

    def _check_simulator(self, now: float) -> None:
        """Request SIM_STATE and LOCAL_POSITION_NED (every 2 s while under half their
        rate); refuse a real autopilot when a simulated camera requires a simulator.
        LOCAL_POSITION_NED resumes the integrated position and gives a follow hold its
        point."""
        wants_position = self.params.send_position_estimate or self._follow is not None
        rates = {mavlink2.MAVLINK_MSG_ID_SIM_STATE: self._sim_state_hz,
                 mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: max(
                     self._sim_state_hz, LOCAL_POSITION_HZ if wants_position else 0.0)}
        if now - self._last_stream_request >= ATTITUDE_REQUEST_PERIOD_S:
            for msg_id, rx in self._stream_rx.items():
                hz = rates[msg_id]
                recent = sum(1 for t in rx if t > now - ATTITUDE_REQUEST_PERIOD_S)
                if hz > 0 and recent < hz * ATTITUDE_REQUEST_PERIOD_S * 0.5:
                    self._last_stream_request = now
                    self._send(messages.set_message_interval(self._target, msg_id, hz))
        if (self._require_simulator and not self._refused and self._sim_state is None
                and now - self._first_hb_rx >= self._simulator_wait_s):
            self._refused = True
            self._bump("refusals")
            log.warning("the autopilot sent no SIM_STATE within %.0f s: it is not a "
                        "simulator, and a simulated camera must not feed it; navigation "
                        "messages withheld (set [service] allow_simulated_on_real = true "
                        "to override)", self._simulator_wait_s)

    def _nav_allowed(self) -> bool:
        return not self._require_simulator or (self._sim_state is not None
                                                   and not self._refused)

    # --- outgoing ---------------------------------------------------------------------

    def _drain(self, now: float) -> None:
        with self._lock:
            items = list(self._queue)
            self._queue.clear()
        for arrival, est in items:
            if self.params.send_position_delta:
                self._delta.add(est, self.attitude_at)
            if self.params.send_position_estimate:
                self._position.add(est, self.attitude_at, self._ekf_position)
            if self._line_seen and not est.line_ok:
                self._rates["line_lost"].last = -math.inf  # tell the loss at once
            self._line_seen = est.line_ok
            self._latest = (arrival, est)
            self._fresh = {"speed": True, "distance": True, "named": est.line_ok}

    def _time_boot_ms(self, now: float) -> int:
        return int((now - self._t0) * 1000.0)

    def _send(self, msg) -> bool:
        return self._link.send(msg)

    def _send_due(self, now: float) -> None:
        p, r = self.params, self._rates
        if r["heartbeat"].ready(now):
            r["heartbeat"].last = now
            self._send(messages.heartbeat(self._system_status()))
        self._send_statustext(now)
        if self._refused and now - self._last_refusal_text >= REFUSAL_PERIOD_S:
            self._last_refusal_text = now
            self._send(messages.statustext(mavlink2.MAV_SEVERITY_WARNING, REFUSAL_TEXT))
        self._send_follow(now)
        latest = self._latest
        fresh = latest is not None and now - latest[0] <= p.estimate_timeout_s
        est = latest[1] if latest is not None else None
        boot_ms = self._time_boot_ms(now)
        if not self._nav_allowed():
            self._fresh["speed"] = self._fresh["distance"] = False
            if self._delta.ready():
                self._delta.take()
            return
        if self._fresh["speed"]:
            self._fresh["speed"] = False
            if p.send_speed_estimate and fresh and self._speed_sendable(est):
                att = self.attitude_at(est.t)
                if att is None:
                    self._bump("speed_no_attitude")
                elif r["speed"].take(now) and self._send(
                        messages.speed_estimate(est, att, p.heave_sigma_mps ** 2)):
                    self._last_speed_t = est.t
        pos = self._position
        if (p.send_position_estimate and pos.t is not None and r["position"].ready(now)
                and pos.t - self._position_sent_t >= messages.MIN_SAMPLE_INTERVAL_S):
            r["position"].last = now
            self._position_sent_t = pos.t
            self._send(pos.message())
        if p.send_position_delta and self._delta.ready() and r["delta"].ready(now):
            r["delta"].last = now
            self._send(self._delta.take())
        if self._fresh["distance"] and r["distance"].ready(now):
            self._fresh["distance"] = False
            if p.send_distance_sensor and fresh:
                r["distance"].last = now
                self._send(messages.distance_sensor(est, boot_ms, self._limits_cm,
                                                    p.rangefinder_orientation))
        if not p.send_line_errors:
            return
        if fresh and est.line_ok:
            if self._fresh["named"] and r["named"].ready(now):
                self._fresh["named"] = False
                r["named"].last = now
                self._send(messages.named_value(boot_ms, p.name_line_offset, est.line_offset_m))
                self._send(messages.named_value(boot_ms, p.name_line_angle, est.line_angle_rad))
                self._send(messages.named_value(boot_ms, p.name_line_ok, 1.0))
        elif r["line_lost"].ready(now):
            r["line_lost"].last = now
            self._fresh["named"] = False
            self._send(messages.named_value(boot_ms, p.name_line_ok, 0.0))

    def _send_follow(self, now: float) -> None:
        gate = self._follow
        if gate is None or self._target is None or not self._nav_allowed():
            return  # a simulated camera never steers a real vehicle
        with self._lock:
            latest = self._follow_latest
        cmd = gate.due(now, latest, self._ekf_position())
        if cmd is not None:
            att = self._attitude.at(now, self.params.attitude_timeout_s)
            self._send(position_target(self._target, cmd, self._time_boot_ms(now),
                                       math.nan if att is None else att.yaw,
                                       gate.hold_position))
        self._send_follow_texts()

    def _send_follow_texts(self) -> None:
        for text in self._follow.texts:
            log.info("%s", text)
            self._send(messages.statustext(mavlink2.MAV_SEVERITY_NOTICE, text))
        self._follow.texts.clear()

    def _speed_sendable(self, est: Estimate) -> bool:
        return (est.speed_ok and math.isfinite(est.u) and math.isfinite(est.v)
                and est.t - self._last_speed_t >= messages.MIN_SAMPLE_INTERVAL_S)

    def _system_status(self) -> int:
        with self._lock:
            delivering = self._health[0]
        if delivering:
            self._ever_delivered = True
            return mavlink2.MAV_STATE_ACTIVE
        return mavlink2.MAV_STATE_CRITICAL if self._ever_delivered else mavlink2.MAV_STATE_STANDBY

    def _send_statustext(self, now: float) -> None:
        with self._lock:
            delivering, text = self._health
        if text == self._sent_text or not self._rates["statustext"].ready(now):
            return
        # A warning for any fault, not for the "starting" of every boot.
        fault = not delivering and text != STARTING
        severity = mavlink2.MAV_SEVERITY_WARNING if fault else mavlink2.MAV_SEVERITY_INFO
        if self._send(messages.statustext(severity, text)):
            self._rates["statustext"].last = now
            self._sent_text = text
