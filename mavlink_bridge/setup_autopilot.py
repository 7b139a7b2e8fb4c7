"""``companion setup-autopilot``: read, show and set the ArduSub parameters this sensor needs.

  companion setup-autopilot --mavlink CONN [--yes] [--save FILE] [--latency-ms N]
                            [--range-m MIN MAX] [--reboot]
  companion setup-autopilot --mavlink CONN --restore FILE [--yes]

Wanted (DESIGN.md "What goes to the autopilot"): rangefinder 1 on MAVLink looking down
(RNGFND1_TYPE=10, RNGFND1_ORIENT=25, its range in RNGFND1_MIN_CM/RNGFND1_MAX_CM (cm, 4.5)
or RNGFND1_MIN/RNGFND1_MAX (m, later), whichever the autopilot has), visual odometry on
MAVLink (VISO_TYPE=1, VISO_DELAY_MS = pipeline latency), EKF3 source set 1 for body
odometry without GPS (EK3_SRC1_POSXY=0 none, VELXY=6 ExternalNav, POSZ=1 baro/depth,
VELZ=0 none, YAW=1 compass).

It prints ``NAME old → new`` per parameter, asks before writing unless --yes (an answer
other than y/yes, or no stdin, writes nothing), saves the old values first (``--save``,
default ``autopilot-params-YYYYmmdd-HHMMSS.parm``; "NAME VALUE" lines, the .parm format
that ``--restore`` reads), verifies every write by the PARAM_VALUE that answers it, and
names the changes that need a reboot. A parameter the autopilot does not have is reported,
never guessed. With ``--reboot`` it then reboots the autopilot
(MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, param1 = 1) when a change needs it and waits for its
HEARTBEAT to come back. Exit status: 0 done, 1 not confirmed, 2 a parameter missing, 3 a write not
verified, 4 no autopilot (or it did not come back after the reboot).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mavlink_bridge.link import Link
from mavlink_bridge.param_protocol import ParamClient, as_float32, wait_for_autopilot

NEEDS_REBOOT = {"RNGFND1_TYPE", "VISO_TYPE", "AHRS_EKF_TYPE", "EK3_ENABLE"}
# EKF3 uses body odometry only while (arrival - VISO_DELAY_MS) is under 200 ms old, and we
# send it every ~55 ms: a larger delay would keep relative aiding from ever starting.
VISO_DELAY_MAX_MS = 120
# Not 255: ArduSub takes heartbeats from MAV_GCS_SYSID (255) as its GCS, and a tool that then
# leaves trips the GCS failsafe (FS_GCS_ENABLE disarms). Start as system 1, the vehicle's
# default, and take the autopilot's own id once heard, as the bridge does.
OUR_SYSTEM, OUR_COMPONENT = 1, 197


def _fmt(v: float) -> str:
    return str(int(v)) if float(v).is_integer() else f"{v:.6g}"


def _same(a: float, b: float) -> bool:
    return as_float32(a) == as_float32(b)


def read_parm(path: str | Path) -> dict[str, float]:
    """A .parm file: "NAME VALUE" (or NAME,VALUE) per line, '#' comments."""
    out = {}
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 2:
            raise ValueError(f"{path}:{n}: expected NAME VALUE")
        out[parts[0]] = float(parts[1])
    return out


def write_parm(path: str | Path, values: dict[str, float], note: str) -> None:
    lines = [f"# {note}"] + [f"{k} {_fmt(v)}" for k, v in values.items()]
    Path(path).write_text("\n".join(lines) + "\n")


# EKF3 sources per message set: "odometry" = VISION_POSITION_DELTA (body odometry, no
# position source); "position" = VISION_POSITION_ESTIMATE of the integrated position with
# VISION_SPEED_ESTIMATE (position and velocity from external nav).
SOURCES = {
    "odometry": {"EK3_SRC1_POSXY": 0, "EK3_SRC1_VELXY": 6},
    "position": {"EK3_SRC1_POSXY": 6, "EK3_SRC1_VELXY": 6},
}


def wanted(client: ParamClient, latency_ms: int, range_m: tuple[float, float],
           message_set: str = "odometry") -> dict:
    """The values this sensor needs, with the range parameters the autopilot actually has."""
    delay = min(VISO_DELAY_MAX_MS, max(0, int(latency_ms)))
    if delay != latency_ms:
        print(f"VISO_DELAY_MS: {latency_ms} ms is outside 0..{VISO_DELAY_MAX_MS} (EKF3 needs "
              f"body odometry less than 200 ms old after the delay); using {delay}")
    values = {"RNGFND1_TYPE": 10, "RNGFND1_ORIENT": 25}
    if client.read("RNGFND1_MIN_CM") is not None:
        values |= {"RNGFND1_MIN_CM": round(range_m[0] * 100), "RNGFND1_MAX_CM":
                   round(range_m[1] * 100)}
    else:
        values |= {"RNGFND1_MIN": range_m[0], "RNGFND1_MAX": range_m[1]}
    values |= {
        "VISO_TYPE": 1, "VISO_DELAY_MS": delay,
        **SOURCES[message_set], "EK3_SRC1_POSZ": 1, "EK3_SRC1_VELZ": 0, "EK3_SRC1_YAW": 1,
    }
    return values


def _confirm(n: int) -> bool:
    print(f"Write {n} parameter(s) to the autopilot? [y/N] ", end="", flush=True)
    answer = sys.stdin.readline() if sys.stdin is not None else ""
    return answer.strip().lower() in ("y", "yes")


def parse_args(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="companion setup-autopilot", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mavlink", required=True, help="connection string, e.g. udpout:HOST:PORT")
    ap.add_argument("--yes", action="store_true", help="write without asking")
    ap.add_argument("--save", help="file for the old values (.parm)")
    ap.add_argument("--restore", help="put back the values saved in this .parm file")
    ap.add_argument("--latency-ms", type=int, default=50, help="pipeline latency: VISO_DELAY_MS")
    ap.add_argument("--range-m", type=float, nargs=2, default=(0.2, 3.0), metavar=("MIN", "MAX"),
                    help="rangefinder limits from the laser geometry, m")
    ap.add_argument("--timeout", type=float, default=1.0, help="seconds per parameter try")
    ap.add_argument("--retries", type=int, default=3)
    ap.add_argument("--messages", choices=sorted(SOURCES), default="odometry",
                    help="the message set the companion sends ([mavlink]): EKF3 sources")
    ap.add_argument("--reboot", action="store_true",
                    help="reboot the autopilot after writing parameters that need it, "
                    "and wait for it to come back")
    ap.add_argument("--reboot-wait", type=float, default=60.0,
                    help="seconds to wait for the autopilot after the reboot")
    ap.add_argument("--wait", type=float, default=5.0, help="seconds to wait for the autopilot")
    return ap.parse_args(argv)


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    link = Link(args.mavlink, source_system=OUR_SYSTEM, source_component=OUR_COMPONENT)
    try:
        target = wait_for_autopilot(link, args.wait)
        if target is None:
            print(f"no autopilot HEARTBEAT on {args.mavlink} within {args.wait:g} s")
            return 4
        link.mav.srcSystem = target[0]
        client = ParamClient(link, target, args.timeout, args.retries)
        code, reboot = _run(args, client)
        if reboot and args.reboot and code in (0, 2):
            if not reboot_autopilot(link, target, args.reboot_wait):
                return 4
        return code
    finally:
        link.close()


def reboot_autopilot(link: Link, target: tuple[int, int], wait_s: float) -> bool:
    """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN (param1 = 1: reboot the autopilot), then wait for
    a HEARTBEAT after a gap (ArduPilot stops its heartbeats while it restarts; a TCP link
    to SITL drops and is reopened by the Link)."""
    print("Rebooting the autopilot ...", flush=True)
    link.send(mavlink2.MAVLink_command_long_message(
        target[0], target[1], mavlink2.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, 1, 0, 0, 0, 0, 0,
        0))
    deadline = time.monotonic() + wait_s
    last_hb = time.monotonic()
    gone = False
    while (now := time.monotonic()) < deadline:
        link.ensure_open(now)
        for m in link.wait(0.1):
            if m.get_type() == "HEARTBEAT" and (m.get_srcSystem(), m.get_srcComponent()) == target:
                if gone:
                    print(f"Autopilot back after {wait_s - (deadline - now):.1f} s")
                    return True
                last_hb = now
        if not link.is_open or now - last_hb > 2.0:
            gone = True
    print(f"the autopilot did not come back within {wait_s:g} s of the reboot")
    return False


def _run(args: argparse.Namespace, client: ParamClient) -> tuple[int, bool]:
    """Exit status and whether a written parameter needs a reboot."""
    want = read_parm(args.restore) if args.restore else wanted(
        client, args.latency_ms, tuple(args.range_m), args.messages)
    current: dict[str, tuple[float, int]] = {}
    missing = []
    changes = []
    for name, new in want.items():
        got = client.read(name)
        if got is None:
            missing.append(name)
            print(f"{name}: not on this autopilot (no PARAM_VALUE after {client.retries} tries)")
            continue
        current[name] = got
        if _same(got[0], new):
            print(f"{name} {_fmt(got[0])} (unchanged)")
        else:
            changes.append(name)
            print(f"{name} {_fmt(got[0])} → {_fmt(new)}")
    if not changes:
        print("Nothing to change.")
        return (2 if missing else 0), False
    if not args.yes and not _confirm(len(changes)):
        print("Nothing written.")
        return 1, False
    if not args.restore:
        save = args.save or time.strftime("autopilot-params-%Y%m%d-%H%M%S.parm")
        write_parm(save, {k: v for k, (v, _) in current.items()},
                   f"values before companion setup-autopilot, {time.strftime('%Y-%m-%d %H:%M:%S')}")
        print(f"Old values saved to {save} (restore with --restore {save})")
    failed = []
    for name in changes:
        old, ptype = current[name]
        got = client.set(name, want[name], ptype)
        if got is None:
            failed.append(name)
            print(f"{name}: no PARAM_VALUE after PARAM_SET ({client.retries} tries)")
        elif not _same(got, want[name]):
            failed.append(name)
            print(f"{name}: autopilot kept {_fmt(got)}, not {_fmt(want[name])}")
        else:
            print(f"{name} {_fmt(old)} → {_fmt(got)} written")
    reboot = [n for n in changes if n in NEEDS_REBOOT and n not in failed]
    if reboot and not args.reboot:
        print("Reboot the autopilot for these to take effect: " + ", ".join(reboot))
    if failed:
        return 3, False
    return (2 if missing else 0), bool(reboot)
