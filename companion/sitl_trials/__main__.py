"""``python -m companion.sitl_trials --ardusub PATH [--trial NAME] [--messages SET]``."""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

from companion.sitl_trials import TRIALS
from companion.sitl_trials.harness import CAMERAS, MESSAGE_SETS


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
    args = ap.parse_args(argv)
    ardusub = Path(args.ardusub)
    if not ardusub.is_file():
        print(f"sitl_trials: {ardusub}: no such file (build ArduSub SITL first)",
              file=sys.stderr)
        return 2
    failed = 0
    for name in args.trial or TRIALS:
        module = importlib.import_module(f"companion.sitl_trials.{name}")
        result = module.run(ardusub, Path(args.out), message_set=args.messages,
                            instance=args.instance, camera=args.camera,
                            cpu_quota=args.cpu_quota)
        print(result.report(), flush=True)
        failed += not result.ok
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
