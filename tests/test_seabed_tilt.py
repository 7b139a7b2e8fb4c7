"""The seabed's tilt filtered in the world frame (companion.vision.seabed_tilt)."""

import numpy as np
import pytest

from companion.types import Attitude
from companion.vision.camera import CameraModel, CameraParams
from companion.vision.laser_triangulation import AltimeterParams, LaserAltimeter
from companion.vision.seabed_tilt import (
    ConsecutiveNoise,
    TiltFilter,
    camera_tilt,
    gradient_of,
    world_from_camera,
)

CAM = CameraModel(CameraParams())
DT = 1.0 / 30.0


def _camera_plane(gradient, attitude):
    """The camera-frame plane Z = aX + bY + c of a seabed z = gx x + gy y + d (NED) seen
    from ``attitude``: the points of three NED rays' hits, refitted in the camera frame."""
    R_wc = world_from_camera(attitude, CAM.R_body_cam)
    pts = []
    for ray in ((0.0, 0.0, 1.0), (0.3, 0.1, 1.0), (-0.2, 0.25, 1.0)):
        r = R_wc @ np.array(ray)
        # camera at the origin, seabed at depth 1 below it: z = gx x + gy y + 1
        s = 1.0 / (r[2] - gradient[0] * r[0] - gradient[1] * r[1])
        pts.append(R_wc.T @ (s * r))
    A = np.column_stack((np.array(pts)[:, :2], np.ones(3)))
    return np.linalg.solve(A, np.array(pts)[:, 2])


def test_the_world_gradient_does_not_turn_with_the_vehicle():
    g = np.array([0.12, -0.05])
    for roll, pitch, yaw in ((0.0, 0.0, 0.0), (0.1, -0.08, 1.0), (-0.2, 0.15, -2.5)):
        att = Attitude(0.0, roll, pitch, yaw, 0.0, 0.0, 0.0)
        plane = _camera_plane(g, att)
        R_wc = world_from_camera(att, CAM.R_body_cam)
        assert gradient_of(plane, R_wc) == pytest.approx(g, abs=1e-9)
        assert camera_tilt(g, R_wc) == pytest.approx(tuple(plane[:2]), abs=1e-9)
    # a yaw alone turns the camera-frame tilt but not the world gradient
    a0 = _camera_plane(g, Attitude(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))[:2]
    a1 = _camera_plane(g, Attitude(0.0, 0.0, 0.0, np.pi / 2, 0.0, 0.0, 0.0))[:2]
    assert np.hypot(*(a1 - a0)) > 0.1


def test_the_filter_averages_noisy_planes_and_follows_clean_ones():
    """No setting per camera: the noise is measured from the frames. With the default
    process noise, planes 0.05 off a frame (a compressed video's spots) are averaged to 0.2
    of that; planes 0.002 off (clean video) follow a 0.1 change of gradient (the vehicle
    onto another slope) within 0.01 after half a second, the noisy ones within 0.02 after
    two seconds."""
    q = AltimeterParams().tilt_gradient_noise
    rng = np.random.default_rng(3)
    g, g2 = np.array([0.05, -0.02]), np.array([0.15, -0.02])

    def step(sigma, frames_after):
        f = TiltFilter(q, 30, 1.0)
        before = [f.update(g + sigma * rng.standard_normal(2), k * DT) - g for k in range(150)]
        for k in range(150, 150 + frames_after):
            x = f.update(g2 + sigma * rng.standard_normal(2), k * DT)
        return np.sqrt(np.mean(np.square(before[60:]))), np.abs(x - g2).max(), f

    rms_noisy, after_noisy, _ = step(0.05, 60)
    assert rms_noisy < 0.2 * 0.05
    assert after_noisy < 0.02
    _, after_clean, clean = step(0.002, 15)
    assert after_clean < 0.01
    # frames without a tilt of their own (1-2 spots) get the filtered one for a second
    # after the last measured, then none: the filter restarts
    t_last = 164 * DT
    assert all(clean.predict(t_last + dt) is not None for dt in (0.3, 0.6, 0.9))
    assert clean.predict(t_last + 1.2) is None and clean.x is None


