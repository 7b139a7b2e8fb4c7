"""The trials' network camera (companion.sitl_trials.camera_server): the SITL world rendered
in a process of its own from SIM_STATE and served as MJPEG over HTTP or RTSP H.264, read by
`companion run` as a real camera (issue 31 item 5). A pymavlink peer stands in for SITL
(a stationary SIM_STATE at 2 m depth), another for the companion's autopilot."""

from __future__ import annotations

import csv
import select
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mav_peer import Peer, free_udp_port, wait_for
from service_harness import ServiceProcess
from test_stream_rtsp import gst_missing

FPS = 10.0
CONFIG = f"[camera]\nfps = {FPS}\n[service]\nstatus_interval_s = 1.0\n"


class CameraServer:
    def __init__(self, tmp: Path, sim: str, serve: str) -> None:
        self.csv = tmp / "camera.sitl.csv"
        cfg = tmp / "camera.toml"
        cfg.write_text(CONFIG)
        self.err = open(tmp / "camera.stderr", "w")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "companion.sitl_trials.camera_server", "--mavlink",
             f"udpout:{sim}", "--config", str(cfg), "--serve", serve, "--csv",
             str(self.csv), "--port", "0" if serve == "mjpeg" else str(free_udp_port())],
            stdout=subprocess.PIPE, stderr=self.err, text=True)
        ready, _, _ = select.select([self.proc.stdout], [], [], 60.0)
        line = self.proc.stdout.readline().split() if ready else []
        assert len(line) == 2 and line[0] == "READY", (line, (tmp / "camera.stderr").read_text())
        self.url = line[1]

    def stop(self) -> list[dict]:
        self.proc.terminate()
        self.proc.wait(10)
        self.err.close()
        with open(self.csv, newline="") as f:
            return list(csv.DictReader(f))


@pytest.mark.parametrize("serve", ["mjpeg", "rtsp"])
def test_served_sitl_world_is_measured_through_the_stream(tmp_path, serve):
    if serve == "rtsp" and gst_missing():
        pytest.skip(gst_missing())
    sim = Peer(tmp_path, "--udpin", f"127.0.0.1:{free_udp_port()}", "--sim-state-hz", "50",
               "--duration", "120", name="sitl")
    autopilot = Peer(tmp_path, "--udpin", f"127.0.0.1:{free_udp_port()}",
                     "--attitude-hz", "50", "--duration", "120", name="autopilot")
    camera = CameraServer(tmp_path, sim.address, serve)
    svc = ServiceProcess(tmp_path, "--source", camera.url, "--mavlink",
                         f"udpout:{autopilot.address}", config=CONFIG)
    try:
        delivered = wait_for(lambda: svc.proc.poll() is not None or
                             len(autopilot.messages("VISION_SPEED_ESTIMATE")) >= 80, 120.0, 0.5)
        assert delivered and svc.proc.poll() is None, svc.stderr[-3000:]
    finally:
        svc.stop()
        rows = camera.stop()
        sim.stop()
        autopilot.stop()
    t = np.array([float(r["time_s"]) for r in rows])
    altitude = np.array([float(r["altitude_m"]) for r in rows])
    assert len(rows) >= 80
    # on the camera's clock at the configured rate (a busy renderer skips frames, as a
    # camera does, rather than stretching the interval)
    periods = np.diff(t) * FPS
    assert np.all(np.abs(periods - np.rint(periods)) < 0.002 * FPS), periods
    assert np.all(np.abs(np.array([float(r["depth_m"]) for r in rows]) - 2.0) < 0.01)
    # the companion measured the world the server rendered: altitude, and no motion
    ds = autopilot.messages("DISTANCE_SENSOR")[-40:]
    measured = np.array([m["fields"]["current_distance"] for m in ds]) / 100.0
    assert np.all(np.abs(measured - np.median(altitude)) <= 0.02), (measured, altitude[:3])
    vse = autopilot.messages("VISION_SPEED_ESTIMATE")[-40:]
    speed = np.hypot([m["fields"]["x"] for m in vse], [m["fields"]["y"] for m in vse])
    assert np.all(speed < 0.02), speed
    expected = "arrival" if serve == "mjpeg" else "source"
    assert f"clock={expected}" in svc.stderr, svc.stderr[-2000:]
