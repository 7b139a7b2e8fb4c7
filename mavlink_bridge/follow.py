"""Line-following targets to ArduSub's GUIDED mode: when to send, and how to encode.

ArduSub (GCS_MAVLink_Sub.cpp, mode_guided.cpp) drops SET_POSITION_TARGET_LOCAL_NED
outside GUIDED; in MAV_FRAME_BODY_NED it rotates vx, vy by its own yaw, takes vz down,
and an absolute ``yaw``. A velocity target lapses after a fixed 3 s
(GUIDED_POSVEL_TIMEOUT_MS, no parameter) but a yaw-rate-only target never does, so the
yaw rate goes as a heading 8 deg ahead in the turn's direction, slewed at |rate|: beyond
MAX_YAW_ERROR (5 deg) ArduSub turns at the slew rate, and if the companion dies the
vehicle turns at most 8 deg more, then holds that heading. A hold is a position target
(MAV_FRAME_LOCAL_NED, the LOCAL_POSITION_NED of its first moment), which never lapses and
which ArduSub's position loop brakes to; a zero velocity only when no position is known.
Sent only while the autopilot's HEARTBEAT says armed and custom_mode 4; a stale command
becomes a hold.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion.types import FollowCommand

GUIDED = 4
SUB_MODES = {0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 7: "CIRCLE",
             9: "SURFACE", 16: "POSHOLD", 19: "MANUAL", 20: "MOTOR_DETECT", 21: "SURFTRAK"}
YAW_LEAD_RAD = math.radians(8.0)  # > ArduSub's MAX_YAW_ERROR of 5 deg, with margin for lag
MIN_SLEW_RPS = 1e-3  # a slew of exactly 0 means "default 60 deg/s" to ArduSub
IGNORE_POS = 0b111
IGNORE_VEL = 0b111 << 3
IGNORE_ACC = 0b111 << 6
IGNORE_YAW = 1 << 10
IGNORE_YAW_RATE = 1 << 11


def mode_name(custom_mode: int | None) -> str:
    if custom_mode is None:
        return "unknown"
    return SUB_MODES.get(custom_mode, f"mode {custom_mode}")


def wrap_pi(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def position_target(target: tuple[int, int], cmd: FollowCommand, time_boot_ms: int,
                    heading_now: float,
                    hold_position: tuple[float, float, float] | None = None
                    ) -> mavlink2.MAVLink_message:
    """SET_POSITION_TARGET_LOCAL_NED (84): following, MAV_FRAME_BODY_NED velocity + yaw;
    hold, MAV_FRAME_LOCAL_NED position + yaw at ``hold_position`` when it is given.

    Parameters
    ----------
    target : (system, component) of the autopilot.
    cmd : the controller's targets; in "hold" zero (or braking) velocity, no heave, and
        the heading kept.
    time_boot_ms : our milliseconds since start.
    heading_now : the autopilot's current yaw (rad, from ATTITUDE), NaN if unknown.
    hold_position : (north, east, down) in the autopilot's local frame (m) to hold.

    Notes
    -----
    Following: yaw = heading_now + sign(r) 8 deg, yaw_rate = max(|r|, 1e-3) as the slew.
    Without a heading, yaw is ignored and the yaw rate sent alone. Hold: yaw = the held
    heading, yaw rate ignored; with no heading, a zero yaw rate. ArduSub's velocity loop
    has no position feedback (stop_pos_NE_stabilisation) and its integrator, wound up by
    the cruise, lets the vehicle creep on after a zero velocity; its position loop
    (Guided_WP) brakes against the distance run on as well.
    """
    mask = IGNORE_POS | IGNORE_ACC
    hold = cmd.state != "following"
    if hold and hold_position is not None:
        heading = cmd.heading_rad if math.isfinite(cmd.heading_rad) else heading_now
        mask = IGNORE_VEL | IGNORE_ACC | IGNORE_YAW_RATE | (
            0 if math.isfinite(heading) else IGNORE_YAW)
        x, y, z = hold_position
        return mavlink2.MAVLink_set_position_target_local_ned_message(
            time_boot_ms & 0xFFFFFFFF, target[0], target[1], mavlink2.MAV_FRAME_LOCAL_NED,
            mask, float(x), float(y), float(z), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            float(wrap_pi(heading)) if math.isfinite(heading) else 0.0, 0.0)
    vx, vy, vz = (cmd.u, cmd.v, 0.0) if hold else (cmd.u, cmd.v, cmd.w)
    yaw = yaw_rate = 0.0
    if hold:
        heading = cmd.heading_rad if math.isfinite(cmd.heading_rad) else heading_now
        if math.isfinite(heading):
            yaw, mask = heading, mask | IGNORE_YAW_RATE
        else:
            mask |= IGNORE_YAW
    elif math.isfinite(heading_now):
        yaw = heading_now + math.copysign(YAW_LEAD_RAD, cmd.yaw_rate_rps)
        yaw_rate = max(abs(cmd.yaw_rate_rps), MIN_SLEW_RPS)
    else:
        yaw_rate, mask = cmd.yaw_rate_rps, mask | IGNORE_YAW
    yaw = wrap_pi(yaw)
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        time_boot_ms & 0xFFFFFFFF, target[0], target[1], mavlink2.MAV_FRAME_BODY_NED, mask,
        0.0, 0.0, 0.0, float(vx), float(vy), float(vz), 0.0, 0.0, 0.0, float(yaw),
        float(yaw_rate),
    )


class FollowGate:
    """Decides, in the bridge's I/O thread, whether a follow command goes out.

    ``engaged``: the last autopilot HEARTBEAT (fresher than ``heartbeat_timeout_s``) was
    armed in GUIDED. ``texts`` collects the pilot's STATUSTEXTs (start, stop, why, and
    each new FollowCommand.notice).
    """

    def __init__(self, rate_hz: float, command_timeout_s: float,
                 heartbeat_timeout_s: float) -> None:
        self.period = 1.0 / rate_hz
        self.command_timeout_s = command_timeout_s
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.custom_mode: int | None = None
        self.armed = False
        self.last_heartbeat = -math.inf
        self.last_sent = -math.inf
        self.sending_state = ""  # "" (not sending), "following" or "hold"
        self.hold_position: tuple[float, float, float] | None = None
        self.notice = ""  # the last command's FollowCommand.notice
        self.texts: list[str] = []

    def on_heartbeat(self, custom_mode: int, base_mode: int, now: float) -> None:
        self.custom_mode = custom_mode
        self.armed = bool(base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
        self.last_heartbeat = now
        if self.sending_state and not self.engaged(now):
            self.stop(f"mode {mode_name(custom_mode)}" if custom_mode != GUIDED else "disarmed")

    def engaged(self, now: float) -> bool:
        return (self.custom_mode == GUIDED and self.armed
                and now - self.last_heartbeat <= self.heartbeat_timeout_s)

    def stop(self, why: str) -> None:
        if self.sending_state:
            self.texts.append(f"follow: stopped ({why})")
        self.sending_state = ""
        self.hold_position = None
        self.notice = ""

    def due(self, now: float, latest: tuple[float, FollowCommand] | None,
            position: tuple[float, float, float] | None = None) -> FollowCommand | None:
        """The command to send now, or None (not engaged, idle, or not yet time).

        ``position``: the autopilot's fresh LOCAL_POSITION_NED (N, E, D), None if unknown;
        the first one of a hold becomes ``hold_position`` until the hold ends.
        """
        if not self.engaged(now):
            if self.sending_state:
                self.stop("heartbeat lost" if self.custom_mode == GUIDED and self.armed
                          else f"mode {mode_name(self.custom_mode)}")
            return None
        if now - self.last_sent < self.period:
            return None
        # the tick, sent or not, on a fixed grid (the mean rate is command_rate_hz) that
        # catches up at most half a period, so a late tick sends no burst
        self.last_sent = max(self.last_sent + self.period, now - 0.5 * self.period)
        if latest is None or latest[1].state == "idle":
            if not self.sending_state:
                return None
            cmd = FollowCommand(now, "hold", "no command")
        elif now - latest[0] > self.command_timeout_s:
            cmd = FollowCommand(now, "hold", "vision stalled")
        else:
            cmd = latest[1]
        if cmd.state != self.sending_state:
            verb = {"following": "started" if not self.sending_state else "resumed",
                    "hold": "hold"}[cmd.state]
            self.texts.append(f"follow: {verb} ({cmd.reason})")
        if cmd.notice and cmd.notice != self.notice:
            self.texts.append(f"follow: {cmd.notice}")
        self.notice = cmd.notice
        if cmd.state != "hold":
            self.hold_position = None
        elif self.hold_position is None:
            self.hold_position = position
        self.sending_state = cmd.state
        return cmd
