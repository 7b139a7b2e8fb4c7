"""The MAVLink parameter protocol client: PARAM_REQUEST_READ / PARAM_SET / PARAM_VALUE.

ArduPilot answers a PARAM_REQUEST_READ by name with PARAM_VALUE and a PARAM_SET with a
PARAM_VALUE holding the value it now has; for a name it does not have it stays silent, so
"no PARAM_VALUE after the retries" is how a missing parameter shows. The param_type read
from PARAM_VALUE is reused in PARAM_SET.
"""

from __future__ import annotations

import struct
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mavlink_bridge import messages
from mavlink_bridge.link import Link

_NOT_AUTOPILOT_TYPES = {
    mavlink2.MAV_TYPE_GCS, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_TYPE_GIMBAL,
    mavlink2.MAV_TYPE_ADSB,
}


def as_float32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def wait_for_autopilot(link: Link, timeout_s: float) -> tuple[int, int] | None:
    """(system, component) of the first autopilot HEARTBEAT, sending ours every second."""
    deadline = time.monotonic() + timeout_s
    next_hb = 0.0
    while (now := time.monotonic()) < deadline:
        link.ensure_open(now)
        if now >= next_hb:
            next_hb = now + 1.0
            link.send(messages.heartbeat(mavlink2.MAV_STATE_ACTIVE))
        for m in link.wait(min(0.1, deadline - now)):
            if (m.get_type() == "HEARTBEAT" and m.type not in _NOT_AUTOPILOT_TYPES
                    and m.autopilot != mavlink2.MAV_AUTOPILOT_INVALID):
                return m.get_srcSystem(), m.get_srcComponent()
    return None


class ParamClient:
    def __init__(self, link: Link, target: tuple[int, int], timeout_s: float = 1.0,
                 retries: int = 3) -> None:
        self.link = link
        self.target = target
        self.timeout_s = timeout_s
        self.retries = retries
        self.seen: dict[str, tuple[float, int]] = {}

    def _exchange(self, request, name: str) -> tuple[float, int] | None:
        for _ in range(self.retries):
            self.seen.pop(name, None)
            self.link.ensure_open(time.monotonic())
            self.link.send(request)
            deadline = time.monotonic() + self.timeout_s
            while (now := time.monotonic()) < deadline:
                for m in self.link.wait(deadline - now):
                    if (m.get_type() == "PARAM_VALUE"
                            and m.get_srcSystem() == self.target[0]):
                        self.seen[m.param_id] = (m.param_value, m.param_type)
                if name in self.seen:
                    return self.seen[name]
        return None

    def read(self, name: str) -> tuple[float, int] | None:
        """(value, param_type) of ``name``, or None if the autopilot never answered."""
        req = mavlink2.MAVLink_param_request_read_message(
            self.target[0], self.target[1], name.encode("ascii"), -1
        )
        return self._exchange(req, name)

    def set(self, name: str, value: float, param_type: int) -> float | None:
        """Write ``name``; the value the autopilot reports back, None if it did not answer."""
        req = mavlink2.MAVLink_param_set_message(
            self.target[0], self.target[1], name.encode("ascii"), float(value), param_type
        )
        got = self._exchange(req, name)
        return None if got is None else got[0]
