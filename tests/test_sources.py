"""Frame sources and the capture thread: frame times, latest-frame-wins, end of file."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.pipeline import frame_problem
from companion.runtime.capture import Capture
from companion.runtime.faults import open_planned_source
from companion.runtime.frame_time import FrameTime, SourceClock, least_delay_line
from companion.runtime.service_params import ServiceParams
from companion.runtime.sources import (
    DECODER_FRAMES,
    SourceError,
    clock_judged,
    clock_of,
    hidden_delay_s,
    is_simulated,
    open_source,
    stream_options,
)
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
    with pytest.raises(SourceError, match="FOURCC"):
        open_source("/dev/video0?format=MJPEG", CameraParams(), ServiceParams())
    src = open_source("/dev/video0?format=mjpg", CameraParams(), ServiceParams())
    assert src.target == "/dev/video0" and src.pixel_format == "MJPG"
    assert open_source("camera:2?format=YUYV", CameraParams(), ServiceParams()).target == 2


def test_stream_specs_and_their_low_delay_options(tmp_path, monkeypatch):
    """RTSP's transport by its scheme (GStreamer's rtspt:// and rtspu://), an .sdp file
    as an RTP stream (a live camera, not a video file), one decoder thread and the read
    timeout of frame_timeout_s; the user's own FFmpeg options appended, so theirs win."""
    svc = ServiceParams(frame_timeout_s=1.5)
    monkeypatch.delenv("OPENCV_FFMPEG_CAPTURE_OPTIONS", raising=False)
    url, options, params = stream_options("rtspu://192.168.2.2:8554/video_stream__dev_video2",
                                          svc)
    assert url == "rtsp://192.168.2.2:8554/video_stream__dev_video2"
    assert options == "fflags;nobuffer|rtsp_transport;udp"
    got = dict(zip(params[::2], params[1::2], strict=True))
    assert got[cv2.CAP_PROP_READ_TIMEOUT_MSEC] == 1500
    # one decoder thread where OpenCV can be told (4.7+); Debian's 4.6 has no such property
    assert got.get(getattr(cv2, "CAP_PROP_N_THREADS", None)) == \
        (1 if hasattr(cv2, "CAP_PROP_N_THREADS") else None)
    assert "rtsp_transport;tcp" in stream_options("rtspt://h/p", svc)[1]
    assert stream_options("rtsp://h/p", svc)[1] == "fflags;nobuffer|rtsp_flags;prefer_tcp"
    assert stream_options("/x/cam.sdp", svc)[1] == \
        "fflags;nobuffer|protocol_whitelist;file,udp,rtp"
    assert stream_options("http://h:8080/?action=stream", svc)[1] == ""  # a file's 1st frame
    monkeypatch.setenv("OPENCV_FFMPEG_CAPTURE_OPTIONS", "rtsp_transport;tcp")
    assert stream_options("rtspu://h/p", svc)[1].endswith("rtsp_transport;udp|"
                                                          "rtsp_transport;tcp")
    sdp = tmp_path / "blueos.sdp"
    assert not is_simulated(str(sdp)) and not is_simulated("rtsp://h/p?x=1")
    assert is_simulated("synthetic:clear?faults=black@1-2") and is_simulated("v.mkv")
    with pytest.raises(SourceError, match="no such SDP file"):
        open_source(str(sdp), CameraParams(), svc)
    sdp.write_text("v=0\n")
    src = open_source(str(sdp), CameraParams(), svc)
    assert not src.is_file and hidden_delay_s(src) == pytest.approx(DECODER_FRAMES / 30 + 0.02)
    assert hidden_delay_s(open_source("http://h/video.mjpg", CameraParams(), svc)) < 0.01
    assert hidden_delay_s(open_planned_source("synthetic:clear?faults=black@1-2",
                                              CameraParams(), svc)) == 0.0


