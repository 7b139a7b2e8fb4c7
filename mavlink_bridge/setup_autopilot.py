"""``companion setup-autopilot``: read, show and set the ArduSub parameters this sensor needs.

Wanted (DESIGN.md): rangefinder 1 on MAVLink looking down (RNGFND1_TYPE=10, ORIENT=25, its
range in RNGFND1_MIN_CM/MAX_CM or RNGFND1_MIN/MAX, whichever the autopilot has), visual
odometry on MAVLink (VISO_TYPE=1, VISO_DELAY_MS = pipeline latency) and EKF3 source set 1
without GPS for the companion's message set (``--messages``): ``position`` (default; the
integrated position and the velocity: EK3_SRC1_POSXY=6, VELXY=6) or ``odometry`` (body
odometry: POSXY=0, VELXY=6); POSZ=1, VELZ=0, YAW=1; GUIDED's velocity loop for the follower
(PSC_VELXY_FF, _I, PSC_POSXY_P: :func:`velocity_loop`). It prints ``NAME old → new``, asks
unless --yes, first saves the old values (``--save``, the .parm file ``--restore`` reads),
verifies each write by its PARAM_VALUE; ``--reboot`` then reboots the autopilot when a
change needs it and waits for it. ``--signing KEYFILE [--config FILE]`` instead installs
MAVLink signing (:func:`install_signing`). Exit status: 0 done, 1 not confirmed, 2 a
parameter missing, 3 a write (or the signing) not verified, 4 no autopilot (or it did not
come back after the reboot).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mavlink_bridge import messages
from mavlink_bridge.config import MavlinkConfigError
from mavlink_bridge.link import Link, signing_timestamp
from mavlink_bridge.param_protocol import ParamClient, as_float32, wait_for_autopilot
from mavlink_bridge.signing import new_key_file, set_key_in_config

NEEDS_REBOOT = {"RNGFND1_TYPE", "VISO_TYPE", "AHRS_EKF_TYPE", "EK3_ENABLE"}
# EKF3 uses body odometry only while (arrival - VISO_DELAY_MS) is under 200 ms old, and we
# send it every ~55 ms: a larger delay would keep relative aiding from ever starting.
VISO_DELAY_MAX_MS = 120
# Not 255: ArduSub takes heartbeats from MAV_GCS_SYSID (255) as its GCS, and a tool that then
# leaves trips the GCS failsafe (FS_GCS_ENABLE disarms). Start as system 1, the vehicle's
# default, and take the autopilot's own id once heard, as the bridge does.
OUR_SYSTEM, OUR_COMPONENT = 1, 197
# GUIDED's horizontal velocity loop (AC_PosControl's PSC_VELXY PID, output a lean angle that
# ArduSub scales by ANGLE_MAX into lateral/forward thrust, motors.cpp translate_pos_control_rp).
# Thrust and drag both go with the square (of the output, of the speed), so a steady speed
# needs an output proportional to it, and an ESC's deadband (±25 µs) gives nothing below
# ~6 % of it: with no feed-forward (ArduSub's 0) the integrator alone had to supply all of
# it, and SITL made 5-40 % of a 0.05-0.1 m/s sway or surge within 12 s. FF 4 (cm/s² per
# cm/s) is that proportion for SITL's vectored BlueROV2 at ANGLE_MAX 45°; I 2 (was 0.5)
# takes up the rest, near the deadband and while cruising (docs/follow.md "The sway").
VELOCITY_LOOP = {"PSC_VELXY_FF": 4.0, "PSC_VELXY_I": 2.0}


def velocity_loop(client: ParamClient, ff: float, i: float) -> dict[str, float]:
    """PSC_VELXY_FF = ``ff`` and PSC_VELXY_I = ``i`` (each only if >= 0), and with a new FF
    PSC_POSXY_P scaled so that the position loop keeps its stiffness.

    In POSHOLD and GUIDED's position hold the velocity target is POSXY_P x the position
    error and the feed-forward acts on it too: the acceleration per metre of error is
    (VELXY_P + VELXY_FF) x POSXY_P, the damping VELXY_P alone. Kept at its value now, so a
    second run changes nothing (SITL: 2.5 -> 1.39; unscaled, POSHOLD in a 0.2 m/s current
    at ~450 ms of vision delay oscillated and ran away, 52 cm RMS, against 1.9 cm).
    """
    out = {k: v for k, v in (("PSC_VELXY_FF", ff), ("PSC_VELXY_I", i)) if v >= 0}
    got = [client.read(n) for n in ("PSC_VELXY_P", "PSC_VELXY_FF", "PSC_POSXY_P")]
    if ff >= 0 and all(g is not None for g in got):
        (p, _), (ff_now, _), (pos_p, _) = got
        if p + ff > 0:
            out["PSC_POSXY_P"] = round(pos_p * (p + ff_now) / (p + ff), 3)
    return out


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
           message_set: str = "odometry", velocity_loop: dict | None = None) -> dict:
    """The values this sensor needs, with the range parameters the autopilot actually has,
    and the follower's velocity loop (``velocity_loop``: name → value; None = none)."""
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
    return values | (velocity_loop or {})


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
    ap.add_argument("--messages", choices=sorted(SOURCES), default="position",
                    help="the message set the companion sends ([mavlink]): EKF3 sources")
    ap.add_argument("--velxy-ff", type=float, default=VELOCITY_LOOP["PSC_VELXY_FF"],
                    help="PSC_VELXY_FF for GUIDED's velocity loop (the follower's sway and "
                    "surge; PSC_POSXY_P is scaled to keep the position loop's stiffness); 4 "
                    "for a BlueROV2-like vectored frame; negative: left as it is")
    ap.add_argument("--velxy-i", type=float, default=VELOCITY_LOOP["PSC_VELXY_I"],
                    help="PSC_VELXY_I likewise (ArduSub's default 0.5); negative: left as it is")
    ap.add_argument("--reboot", action="store_true",
                    help="reboot the autopilot after writing parameters that need it, "
                    "and wait for it to come back")
    ap.add_argument("--reboot-wait", type=float, default=60.0,
                    help="seconds to wait for the autopilot after the reboot")
    ap.add_argument("--wait", type=float, default=5.0, help="seconds to wait for the autopilot")
    ap.add_argument("--signing", metavar="KEYFILE",
                    help="install MAVLink 2 signing: the key in KEYFILE (made if missing) on "
                    "the autopilot (SETUP_SIGNING) and, with --config, in the companion's")
    ap.add_argument("--config", help="companion configuration file that gets "
                    "[mavlink] signing_key_file = KEYFILE (with --signing)")
    return ap.parse_args(argv)


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    key = None
    if args.signing:
        try:
            key = new_key_file(args.signing)
        except MavlinkConfigError as e:
            print(f"companion: {e}", file=sys.stderr)
            return 2
    link = Link(args.mavlink, source_system=OUR_SYSTEM, source_component=OUR_COMPONENT)
    try:
        target = wait_for_autopilot(link, args.wait)
        if target is None:
            print(f"no autopilot HEARTBEAT on {args.mavlink} within {args.wait:g} s")
            return 4
        link.mav.srcSystem = target[0]
        if key is not None:
            return install_signing(link, target, key, args)
        client = ParamClient(link, target, args.timeout, args.retries)
        code, reboot = _run(args, client)
        if reboot and args.reboot and code in (0, 2):
            if not reboot_autopilot(link, target, args.reboot_wait):
                return 4
        return code
    finally:
        link.close()


