"""`companion calibrate camera` and `companion calibrate lasers` (DESIGN.md "Command line").

Each prints the ``[camera]`` or ``[lasers]`` section with its residuals as TOML comments
(and writes them with ``--out``); input that cannot determine the calibration raises
:class:`~companion.calibrate.frames.CalibrationError`, which the command line turns into
one line and exit 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from companion.calibrate import intrinsics, laser_rays, live, reference, report
from companion.calibrate.frames import CalibrationError, frame_groups, frames
from companion.config import load_config
from companion.vision.camera import CameraModel, CameraParams

WATER_FOCAL_RATIO = 1.333  # a flat port: the focal length grows by water's refractive index
MIN_ROUTE_FRAMES = 20


def _warn(text: str) -> None:
    print(f"companion: warning: {text}", file=sys.stderr)


def parse_board(text: str) -> tuple[int, int]:
    try:
        cols, rows = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise CalibrationError(f"--board {text}: expected COLSxROWS squares, e.g. 10x7") from None
    if cols < 3 or rows < 3:
        raise CalibrationError(f"--board {text}: at least 3x3 squares")
    return cols, rows


def camera(args: argparse.Namespace) -> int:
    cols, rows = parse_board(args.board)
    if not args.square > 0:
        raise CalibrationError(f"--square {args.square}: must be a positive length in metres")
    spec = intrinsics.BoardSpec(args.type, cols, rows, args.square,
                                args.marker or 0.75 * args.square, args.dictionary)
    config = load_config(args.config)
    views, size, n_read = intrinsics.collect_views(Path(args.source), spec)
    if not views:
        raise CalibrationError(f"{args.source}: no {args.type} of {cols}x{rows} squares found "
                               f"in {n_read} image(s) (check --board and --type)")
    result = intrinsics.calibrate(views, size)
    K, d = result.K, result.dist
    params = CameraParams(
        width=size[0], height=size[1], fps=config.camera.fps,
        fx=round(float(K[0, 0]), 3), fy=round(float(K[1, 1]), 3),
        cx=round(float(K[0, 2]), 3), cy=round(float(K[1, 2]), 3),
        distortion=[round(float(v), 6) for v in d], mount_rpy_deg=config.camera.mount_rpy_deg)
    text = report.section_toml("camera", params) + report.camera_text(result)
    sys.stdout.write(text)
    if args.out:
        Path(args.out).write_text(text)
    plot = Path(args.plot) if args.plot else (
        Path(args.out).with_suffix(".png") if args.out else Path("camera_calibration.png"))
    report.camera_plot(result, plot)
    print(f"companion: rms reprojection error {result.rms_px:.3f} px over {len(result.views)} "
          f"views; picture {plot}", file=sys.stderr)
    _medium_warnings(args, params, config.camera, result)
    return 0


def _medium_warnings(args, params: CameraParams, configured: CameraParams,
                     result: intrinsics.Intrinsics) -> None:
    if args.medium == "air":
        _warn(f"calibrated in air: behind a flat port in water the focal length grows "
              f"~{WATER_FOCAL_RATIO}x (fx ~ {WATER_FOCAL_RATIO * params.fx:.0f} px) and the "
              "distortion changes; calibrate in water for the sensor's metres")
    elif args.config:
        ratio = params.fx / configured.fx
        if abs(ratio * WATER_FOCAL_RATIO - 1.0) < 0.08:
            _warn(f"fx {params.fx:.1f} px is 1/{configured.fx / params.fx:.2f} of the config's "
                  f"{configured.fx:.1f}: this looks like a calibration done in air; "
                  "calibrate in water")
    if result.coverage < 0.6:
        _warn(f"the board covered {100 * result.coverage:.0f} % of the image; show it near "
              "the edges and corners too (distortion is largest there)")
    if len(result.views) < 10:
        _warn(f"only {len(result.views)} distinct views; 15 or more at varied tilts give "
              "steadier focal lengths")


def lasers(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    model = CameraModel(config.camera)
    source = Path(args.source)
    if args.distances is not None:
        try:
            depth = np.array([float(v) for v in args.distances.split(",") if v.strip()])
        except ValueError:
            raise CalibrationError(f"--distances {args.distances}: expected metres, "
                                   "e.g. 0.60,0.65,0.70") from None
        if (depth <= 0).any():
            raise CalibrationError(f"--distances {args.distances}: distances must be > 0")
        laser_rays.check_depths(depth, "--distances")
        groups = frame_groups(source, len(depth))
        if groups is not None:
            xy = _group_spots(groups, depth, model, config)
        else:
            xy = _sequence_spots(source, depth, model, config)
        fit = laser_rays.fit_rays(depth, xy, config.camera.fx, config.camera.fy)
        how = "distances"
    else:
        if live.is_live(args.reference):
            depth, xy = _live_route(args, model, config)
            how = "frames against the rangefinder, recorded live"
        else:
            depth, xy = _route_spots(source, Path(args.reference), args, model, config)
            how = "frames against the rangefinder"
        fit = laser_rays.fit_rays(depth, xy, config.camera.fx, config.camera.fy,
                                  noisy_depth=True)
    text = report.section_toml("lasers", laser_rays.laser_params(fit)) + report.lasers_text(
        fit, how)
    sys.stdout.write(text)
    if args.out:
        Path(args.out).write_text(text)
    worst = float(fit.residual_px.max())
    if worst > 1.0:
        _warn(f"a ray fits its spots to {worst:.2f} px rms only: a spot confused with a "
              "glint, or a target that was not flat / not square to the camera?")
    return 0


def _group_spots(groups, depth: np.ndarray, model: CameraModel, config) -> np.ndarray:
    """Median normalized spot coordinates (K, L, 2) of each distance's frames."""
    out = []
    for z, group in zip(depth, groups, strict=True):
        good, counts = [], []
        for _, img in group:
            px, n = laser_rays.detect_spots(img, model, config.lasers, config.altimeter)
            counts.append(n)
            if np.isfinite(px).all():
                good.append(model.normalize(px))
        if not good:
            n_lasers = len(config.lasers.origins_m)
            raise CalibrationError(
                f"distance {z:g} m ({group[0][0]}...): {max(counts)} of {n_lasers} laser spots "
                "found; a laser blocked, out of view, or too faint (check the target and "
                "altimeter.min_contrast)")
        out.append(np.median(np.stack(good), axis=0))
    return np.stack(out)


