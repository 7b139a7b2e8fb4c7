"""`companion replay VIDEO --web HOST:PORT`: the commissioning page over a recording.

Frames are shown at the recording's frame rate (the pipeline gets the sidecar's capture
times and attitudes when there, as `companion replay` does); the page can pause it and
tunes it exactly as `companion run`. The recording's folder is the page's state
directory. At the end the last frame stays on the page until Ctrl-C.
"""

from __future__ import annotations

import csv
import signal
import sys
import threading
import time
from pathlib import Path

import cv2

from companion.config import Config
from companion.pipeline import Pipeline
from companion.runtime.recording import read_sidecar, replayed_frame
from companion.runtime.replay import CSV_COLUMNS, ReplayError, csv_row
from companion.types import Frame
from companion.web import start_page

TICK_S = 0.05  # how often a paused or finished replay looks for changes and Ctrl-C


def serve_replay(video: Path, config: Config, config_path: Path | None, *,
                 csv_path: Path | None = None, stop: threading.Event | None = None) -> int:
    """Serve the page while replaying; returns 0 on Ctrl-C/SIGTERM (or ``stop``)."""
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise ReplayError(f"{video}: cannot be opened as a video")
    fps = cap.get(cv2.CAP_PROP_FPS)
    fps = fps if fps and 0 < fps < 1000 else config.camera.fps
    sidecar = read_sidecar(video)
    # the recording's folder is the state directory: its files, and no other, downloadable
    config = config.replace("web", state_dir=str(video.resolve().parent))
    hub, server = start_page(config, source=str(video), mode="replay",
                             config_path=config_path)
    if hub is None:
        cap.release()
        raise ReplayError(f"commissioning page on {config.web.listen!r} could not be started")
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    hub.downloads = {"recording": lambda: video}
    pipeline = Pipeline(config)
    print(f"commissioning page on {server.url} (Ctrl-C to stop)", file=sys.stderr, flush=True)
    out = open(csv_path, "w", newline="") if csv_path else None  # noqa: SIM115
    rows = csv.writer(out) if out else None
    if rows:
        rows.writerow(CSV_COLUMNS)
    index = 0
    start = time.monotonic()
    try:
        while not stop.is_set():
            hub.apply_changes(pipeline)
            if hub.paused.is_set():
                paused_at = time.monotonic()
                stop.wait(TICK_S)
                start += time.monotonic() - paused_at  # the recording's clock stops too
                continue
            ok, image = cap.read()
            if not ok:
                hub.state = "end of recording"
                stop.wait(TICK_S)
                continue
            time_s = index / fps
            frame, attitude = replayed_frame(sidecar, index, image, time_s)
            delay = start + time_s - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            t0 = time.monotonic()
            m, e = pipeline.process(frame, attitude)
            hub.state = "delivering" if e.speed_ok else f"gate closed ({m.verdict.reason})"
            hub.publish(pipeline, Frame(index, time_s, image), m, e, time.monotonic() - t0)
            if rows:
                rows.writerow(csv_row(time_s, m, e))
            index += 1
    finally:
        cap.release()
        server.stop()
        if out:
            out.close()
    return 0
