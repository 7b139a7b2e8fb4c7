"""Frame sources and the capture thread: frame times, latest-frame-wins, end of file."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from companion.pipeline import frame_problem
from companion.runtime.capture import Capture
from companion.runtime.faults import open_planned_source
from companion.runtime.service_params import ServiceParams
from companion.runtime.sources import SourceError, open_source
from companion.vision.camera import CameraParams


def test_synthetic_frames_are_stamped_on_the_scene_clock():
    src = open_source("synthetic:clear", CameraParams(), ServiceParams(realtime=True))
    src.open()
    stamps = []
    for _ in range(6):
        src.read()
        stamps.append(src.last_t)
        time.sleep(0.05)  # a slow consumer: the scene runs on and frames are skipped
    steps = np.diff(stamps) * src.fps
    assert np.allclose(steps, np.round(steps), atol=1e-6)  # whole frame periods
    assert np.round(steps).min() >= 1 and np.round(steps).max() >= 2


def test_capture_keeps_only_the_newest_frame():
    cap = Capture(open_source("synthetic:clear", CameraParams(), ServiceParams()),
                  ServiceParams())
    cap.start()
    try:
        first = cap.latest(timeout=10.0)
        assert first is not None
        time.sleep(0.5)  # ~15 frames arrive meanwhile; only the newest is kept
        newest = cap.latest(timeout=1.0)
        assert newest is not None and newest.index > first.index
        assert cap.stats.dropped >= 5
        periods = (newest.t - first.t) * 30.0
        assert periods >= 5 and abs(periods - round(periods)) < 1e-6
    finally:
        cap.stop()


def test_video_file_plays_every_frame_then_finishes(tmp_path):
    path = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 25.0, (64, 48))
    for i in range(10):
        w.write(np.full((48, 64, 3), i * 20, np.uint8))
    w.release()
    svc = ServiceParams(realtime=False)
    cap = Capture(open_source(str(path), CameraParams(), svc), svc, lossless=True)
    cap.start()
    frames = []
    try:
        while (f := cap.latest(timeout=2.0)) is not None:
            frames.append(f)
    finally:
        cap.stop()
    assert [f.index for f in frames] == list(range(10))
    assert np.allclose(np.diff([f.t for f in frames]), 1 / 25.0)
    assert cap.stats.finished


def test_bad_specs_are_refused_with_their_name():
    with pytest.raises(SourceError, match="camera index"):
        open_source("camera:x", CameraParams(), ServiceParams())
    with pytest.raises(SourceError, match="nosuch"):
        open_source("synthetic:nosuch", CameraParams(), ServiceParams())
    with pytest.raises(SourceError, match="faults"):
        open_planned_source("synthetic:clear?faults=melt@1", CameraParams(), ServiceParams())


@pytest.mark.parametrize(
    ("image", "why"),
    [
        (None, "empty"),
        (np.zeros((0, 0, 3), np.uint8), "empty"),
        (np.zeros((480, 640, 3), np.float32), "dtype"),
        (np.zeros((480, 640), np.uint8), "shape"),
        (np.zeros((240, 320, 3), np.uint8), "size"),
    ],
)
def test_frame_problems_are_named(image, why):
    assert why in frame_problem(image, 640, 480)
    assert frame_problem(np.zeros((480, 640, 3), np.uint8), 640, 480) is None


def test_network_stream_url(tmp_path):
    """A stream URL goes through cv2.VideoCapture's network reader (HTTP on loopback)."""
    import functools
    import http.server
    import threading

    path = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48))
    for i in range(8):
        w.write(np.full((48, 64, 3), 30 * i, np.uint8))
    w.release()
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(tmp_path))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}/v.avi"
        src = open_source(url, CameraParams(), ServiceParams())
        src.open()
        means = []
        while (image := src.read()) is not None:
            means.append(float(image.mean()))
        src.close()
    finally:
        server.shutdown()
    assert len(means) == 8
    assert np.allclose(means, [30 * i for i in range(8)], atol=3)