def _sequence_spots(source: Path, depth: np.ndarray, model: CameraModel, config
                    ) -> np.ndarray:
    """Median normalized spot coordinates (K, L, 2) of the stretches, in time order, in
    which the target stood still (one per distance)."""
    names, spots, found = [], [], 0
    for name, img in frames(source, "finding the spots"):
        px, n = laser_rays.detect_spots(img, model, config.lasers, config.altimeter)
        names.append(name)
        spots.append(px)
        found = max(found, n)
    n_lasers = len(config.lasers.origins_m)
    if found < n_lasers:
        raise CalibrationError(
            f"{source}: no frame shows all {n_lasers} laser spots (at most {found}); a laser "
            "blocked, out of view, or too faint (check the target and altimeter.min_contrast)")
    runs = laser_rays.steady_runs(spots)
    if len(runs) != len(depth):
        incomplete = sum(1 for px in spots if not np.isfinite(px).all())
        raise CalibrationError(
            f"{source}: the target stood still {len(runs)} times for {len(depth)} distances "
            f"({incomplete} frames lacked a spot: a laser blocked?); hold it still at each "
            "distance, or give one sub-folder of images per distance")
    return np.stack([np.median(np.stack([model.normalize(spots[k]) for k in run]), axis=0)
                     for run in runs])


def _live_route(args, model: CameraModel, config) -> tuple[np.ndarray, np.ndarray]:
    """Record the route from the live source and link (into --keep or a temporary
    folder), then match it as a recorded one."""
    import tempfile

    if not args.duration > 0:
        raise CalibrationError(f"--duration {args.duration}: must be a positive number of s")
    with tempfile.TemporaryDirectory(prefix="companion-cal-") as tmp:
        out = Path(args.keep) if args.keep else Path(tmp)
        rec = live.record(args.source, args.reference, config, args.duration, out)
        print(f"companion: recorded {rec.frames} frames to {rec.video} and {rec.tlog}",
              file=sys.stderr)
        return _route_spots(rec.video, rec.tlog, args, model, config)


def _route_spots(source: Path, ref: Path, args, model: CameraModel, config
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Rangefinder distance and normalized spot coordinates of each usable route frame."""
    from mavlink_bridge.rangefinder import RangeLogError, read_tlog

    if not ref.is_file():
        raise CalibrationError(f"--reference {args.reference}: no such tlog (nor a MAVLink "
                               "connection: udpin:/udpout:/tcp:HOST:PORT or a serial device)")
    try:
        log = read_tlog(ref, own_component=config.mavlink.source_component)
    except RangeLogError as e:
        raise CalibrationError(str(e)) from None
    t, att = reference.frame_clock(source)
    offset = args.time_offset if args.time_offset is not None else reference.clock_offset(
        t, att, log)
    dist = reference.distances_at(t - offset, log) + args.sonar_offset
    depth, xy, missing = [], [], 0
    for k, (_, img) in enumerate(frames(source, "finding the spots")):
        if k >= len(dist):
            break
        px, _ = laser_rays.detect_spots(img, model, config.lasers, config.altimeter)
        if not np.isfinite(px).all():
            missing += 1
            continue
        if np.isfinite(dist[k]):
            depth.append(dist[k])
            xy.append(model.normalize(px))
    if len(depth) < MIN_ROUTE_FRAMES:
        raise CalibrationError(
            f"{source}: {len(depth)} frames with every laser spot and a rangefinder distance "
            f"(need {MIN_ROUTE_FRAMES}); {missing} frames lacked a spot (a laser "
            "blocked or out of view?)")
    depth = np.array(depth)
    laser_rays.check_depths(depth, f"{ref} (rangefinder)")
    print(f"companion: {len(depth)} frames matched to the {log.kind} samples "
          f"(clock offset {offset:.3f} s)", file=sys.stderr)
    return depth, np.stack(xy)
