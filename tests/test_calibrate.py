"""`companion calibrate camera|lasers` against the synthetic calibration sequences' truth.

The commands run in a subprocess, as an integrator runs them; their printed TOML is
parsed and compared with the true camera and laser geometry, and the calibrated lasers
are checked by the altimeter itself on fresh frames of a flat target at 0.60-1.05 m.
"""

from __future__ import annotations

import subprocess
import sys
import tomllib
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from service_harness import mavlogdump

from companion.calibrate.frames import CalibrationError
from companion.calibrate.laser_rays import check_depths, fit_rays, steady_runs
from companion.calibrate.reference import clock_offset
from companion.calibrate.report import section_toml
from companion.sim.calibration import (
    PERTURBED_LASERS,
    TRUE_CAMERA,
    Board,
    Route,
    flat_target_image,
    laser_points,
    write_board_views,
    write_route,
    write_target_sequence,
)
from companion.vision.camera import CameraModel, CameraParams, LaserParams
from companion.vision.laser_triangulation import AltimeterParams, LaserAltimeter
from mavlink_bridge.rangefinder import RangeLog

DISTANCES = [round(float(z), 3) for z in np.linspace(0.60, 0.95, 8)]  # seed 001 section 7
D_ARG = ",".join(f"{z:.3f}" for z in DISTANCES)


def companion(*args: str, cwd: Path | None = None, timeout: float = 600
              ) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "companion", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=cwd)


def message(r: subprocess.CompletedProcess) -> list[str]:
    """stderr without the progress bars (lines redrawn with carriage returns)."""
    lines = r.stderr.replace("\r", "\n").splitlines()
    return [s for s in lines if s.strip() and "] " not in s]


def altitude_fixes(lasers: LaserParams, seed: int = 5) -> list[tuple[float, object]]:
    """(true depth, altimeter fix) with ``lasers`` configured, perturbed rig, 0.60-1.05 m."""
    rng = np.random.default_rng(seed)
    out = []
    for z in np.linspace(0.60, 1.05, 10):
        alt = LaserAltimeter(AltimeterParams(), CameraModel(TRUE_CAMERA), lasers)
        out.append((z, alt.update(flat_target_image(TRUE_CAMERA, PERTURBED_LASERS, z, rng))))
    return out


def altitude_errors(lasers: LaserParams) -> np.ndarray:
    """Altimeter minus truth, every fix from all four spots."""
    fixes = altitude_fixes(lasers)
    assert all(fix.ok and fix.n_spots == 4 for _, fix in fixes)
    return np.array([fix.altitude_m - z for z, fix in fixes])


def in_air_camera() -> CameraParams:
    """The camera's config as an in-water calibration would give it (fx 1.333 x in air)."""
    return replace(TRUE_CAMERA, fx=TRUE_CAMERA.fx * 1.333, fy=TRUE_CAMERA.fy * 1.333)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("calibration")
    (root / "config.toml").write_text(section_toml("camera", TRUE_CAMERA)
                                      + section_toml("lasers", LaserParams()))
    return root


def test_camera_chessboard_folder(data: Path):
    write_board_views(data / "chessboard", TRUE_CAMERA, Board(), n=20, seed=1)
    in_water = data / "in_water.toml"  # fx 1.333 x the board's: the board was filmed in air
    in_water.write_text(section_toml("camera", in_air_camera()))
    r = companion("calibrate", "camera", str(data / "chessboard"), "--board", "9x7",
                  "--square", "0.03", "--out", str(data / "cam.toml"), "--config", str(in_water),
                  cwd=data)
    assert r.returncode == 0, r.stderr
    cam = tomllib.loads(r.stdout)["camera"]
    assert abs(cam["fx"] / TRUE_CAMERA.fx - 1) < 0.003
    assert abs(cam["fy"] / TRUE_CAMERA.fy - 1) < 0.003
    assert abs(cam["cx"] - TRUE_CAMERA.cx) < 1.0
    assert abs(cam["cy"] - TRUE_CAMERA.cy) < 1.0
    assert (cam["width"], cam["height"]) == (640, 480)
    rms = float(r.stdout.split("rms reprojection error ")[1].split()[0])
    assert 0.0 < rms < 0.3
    assert r.stdout.count(" corners\n") == 20  # one residual line per view
    assert (data / "cam.toml").read_text() == r.stdout
    picture = cv2.imread(str(data / "cam.png"))
    assert picture is not None and picture.shape[:2] == (480, 1000)
    assert any("looks like a calibration done in air" in s for s in message(r))
    assert "Traceback" not in r.stderr