def test_the_gate_waits_for_a_live_streams_clock_to_be_judged():
    """``clock_judged`` is False for a live stream's frames until its clock is judged,
    True from the frame it was judged on, and at once on a reconnection (kept) and for
    sources with a clock of their own (the synthetic scene, a file)."""
    stream = open_source("http://127.0.0.1:9/video.mjpg", CameraParams(), ServiceParams())
    clock = stream._source_clock
    t, judged = 100.0, []
    for i in range(150):  # 15 frames/s numbered at 25/s: judged "arrival" after ~2 s
        arrival = t + i / 15
        stamp = clock.stamp(i / 25, arrival)
        if clock.decided and not np.isfinite(stream.judged_t):
            stream.judged_t = stamp.t
        judged.append(clock_judged(stream, stamp.t))
    first = judged.index(True)
    assert 15 < first < 60 and all(judged[first:]), first
    assert clock.clock == "arrival"
    stream._source_clock = SourceClock(clock.clock)  # as a reopen does
    assert clock_judged(stream, t + 20.0)
    assert clock_judged(open_planned_source("synthetic:clear?faults=black@1-2",
                                            CameraParams(), ServiceParams()), 0.0)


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


# --- frame times from the camera's own clock (companion.runtime.frame_time) ------------

def _stamps(arrivals, source_s):
    clock = SourceClock()
    return [clock.stamp(s, a) for s, a in zip(source_s, arrivals, strict=True)]


def test_source_clock_keeps_the_intervals_through_jitter_and_a_backlog():
    """30 frames/s on a clock of its own (a stream's PTS from 0.033 s); arrivals late by
    transport (2 ms) plus 0-30 ms of scheduling, and the first 20 delivered at once, as
    a decoder's backlog after a (re)connection."""
    rng = np.random.default_rng(0)
    n, base = 200, 5000.0
    pts = np.arange(1, n + 1) / 30.0
    arrival = base + pts + 0.002 + rng.uniform(0.0, 0.03, n)
    arrival[:20] = arrival[20] - np.linspace(0.002, 0.0, 20)
    st = _stamps(arrival, pts)
    cam = np.array([s.t_camera for s in st])
    t = np.array([s.t for s in st])
    assert np.allclose(np.diff(cam), 1 / 30.0, atol=1e-9)  # jitter and backlog gone
    assert np.all(t <= arrival + 1e-12)  # never stamped after it came
    # once a frame has come with no more than ~1 ms of scheduling delay (a few seconds
    # here), t is the capture time to within it, plus the transport delay
    err = t - (base + pts)
    assert np.all(np.abs(err[60:] - 0.002) < 0.0015), err[60:].max()
    assert np.std(np.diff(arrival[20:])) > 0.008  # what the arrival times would have given


def test_source_clock_drift_restart_and_missing_timestamps():
    n = 900  # 30 s
    pts = np.arange(1, n + 1) / 30.0
    capture = 100.0 + pts * (1 + 1e-4)  # the camera's clock 100 ppm slow
    arrival = capture + 0.003 + np.random.default_rng(2).uniform(0.0, 0.03, n)
    clock = SourceClock()
    err = np.array([clock.stamp(s, a).t for s, a in zip(pts, arrival, strict=True)]) - capture
    assert np.all(np.abs(err[60:] - 0.003) < 0.0015), err[60:].max()
    assert clock.decided and clock.clock == "source" and abs(clock.rate - 1.0) < 5e-3
    # a restart: the timestamps begin again; a new epoch starts at the arrival time
    clock = SourceClock()
    for k in range(10):
        clock.stamp(pts[k], arrival[k])
    s = clock.stamp(pts[0], arrival[10])
    assert s.t == pytest.approx(arrival[10]) and s.t_camera == pytest.approx(arrival[10])
    # a clock set forward 2 s while running: a new epoch, not a 2-s interval
    s = clock.stamp(pts[1] + 2.0, arrival[11])
    assert s.t_camera == pytest.approx(arrival[11])
    # a frame without a timestamp (a driver that gives 0, or NaN) in a stream that has
    # them: the arrival filter's time, t_camera going on from the source's
    s = clock.stamp(pts[2] + 2.0, arrival[12])
    for k, missing in ((13, 0.0), (14, float("nan"))):
        prev, s = s, clock.stamp(missing, arrival[k])
        assert s.t <= arrival[k]
        assert s.t_camera - prev.t_camera == pytest.approx(arrival[k] - arrival[k - 1])


