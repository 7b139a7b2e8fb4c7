"""An autopilot that replays a calibration route's tlog over UDP, for the live calibration.

Run as a separate process. It sends HEARTBEAT (ArduSub) every second to ``--udpout`` and,
from the first COMMAND_LONG it receives (the companion's stream request, sent just before
the companion starts its camera), the tlog's ATTITUDE and DISTANCE_SENSOR from boot time
``--start-boot-s`` on, paced by their boot times, so the telemetry runs in step with the
route's video played from its start. Every message received is one JSON line in
``--record``. It prints ``READY`` once its socket is open.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402


def route_messages(tlog: str, start_boot_s: float) -> list[tuple[float, bytes]]:
    """(boot time s, packet) of the tlog's ATTITUDE and DISTANCE_SENSOR from ``start_boot_s``."""
    log = mavutil.mavlink_connection(tlog, dialect="ardupilotmega")
    out = []
    while (m := log.recv_match(type=["ATTITUDE", "DISTANCE_SENSOR"])) is not None:
        boot = m.time_boot_ms * 1e-3
        if boot >= start_boot_s:
            out.append((boot, bytes(m.get_msgbuf())))
    log.close()
    return sorted(out, key=lambda r: r[0])


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--udpout", required=True, help="HOST:PORT the companion listens on")
    ap.add_argument("--tlog", required=True)
    ap.add_argument("--start-boot-s", type=float, required=True)
    ap.add_argument("--record", required=True)
    ap.add_argument("--duration", type=float, default=120.0)
    args = ap.parse_args(argv)
    route = route_messages(args.tlog, args.start_boot_s)
    conn = mavutil.mavlink_connection(f"udpout:{args.udpout}", source_system=1,
                                      source_component=1, dialect="ardupilotmega")
    rec = open(args.record, "w")  # noqa: SIM115
    print("READY", flush=True)
    end = time.monotonic() + args.duration
    next_hb, t0, k = 0.0, None, 0
    while time.monotonic() < end:
        now = time.monotonic()
        if now >= next_hb:
            conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_SUBMARINE,
                                    mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4)
            next_hb = now + 1.0
        while t0 is not None and k < len(route) and now - t0 >= route[k][0] - route[0][0]:
            conn.write(route[k][1])
            k += 1
        while (m := conn.recv_match(blocking=False)) is not None:
            if m.get_type() == "BAD_DATA":
                continue
            rec.write(json.dumps({**m.to_dict(), "msg": m.get_type()}) + "\n")
            rec.flush()
            if m.get_type() == "COMMAND_LONG" and t0 is None:
                t0 = time.monotonic()
        time.sleep(0.002)
    rec.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