def test_camera_charuco_video_picks_sharp_frames(data: Path):
    board = Board(kind="charuco")
    video = write_board_views(data / "charuco", TRUE_CAMERA, board, n=14, seed=2, video=True)
    r = companion("calibrate", "camera", str(video), "--board", "9x7", "--square", "0.03",
                  "--type", "charuco", "--marker", "0.022", "--medium", "air", cwd=data)
    assert r.returncode == 0, r.stderr
    cam = tomllib.loads(r.stdout)["camera"]
    assert abs(cam["fx"] / TRUE_CAMERA.fx - 1) < 0.003
    assert abs(cam["fy"] / TRUE_CAMERA.fy - 1) < 0.003
    assert abs(cam["cx"] - TRUE_CAMERA.cx) < 1.0
    assert abs(cam["cy"] - TRUE_CAMERA.cy) < 1.0
    # Three frames a pose, the middle one sharp: one view per pose, the sharp one.
    views = [int(s.split("frame ")[1].split(":")[0]) for s in r.stdout.splitlines()
             if s.startswith("#   frame ")]
    assert len(views) >= 12 and all(i % 3 == 1 for i in views)
    assert "detecting the board [" in r.stderr  # the progress bar
    assert any("calibrated in air" in s for s in message(r))
    assert (data / "camera_calibration.png").is_file()


def test_lasers_from_distances_recover_perturbed_rays(data: Path):
    target = write_target_sequence(data / "target", TRUE_CAMERA, PERTURBED_LASERS, DISTANCES)
    r = companion("calibrate", "lasers", str(target), "--config", str(data / "config.toml"),
                  "--distances", D_ARG, "--out", str(data / "lasers.toml"))
    assert r.returncode == 0, r.stderr
    lasers = LaserParams(**tomllib.loads(r.stdout)["lasers"])
    assert np.abs(np.subtract(lasers.origins_m, PERTURBED_LASERS.origins_m)).max() < 3e-4
    assert np.abs(np.subtract(lasers.slopes, PERTURBED_LASERS.slopes)).max() < 1e-3
    errs = altitude_errors(lasers)
    assert np.sqrt(np.mean(errs**2)) <= 0.001
    assert r.stdout.count("#   laser ") == 4 and "k = " in r.stdout
    # With the nominal (parallel) rays the same altimeter loses spots or is far off.
    nominal = altitude_fixes(LaserParams())
    assert not any(f.n_spots == 4 and abs(f.altitude_m - z) < 0.01 for z, f in nominal)


def test_lasers_from_a_run_recording(data: Path):
    video = write_target_sequence(data / "played", TRUE_CAMERA, PERTURBED_LASERS, DISTANCES,
                                  frames_per_distance=15, video=True)
    rec = data / "rec"
    r = companion("run", "--config", str(data / "config.toml"), "--source", str(video),
                  "--record", str(rec), "--mavlink", "udpout:127.0.0.1:14989")
    assert r.returncode == 0, r.stderr
    (recording,) = rec.glob("dive-*.avi")
    r = companion("calibrate", "lasers", str(recording), "--config",
                  str(recording.with_suffix(".config.toml")), "--distances", D_ARG)
    assert r.returncode == 0, r.stderr
    errs = altitude_errors(LaserParams(**tomllib.loads(r.stdout)["lasers"]))
    assert np.sqrt(np.mean(errs**2)) <= 0.001


def test_lasers_from_the_rangefinder_route(data: Path):
    route = Route()
    video = write_route(data / "route", TRUE_CAMERA, PERTURBED_LASERS, route)
    tlog = video.with_suffix(".tlog")
    sonar = mavlogdump(tlog, "DISTANCE_SENSOR")
    assert abs(len(sonar) - (route.duration_s + 2) * route.sonar_hz) <= 1
    r = companion("calibrate", "lasers", str(video), "--config", str(data / "config.toml"),
                  "--reference", str(tlog))
    assert r.returncode == 0, r.stderr
    assert f"clock offset {route.clock_t0_s - route.boot_t0_s:.3f} s" in r.stderr
    errs = altitude_errors(LaserParams(**tomllib.loads(r.stdout)["lasers"]))
    assert np.sqrt(np.mean(errs**2)) <= 0.002


@pytest.mark.parametrize("case", ["no_board", "one_distance", "blocked_laser",
                                  "blocked_in_video", "no_tlog", "no_sidecar", "bad_board"])
def test_bad_input_exit_2_one_line(data: Path, case: str):
    cfg = str(data / "config.toml")
    if case in ("no_board", "bad_board"):
        folder = write_target_sequence(data / "plain", TRUE_CAMERA, PERTURBED_LASERS, [0.7], 3)
        args = ["camera", str(folder / "d_00"), "--board", "9x7" if case == "no_board"
                else "9by7", "--square", "0.03"]
        expect = "no chessboard of 9x7 squares found" if case == "no_board" else "COLSxROWS"
    elif case == "one_distance":
        args = ["lasers", str(data), "--config", cfg, "--distances", "0.7"]
        expect = "1 distinct distance"
    elif case == "blocked_laser":
        folder = write_target_sequence(data / "blocked", TRUE_CAMERA, PERTURBED_LASERS,
                                       DISTANCES, 2, blocked=(2,))
        args = ["lasers", str(folder), "--config", cfg, "--distances", D_ARG]
        expect = "3 of 4 laser spots found"
    elif case == "blocked_in_video":
        video = write_target_sequence(data / "blockedv", TRUE_CAMERA, PERTURBED_LASERS,
                                      DISTANCES, 2, blocked=(1,), video=True)
        args = ["lasers", str(video), "--config", cfg, "--distances", D_ARG]
        expect = "no frame shows all 4 laser spots"
    elif case == "no_tlog":
        video = write_target_sequence(data / "tv", TRUE_CAMERA, PERTURBED_LASERS, DISTANCES,
                                      2, video=True)
        args = ["lasers", str(video), "--config", cfg, "--reference", str(data / "none.tlog")]
        expect = "no such tlog"
    else:
        video = write_target_sequence(data / "tv2", TRUE_CAMERA, PERTURBED_LASERS, DISTANCES,
                                      2, video=True)
        tlog = data / "empty.tlog"
        from mavlink_bridge.rangefinder import write_route_tlog

        write_route_tlog(tlog, [(1.0, 0, 0, 0, 0, 0, 0)], [(1.0, 0.8)], 1.8e9)
        args = ["lasers", str(video), "--config", cfg, "--reference", str(tlog)]
        expect = "frames.csv beside it"
    r = companion("calibrate", *args, cwd=data)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    lines = message(r)
    assert len(lines) == 1 and lines[0].startswith("companion: ") and expect in lines[0], lines


