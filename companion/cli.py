"""The `companion` command line (DESIGN.md "Command line")."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from companion.config import Config, ConfigError, dump_toml, load_config
from companion.runtime.cpu_quota import QuotaUnavailable

EXIT_CONFIG = 2

# What to install for a module a command needs and the base install may lack.
_MISSING_MODULE_HINT = {
    "cv2": "OpenCV: pip install 'rov-vision-companion[opencv]', or Debian's python3-opencv "
           "under a venv made with --system-site-packages (deploy/install.sh does either)",
    "matplotlib": "the extra 'bench': pip install 'rov-vision-companion[bench]'",
    "av": "the extra 'scenes': pip install 'rov-vision-companion[scenes]'",
    "skimage": "the extra 'scenes': pip install 'rov-vision-companion[scenes]'",
}

_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3,
             logging.CRITICAL: 2}


class _JournalFormatter(logging.Formatter):
    """``<priority>name: message`` so that journald keeps the level (SyslogLevelPrefix)."""

    def format(self, record: logging.LogRecord) -> str:
        return f"<{_PRIORITY.get(record.levelno, 6)}>{record.name}: {record.getMessage()}"


def setup_logging(verbose: bool) -> None:
    handler = logging.StreamHandler(sys.stderr)
    if os.environ.get("JOURNAL_STREAM"):
        handler.setFormatter(_JournalFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(logging.DEBUG if verbose else logging.INFO)


def _config(args: argparse.Namespace) -> Config:
    config = load_config(args.config)
    overrides = {}
    for flag, key in (("source", "source"), ("mavlink", "mavlink"), ("tlog", "tlog"),
                      ("record", "record_dir")):
        value = getattr(args, flag, None)
        if value is not None:
            overrides[key] = value
    if getattr(args, "fast", False):
        overrides["realtime"] = False
    config = config.replace("service", **overrides) if overrides else config
    if getattr(args, "web", None) is not None:
        config = config.replace("web", listen=args.web)
    return config


def cmd_run(args: argparse.Namespace) -> int:
    from companion.runtime.service import run_service
    from companion.runtime.sources import SourceError

    config = _config(args)
    try:
        code = run_service(config, verbose=args.verbose,
                           config_path=Path(args.config) if args.config else None)
    except SourceError as e:
        print(f"companion: {e}", file=sys.stderr)
        return EXIT_CONFIG
    # Everything is closed by now (tlog, recording, link, page). The interpreter's own
    # teardown of aiohttp's modules took another 0.5-1 s on a loaded machine, which
    # would break the 2-s stop that SIGTERM promises: skip it.
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def cmd_replay(args: argparse.Namespace) -> int:
    from companion.runtime.replay import ReplayError, replay

    config = _config(args)
    if args.web is None and args.csv is None:
        print("companion: replay needs --csv OUT.csv or --web HOST:PORT", file=sys.stderr)
        return EXIT_CONFIG
    try:
        if args.web is not None:
            from companion.web.replay import serve_replay

            return serve_replay(Path(args.video), config, Path(args.config),
                                csv_path=Path(args.csv) if args.csv else None)
        result = replay(Path(args.video), config, Path(args.csv),
                        tlog_path=Path(args.tlog) if args.tlog else None)
    except ReplayError as e:
        print(f"companion: {e}", file=sys.stderr)
        return 1
    fps = result.frames / result.seconds if result.seconds > 0 else float("nan")
    print(f"{result.frames} frames in {result.seconds:.1f} s ({fps:.0f} frames/s) -> "
          f"{args.csv}", file=sys.stderr)
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from companion.sim import SCENARIOS, write_dataset
    from companion.sim.relief_scene import make_scene
    from companion.sim.scenarios import MissingExtra

    if args.scenario == "calibration":
        from companion.sim.calibration import write_calibration_set

        print(f"wrote {write_calibration_set(Path(args.out), seed=args.seed)}", file=sys.stderr)
        return 0
    if args.scenario not in SCENARIOS:
        print(f"companion: unknown scenario {args.scenario!r}; known: "
              f"{', '.join(SCENARIOS)}", file=sys.stderr)
        return EXIT_CONFIG
    try:
        scene = make_scene(args.scenario, seed=args.seed)
    except MissingExtra as e:
        print(f"companion: {e}", file=sys.stderr)
        return EXIT_CONFIG
    out = write_dataset(scene, Path(args.out), n_frames=args.frames)
    print(f"wrote {out}", file=sys.stderr)
    return 0


def cmd_check_config(args: argparse.Namespace) -> int:
    config = load_config(args.file)
    sys.stdout.write(dump_toml(config, comments=False))
    return 0


def cmd_default_config(args: argparse.Namespace) -> int:
    sys.stdout.write(
        "# ROV vision companion: every key with its default value.\n"
        "# Generated by `companion default-config`; /etc/companion/companion.toml on a vehicle.\n\n"
        + dump_toml(load_config(None))
    )
    return 0


def cmd_setup_autopilot(args: argparse.Namespace, rest: list[str]) -> int:
    from mavlink_bridge.setup_autopilot import main as setup_main

    if not any(a == "--latency-ms" or a.startswith("--latency-ms=") for a in rest) and \
            not any(a in ("-h", "--help", "--restore") for a in rest):
        print("companion setup-autopilot: VISO_DELAY_MS 50 ms (the default); for your camera "
              "and computer give --latency-ms with the viso_delay_ms= of `companion run`'s "
              "status line (its processing latency plus what the frame times leave out: one "
              "frame interval + ~20 ms for H.264 over RTSP or RTP)", file=sys.stderr)
    return setup_main(rest)


def cmd_bench(args: argparse.Namespace) -> int:
    import importlib.util

    if not getattr(args, "no_plots", False) and importlib.util.find_spec("matplotlib") is None:
        raise ModuleNotFoundError("the bench's plots need matplotlib", name="matplotlib")
    from companion.bench import main as bench_main

    return bench_main(args)


def cmd_calibrate(args: argparse.Namespace) -> int:
    import cv2

    from companion.calibrate import commands
    from companion.calibrate.frames import CalibrationError

    try:
        return commands.camera(args) if args.what == "camera" else commands.lasers(args)
    except (CalibrationError, OSError) as e:
        print(f"companion: {e}", file=sys.stderr)
        return EXIT_CONFIG
    except cv2.error as e:
        print(f"companion: OpenCV refused the input: {e.msg.strip()}", file=sys.stderr)
        return EXIT_CONFIG


def _add_calibrate(sub) -> None:
    cal = sub.add_parser("calibrate", help="camera intrinsics or laser rays -> [camera] / [lasers]")
    what = cal.add_subparsers(dest="what", required=True)
    cam = what.add_parser("camera", help="from a folder of board images or a video")
    cam.add_argument("source", help="folder of images or a video")
    cam.add_argument("--board", required=True, help="COLSxROWS squares of the board, e.g. 10x7")
    cam.add_argument("--square", required=True, type=float, help="square side, metres")
    cam.add_argument("--type", choices=("chessboard", "charuco"), default="chessboard")
    cam.add_argument("--marker", type=float, help="ChArUco marker side, m (0.75 square)")
    cam.add_argument("--dictionary", default="DICT_4X4_50", help="ChArUco ArUco dictionary")
    cam.add_argument("--medium", choices=("water", "air"), default="water",
                     help="where the board was filmed (air: warns that water changes fx)")
    cam.add_argument("--config", help="the current config: fps, mount, fx to compare with")
    cam.add_argument("--out", help="write the [camera] section here")
    cam.add_argument("--plot", help="PNG of coverage and residuals (default: beside --out)")
    cam.set_defaults(func=cmd_calibrate)
    las = what.add_parser("lasers", help="from a flat target at known distances or the "
                          "autopilot's rangefinder")
    las.add_argument("source", help="folder (one sub-folder per distance, or frames in "
                     "order) or a video; with --reference TLOG a `run --record` recording, "
                     "with --reference CONN a live source as `run --source` takes it")
    las.add_argument("--config", required=True, help="config with the calibrated [camera]")
    ref = las.add_mutually_exclusive_group(required=True)
    ref.add_argument("--distances", help="target distances D1,D2,... in metres, one per "
                     "sub-folder, or per stretch of frames the target stood still, in order")
    ref.add_argument("--reference", help="tlog with the rangefinder's DISTANCE_SENSOR "
                     "or RANGEFINDER and ATTITUDE, or a MAVLink connection to record them live")
    las.add_argument("--duration", type=float, default=60.0,
                     help="with --reference CONN: seconds to record (default 60)")
    las.add_argument("--keep", help="with --reference CONN: keep the recording in this folder")
    las.add_argument("--time-offset", type=float, help="recording clock minus autopilot "
                     "boot clock, s (default: found by matching the attitude)")
    las.add_argument("--sonar-offset", type=float, default=0.0,
                     help="added to the rangefinder's distance to give the camera's, m")
    las.add_argument("--out", help="write the [lasers] section here")
    las.set_defaults(func=cmd_calibrate)


def _enter_cpu_quota(percent: float) -> None:
    """``--cpu-quota``: the process (every thread, and children) on ``percent`` of one
    core from here on (:mod:`companion.runtime.cpu_quota`)."""
    from companion.runtime import cpu_quota

    cpu_quota.enter(percent)


def _add_cpu_quota(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--cpu-quota", type=float, metavar="PERCENT",
                        help="run under a cgroup CPU quota of PERCENT of one core (25: a "
                        "Raspberry Pi 4 core's worth of a recent PC; needs root)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="companion", description=__doc__)
    parser.add_argument("--verbose", "-v", action="store_true", help="more log output")
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="the service: camera -> vision -> fusion -> MAVLink")
    run.add_argument("--config", help="TOML configuration file (default: built-in defaults)")
    run.add_argument("--source", help="camera:0, /dev/video0, a stream URL, a video file, "
                     "or synthetic[:SCENARIO]")
    run.add_argument("--mavlink", help="pymavlink connection string, e.g. "
                     "udpout:127.0.0.1:14550 or /dev/ttyACM0,115200")
    run.add_argument("--tlog", help="write every MAVLink message to this tlog")
    run.add_argument("--record", help="record the processed camera stream in this directory")
    run.add_argument("--verbose", "-v", action="store_true", default=argparse.SUPPRESS,
                     help="more in the status line")
    run.add_argument("--fast", action="store_true",
                     help="process video files / the synthetic scene as fast as possible")
    run.add_argument("--web", metavar="HOST:PORT",
                     help="serve the commissioning page here ([web] listen; empty for none)")
    _add_cpu_quota(run)
    run.set_defaults(func=cmd_run)

    rp = sub.add_parser("replay", help="run the pipeline over a video, one CSV row a frame")
    rp.add_argument("video")
    rp.add_argument("--config", required=True)
    rp.add_argument("--csv", help="one row per frame to this file")
    rp.add_argument("--tlog", help="also write the messages that would be sent to a tlog")
    rp.add_argument("--web", metavar="HOST:PORT",
                    help="serve the commissioning page over the recording, at its frame "
                    "rate, pausable, until Ctrl-C")
    _add_cpu_quota(rp)
    rp.set_defaults(func=cmd_replay)

    sim = sub.add_parser("simulate", help="write a synthetic scenario with its ground truth")
    sim.add_argument("--scenario", default="clear")
    sim.add_argument("--out", required=True)
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--frames", type=int, default=None, help="number of frames to write")
    sim.set_defaults(func=cmd_simulate)

    cc = sub.add_parser("check-config", help="validate a config file and print it in effect")
    cc.add_argument("file")
    cc.set_defaults(func=cmd_check_config)

    dc = sub.add_parser("default-config", help="print every key with its default and help")
    dc.set_defaults(func=cmd_default_config)

    sub.add_parser("setup-autopilot", add_help=False,
                   help="read and set the ArduSub parameters this sensor needs")

    bench = sub.add_parser("bench", help="accuracy and speed against peer methods")
    bench.add_argument("--frames", type=int, default=300, help="frames per scenario")
    bench.add_argument("--scenarios", default="", help="comma-separated subset")
    bench.add_argument("--out", default="bench_out", help="directory for the plots")
    bench.add_argument("--no-plots", action="store_true")
    bench.add_argument("--startup", type=int, default=5, metavar="N",
                       help="starts of the service timed for the start-up table (0: none)")
    bench.add_argument("--web-frames", type=int, default=50,
                       help="frames for the commissioning page's cost (0: not measured)")
    bench.add_argument("--camera-only", action="store_true",
                       help="neither the pipeline nor the peers get the attitude and rates "
                       "(= --mode camera-only)")
    bench.add_argument("--mode", choices=("exact", "realistic", "camera-only", "all",
                                          "attitude", "both"),
                       default="exact", help="the exact attitude (default; = attitude), "
                       "the autopilot's as it arrives (realistic), none (camera-only), or "
                       "all three (both: exact and camera-only), one report part each")
    bench.add_argument("--family", choices=("1", "2", "3", "4", "all"), default="all",
                       help="scene family when --scenarios is not given: 1 (the scenes the "
                       "pipeline was tuned on: the bench as it was), 2 (issue 15's unseen "
                       "scenes, needs the extra 'scenes'), 3 (seabeds with relief, issue 32), "
                       "4 (clutter and other lines, issues 32-33), all (default)")
    _add_cpu_quota(bench)
    bench.set_defaults(func=cmd_bench)
    _add_calibrate(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    if "setup-autopilot" in argv:
        i = argv.index("setup-autopilot")
        setup_logging("--verbose" in argv[:i] or "-v" in argv[:i])
        return cmd_setup_autopilot(argparse.Namespace(), argv[i + 1:])
    args = parser.parse_args(argv)
    setup_logging(args.verbose)
    try:
        if getattr(args, "cpu_quota", None) is not None:
            _enter_cpu_quota(args.cpu_quota)
        return args.func(args)
    except (ConfigError, QuotaUnavailable) as e:
        print(f"companion: {e}", file=sys.stderr)
        return EXIT_CONFIG
    except ModuleNotFoundError as e:
        top = (e.name or "").split(".")[0]
        if top not in _MISSING_MODULE_HINT:
            raise
        print(f"companion: the module {top} is not installed; it comes with "
              f"{_MISSING_MODULE_HINT[top]}", file=sys.stderr)
        return EXIT_CONFIG
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
