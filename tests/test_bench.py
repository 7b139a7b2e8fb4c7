"""The bench: peer velocity conversion against exact geometry, and a smoke run."""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest

from companion.bench import main
from companion.bench.peers import velocity_from_pairs
from companion.bench.report import metrics
from companion.bench.traces import LineTrace, PeerTrace, ScenarioRun
from companion.vision.camera import CameraModel, CameraParams, rotation_rpy

SCENARIOS = ("clear", "turbid")
nan = math.nan


def _pairs(camera: CameraModel, v_body, w_body, depth: float, dt: float):
    """Pixels of seabed points before/after the camera moves by v dt and turns by w dt."""
    rng = np.random.default_rng(1)
    px = rng.uniform((40, 40), (600, 440), size=(200, 2))
    pts_cam = np.column_stack((camera.normalize(px) * depth, np.full(len(px), depth)))
    R_bc = camera.R_body_cam
    t_cam = R_bc.T @ np.asarray(v_body, float) * dt
    rot_cam = R_bc.T @ rotation_rpy(*(np.asarray(w_body, float) * dt)) @ R_bc
    moved = (pts_cam - t_cam) @ rot_cam  # point in the new camera frame: R^T (P - t)
    return px, camera.project(moved)


@pytest.mark.parametrize("rates", [(0.0, 0.0, 0.0), (0.05, -0.08, 0.3)])
def test_velocity_from_pairs_recovers_body_velocity(rates):
    camera = CameraModel(CameraParams(distortion=[-0.08, 0.02, 0.0, 0.0, 0.0]))
    v_body, depth, dt = (0.4, -0.15, 0.0), 0.8, 1 / 30
    p0, p1 = _pairs(camera, v_body, rates, depth, dt)
    out = velocity_from_pairs(camera, p0, p1, depth, dt, rates)
    assert out.ok and out.n_points == 200
    assert out.u == pytest.approx(0.4, abs=4e-3)
    assert out.v == pytest.approx(-0.15, abs=4e-3)
    if any(rates):  # without derotation the turn would be read as sway/surge
        raw = velocity_from_pairs(camera, p0, p1, depth, dt, None)
        assert math.hypot(raw.u - 0.4, raw.v + 0.15) > 0.02


def test_metrics_definitions():
    """RMSE over usable frames with an estimate, recall/FP split on line visibility."""
    run = ScenarioRun("x", peers={"dis": PeerTrace([True, True, True, False], [0.1, 0.4, 9.0, 0.0],
                                                   [0.0, 0.0, 9.0, 0.0], 0.2)})
    run.truth.update(t=[0, 1, 2, 3], image_usable=[True, True, False, True],
                     line_visible=[True, False, False, True], line_offset_m=[0.1, nan, nan, 0.2],
                     line_angle_rad=[0.0, nan, nan, 0.1], u=[0.0, 0.3, 0.0, 0.0],
                     v=[0.0] * 4, altitude_m=[1.0] * 4)
    run.ours.update(u=[0.03, 0.3, 5.0, 0.0], v=[0.04, 0.0, 5.0, 0.0], altitude_m=[1.1, 1.0, 5, 1],
                    speed_ok=[True, True, True, False], altitude_ok=[True] * 4,
                    line_ok=[True, True, False, False], line_offset_m=[0.13, 0.0, nan, nan],
                    line_angle_rad=[0.0, 0.0, nan, nan], supervisor_ok=[True, True, False, True])
    run.verdict_usable[:] = [True, True, True, True]
    run.tokens = PeerTrace([False] * 4, [nan] * 4, [nan] * 4, 0.1)
    run.rate = PeerTrace([True, False, True, False], [0.02, nan, 7.0, nan], [0.0, nan, 0.0, nan],
                         0.1)
    run.line_peers["hough"] = LineTrace([True, False, True, True], [0.1, nan, 0.0, 0.24],
                                        [0.02, nan, 0.0, 0.1 - 2 * math.pi], 0.008)
    run.process_s[:] = run.encode_s[:] = [0.01] * 4
    run.stage_seconds = {"line": 0.04}
    m = metrics(run)
    assert m.velocity["ours"].rmse == pytest.approx(math.sqrt(0.05 ** 2 / 2))
    assert m.velocity["ours"].availability == pytest.approx(2 / 3)
    assert m.velocity["dis"].rmse == pytest.approx(0.1)
    assert m.velocity["dis"].fps == pytest.approx(20.0)
    assert math.isnan(m.velocity["tokens"].rmse) and m.velocity["tokens"].availability == 0
    assert m.velocity["rate"].rmse == pytest.approx(0.02)  # frame 2 is not usable
    assert m.altitude_rmse == pytest.approx(0.1 / math.sqrt(3))
    assert m.offset_rmse == pytest.approx(0.03)
    assert m.recall == 0.5 and m.false_positives == 0.5
    assert m.supervisor_agreement == 0.75 and m.usable_agreement == 0.75
    assert m.stage_ms["line"] == pytest.approx(10.0) and m.latency_p50_ms == pytest.approx(20.0)
    hough = m.line_peers["hough"]  # visible frames 0 and 3 both reported; frame 2 is false
    assert hough.offset_rmse == pytest.approx(math.sqrt(0.04 ** 2 / 2))
    assert hough.angle_rmse == pytest.approx(math.sqrt(0.02 ** 2 / 2))  # wrapped
    assert hough.recall == 1.0 and hough.false_positives == 0.5
    assert hough.ms == pytest.approx(2.0)