# ----------------------------------------------------------------- the pieces alone


def test_fit_rays_exact_on_eq1_and_refuses_few_depths():
    depth = np.array(DISTANCES)
    pts = np.stack([laser_points(PERTURBED_LASERS, z) for z in depth])
    xy = pts[..., :2] / pts[..., 2:3]
    fit = fit_rays(depth, xy, 600.0, 600.0)
    assert np.allclose(fit.origins_m, PERTURBED_LASERS.origins_m, atol=1e-9)
    assert np.allclose(fit.slopes, PERTURBED_LASERS.slopes, atol=1e-9)
    assert fit.residual_px.max() < 1e-6
    for bad in ([0.7], [0.7, 0.8], [0.70, 0.72, 0.74]):
        with pytest.raises(CalibrationError):
            check_depths(np.array(bad), "--distances")


def test_reverse_fit_is_unbiased_by_depth_noise():
    """1 cm noise in the depths: regressing the image on 1/Z would shrink the origins."""
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.6, 1.05, 40000)
    o, a = np.array(PERTURBED_LASERS.origins_m), np.array(PERTURBED_LASERS.slopes)
    xy = a + o / depth[:, None, None] + rng.normal(0, 0.05 / 600, (len(depth), 4, 2))
    noisy = depth + rng.normal(0, 0.01, len(depth))
    plain = fit_rays(noisy, xy, 600.0, 600.0)
    reverse = fit_rays(noisy, xy, 600.0, 600.0, noisy_depth=True)
    err_plain = np.abs(plain.origins_m - o).max()
    err_reverse = np.abs(reverse.origins_m - o).max()
    assert err_reverse < 1e-4 and err_plain > 3e-4


def test_steady_runs_split_where_the_target_moves():
    a, b = np.zeros((4, 2)), np.full((4, 2), 30.0)
    nan = np.full((4, 2), np.nan)
    seq = [a, a + 0.2, a, b + 5, b, b + 0.3, nan, b, b]
    assert steady_runs(seq) == [[0, 1, 2], [4, 5], [7, 8]]


def test_clock_offset_from_the_attitude():
    route = Route()
    b = np.arange(0.0, 70.0, 0.05)
    att = np.column_stack(route.attitude(b)[:3])
    log = RangeLog(b + 100.0, att, b + 100.0, np.ones_like(b), "DISTANCE_SENSOR")
    t = np.arange(5.0, 60.0, 0.1)
    side = np.column_stack(route.attitude(t)[:3])
    assert abs(clock_offset(t + 2000.0, side, log) - 1900.0) < 1e-3
    with pytest.raises(CalibrationError, match="hardly changed"):
        clock_offset(t, np.zeros((len(t), 3)), log)


def test_tlog_reader_skips_the_companions_own_distance_sensor(tmp_path: Path):
    """The companion's laser DISTANCE_SENSOR (component 197) is in the same tlog."""
    from mavlink_bridge.rangefinder import RangeLogError, read_tlog, write_route_tlog

    att = [(b, 0.0, 0.0, 0.1 * b, 0.0, 0.0, 0.1) for b in np.arange(0.0, 5.0, 0.05)]
    sonar = [(b, 0.8 + 0.01 * b) for b in np.arange(0.0, 5.0, 0.1)]
    write_route_tlog(tmp_path / "own.tlog", att, sonar, 1.8e9, component=197)
    with pytest.raises(RangeLogError, match="no downward DISTANCE_SENSOR"):
        read_tlog(tmp_path / "own.tlog", own_component=197)
    write_route_tlog(tmp_path / "ap.tlog", att, sonar, 1.8e9, component=1)
    log = read_tlog(tmp_path / "ap.tlog", own_component=197)
    assert log.kind == "DISTANCE_SENSOR" and len(log.range_m) == len(sonar)
    assert np.allclose(log.range_m, np.round(np.array(sonar)[:, 1] * 100) / 100)
    assert np.allclose(log.range_boot_s, np.array(sonar)[:, 0], atol=1e-3)