def _arrivals(fps: float, seconds: float, seed: int = 0, jitter: float = 0.03):
    """Capture times at ``fps`` from 1000 s and their arrivals: 3 ms of transport plus
    0-``jitter`` of scheduling, in order."""
    n = round(seconds * fps)
    capture = 1000.0 + np.arange(n) / fps
    rng = np.random.default_rng(seed)
    return capture, np.maximum.accumulate(capture + 0.003 + rng.uniform(0.0, jitter, n))


def _run(clock: SourceClock, source_s, arrival):
    st = [clock.stamp(s, a) for s, a in zip(source_s, arrival, strict=True)]
    return np.array([s.t for s in st]), np.array([s.t_camera for s in st])


@pytest.mark.parametrize("fps", [10.0, 15.0, 30.0])
def test_a_made_up_clock_gives_way_to_the_arrivals(fps):
    """FFmpeg numbers the frames of a clockless stream (MJPEG over HTTP) at 25 per
    second whatever their rate: judged against the arrivals, that clock is not the
    camera's, and the arrival times filtered on the frame interval take its place."""
    capture, arrival = _arrivals(fps, 40.0)
    made_up = np.arange(len(capture)) / 25.0
    clock = SourceClock()
    t, cam = _run(clock, made_up, arrival)
    assert clock.decided and clock.clock == "arrival"
    assert clock.rate == pytest.approx(25.0 / fps, rel=0.02)
    assert clock.filter.period == pytest.approx(1 / fps, rel=1e-4)
    after = capture > capture[0] + 4.0  # the judgement takes 3 s, the filter 1 s more
    err = np.diff(cam)[after[1:]] - 1 / fps
    assert np.abs(err).max() < 0.002, np.abs(err).max()  # the bound
    assert np.sqrt(np.mean(err ** 2)) < 0.0005
    # t: the capture time plus the least delay, never after the arrival
    assert np.all(t <= arrival)
    off = np.abs(t - capture - 0.003)
    assert off[after].max() < 0.015 and off[capture > capture[0] + 15.0].max() < 0.002
    # the intervals across the switch from the made-up clock have no jump
    switch = np.diff(cam)[(capture[1:] > capture[0] + 2.5) & ~after[1:]]
    assert switch.min() > 0.5 / 25 and switch.max() < 1.5 / fps


def test_the_arrival_filter_ignores_jitter_and_a_late_frame_and_follows_a_skip():
    fps = 15.0
    capture, arrival = _arrivals(fps, 30.0, seed=3)
    arrival[200] += 0.9 / fps  # a frame late by most of a period (the next ones not)
    skip = 300
    keep = np.ones(len(capture), bool)
    keep[skip:skip + 2] = False  # the sender skipped two frames
    capture, arrival = capture[keep], np.maximum.accumulate(arrival[keep])
    clock = SourceClock()
    _, cam = _run(clock, np.zeros(len(capture)), arrival)  # no timestamps at all
    assert clock.decided and clock.clock == "arrival" and np.isnan(clock.rate)
    steps = np.diff(cam)
    truth = np.diff(capture)
    assert np.abs(steps - truth)[4 * 15:skip - 1].max() < 0.002  # the late frame too
    # the skip is taken in within a second: an interval of three periods, spread over
    # the frames since it, then the grid again
    assert sum(steps[skip - 1:skip + 15]) == pytest.approx(sum(truth[skip - 1:skip + 15]),
                                                           abs=0.002)
    assert np.abs(steps - truth)[skip + 15:].max() < 0.002
    err = cam - capture
    assert np.ptp(err[10 * 15:skip - 1]) < 0.002 and np.ptp(err[skip + 15:]) < 0.002