def install_signing(link: Link, target: tuple[int, int], key: bytes,
                    args: argparse.Namespace) -> int:
    """Send SETUP_SIGNING with ``key``, then sign our own traffic and wait for a HEARTBEAT
    from the autopilot that carries a valid signature (unsigned ones are now refused);
    only then write the key file's path into ``--config``.

    ArduPilot keeps the key in its storage and signs at once on every link; it always
    accepts unsigned traffic on its first (USB) link. Set the key over USB or a trusted
    link: SETUP_SIGNING itself travels in clear.
    """
    link.send(messages.setup_signing(target, key, signing_timestamp()))
    link.enable_signing(key)
    if wait_for_autopilot(link, args.wait) != target:
        print(f"the autopilot sent no signed HEARTBEAT within {args.wait:g} s after "
              "SETUP_SIGNING; the companion's configuration is unchanged")
        return 3
    print(f"signing on: the autopilot signs with the key in {args.signing}; "
          f"{link.counts.get('signature_rejected', 0)} unsigned messages refused meanwhile")
    if args.config:
        set_key_in_config(args.config, args.signing)
        print(f"{args.config}: [mavlink] signing_key_file = {args.signing}")
    return 0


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
        client, args.latency_ms, tuple(args.range_m), args.messages,
        velocity_loop(client, args.velxy_ff, args.velxy_i))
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
