"""The second family of scenes (issue 15): each new perturbation measured against its truth."""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util

import cv2
import numpy as np
import pytest

from companion.bench import main as bench_main
from companion.cli import main as cli_main
from companion.sim import SCENARIOS, SyntheticScene
from companion.sim.scenarios import MissingExtra
from companion.sim.seabeds import PHOTO_TEXEL_M, SAND_BGR, photo_albedo, photo_path, seabed
from companion.sim.texture import seabed_texture
from companion.sim.trajectory import Trajectory

FAMILY_2 = {name: sc for name, sc in SCENARIOS.items() if sc.family == 2}


def _still(name: str, altitude_m: float = 0.8, **perturbations) -> SyntheticScene:
    """Scene ``name`` with the vehicle on the line at a fixed heading and altitude."""
    sc = SCENARIOS[name]
    return SyntheticScene(dataclasses.replace(
        sc, trajectory=Trajectory(sway_amp_m=0.0, yaw_amp_rad=0.0, altitude_m=altitude_m,
                                  altitude_amp_m=0.0),
        perturbations=dataclasses.replace(sc.perturbations, **perturbations)))


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(255.0**2 / np.mean((a.astype(float) - b) ** 2)))


def test_the_family_covers_the_issue():
    """8-12 scenes of 300 frames, own lines and trajectories, the targets' marks set."""
    first = [sc for sc in SCENARIOS.values() if sc.family == 1]
    assert 8 <= len(FAMILY_2) <= 12
    assert all(sc.n_frames == 300 for sc in FAMILY_2.values())
    for sc in FAMILY_2.values():
        assert all(sc.trajectory != f.trajectory and sc.path != f.path for f in first), sc.name
    assert [n for n, sc in FAMILY_2.items() if sc.roll_pitch] == ["swell"]
    assert [n for n, sc in FAMILY_2.items() if sc.light_changes] == ["lamp_flicker"]
    textures = {sc.texture for sc in FAMILY_2.values()}
    assert {f"photo:{k}" for k in PHOTO_TEXEL_M} | {"fine_sand"} <= textures
    pt = [sc.perturbations for sc in FAMILY_2.values()]
    assert any(p.h264_kbps for p in pt) and any(p.jpeg_quality for p in pt)
    assert any(p.marine_snow for p in pt) and any(p.hotspot_gain for p in pt)
    assert any(p.noise_sigma >= 8 for p in pt)


@pytest.mark.parametrize("name", sorted(FAMILY_2))
def test_the_truth_velocity_never_jumps(name):
    """Each step is of the acceleration, not of the velocity: between 10 ms samples the
    body velocity changes at most at 1 m/s^2 (manoeuvres and the turns' rotation of it)."""
    motion = SyntheticScene(name).motion
    uv = np.array([motion.rates(x)[0][:2] for x in np.arange(0.0, 10.0, 0.01)])
    assert np.abs(np.diff(uv, axis=0)).max() / 0.01 < 1.0


def test_a_scene_leaves_the_line_for_stretches():
    scene = SyntheticScene("brick_offline")
    visible = np.array([scene.truth(i).line_visible for i in range(0, 300, 3)])
    assert 0.3 < 1 - visible.mean() < 0.6
    assert len(np.flatnonzero(np.diff(visible.astype(int)))) == 4  # two stretches off it


@pytest.mark.parametrize("name", sorted(PHOTO_TEXEL_M))
def test_photographs_tile_without_a_seam(name):
    """Across the tile's wrap (both ways) neighbouring texels differ no more than inside
    the photograph; the photograph tiled as it is shows a seam."""
    grey = cv2.imread(str(photo_path(name)), cv2.IMREAD_GRAYSCALE).astype(float)
    tile = photo_albedo(name)
    assert tile.shape == (1024, 1024, 3) and tile.dtype == np.uint8
    g = cv2.cvtColor(tile, cv2.COLOR_BGR2GRAY).astype(float)
    inside = np.abs(np.diff(grey, axis=1)).mean()
    for t in (g, g.T):
        assert np.abs(t[:, 0] - t[:, -1]).mean() <= inside
        assert np.abs(t[:, 1] - t[:, -1]).mean() < 1.3 * inside  # two texels apart
    raw_seam = max(np.abs(grey[:, 0] - grey[:, -1]).mean(), np.abs(grey[0] - grey[-1]).mean())
    assert raw_seam > 1.5 * inside
    assert np.allclose(tile.reshape(-1, 3).mean(0), SAND_BGR, rtol=0.04)  # sand's tint
    assert g.std() / g.mean() > 0.08  # the photograph's own contrast is kept


def test_photograph_grain_is_a_seabed_seen_from_a_metre():
    """A texel of a photograph covers 1-3 pixels at 0.6-1.2 m; the tile spans >= 1 m."""
    tex = seabed("photo:gravel", 0)
    for altitude in (0.6, 1.2):
        px_per_texel = 600.0 * tex.texel_m / altitude
        assert 0.9 < px_per_texel < 3.0
    assert tex.size * tex.texel_m >= 1.0