def test_the_arrival_filter_restarts_after_a_stall():
    """A sender restarted after 2 s with another phase: a new epoch, settled again."""
    fps = 15.0
    c1, a1 = _arrivals(fps, 10.0, seed=4)
    c2, a2 = _arrivals(fps, 10.0, seed=5)
    shift = c1[-1] + 2.021 - c2[0]
    c2, a2 = c2 + shift, a2 + shift
    capture, arrival = np.concatenate([c1, c2]), np.concatenate([a1, a2])
    clock = SourceClock()
    _, cam = _run(clock, np.arange(len(capture)) / 25.0, arrival)
    assert clock.clock == "arrival"
    steps, truth = np.diff(cam), np.diff(capture)
    restart = len(c1) - 1
    assert 0.0 <= steps[restart] - (c2[0] - c1[-1]) < 0.035  # the gap, as it came
    late = slice(restart + round(2 * fps), None)
    assert np.abs(steps - truth)[late].max() < 0.002


def test_a_true_clock_is_kept_through_jitter_and_a_late_frame():
    """A camera's own clock (V4L2's buffer time, RTP) 100 ppm off the computer's, its
    frames delivered with jitter and one of them 100 ms late: ``source``, and every
    interval its own."""
    for fps in (10.0, 30.0):
        capture, arrival = _arrivals(fps, 20.0, seed=6)
        arrival[round(5 * fps)] += 0.1
        arrival = np.maximum.accumulate(arrival)
        own = 50.0 + (capture - capture[0]) * (1 - 1e-4)
        clock = SourceClock()
        _, cam = _run(clock, own, arrival)
        assert clock.decided and clock.clock == "source"
        assert abs(clock.rate - 1.0) < 5e-3
        assert np.allclose(np.diff(cam), np.diff(own), atol=1e-9)


def test_a_reconnection_keeps_the_judgement_and_the_page_names_it():
    """A reconnection to the same stream (SourceClock(decided)) stamps by the arrivals
    from its first frame; ``clock_of`` sees through a fault plan."""
    clock = SourceClock("arrival")
    assert clock.decided and clock.clock == "arrival"
    assert clock.stamp(0.04, 7.0) == FrameTime(7.0, 7.0)  # the arrival, not the timestamp
    plan = open_planned_source("synthetic:clear?faults=black@1-2", CameraParams(),
                               ServiceParams())
    assert clock_of(plan) == "source"
    stream = open_source("http://127.0.0.1:9/video.mjpg", CameraParams(), ServiceParams())
    stream._source_clock = clock
    assert clock_of(stream) == "arrival"


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 30), st.floats(0.0, 1.0)), min_size=2,
                max_size=25))
def test_least_delay_line_is_the_linear_programme(points):
    """The line below all points with the least sum of heights above it (Moon, Skelly &
    Towsley 1999), against all lines through two of the points."""
    points.sort()
    x = [float(p[0]) for p in points]
    y = [p[1] for p in points]
    line = least_delay_line(x, y)
    xs, ys = np.array(x), np.array(y)
    best = None
    for i in range(len(x)):
        for j in range(len(x)):
            if xs[j] > xs[i]:
                a = (ys[j] - ys[i]) / (xs[j] - xs[i])
                b = ys[i] - a * xs[i]
                if np.all(ys - a * xs - b >= -1e-9):
                    cost = np.sum(ys - a * xs - b)
                    best = cost if best is None else min(best, cost)
    if best is None:
        assert line is None
        return
    a, b = line
    assert np.all(ys - a * xs - b >= -1e-9)
    # (the reference's lines may pass 1e-9 above a point: its cost that much lower each)
    assert np.sum(ys - a * xs - b) == pytest.approx(best, abs=1e-9 * (len(x) + 1))


def _mpegts(n: int, fps: int) -> tuple[bytes, list[int]]:
    """An H.264 MPEG-TS stream of ``n`` numbered frames and the byte offset after each."""
    import io
    from fractions import Fraction

    av = pytest.importorskip("av")
    buf = io.BytesIO()
    out = av.open(buf, "w", format="mpegts")
    stream = out.add_stream("libx264", rate=fps)
    stream.width, stream.height, stream.pix_fmt = 160, 120, "yuv420p"
    stream.options = {"tune": "zerolatency", "preset": "ultrafast", "g": "10"}
    ends = []
    for i in range(n):
        img = np.full((120, 160, 3), 40, np.uint8)
        cv2.putText(img, str(i), (20, 90), cv2.FONT_HERSHEY_SIMPLEX, 2, (230, 230, 230), 4)
        frame = av.VideoFrame.from_ndarray(img, format="bgr24")
        frame.pts, frame.time_base = i, Fraction(1, fps)
        for packet in stream.encode(frame):
            out.mux(packet)
        ends.append(buf.tell())
    for packet in stream.encode():
        out.mux(packet)
    out.close()
    data = buf.getvalue()
    ends[-1] = len(data)
    return data, ends


