"""`companion replay`: the whole pipeline over a recorded video, as fast as it goes.

One CSV row per frame, the DESIGN.md columns first. Frame times come from the video's
frame rate (or camera.fps); when the video is a recording with a ``.frames.csv``
sidecar, the recorded capture times and attitudes are used for processing, so the
numbers are those of the live run: with its ``.attitude.csv`` (each ATTITUDE as it
arrived), the frame is matched to its capture time from the same history the live
service held (the recorded changes up to the frame's count), as live.
"""

from __future__ import annotations

import csv
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import cv2

from companion.config import Config
from companion.pipeline import Pipeline
from companion.runtime.recording import read_attitude_journal, read_sidecar, replayed_frame
from companion.types import Estimate, Measurement
from mavlink_bridge.attitude import AttitudeHistory, replay_journal

CSV_COLUMNS = [
    "frame", "time_s", "supervisor_ok", "line_ok", "line_offset_m", "line_angle_rad",
    "speed_ok", "u_mps", "v_mps", "altitude_ok", "altitude_m",
    # more columns may follow (DESIGN.md): the raw channels and the gate's reasons
    "image_usable", "reason", "reset_counter", "confidence", "altitude_quality",
    "tokens_ok", "tokens_u_mps", "tokens_v_mps", "n_tokens",
    "rate_ok", "rate_u_mps", "rate_v_mps", "laser_ok", "laser_altitude_m", "n_spots",
    "capture_t",
]


class ReplayError(RuntimeError):
    pass


@dataclass
class ReplayResult:
    frames: int
    seconds: float
    stage_seconds: dict[str, float]


def _num(x: float, ok: bool = True, digits: int = 6) -> str:
    return f"{x:.{digits}f}" if ok and math.isfinite(x) else ""


def csv_row(time_s: float, m: Measurement, e: Estimate) -> list[str]:
    tk, rt, al = m.tokens, m.rate, m.altimeter
    return [
        str(m.index), f"{time_s:.6f}", str(int(e.supervisor_ok)), str(int(e.line_ok)),
        _num(e.line_offset_m, e.line_ok), _num(e.line_angle_rad, e.line_ok),
        str(int(e.speed_ok)), _num(e.u, e.speed_ok), _num(e.v, e.speed_ok),
        str(int(e.altitude_ok)), _num(e.altitude_m, e.altitude_ok),
        str(int(m.verdict.image_usable)), m.verdict.reason, str(e.reset_counter),
        str(e.confidence), str(e.altitude_quality if e.altitude_ok else 0),
        str(int(tk.ok)), _num(tk.u, tk.ok), _num(tk.v, tk.ok), str(tk.n_tokens),
        str(int(rt.ok)), _num(rt.u, rt.ok), _num(rt.v, rt.ok),
        str(int(al.ok)), _num(al.altitude_m, al.ok), str(al.n_spots), f"{m.t:.6f}",
    ]


def _progress(stream: TextIO, done: int, total: int) -> None:
    width = 40
    frac = done / total if total > 0 else 0.0
    bar = "#" * int(frac * width)
    stream.write(f"\r[{bar:<{width}}] {done}/{total if total > 0 else '?'} frames")
    stream.flush()


def replay(video: Path, config: Config, csv_path: Path, *, tlog_path: Path | None = None,
           progress: bool | None = None) -> ReplayResult:
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise ReplayError(f"{video}: cannot be opened as a video")
    fps = cap.get(cv2.CAP_PROP_FPS)
    fps = fps if fps and 0 < fps < 1000 else config.camera.fps
    total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    sidecar = read_sidecar(video)
    journal = read_attitude_journal(video) if sidecar is not None else None
    history, applied = AttitudeHistory(), 0
    show = sys.stderr.isatty() if progress is None else progress
    pipeline = Pipeline(config)
    recorder = None
    if tlog_path is not None:
        from mavlink_bridge import OfflineRecorder

        recorder = OfflineRecorder(config.mavlink, tlog_path,
                                   pipeline.sensor.altimeter.distance_limits())
    t0 = time.perf_counter()
    index = 0
    try:
        with open(csv_path, "w", newline="") as f:
            rows = csv.writer(f)
            rows.writerow(CSV_COLUMNS)
            while True:
                ok, image = cap.read()
                if not ok:
                    break
                time_s = index / fps
                frame, attitude = replayed_frame(sidecar, index, image, time_s)
                changes = sidecar[index].attitude_changes \
                    if journal is not None and index < len(sidecar) else None
                if changes is not None:
                    for entry in journal[applied:changes]:
                        replay_journal(history, entry)
                    applied = max(applied, changes)
                    m, e = pipeline.process(frame, history=history)
                    attitude = pipeline.sensor.attitude
                else:
                    m, e = pipeline.process(frame, attitude)
                rows.writerow(csv_row(time_s, m, e))
                if recorder is not None:
                    recorder.record(e, attitude)
                index += 1
                if show and (index % 10 == 0 or index == total):
                    _progress(sys.stderr, index, total)
    finally:
        cap.release()
        if recorder is not None:
            recorder.close()
        if show:
            sys.stderr.write("\n")
    return ReplayResult(index, time.perf_counter() - t0, dict(pipeline.sensor.stage_seconds))