def _tilt_errors(params, n):
    sim = pytest.importorskip("companion.sim")
    scene = sim.SyntheticScene("h264_fast", seed=0)
    alt = LaserAltimeter(params, CameraModel(scene.camera), scene.lasers)
    err = []
    for i in range(n):
        img, truth = scene.render(i)
        fix = alt.update(img, scene.attitude(truth.t), truth.t)
        if fix.ok and fix.tilt_known and i >= 30:
            err.append(fix.slope_rad - truth.slope_rad)
    return np.degrees(err)


def test_h264_spots_tilt_the_plane_less_once_filtered():
    """H.264 at 1 Mbit/s smears the spots (chroma, copied along the motion vectors): one
    frame's plane is ~3.5 degrees off (flat seabed, level vehicle); filtered, a fifth."""
    raw = _tilt_errors(AltimeterParams(filter_tilt=False), 120)
    filtered = _tilt_errors(AltimeterParams(), 120)
    assert len(filtered) >= 80
    rms_raw, rms = np.sqrt(np.mean(raw**2)), np.sqrt(np.mean(filtered**2))
    assert rms_raw > 2.5 and rms < 0.3 * rms_raw


def test_a_young_filter_owns_to_one_measurement_s_noise():
    """Until the noise window has been seen, how far the filtered gradient may be off is
    one measurement's R (the average is not trusted yet); after it, the filter's P, which
    shrinks with the frames averaged, grown by the process noise since the last one."""
    rng = np.random.default_rng(4)
    f = TiltFilter(0.01, 30, 1.0)
    assert f.variance(0.0) == np.inf
    for k in range(29):
        f.update(0.05 * rng.standard_normal(2), k * DT)
    assert f.variance(28 * DT) == f.R
    f.update(0.05 * rng.standard_normal(2), 29 * DT)
    young, settled = f.R, f.variance(29 * DT)
    assert settled < 0.2 * young
    assert f.variance(29 * DT + 0.5) == pytest.approx(settled + 0.01**2 * 0.5)


def test_consecutive_noise_is_the_variance_of_white_noise_and_restarts_after_a_gap():
    rng = np.random.default_rng(6)
    noise = ConsecutiveNoise(30)
    assert noise.update(np.array([0.1, -0.2])) is None  # one measurement: no change yet
    for _ in range(600):
        R = noise.update(np.array([0.1, -0.2]) + 0.02 * rng.standard_normal(2))
    assert R == pytest.approx(0.02**2, rel=0.25)
    noise.forget_last()  # a jump across a gap is not noise
    assert noise.update(np.array([5.0, 5.0])) == R


def test_without_the_attitude_a_frame_s_plane_owns_to_its_tilt_noise():
    """Camera-only there is no tilt filter: the heave's a u + b v takes one frame's plane,
    whose H.264 noise (the bed is flat, the camera level) its variance now carries (it was
    0). Consecutive changes see the codec's fast part: a third of the truth here."""
    sim = pytest.importorskip("companion.sim")
    scene = sim.SyntheticScene("h264_fast", seed=0)
    alt = LaserAltimeter(AltimeterParams(), CameraModel(scene.camera), scene.lasers)
    reported, actual = [], []
    for i in range(120):
        img, truth = scene.render(i)
        fix = alt.update(img, None, truth.t)
        if i == 0:
            assert fix.tilt_var == np.inf  # one plane: no noise measured yet
        if fix.ok and fix.tilt_known and i >= 30:
            reported.append(fix.tilt_var)
            actual.append(0.5 * (fix.plane[0] ** 2 + fix.plane[1] ** 2))
    assert len(reported) >= 80
    assert 0.2 < np.mean(reported) / np.mean(actual) < 2.0