def test_live_stream_frames_are_stamped_on_its_own_clock():
    """A live H.264 stream over TCP on loopback, sent at 30 frames/s with 0-30 ms of
    jitter: FFmpeg's reader delivers its start as a backlog and the rest as sent, yet
    the frames' intervals are the stream's (the velocity's dt is made of them)."""
    import socket
    import threading

    fps, n = 30, 75
    data, ends = _mpegts(n, fps)
    server = socket.create_server(("127.0.0.1", 0))
    rng = np.random.default_rng(1)

    def send() -> None:
        conn, _ = server.accept()
        with conn:
            t0, start = time.monotonic(), 0
            for i, end in enumerate(ends):
                delay = t0 + i / fps + rng.uniform(0.0, 0.03) - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                conn.sendall(data[start:end])
                start = end
            time.sleep(0.3)

    threading.Thread(target=send, daemon=True).start()
    src = open_source(f"tcp://127.0.0.1:{server.getsockname()[1]}", CameraParams(),
                      ServiceParams())
    src.open()
    cam, arrived = [], []
    try:
        while src.read() is not None:
            cam.append(src.last_t_camera)
            arrived.append(time.monotonic())
    finally:
        src.close()
        server.close()
    assert len(cam) >= n - 2
    steps = np.diff(cam[1:])  # the first frame has PTS 0: no timestamp, its arrival time
    assert np.allclose(steps, 1 / fps, atol=1e-3), steps
    assert np.diff(arrived).min() < 0.005 and np.std(np.diff(arrived)) > 0.005


class _Counting:
    """A source of numbered 4x4 frames, stamped with their read time."""

    name, fps, last_t_camera = "counting", 200.0, 0.0

    def __init__(self) -> None:
        self.last_t, self.n = 0.0, 0

    def open(self) -> None:
        pass

    def read(self) -> np.ndarray:
        self.n += 1
        self.last_t = self.last_t_camera = time.monotonic()
        return np.full((4, 4, 3), 1 + self.n % 250, np.uint8)

    def close(self) -> None:
        pass


def test_a_fault_plan_logs_what_each_fault_did_as_the_frames_saw_it(caplog):
    """One line when a fault first acts and one once its window is over, naming the first
    and last frame it corrupted (the index of the frames returned) and their times, or
    the reads it failed: the fault tests place their windows on these, not on the clock."""
    from companion.runtime.faults import FaultySource

    src = FaultySource(_Counting(), "black@0.05-0.1,vanish@0.15-0.2")
    caplog.set_level("INFO", logger="companion.runtime.faults")
    src.open()
    black, times, index = [], {}, 0
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and "vanish@0.15-0.2 ended" not in caplog.text:
        image = src.read()
        if image is None:
            continue
        if not image.any():
            black.append(index)
        times[index] = src.last_t
        index += 1
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("fault ")
             and not r.getMessage().startswith("fault plan")]
    a, b = black[0], black[-1]
    assert black == list(range(a, b + 1)), black
    assert lines[0] == f"fault black@0.05-0.1 began at t={times[a]:.6f} (frame {a})"
    assert lines[1] == (f"fault black@0.05-0.1 ended: acted from t={times[a]:.6f} to "
                        f"{times[b]:.6f} on frames {a}-{b} ({b - a + 1})")
    last = max(i for i, t in times.items() if t < float(lines[2].split("t=")[1].split()[0]))
    assert lines[2].endswith(f"(no frame after frame {last})"), lines[2]
    assert lines[3].startswith("fault vanish@0.15-0.2 ended: acted from t=")
    assert lines[3].endswith("reads and opens, no frame") and len(lines) == 4, lines
