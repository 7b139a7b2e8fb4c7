"""`companion simulate` + `companion replay`: the CSV contract, accuracy against the
scene's truth, the replay tlog, and a recorded live run replayed to the same numbers."""

from __future__ import annotations

import csv
import math
import signal
import subprocess
import sys
import time

import numpy as np
from mav_peer import Peer, free_udp_port, wait_for
from service_harness import NotifySocket, ServiceProcess, mavlogdump

DESIGN_COLUMNS = ("frame,time_s,supervisor_ok,line_ok,line_offset_m,line_angle_rad,speed_ok,"
                  "u_mps,v_mps,altitude_ok,altitude_m").split(",")


def companion(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "companion", *args], capture_output=True,
                          text=True, timeout=300)


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def num(x: str) -> float:
    return float(x) if x not in ("", "nan") else math.nan


def test_simulate_then_replay_matches_truth(tmp_path):
    out = tmp_path / "clear"
    r = companion("simulate", "--scenario", "clear", "--out", str(out), "--frames", "90")
    assert r.returncode == 0, r.stderr
    assert {p.name for p in out.iterdir()} >= {"video.avi", "config.toml", "truth.csv"}
    cfg = out / "config.toml"  # body odometry: the default set needs the attitude
    cfg.write_text(cfg.read_text() + "\n[mavlink]\nsend_position_delta = true\n")
    r = companion("replay", str(out / "video.avi"), "--config", str(cfg),
                  "--csv", str(tmp_path / "out.csv"), "--tlog", str(tmp_path / "out.tlog"))
    assert r.returncode == 0, r.stderr
    assert "\r[" not in r.stderr  # no progress bar when stderr is not a terminal
    with open(tmp_path / "out.csv") as f:
        header = f.readline().strip().split(",")
    assert header[: len(DESIGN_COLUMNS)] == DESIGN_COLUMNS
    rows, truth = read_csv(tmp_path / "out.csv"), read_csv(out / "truth.csv")
    assert len(rows) == len(truth) == 90
    assert [int(r["frame"]) for r in rows] == list(range(90))
    assert all(abs(float(r["time_s"]) - i / 30.0) < 1e-6 for i, r in enumerate(rows))
    for r in rows:
        assert r["supervisor_ok"] in "01" and r["speed_ok"] in "01"
        if r["speed_ok"] == "0":
            assert r["u_mps"] == ""
    offs = [num(r["line_offset_m"]) - num(t["line_offset_m"]) for r, t in zip(rows, truth,
            strict=True) if r["line_ok"] == "1" and t["line_visible"] == "1"]
    alts = [num(r["altitude_m"]) - num(t["altitude_m"]) for r, t in zip(rows, truth,
            strict=True) if r["altitude_ok"] == "1"]
    vel = [(num(r["u_mps"]) - num(t["u"]), num(r["v_mps"]) - num(t["v"]))
           for r, t in zip(rows, truth, strict=True) if r["speed_ok"] == "1"]
    assert len(offs) >= 85 and np.sqrt(np.mean(np.square(offs))) < 0.01
    assert len(alts) >= 85 and np.sqrt(np.mean(np.square(alts))) < 0.003
    assert len(vel) >= 85 and np.sqrt(np.mean(np.sum(np.square(vel), axis=1))) < 0.015
    kinds = {line.split(": ", 1)[1].split(" ", 1)[0] for line in mavlogdump(tmp_path / "out.tlog")}
    assert {"VISION_POSITION_DELTA", "DISTANCE_SENSOR", "NAMED_VALUE_FLOAT"} <= kinds


def test_replay_of_unreadable_video_fails_cleanly(tmp_path):
    bad = tmp_path / "bad.avi"
    bad.write_bytes(b"\x00garbage" * 100)
    cfg = tmp_path / "c.toml"
    cfg.write_text("")
    r = companion("replay", str(bad), "--config", str(cfg), "--csv", str(tmp_path / "o.csv"))
    assert r.returncode == 1 and "bad.avi" in r.stderr and "Traceback" not in r.stderr