def _row(table: str, name: str) -> list[str]:
    rows = [line for line in table.splitlines() if line.startswith(f"| {name} |")]
    assert rows, f"no row for {name}"
    return [c.strip() for c in rows[0].strip("|").split("|")]


def test_bench_smoke(tmp_path, capsys):
    out = tmp_path / "plots"
    args = argparse.Namespace(frames=12, scenarios=",".join(SCENARIOS), out=str(out),
                              no_plots=False)
    assert main(args) == 0
    text = capsys.readouterr().out
    accuracy, rest = text.split("## Speed")
    speed, targets = rest.split("## Targets")
    header = [c.strip() for c in accuracy.splitlines()[4].strip("|").split("|")]
    for name in (*SCENARIOS, "all"):
        row = dict(zip(header, _row(accuracy, name), strict=True))
        assert row["frames"] == ("24" if name == "all" else "12")
        for key in ("vel RMSE ours mm/s", "vel RMSE tokens mm/s", "vel RMSE dis mm/s",
                    "vel RMSE phase mm/s", "vel RMSE lk mm/s", "alt RMSE mm", "avail ours %"):
            assert math.isfinite(float(row[key])), (name, key, row[key])
        assert float(row["vel RMSE dis mm/s"]) < 50.0  # the peers work on a good day
        if name == "clear":
            for key in ("offset RMSE hough mm", "angle RMSE hough deg", "line recall hough %",
                        "line FP hough %", "offset RMSE mm", "angle RMSE deg"):
                assert key in row, key
            for key in ("offset RMSE hough mm", "angle RMSE hough deg", "line recall hough %"):
                assert math.isfinite(float(row[key])), (key, row[key])
            assert float(row["offset RMSE hough mm"]) < 30.0  # the line peer works when clear
            assert float(row["line recall hough %"]) >= 50.0
            assert row["line FP hough %"] == "n/a"  # the line is always in view when clear
        timing = [float(c) for c in _row(speed, name)[1:]]
        assert all(math.isfinite(c) and c >= 0 for c in timing), timing
    speed_header = [c.strip() for c in _row(speed, "scenario")]
    i = speed_header.index("ms/frame: line")
    assert speed_header[i + 1] == "ms/frame: line peer hough"  # beside our line stage
    assert targets.count("MET") + targets.count("MISSED") == 3
    for name in (*SCENARIOS, "summary"):
        png = out / f"{name}.png"
        assert png.exists() and png.stat().st_size > 1000
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bench_refuses_unknown_scenario(capsys):
    args = argparse.Namespace(frames=12, scenarios="nowhere", out="x", no_plots=True)
    assert main(args) == 2
    assert "nowhere" in capsys.readouterr().err


