"""``python -m companion.sitl_trials --ardusub PATH [--trial NAME] [--messages SET]
[--world NAME|FILE.toml ...] [--current-mps V --current-from N|E|S|W|DEG ...]``: the
follow trial runs once per world and current direction, one after the other."""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

from companion.sim.world_file import WorldFileError, world_of
from companion.sitl_trials import TRIALS
from companion.sitl_trials.harness import CAMERAS, MESSAGE_SETS

COMPASS = {"N": 0.0, "E": 90.0, "S": 180.0, "W": 270.0}
WORLD_TRIALS = ("follow",)  # the trials that take --world and --current-*


def compass(text: str) -> float:
    """``N``, ``E``, ``S``, ``W`` or degrees (true, where the water comes from)."""
    if text.upper() in COMPASS:
        return COMPASS[text.upper()]
    try:
        return float(text) % 360.0
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: N, E, S, W or degrees") from None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m companion.sitl_trials")
    ap.add_argument("--ardusub", required=True, help="path of the ardusub SITL binary")
    ap.add_argument("--trial", action="append", choices=TRIALS,
                    help="trial to run (repeatable; default: all)")
    ap.add_argument("--messages", choices=MESSAGE_SETS, default="position",
                    help="message set the companion sends (setup-autopilot --messages)")
    ap.add_argument("--out", default="sitl-trials", help="directory for CSV, tlog, plots")
    ap.add_argument("--instance", type=int, default=5, help="SITL instance (ports 5760+10 N)")
    ap.add_argument("--camera", choices=CAMERAS, default="sitl",
                    help="sitl: rendered inside the companion; mjpeg, rtsp: rendered by a "
                    "process of its own and served to the companion as a network camera")
    ap.add_argument("--cpu-quota", type=float, metavar="PERCENT",
                    help="the companion (only) under a CPU quota of PERCENT of one core "
                    "(25: a Raspberry Pi 4 core; needs root); with --camera sitl the renderer "
                    "would share it, so use mjpeg or rtsp")
    ap.add_argument("--world", action="append", metavar="NAME|FILE.toml",
                    help="the follow trial's world (repeatable; default: default)")
    ap.add_argument("--current-mps", type=float, default=0.0,
                    help="a water current of this speed during the follow trial (SITL's "
                    "SIM_WIND_SPD), set once the vehicle holds at depth")
    ap.add_argument("--current-from", type=compass, action="append", metavar="N|E|S|W|DEG",
                    help="where the current comes from, true (SIM_WIND_DIR; repeatable: "
                    "one run per direction; default N)")
    args = ap.parse_args(argv)
    trials = args.trial or TRIALS
    per_world = bool(args.world or args.current_mps or args.current_from)
    if per_world and set(trials) - set(WORLD_TRIALS):
        print(f"sitl_trials: --world and --current-* apply to {', '.join(WORLD_TRIALS)} "
              "only: give --trial follow", file=sys.stderr)
        return 2
    if args.current_mps < 0 or (args.current_from and not args.current_mps):
        print("sitl_trials: --current-from needs --current-mps V > 0", file=sys.stderr)
        return 2
    for w in args.world or ():
        try:
            world_of(w)
        except WorldFileError as e:
            print(f"sitl_trials: {e}", file=sys.stderr)
            return 2
    ardusub = Path(args.ardusub)
    if not ardusub.is_file():
        print(f"sitl_trials: {ardusub}: no such file (build ArduSub SITL first)",
              file=sys.stderr)
        return 2
    runs = [{}]
    if per_world:
        runs = [{"world": w, "current_mps": args.current_mps, "current_from_deg": d}
                for w in args.world or ["default"] for d in args.current_from or [0.0]]
    failed = 0
    for name in trials:
        module = importlib.import_module(f"companion.sitl_trials.{name}")
        for extra in runs:
            result = module.run(ardusub, Path(args.out), message_set=args.messages,
                                instance=args.instance, camera=args.camera,
                                cpu_quota=args.cpu_quota, **extra)
            print(result.report(), flush=True)
            failed += not result.ok
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
