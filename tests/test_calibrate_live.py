"""`companion calibrate lasers SOURCE --reference CONN`: the route recorded live.

The synthetic route's video plays as the live source while a real pymavlink autopilot in
another process (tests/route_peer.py) replays the route's ATTITUDE and echo sounder over
loopback UDP; the calibrated rays are checked by the altimeter against the truth.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from mav_peer import free_udp_port
from test_calibrate import altitude_errors, companion

from companion.calibrate.report import section_toml
from companion.sim.calibration import PERTURBED_LASERS, TRUE_CAMERA, Route, write_route
from companion.vision.camera import LaserParams

HERE = Path(__file__).parent


def _config(tmp: Path) -> Path:
    cfg = tmp / "config.toml"
    cfg.write_text(section_toml("camera", TRUE_CAMERA) + section_toml("lasers", LaserParams()))
    return cfg


def test_lasers_from_a_live_route(tmp_path: Path):
    route = Route(duration_s=25.0, period_s=12.5)
    video = write_route(tmp_path / "route", TRUE_CAMERA, PERTURBED_LASERS, route)
    port = free_udp_port()
    record = tmp_path / "peer.jsonl"
    peer = subprocess.Popen(
        [sys.executable, str(HERE / "route_peer.py"), "--udpout", f"127.0.0.1:{port}",
         "--tlog", str(video.with_suffix(".tlog")), "--start-boot-s", str(route.boot_t0_s),
         "--record", str(record)], stdout=subprocess.PIPE, text=True)
    try:
        assert peer.stdout.readline().strip() == "READY"
        keep = tmp_path / "kept"
        r = companion("calibrate", "lasers", str(video), "--config", str(_config(tmp_path)),
                      "--reference", f"udpin:127.0.0.1:{port}", "--duration", "40",
                      "--keep", str(keep))
    finally:
        peer.kill()
        peer.wait()
    assert r.returncode == 0, r.stderr
    assert re.search(r"companion: recording 2\d/40 s: \d+ frames, \d+ ATTITUDE", r.stderr)
    (recorded,) = keep.glob("dive-*.avi")
    assert (keep / "calibration.tlog").is_file()
    n_frames = sum(1 for _ in open(recorded.with_suffix(".frames.csv"))) - 1
    assert n_frames >= 0.9 * route.duration_s * route.fps, n_frames
    errs = altitude_errors(LaserParams(**tomllib.loads(r.stdout)["lasers"]))
    rms = float(np.sqrt(np.mean(errs**2)))
    print(f"live route: {n_frames} frames, altitude error rms {1000 * rms:.2f} mm")
    assert rms <= 0.002
    got = [json.loads(line) for line in record.read_text().splitlines()]
    kinds = {m["msg"] for m in got}
    assert kinds == {"HEARTBEAT", "COMMAND_LONG"}, kinds
    asked = {int(m["param1"]) for m in got if m["msg"] == "COMMAND_LONG"}
    assert {int(m["command"]) for m in got if m["msg"] == "COMMAND_LONG"} == {511}
    assert asked == {30, 132, 173}  # ATTITUDE, DISTANCE_SENSOR, RANGEFINDER


@pytest.mark.parametrize("case", ["no_autopilot", "no_serial_port", "no_video"])
def test_live_reference_bad_input_exit_2(tmp_path: Path, case: str):
    source, conn = "camera:0", f"udpin:127.0.0.1:{free_udp_port()}"
    expect = "no autopilot HEARTBEAT in 5 s"
    if case == "no_serial_port":
        conn, expect = str(tmp_path / "ttyNONE"), "could not open port"
    elif case == "no_video":
        source, expect = str(tmp_path / "none.avi"), "no such video file"
    r = companion("calibrate", "lasers", source, "--config", str(_config(tmp_path)),
                  "--reference", conn, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    lines = r.stderr.splitlines()  # no progress bar comes before these
    assert len(lines) == 1 and expect in lines[0], lines
    assert lines[0].startswith(f"companion: {'--reference ' if case != 'no_video' else ''}")