def test_fine_sand_has_little_contrast():
    sand = cv2.cvtColor(seabed_texture(0, kind="sand"), cv2.COLOR_BGR2GRAY).astype(float)
    fine = cv2.cvtColor(seabed("fine_sand", 0).full, cv2.COLOR_BGR2GRAY).astype(float)
    assert sand.std() / sand.mean() > 0.2
    assert fine.std() / fine.mean() < 0.06
    assert abs(fine.mean() - sand.mean()) < 2.0
    # In the image: the fine detail (high-pass std) beside the line, against the sand's.
    a, _ = _still("fine_sand", noise_sigma=0.0).render(0)
    b, _ = SyntheticScene(dataclasses.replace(
        _still("fine_sand", noise_sigma=0.0).scenario, texture="sand")).render(0)

    def detail(img):
        g = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32)[:, :200]
        return float((g - cv2.GaussianBlur(g, (0, 0), 6)).std())

    assert detail(a) < 0.3 * detail(b)
    assert detail(a) < 3.0  # grey levels: at the noise of a high-gain camera


def test_lamp_hotspots_saturate_and_move_with_altitude():
    centroids = []
    for z in (0.5, 1.0):
        img, _ = _still("lamp_hotspots", z).render(3)
        off, _ = _still("lamp_hotspots", z, hotspot_gain=0.0).render(3)
        sat = img[..., 1] == 255
        assert not (off[..., 1] == 255).any()
        for ox, oy in SCENARIOS["lamp_hotspots"].perturbations.hotspots_m:
            x, y = int(320 + 600 * ox / z), int(240 + 600 * oy / z)
            assert sat[y - 10 : y + 10, x - 10 : x + 10].mean() > 0.8, (z, ox)
        ys, xs = np.nonzero(sat[:, :320])
        centroids.append(xs.mean())
    moved = centroids[1] - centroids[0]  # f * 0.15 m * (1/0.5 - 1/1.0) = 90 px inward
    assert 70 < moved < 110


def test_high_gain_noise():
    noisy, _ = _still("high_gain").render(4)
    clean, _ = _still("high_gain", noise_sigma=0.0).render(4)
    d = noisy.astype(float) - clean
    assert 7.0 < d.std() < 14.0  # 10 DN at mid-grey, signal dependent


def test_h264_at_camera_bit_rates():
    """The stream at 1.5 Mbit/s: frames changed by a bounded amount, PSNR in the band of
    x264 at that rate, the bit rate met; a lower bit rate costs PSNR; render(i) out of
    order equals render(i) in order (the group is re-encoded from its keyframe)."""
    gop = 10
    coded = _still("grass_h264", h264_gop=gop)
    raw = _still("grass_h264", h264_kbps=0)
    low = _still("grass_h264", h264_gop=gop, h264_kbps=400)
    frames = [coded.render(i)[0] for i in range(2 * gop)]
    psnr = [_psnr(f, raw.render(i)[0]) for i, f in enumerate(frames)]
    assert all(26.0 < p < 42.0 for p in psnr), psnr  # a detailed weed bed: ~29-31 dB
    kbps = coded._h264.bytes_out * 8 / 1000 / (len(frames) / coded.fps)
    assert 0.7 * 1500 < kbps < 1.3 * 1500
    low_psnr = [_psnr(low.render(i)[0], raw.render(i)[0]) for i in range(gop)]
    assert np.mean(low_psnr) < np.mean(psnr[:gop]) - 1.5
    fresh = _still("grass_h264", h264_gop=gop)
    assert np.array_equal(fresh.render(gop + 3)[0], frames[gop + 3])
    assert np.array_equal(fresh.render(gop + 7)[0], frames[gop + 7])  # skipped 4 frames
    assert np.array_equal(fresh.render(2)[0], frames[2])  # backwards: from keyframe 0


def test_abrupt_manoeuvres_step_the_acceleration():
    """Surge and sway accelerations reach 0.6 m/s^2 within a frame of their step; the
    turn's yaw rate reaches 20 deg/s."""
    scene = SyntheticScene("abrupt")
    fps = scene.fps
    vel = np.array([scene.motion.rates(i / fps)[0][:2] for i in range(30, 33)])
    surge_acc = np.diff(np.hypot(vel[:, 0], vel[:, 1])) * fps  # step at t = 1.0 s (frame 30)
    assert np.all(np.abs(surge_acc - 0.6) < 0.03), surge_acc
    path = scene.scenario.path
    eta = [path.to_path(scene.motion.pose(i / fps).position[:2])[1] for i in range(58, 63)]
    sway_acc = np.diff(eta, 2) * fps**2  # frames 59-61; the lateral step at frame 60
    assert abs(sway_acc[0]) < 0.05 and 0.5 < sway_acc[2] < 0.7, sway_acc
    r = [scene.truth(i).r for i in (40, 60, 90)]
    assert np.allclose(np.degrees(r[1:]), 20.0, atol=1.5) and abs(np.degrees(r[0])) < 2.0


def _without(monkeypatch, module: str) -> None:
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == module else real(name, *a))


def test_without_the_extra_one_line_names_it(monkeypatch, capsys, tmp_path):
    _without(monkeypatch, "av")
    with pytest.raises(MissingExtra, match=r"\[scenes\]"):
        SyntheticScene("grass_h264")
    assert cli_main(["simulate", "--scenario", "photo_gravel", "--out", str(tmp_path)]) == 2
    args = argparse.Namespace(frames=12, scenarios="", family="2", out="x", no_plots=True)
    assert bench_main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all("pip install 'rov-vision-companion[scenes]'" in e for e in err)
    SyntheticScene("clear")  # the first family needs nothing more


def test_simulate_writes_a_family_two_scene(tmp_path):
    assert cli_main(["simulate", "--scenario", "abrupt", "--out", str(tmp_path),
                     "--frames", "3"]) == 0
    cap = cv2.VideoCapture(str(tmp_path / "video.avi"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 3
    cap.release()