def test_bench_camera_only_beats_dis_given_the_true_altitude():
    """``--camera-only``: no attitude for the pipeline nor the peers (DIS keeps the true
    altitude). With the turn solved from the image the fused velocity is below DIS median
    flow's error in clear water (300 frames: 1.6 against 2.8 mm/s; 10.0 before)."""
    from companion.bench.run import run_scenario

    m = metrics(run_scenario("clear", 90, camera_only=True))
    assert m.velocity["ours"].availability > 0.95
    assert m.velocity["ours"].rmse < m.velocity["dis"].rmse


def _scene(camera_only: bool, name: str = "s", roll_pitch: bool = False,
           light_changes: bool = False, ours: float = 0.002, fp: float = 0.0,
           without_line: int = 0, recall: float = 1.0, agreement: float = 1.0):
    from companion.bench.report import Metrics, Velocity

    rmse = {"ours": ours, "tokens": 0.003, "rate": 0.010, "dis": 0.0028, "phase": 0.006,
            "lk": nan}
    return Metrics(
        name=name, n_frames=300, velocity={k: Velocity(v, 1.0, 100.0) for k, v in rmse.items()},
        altitude_rmse=0.001, offset_rmse=0.003, angle_rmse=0.003, recall=recall,
        false_positives=fp, supervisor_agreement=agreement, usable_agreement=1.0,
        stage_ms={}, encode_ms=0.0, latency_p50_ms=1.0, latency_p99_ms=1.0, peak_rss_mb=1.0,
        roll_pitch=roll_pitch, light_changes=light_changes, camera_only=camera_only,
        frames_without_line=without_line)


def test_scene_checks_apply_the_issue_targets_where_they_belong():
    from companion.bench.report import scene_checks, scene_targets

    cam = scene_checks(_scene(True))
    assert cam["fused <= DIS, camera-only"].ok  # 2.0 <= 2.8 mm/s
    assert "pass 2.00 <= 2.80 (DIS)" == cam["fused <= DIS, camera-only"].text
    assert not scene_checks(_scene(True, ours=0.0029))["fused <= DIS, camera-only"].ok
    assert not scene_checks(_scene(True, roll_pitch=True))["fused <= DIS, camera-only"].applies
    att = scene_checks(_scene(False))  # half the best peer (DIS 2.8; LK gave none): 1.4
    assert "fused <= DIS, camera-only" not in att
    half = att["fused <= 1/2 best peer"]
    assert not half.ok and "(dis 2.80)" in half.text
    assert scene_checks(_scene(False, ours=0.0014))["fused <= 1/2 best peer"].ok
    assert att["fused <= best raw"].ok and "(tokens)" in att["fused <= best raw"].text
    assert not scene_checks(_scene(False, ours=0.0031))["fused <= best raw"].ok
    assert not att["supervisor >= 98 %"].applies and not att["line FP <= 0.5 %"].applies
    light = scene_checks(_scene(False, light_changes=True, agreement=0.97))
    assert light["supervisor >= 98 %"].applies and not light["supervisor >= 98 %"].ok
    line = scene_checks(_scene(False, fp=0.006, without_line=170, recall=0.985))
    assert not line["line FP <= 0.5 %"].ok and "of 170" in line["line FP <= 0.5 %"].text
    assert line["line recall >= 98 %"].ok
    assert not scene_checks(_scene(False, recall=nan))["line recall >= 98 %"].ok
    text = scene_targets([_scene(False), _scene(False, "t", ours=0.0014)])
    assert "- fused <= 1/2 best peer: 1 of 2 scenes pass; fail: s" in text
    assert "- supervisor >= 98 %: no scene it applies to" in text
