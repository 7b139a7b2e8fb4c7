"""The synthetic scene: determinism, truth against what the image shows, dataset files."""

from __future__ import annotations

import csv
import dataclasses
import tomllib

import cv2
import numpy as np
import pytest

from companion.sim import SCENARIOS, Scenario, SyntheticScene, Truth, write_dataset
from companion.sim.trajectory import Trajectory
from companion.sim.world import LinePath
from companion.vision.camera import CameraModel, rotation_rpy


def _straight(offset_m: float, yaw_rad: float, altitude_m: float = 0.8) -> Scenario:
    """A straight line, the vehicle held beside it at a fixed heading and altitude."""
    return dataclasses.replace(
        SCENARIOS["clear"],
        path=LinePath(amplitudes_m=(0.0,), wavelengths_m=(1.0,), phases_rad=(0.0,)),
        trajectory=Trajectory(sway_amp_m=0.0, sway_bias_m=offset_m, yaw_amp_rad=0.0,
                              yaw_bias_rad=yaw_rad, altitude_m=altitude_m, altitude_amp_m=0.0),
    )


def _rope_columns(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per image row, the centre of the longest run of dark (rope) pixels; only rows whose
    run has the rope's full width (not cut by a white band's slanted edge)."""
    dark = image[..., 1] < 60
    rows, cols, lengths = [], [], []
    for y in range(0, image.shape[0], 4):
        edges = np.flatnonzero(np.diff(np.concatenate(([0], dark[y].astype(int), [0]))))
        if len(edges) == 0:
            continue
        starts, ends = edges[::2], edges[1::2]
        k = np.argmax(ends - starts)
        if ends[k] - starts[k] >= 10:
            rows.append(y)
            cols.append((starts[k] + ends[k] - 1) / 2)
            lengths.append(ends[k] - starts[k])
    full = np.abs(np.array(lengths) - np.median(lengths)) <= 0.1 * np.median(lengths)
    return np.array(rows, float)[full], np.array(cols, float)[full]


def test_same_seed_identical_different_seed_differs():
    a, ta = SyntheticScene("clear", seed=0).render(7)
    b, tb = SyntheticScene("clear", seed=0).render(7)
    c, _ = SyntheticScene("clear", seed=1).render(7)
    assert a.shape == (480, 640, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b) and ta == tb
    assert np.mean(np.abs(a.astype(int) - c)) > 5


@pytest.mark.parametrize("offset, yaw_deg", [(0.12, 0.0), (-0.12, 0.0), (0.0, 10.0),
                                             (0.05, -12.0)])
def test_line_truth_matches_image(offset, yaw_deg):
    """Vehicle to starboard of the line (positive sway) -> the line lies to port (negative
    offset) and appears left of centre; yawed to starboard -> negative angle."""
    scene = SyntheticScene(_straight(offset, np.radians(yaw_deg)), seed=0)
    image, truth = scene.render(0)
    assert truth.line_visible
    assert truth.line_offset_m == pytest.approx(-offset, abs=1e-9)
    assert truth.line_angle_rad == pytest.approx(-np.radians(yaw_deg), abs=1e-9)
    rows, cols = _rope_columns(image)
    slope, x_centre = np.polyfit(rows - scene.camera.cy, cols, 1)
    fx, h = scene.camera.fx, truth.altitude_m
    # Body y = camera x; the line at lateral distance d/cos(a) on the row through the
    # centre; toward the top of the image (the bow) it moves by tan(a) per pixel.
    expected_x = scene.camera.cx + fx * truth.line_offset_m / np.cos(truth.line_angle_rad) / h
    assert x_centre == pytest.approx(expected_x, abs=1.5)
    assert -slope == pytest.approx(np.tan(truth.line_angle_rad), abs=0.01)


def test_distorted_render_matches_the_camera_model():
    """Slope scenario (10 deg seabed, barrel distortion): the rope's centreline projected
    with CameraModel.project lies on the dark rope pixels of the rendered image."""
    scene = SyntheticScene("slope", seed=0)
    model = CameraModel(scene.camera)
    for index in (0, 150):
        image, truth = scene.render(index)
        pose = scene.motion.pose(truth.t)
        xi = np.arange(-3.0, 6.0, 0.002)
        xy = scene.scenario.path.points(xi)
        ned = np.column_stack((xy, scene.scenario.seabed.z(xy[:, 0], xy[:, 1])))
        cam = scene.to_camera(pose, ned)
        px = model.project(cam[cam[:, 2] > 0])
        rows, cols = _rope_columns(image)
        inside = (px[:, 1] > 0) & (px[:, 1] < 479) & (px[:, 0] > 0) & (px[:, 0] < 639)
        order = np.argsort(px[inside, 1])
        expected = np.interp(rows, px[inside, 1][order], px[inside, 0][order])
        assert np.median(np.abs(cols - expected)) < 1.0
        assert np.percentile(np.abs(cols - expected), 90) < 2.0


def _spot_centroid(image: np.ndarray, x: float, y: float, r: int = 7) -> tuple[float, float]:
    """Centroid of the red excess (R - 0.3 G: the seabed's red follows its green) above 40 %
    of its peak, around (x, y)."""
    xi, yi = int(round(x)), int(round(y))
    win = image[yi - r : yi + r + 1, xi - r : xi + r + 1].astype(float)
    excess = win[..., 2] - 0.3 * win[..., 1]
    w = np.clip(excess - 0.4 * excess.max(), 0, None)
    ys, xs = np.mgrid[yi - r : yi + r + 1, xi - r : xi + r + 1]
    return float((w * xs).sum() / w.sum()), float((w * ys).sum() / w.sum())


@pytest.mark.parametrize("name", ["clear", "slope", "wobble"])
def test_laser_spots_where_rays_meet_the_seabed(name):
    scene = SyntheticScene(name, seed=0)
    model = CameraModel(scene.camera)
    for index in (0, 40):
        image, truth = scene.render(index)
        pose = scene.motion.pose(truth.t)
        pts = scene.laser_points(pose)
        # Independent check of the intersection: each point is on its ray and on the plane.
        ned = pts @ (rotation_rpy(truth.roll, truth.pitch, truth.yaw) @ model.R_body_cam).T
        ned += pose.position
        seabed = scene.scenario.seabed
        assert np.allclose(ned[:, 2], seabed.z(ned[:, 0], ned[:, 1]), atol=1e-9)
        for (x0, y0), (ax, ay), p in zip(scene.lasers.origins_m, scene.lasers.slopes, pts,
                                         strict=True):
            assert np.allclose(p[:2], (x0 + ax * p[2], y0 + ay * p[2]), atol=1e-12)
        if name == "clear":  # level vehicle over a level seabed: Z is the altitude
            assert np.allclose(pts[:, 2], truth.altitude_m)
        px = model.project(pts)
        assert np.allclose(scene.laser_pixels(index), px)
        red = image[..., 2].astype(int)
        for x, y in px:
            cx, cy = _spot_centroid(image, x, y)
            assert abs(cx - x) < 0.5 and abs(cy - y) < 0.5
            assert red[int(round(y)), int(round(x))] > np.median(red) + 100
        # The spots stand out in red: the seabed's red channel is dark.
        assert np.median(red) < 80


def test_velocity_and_rates_match_finite_differences_of_the_pose():
    for name in ("clear", "wobble", "slope"):
        scene = SyntheticScene(name, seed=0)
        tr = [scene.truth(i) for i in range(0, 61)]
        dt = 1.0 / scene.fps
        pos = np.array([(t.north_m, t.east_m, t.down_m) for t in tr])
        for i in range(1, 60, 7):
            vel_ned = (pos[i + 1] - pos[i - 1]) / (2 * dt)
            R = rotation_rpy(tr[i].roll, tr[i].pitch, tr[i].yaw)
            assert np.allclose(R @ (tr[i].u, tr[i].v, tr[i].w), vel_ned, atol=3e-3)
            # Euler rates from the body rates (Fossen's T(phi, theta)).
            phi, th = tr[i].roll, tr[i].pitch
            dpsi = np.angle(np.exp(1j * (tr[i + 1].yaw - tr[i - 1].yaw))) / (2 * dt)
            dphi = (tr[i + 1].roll - tr[i - 1].roll) / (2 * dt)
            expected_dpsi = (tr[i].q * np.sin(phi) + tr[i].r * np.cos(phi)) / np.cos(th)
            expected_dphi = tr[i].p + np.tan(th) * (tr[i].q * np.sin(phi)
                                                    + tr[i].r * np.cos(phi))
            assert dpsi == pytest.approx(expected_dpsi, abs=3e-3)
            assert dphi == pytest.approx(expected_dphi, abs=3e-3)
        att = scene.attitude(tr[30].t)
        assert (att.roll, att.pitch, att.yaw, att.r) == pytest.approx(
            (tr[30].roll, tr[30].pitch, tr[30].yaw, tr[30].r))


def test_clear_scenario_ranges():
    scene = SyntheticScene("clear", seed=0)
    tr = [scene.truth(i) for i in range(0, scene.n_frames, 3)]
    h = np.array([t.altitude_m for t in tr])
    off = np.array([t.line_offset_m for t in tr])
    ang = np.array([t.line_angle_rad for t in tr])
    speed = np.array([np.hypot(t.u, t.v) for t in tr])
    assert all(t.line_visible for t in tr)
    assert 0.59 < h.min() and h.max() < 1.01
    assert 0.05 < np.abs(off).max() < 0.15
    assert np.radians(8) < np.abs(ang).max() < np.radians(20)
    assert 0.15 < speed.min() and speed.max() < 0.45


def test_murk_frames_not_usable():
    scene = SyntheticScene("murk", seed=0)
    for start, end, kind in scene.scenario.perturbations.murk:
        image, truth = scene.render((start + end) // 2)
        assert not truth.image_usable and not truth.line_visible, kind
        assert np.isnan(truth.line_offset_m)
        assert image.reshape(-1, 3).std(0).max() < 8, kind
    image, truth = scene.render(0)
    assert truth.image_usable and truth.line_visible


def test_line_loss_has_invisible_stretches():
    scene = SyntheticScene("line_loss", seed=0)
    visible = np.array([scene.truth(i).line_visible for i in range(scene.n_frames)])
    assert 0.2 < 1 - visible.mean() < 0.45
    changes = np.flatnonzero(np.diff(visible.astype(int)))
    assert len(changes) == 4  # two stretches off the line
    lost = int(np.flatnonzero(~visible)[len(np.flatnonzero(~visible)) // 4])
    image, truth = scene.render(lost)
    assert np.isnan(truth.line_offset_m)
    assert (image[..., 1] < 60).mean() < 0.01  # no rope in view


def test_every_scenario_renders():
    for name, sc in SCENARIOS.items():
        scene = SyntheticScene(name, seed=0)
        assert scene.n_frames == sc.n_frames and scene.fps == 30.0
        image, truth = scene.render(100)
        assert image.shape == (480, 640, 3) and image.dtype == np.uint8
        assert isinstance(truth, Truth) and truth.index == 100
        assert truth.t == pytest.approx(100 / 30)
    assert SyntheticScene("slope").truth(0).slope_rad == pytest.approx(np.radians(10))


def test_write_dataset_reads_back(tmp_path):
    scene = SyntheticScene("slope", seed=3)
    out = write_dataset(scene, tmp_path / "ds", n_frames=4)
    cap = cv2.VideoCapture(str(out / "video.avi"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 4
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(30.0)
    ok, first = cap.read()
    assert ok and np.array_equal(first, scene.render(0)[0])  # lossless
    cap.release()
    cfg = tomllib.loads((out / "config.toml").read_text())
    cam, las = cfg["camera"], cfg["lasers"]
    for key in ("width", "height", "fps", "fx", "fy", "cx", "cy", "distortion"):
        assert key in cam
    assert cam["distortion"] == scene.camera.distortion and cam["width"] == 640
    assert las["origins_m"] == scene.lasers.origins_m and las["slopes"] == scene.lasers.slopes
    with open(out / "truth.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 4
    assert list(rows[0]) == [f.name for f in dataclasses.fields(Truth)]
    assert float(rows[2]["altitude_m"]) == pytest.approx(scene.truth(2).altitude_m)
    assert rows[1]["image_usable"] == "1"


def test_marine_snow_and_mjpeg():
    """snow_mjpeg: bright particles that drift across the view unlike the seabed, and the
    frame through a JPEG encoder (blocking artefacts: PSNR 30-45 dB against the same frame
    uncompressed)."""
    snowy = SCENARIOS["snow_mjpeg"]
    plain = dataclasses.replace(snowy, perturbations=dataclasses.replace(
        snowy.perturbations, marine_snow=0, jpeg_quality=0))
    raw = dataclasses.replace(snowy, perturbations=dataclasses.replace(
        snowy.perturbations, jpeg_quality=0))
    a, _ = SyntheticScene(plain, seed=0).render(5)
    b, _ = SyntheticScene(raw, seed=0).render(5)
    c, _ = SyntheticScene(snowy, seed=0).render(5)
    brighter = (b.astype(int) - a).max(axis=2) > 30
    assert 0.01 < brighter.mean() < 0.2  # the particles cover a few % of the view
    mse = np.mean((c.astype(float) - b) ** 2)
    assert 30 < 10 * np.log10(255**2 / mse) < 45
    b2, _ = SyntheticScene(raw, seed=0).render(15)
    moved = (b2.astype(int) - SyntheticScene(plain, seed=0).render(15)[0]).max(axis=2) > 30
    assert (moved & brighter).mean() < 0.5 * brighter.mean()  # drifted away in 10 frames


@pytest.mark.parametrize("motion", [(0.965, 6.143), (1.0, 6.0), (-5.5, 0.3), (3.3, -2.2)])
def test_motion_blur_spreads_without_moving_the_content(motion):
    """The blur is a line over the exposure's motion centred on the pixel: its centroid
    stays put (a cv2.line kernel's jumped 0.43 px at the first motion here) and its
    spread along the motion is that of a uniform segment, length^2 / 12, plus the
    bilinear spreading's (about 1/6 px^2)."""
    from companion.sim import perturb
    img = np.zeros((41, 41), np.float32)
    img[20, 20] = 1.0
    out = perturb.motion_blur(img, np.array(motion))
    yy, xx = np.mgrid[:41, :41]
    d = np.array(motion)
    along = ((xx - 20) * d[0] + (yy - 20) * d[1]) / np.hypot(*d)
    assert out.sum() == pytest.approx(1.0, rel=1e-5)
    assert abs((out * xx).sum() - 20) < 1e-4 and abs((out * yy).sum() - 20) < 1e-4
    assert (out * along**2).sum() == pytest.approx(np.hypot(*d) ** 2 / 12 + 1 / 6, rel=0.15)
