"""The estimates on relief (issue 32 item 2): the swept footprint, the anchored scale, the
line on the laser plane."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.types import Attitude
from companion.vision.camera import CameraModel, CameraParams, line_errors
from companion.vision.line_geometry import level_seabed_points
from companion.vision.swept_footprint import SweptFootprint
from companion.vision.token_motion import anchored_scale, translation_system

SPOTS = np.array([[-0.07, -0.07], [0.07, -0.07], [0.07, 0.07], [-0.07, 0.07]])
FPS = 30.0


def ripples(x: np.ndarray) -> np.ndarray:
    """Bed height (m, up) of 20 cm ripples 3 cm crest to trough, crests across x."""
    return 0.015 * np.sin(2 * np.pi * x / 0.2)


def sweep(bed, frames: int, heave, w_error: float = 0.0,
          fp: SweptFootprint | None = None) -> np.ndarray:
    """A camera moving forward at 0.3 m/s over ``bed`` (height along x) while its altitude
    above the bed's mean is ``heave(t)`` (its odometry's heave off by ``w_error``, m/s):
    per frame, the spots' plane's altitude, that plus the footprint's shift, and the true
    area mean altitude over the square."""
    fp = fp or SweptFootprint(window_s=1.0, match_m=0.07)
    out = []
    for i in range(frames):
        t = i / FPS
        x0 = 0.3 * t
        depth = heave(t) - bed(x0 + SPOTS[:, 0])
        hits = np.column_stack((SPOTS, depth))
        A = np.column_stack((np.ones(4), SPOTS))
        c, gx, gy = np.linalg.lstsq(A, depth, rcond=None)[0]
        w = (heave(t) - heave(t - 1 / FPS)) * FPS  # the camera's heave, down positive
        shift = fp.update(t, hits, 0.0, np.array((0.3, 0.0, w_error - w)) if i else None,
                          (c, gx, gy))
        xs = x0 + np.linspace(-0.07, 0.07, 201)
        out.append((c, c + shift, heave(t) - float(bed(xs).mean())))
    return np.array(out)


def test_the_swept_edges_give_the_footprints_mean_over_ripples():
    """Over ripples the four spots read the crests (the spots' plane off by up to 9 mm);
    the profiles the front spots swept, their heave ramp tied at both ends, give the
    square's mean bed to a millimetre while the camera heaves by 4 cm a second."""
    rows = sweep(ripples, 60, lambda t: 0.8 + 0.04 * t + 0.03 * t * t)[30:]
    assert np.sqrt(np.mean((rows[:, 1] - rows[:, 2]) ** 2)) < 0.001
    assert np.sqrt(np.mean((rows[:, 0] - rows[:, 2]) ** 2)) > 0.008  # the spots alone
    fp = SweptFootprint(1.0, 0.07)
    assert fp.update(0.0, np.column_stack((SPOTS, np.full(4, 0.8))), 0.0, None,
                     (0.8, 0.0, 0.0)) == 0.0  # nothing swept yet: no shift


def test_the_ties_register_the_heave_the_odometry_missed():
    """The odometry's heave 3 cm/s off (a token heave biased over a step): where the back
    spots now see what the front ones saw, the ties register every hit, so that a point
    swept 0.7 s ago reads the bed's depth below the camera now to 2 mm (it would be 2 cm
    off), and the footprint's mean holds."""
    heave = lambda t: 0.8 + 0.04 * t  # noqa: E731
    fp = SweptFootprint(window_s=1.0, match_m=0.07)
    rows = sweep(ripples, 45, heave, w_error=0.03, fp=fp)
    t = 44 / FPS
    x_back = -0.07 - 0.3 * 0.7  # a point the back spots hit 0.7 s ago, camera frame
    got = fp.depth_at(np.array([[x_back, -0.07]]), 0.02)[0]
    assert got == pytest.approx(heave(t) - ripples(0.3 * t + x_back), abs=0.002)
    assert np.sqrt(np.mean((rows[30:, 1] - rows[30:, 2]) ** 2)) < 0.0015


def test_a_flat_bed_under_a_heaving_camera_is_not_shifted():
    """On a flat bed the spots' plane is the footprint's: the camera's heave, taken out
    by its rate and the ramp, leaves no shift."""
    rows = sweep(lambda x: 0.0 * x, 60, lambda t: 0.8 + 0.1 * np.sin(2 * t))
    assert np.abs(rows[:, 1] - rows[:, 2]).max() < 2e-4


def test_a_hovering_vehicle_sweeps_nothing():
    fp = SweptFootprint(1.0, 0.07)
    for i in range(30):
        hits = np.column_stack((SPOTS, 0.8 + 0.01 * np.arange(4)))
        shift = fp.update(i / FPS, hits, 0.0, np.zeros(3), (0.8, 0.0, 0.0))
    assert shift == 0.0 and fp.edges == 0


def test_the_anchored_scale_undoes_a_plane_wrong_over_half_the_image():
    """Tokens behind a step lie 10 cm nearer than the plane says: the fit's translation
    is too long by their share; the tokens whose depth is known (on swept bed) measure
    that scale, whatever depth the plane gave the others."""
    rng = np.random.default_rng(3)
    xy = rng.uniform(-0.5, 0.5, (40, 2))
    true_z = np.where(xy[:, 1] > 0, 0.8, 0.9)
    d = np.array([0.01, 0.002, 0.0])  # camera displacement over the frame
    xy_cur = xy + (-d[:2] + xy * d[2]) / true_z[:, None]
    plane_z = np.full(40, 0.9)  # the spots, beyond the step, see the lower bed
    Ab = translation_system(xy, xy_cur + rng.normal(0, 2e-5, xy.shape), plane_z)
    s = np.linalg.lstsq(Ab[:, :, :3].reshape(-1, 3), Ab[:, :, 3].ravel(), rcond=None)[0]
    assert s[0] / d[0] == pytest.approx(1.06, abs=0.01)  # 6 % too fast
    known = np.where(rng.uniform(size=40) < 0.3, true_z, np.nan)
    k, var = anchored_scale(Ab, s, plane_z, np.ones(40), known, 4)
    assert (s / k)[0] == pytest.approx(d[0], rel=0.005)
    assert math.sqrt(var) < 0.005
    assert anchored_scale(Ab, s, plane_z, np.ones(40), np.full(40, np.nan), 4) is None


def test_the_line_is_met_on_the_laser_plane_along_a_slope():
    """A line offset 10 cm across a 12 deg slope, running down it: met with a horizontal
    plane at the altitude its far end is drawn in (an angle); met with the laser plane
    (camera frame ``Z = a X + b Y + c``) it runs straight down the slope."""
    cam = CameraModel(CameraParams())
    g = math.tan(math.radians(12.0))  # depth grows 12 deg forward (body x = camera -y)
    plane = (0.0, -g, 0.8)
    pts_cam = []
    for x_fwd in (-0.3, 0.3):  # body x forward, y starboard 0.1 m (camera x)
        Y = -x_fwd
        pts_cam.append((0.1, Y, plane[2] + plane[1] * Y))
    p = np.array(pts_cam)
    k = cam.params
    und = np.column_stack((k.fx * p[:, 0] / p[:, 2] + k.cx, k.fy * p[:, 1] / p[:, 2] + k.cy))
    level = Attitude(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    off_h, ang_h = line_errors(*level_seabed_points(und, cam, 0.8, level)[:2])
    off_p, ang_p = line_errors(*level_seabed_points(und, cam, 0.8, level, plane)[:2])
    assert abs(ang_p) < 1e-9 and off_p == pytest.approx(0.1, abs=1e-9)
    assert abs(ang_h) > math.radians(1.0)


def test_the_footprint_holds_over_ripples_and_the_step():
    """relief_ripples_step's first 150 frames through the pipeline: the fused altitude
    within 5 mm RMS of the footprint's mean (7.4 mm before, the spots on the crests), no
    frame-to-frame jump of its error above 2 cm as the step comes under the spots."""
    from companion.bench.report import metrics
    from companion.bench.run import run_scenario

    run = run_scenario("relief_ripples_step", 150)
    assert metrics(run).altitude_rmse <= 0.005
    err = run.array("ours", "altitude_m") - run.array("truth", "altitude_m")
    ok = run.array("ours", "altitude_ok").astype(bool)
    assert np.abs(np.diff(err[ok])).max() <= 0.02
