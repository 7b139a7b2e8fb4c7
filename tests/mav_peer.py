"""A pymavlink peer that plays an ArduSub autopilot, for the bridge tests.

Run as a separate process. It sends HEARTBEAT (MAV_TYPE_SUBMARINE, ARDUPILOTMEGA), streams
ATTITUDE with the given angles (from the start, or once asked with
MAV_CMD_SET_MESSAGE_INTERVAL), answers PARAM_REQUEST_READ / PARAM_SET with PARAM_VALUE from
a parameter table as ArduPilot does (silence for a name it does not have), and records
every message it receives as one JSON line. It prints ``READY <address>`` once listening.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import select
import socket
import subprocess
import sys
import time
import tty
from pathlib import Path

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

INT_TYPES = {1, 2, 3, 4, 5, 6, 7, 8}


class PtyMaster(mavutil.mavfile):
    """The master side of a pseudo-terminal as a mavutil connection."""

    def __init__(self, fd: int, name: str, sysid: int, compid: int) -> None:
        os.set_blocking(fd, False)
        super().__init__(fd, name, source_system=sysid, source_component=compid)

    def recv(self, n=None):
        try:
            return os.read(self.fd, 4096)
        except (BlockingIOError, OSError):
            return b""

    def write(self, buf):
        try:
            os.write(self.fd, bytes(buf))
        except OSError:
            pass

    def close(self):
        os.close(self.fd)


def parse_args(argv):
    ap = argparse.ArgumentParser()
    ap.add_argument("--udpin", help="HOST:PORT to bind")
    ap.add_argument("--udpout", help="HOST:PORT to send to from an ephemeral port, as a "
                    "mavlink-router UDP client endpoint does (the companion listens: udpin)")
    ap.add_argument("--pty", action="store_true", help="create a pty pair, print its slave")
    ap.add_argument("--sysid", type=int, default=1)
    ap.add_argument("--compid", type=int, default=1)
    ap.add_argument("--hb-hz", type=float, default=2.0)
    ap.add_argument("--attitude-hz", type=float, default=0.0, help="0: only when requested")
    ap.add_argument("--roll-deg", type=float, default=0.0)
    ap.add_argument("--pitch-deg", type=float, default=0.0)
    ap.add_argument("--yaw-deg", type=float, default=0.0)
    ap.add_argument("--boot-ms-start", type=int, default=0)
    ap.add_argument("--params", help="JSON {name: [value, mav_param_type]}")
    ap.add_argument("--param-state", help="file the table is written to after every change")
    ap.add_argument("--record", required=True, help="JSON-lines file of what is received")
    ap.add_argument("--signing-key-hex", help="sign outgoing messages with this key")
    ap.add_argument("--accept-setup-signing", action="store_true",
                    help="take the key of a SETUP_SIGNING and require signed traffic after")
    ap.add_argument("--sim-state-hz", type=float, default=0.0,
                    help="also send SIM_STATE (as a simulator does); 0: never")
    ap.add_argument("--local-position-vn", type=float,
                    help="also send LOCAL_POSITION_NED at 10 Hz, moving north at this speed "
                    "from (0, 2, 5) m; each one sent is recorded")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--statustext", action="append", default=[],
                    help="a STATUSTEXT to send every 5 s, as an autopilot repeats none")
    ap.add_argument("--mode-file", help="'CUSTOM_MODE BASE_MODE' for each HEARTBEAT, read "
                    "when sent (the test edits it to switch modes); sent HEARTBEATs recorded")
    return ap.parse_args(argv)


def main(argv):
    a = parse_args(argv)
    if a.pty:
        master, slave = os.openpty()
        tty.setraw(slave)
        conn = PtyMaster(master, "pty", a.sysid, a.compid)
        address = os.ttyname(slave)
    elif a.udpout:
        conn = mavutil.mavlink_connection("udpout:" + a.udpout, source_system=a.sysid,
                                          source_component=a.compid)
        address = a.udpout
    else:
        conn = mavutil.mavlink_connection("udpin:" + a.udpin, source_system=a.sysid,
                                          source_component=a.compid)
        address = a.udpin
    mav = conn.mav
    if a.signing_key_hex:
        conn.setup_signing(bytes.fromhex(a.signing_key_hex), sign_outgoing=True,
                           allow_unsigned_callback=lambda *_: True)
    table = {}
    if a.params:
        with open(a.params) as f:
            table = {k: [float(v[0]), int(v[1])] for k, v in json.load(f).items()}
    names = sorted(table)
    record = open(a.record, "a", buffering=1)  # noqa: SIM115
    print("READY", address, flush=True)

    t0 = time.monotonic()
    att_hz = a.attitude_hz
    next_hb = next_att = next_sim = next_lp = t0
    next_text = t0 + 1.0
    rebooting_until = 0.0  # MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: silent for 2.5 s
    rpy = [math.radians(a.roll_deg), math.radians(a.pitch_deg), math.radians(a.yaw_deg)]

    def boot_ms():
        return a.boot_ms_start + int((time.monotonic() - t0) * 1000)

    def param_value(name):
        value, ptype = table[name]
        mav.param_value_send(name.encode(), value, ptype, len(names), names.index(name))

    def save_state():
        if a.param_state:
            tmp = a.param_state + ".tmp"
            with open(tmp, "w") as f:
                json.dump(table, f)
            os.replace(tmp, a.param_state)

    save_state()
    while time.monotonic() - t0 < a.duration:
        now = time.monotonic()
        if now >= next_hb:
            next_hb += 1.0 / a.hb_hz
            if now < rebooting_until:
                continue
            custom, base = read_mode(a.mode_file)
            mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_SUBMARINE,
                               mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base, custom,
                               mavutil.mavlink.MAV_STATE_ACTIVE)
            if a.mode_file:
                record.write(json.dumps({"mono": time.monotonic(), "type": "SENT_HEARTBEAT",
                                         "fields": {"custom_mode": custom,
                                                    "base_mode": base}}) + "\n")
        if a.statustext and now >= next_text:
            next_text += 5.0
            for text in a.statustext:
                mav.statustext_send(mavutil.mavlink.MAV_SEVERITY_INFO, text.encode())
        if att_hz > 0 and now >= next_att:
            next_att = max(next_att + 1.0 / att_hz, now)
            mav.attitude_send(boot_ms(), rpy[0], rpy[1], rpy[2], 0.0, 0.0, 0.0)
        if a.sim_state_hz > 0 and now >= next_sim:
            next_sim = max(next_sim + 1.0 / a.sim_state_hz, now)
            lat, lon = -35.3632621, 149.1652374
            mav.sim_state_send(1, 0, 0, 0, *rpy, 0, 0, -9.81, 0, 0, 0, lat * 1e7, lon * 1e7,
                               -2.0, 0, 0, 0, 0, 0, int(lat * 1e7), int(lon * 1e7))
        if a.local_position_vn is not None and now >= next_lp:
            next_lp = max(next_lp + 0.1, now)
            lp = (a.local_position_vn * (now - t0), 2.0, 5.0, a.local_position_vn, 0.0, 0.0)
            mav.local_position_ned_send(boot_ms(), *lp)
            record.write(json.dumps({"mono": time.monotonic(), "type": "SENT_LOCAL_POSITION",
                                     "fields": {"x": lp[0], "y": lp[1], "z": lp[2]}}) + "\n")
        wait = min(next_hb, next_att if att_hz > 0 else next_hb) - time.monotonic()
        select.select([conn.fd], [], [], max(0.0, min(wait, 0.01)))
        while True:
            m = conn.recv_msg()
            if m is None:
                break
            kind = m.get_type()
            if kind == "BAD_DATA":
                if "signature" in str(m.reason):  # refused once signing is required
                    record.write(json.dumps({"mono": time.monotonic(),
                                             "type": "REFUSED_UNSIGNED"}) + "\n")
                continue
            buf = m.get_msgbuf()
            record.write(json.dumps({
                "mono": time.monotonic(), "type": kind,
                "src": [m.get_srcSystem(), m.get_srcComponent()],
                "magic": buf[0], "signed_flag": bool(buf[0] == 253 and buf[2] & 1),
                "verified": bool(m.get_signed()), "payload_len": buf[1],
                "fields": m.to_dict(),
            }) + "\n")
            if kind == "SETUP_SIGNING" and a.accept_setup_signing:
                # As ArduPilot: store the key and sign at once; from then on refuse
                # unsigned messages (this peer plays a non-USB link).
                conn.setup_signing(bytes(m.secret_key), sign_outgoing=True,
                                   allow_unsigned_callback=lambda *_: False,
                                   initial_timestamp=m.initial_timestamp)
            if kind == "COMMAND_LONG" and m.command == 511 and int(m.param1) == 30:
                if m.param2 > 0:
                    att_hz = 1e6 / m.param2
                    next_att = time.monotonic()
                mav.command_ack_send(511, 0)
            elif kind == "COMMAND_LONG" and m.command == 246 and int(m.param1) == 1:
                mav.command_ack_send(246, 0)
                rebooting_until = time.monotonic() + 2.5
            elif kind == "PARAM_REQUEST_READ":
                name = m.param_id if m.param_index < 0 else (
                    names[m.param_index] if m.param_index < len(names) else None)
                if name in table:
                    param_value(name)
            elif kind == "PARAM_SET" and m.param_id in table:
                value = m.param_value
                if table[m.param_id][1] in INT_TYPES:
                    value = float(round(value))
                table[m.param_id][0] = value
                save_state()
                param_value(m.param_id)
    return 0


def read_mode(path: str | None) -> tuple[int, int]:
    """(custom_mode, base_mode) from the mode file; (0, 0) without one."""
    if not path:
        return 0, 0
    try:
        custom, base = open(path).read().split()[:2]
        return int(custom), int(base)
    except (OSError, ValueError):
        return 0, 0


class Peer:
    """Test-side handle: start this script in another process, read what it recorded."""

    def __init__(self, tmp: Path, *args: str, name: str = "peer") -> None:
        self.record = tmp / f"{name}.jsonl"
        self.record.touch()
        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--record", str(self.record), *args],
            stdout=subprocess.PIPE, text=True,
        )
        ready, _, _ = select.select([self.proc.stdout], [], [], 10.0)
        line = self.proc.stdout.readline() if ready else ""
        if not line.startswith("READY"):
            self.stop()
            raise RuntimeError(f"mav_peer did not start: {line!r}")
        self.address = line.split(None, 1)[1].strip()

    def messages(self, kind: str | None = None) -> list[dict]:
        out = []
        for line in self.record.read_text().splitlines():
            try:
                d = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line being written
            if kind is None or d["type"] == kind:
                out.append(d)
        return out

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(5)
        self.proc.stdout.close()


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout: float, step: float = 0.02):
    """Poll ``predicate`` until it returns a truthy value or ``timeout`` passes."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value or time.monotonic() > deadline:
            return value
        time.sleep(step)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