def test_recorded_run_replays_to_the_live_numbers(tmp_path):
    port = free_udp_port()
    peer = Peer(tmp_path, "--udpin", f"127.0.0.1:{port}", "--attitude-hz", "50",
                "--yaw-deg", "0")
    notify = NotifySocket(tmp_path)
    rec = tmp_path / "rec"
    # shedding off: a stretch recorded while tokens were shed replays with all of them
    svc = ServiceProcess(tmp_path, "--source", "synthetic:clear", "--mavlink",
                         f"udpout:127.0.0.1:{port}", "--record", str(rec),
                         env={"NOTIFY_SOCKET": notify.path},
                         config="[service]\nshed_load = false\n")
    try:
        assert wait_for(lambda: notify.states("READY=1"), 30.0), svc.stderr
        # 4 s at the camera's rate, longer on a loaded machine (CI: 38 messages in 4 s)
        time.sleep(4.0)
        wait_for(lambda: len(peer.messages("VISION_SPEED_ESTIMATE")) > 45, 30.0)
        code, _ = svc.stop(signal.SIGTERM)
    finally:
        svc.stop(signal.SIGKILL)
        peer.stop()
    assert code == 0, svc.stderr
    videos = list(rec.glob("dive-*.avi"))
    assert len(videos) == 1
    video = videos[0]
    r = companion("replay", str(video), "--config", str(video.with_suffix(".config.toml")),
                  "--csv", str(tmp_path / "replay.csv"))
    assert r.returncode == 0, r.stderr
    by_t = {round(float(row["capture_t"]) * 1e6): row for row in read_csv(tmp_path / "replay.csv")}
    live = peer.messages("VISION_SPEED_ESTIMATE")
    assert len(live) > 40
    matched = 0
    for m in live:
        row = by_t.get(m["fields"]["usec"])
        if row is None:
            continue
        matched += 1
        assert row["speed_ok"] == "1"
        assert abs(float(row["u_mps"]) - m["fields"]["x"]) < 1e-5  # yaw 0: north = surge
        assert abs(float(row["v_mps"]) - m["fields"]["y"]) < 1e-5
    assert matched >= 0.9 * len(live)


def test_progress_bar_on_a_terminal(tmp_path):
    import os
    import pty

    out = tmp_path / "s"
    assert companion("simulate", "--scenario", "clear", "--out", str(out), "--frames",
                     "20").returncode == 0
    master, slave = pty.openpty()
    proc = subprocess.Popen(
        [sys.executable, "-m", "companion", "replay", str(out / "video.avi"), "--config",
         str(out / "config.toml"), "--csv", str(tmp_path / "o.csv")],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=slave)
    os.close(slave)
    seen = b""
    while True:
        try:
            chunk = os.read(master, 4096)
        except OSError:
            break
        if not chunk:
            break
        seen += chunk
    os.close(master)
    assert proc.wait(120) == 0
    assert b"\r[" in seen and b"20/20 frames" in seen


def test_sidecar_keeps_the_camera_clock_and_reads_older_ones(tmp_path):
    """The recording's sidecar carries each frame's camera time (its intervals are the
    live dt) to the last bit; one written before that column existed still reads."""
    from companion.config import load_config
    from companion.runtime.recording import Recorder, SidecarRow, read_sidecar, sidecar_path
    from companion.types import Attitude, Frame

    rec = Recorder(tmp_path, load_config(None))
    image = np.zeros((48, 64, 3), np.uint8)
    rec.write(Frame(0, 10.0123, image, t_camera=10.0),
              Attitude(10.0123, 0.1, 0.2, 0.3, 0.01, 0.02, 0.03))
    rec.write(Frame(1, 10.0571, image, t_camera=10.0 + 1 / 30), None)
    rec.close()
    rows = read_sidecar(rec.video_path)
    assert [r.t for r in rows] == [10.0123, 10.0571]
    assert [r.t_camera for r in rows] == [10.0, 10.0 + 1 / 30]
    assert rows[0].attitude.yaw == 0.3 and rows[0].attitude.r == 0.03
    assert rows[1].attitude is None
    sidecar_path(rec.video_path).write_text("index,t,roll,pitch,yaw,p,q,r\n0,5.0,,,,,,\n")
    assert read_sidecar(rec.video_path) == [SidecarRow(5.0, None, None)]
