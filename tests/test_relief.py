"""Seabeds with relief (issue 32): the ray cast against geometry, the truth, the spots."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from companion.sim import SCENARIOS, SyntheticScene
from companion.sim.relief import Relief
from companion.sim.relief_scene import ReliefScene, make_scene, mean_plane_depth

RELIEF = [name for name, sc in SCENARIOS.items() if sc.family == 3]


def test_the_family_covers_the_issue():
    """Boulders of 5-20 cm, ripples 2-5 cm with a 10 cm step, a fast run over rocks, a
    changing slope; the flat scenes keep render.py's renderer."""
    assert 3 <= len(RELIEF) <= 5
    reliefs = [SCENARIOS[n].relief for n in RELIEF]
    assert any(r.boulders_per_m2 > 0 and r.boulder_diameter_m == (0.05, 0.20) for r in reliefs)
    assert any(0.02 <= r.ripple_height_m <= 0.05 and r.step_height_m == 0.10 for r in reliefs)
    assert any(SCENARIOS[n].trajectory.surge_mps >= 1.0 and SCENARIOS[n].relief.boulders_per_m2
               for n in RELIEF)
    assert any(r.slope_change_rad > 0 for r in reliefs)
    assert type(make_scene("clear")) is SyntheticScene
    assert isinstance(make_scene(RELIEF[0]), ReliefScene)


def test_a_flat_height_field_renders_the_plane_scene():
    """No relief: the ray cast gives render.py's frame (remap vs warpPerspective round
    a few sample positions apart), same truth."""
    flat = ReliefScene(dataclasses.replace(SCENARIOS["slope"], relief=Relief()))
    plane = SyntheticScene("slope")
    for i in (0, 140):
        (a, ta), (b, tb) = flat.render(i), plane.render(i)
        d = np.abs(a.astype(int) - b)
        assert d.max() <= 3 and d.mean() < 0.01
        assert ta.altitude_m == pytest.approx(tb.altitude_m, abs=1e-9)
        np.testing.assert_allclose(flat.laser_pixels(i), plane.laser_pixels(i), atol=1e-6)


def test_every_pixel_sees_the_bed_point_its_ray_meets():
    """A boulder's point seen at a pixel lies on the bed and projects back to that pixel;
    the plane would put it elsewhere."""
    scene = make_scene("relief_fast_rocks")
    pose = scene.motion.pose(2.0)
    rx, ry, _, _ = scene._cast(pose)
    x, y = pose.position[0] + rx, pose.position[1] + ry
    u = scene.relief.sample(x, y)[0]
    rows, cols = np.nonzero(u > 0.03)  # on boulders, 3 cm up or more
    assert len(rows) > 1000
    pick = np.linspace(0, len(rows) - 1, 200).astype(int)
    r, c = rows[pick], cols[pick]
    xy = np.column_stack((x[r, c], y[r, c])).astype(float)
    on_bed = scene._seabed_3d(xy)
    px = scene.model.project(scene.to_camera(pose, on_bed))
    np.testing.assert_allclose(px, np.column_stack((c, r)), atol=0.05)
    flat = np.column_stack((xy, scene.scenario.seabed.z(xy[:, 0], xy[:, 1])))
    moved = scene.model.project(scene.to_camera(pose, flat)) - np.column_stack((c, r))
    assert np.median(np.hypot(*moved.T)) > 1.0


def _polygon_mean(scene: ReliefScene, pose) -> float:
    """The bed's least-squares plane over the spots' quadrilateral, by uniform points in
    it (another way than the scene's Jacobian-weighted grid), below the camera."""
    R_nc = scene.R_cam_ned(pose).T
    quad = (pose.position + scene.laser_points(pose) @ R_nc.T)[:, :2]
    rng = np.random.default_rng(0)
    lo, hi = quad.min(0), quad.max(0)
    pts = rng.uniform(lo, hi, (400_000, 2))
    inside = np.ones(len(pts), bool)
    e0, e1 = quad[1] - quad[0], quad[2] - quad[1]
    turn = np.sign(e0[0] * e1[1] - e0[1] * e1[0])
    for a, b in zip(quad, np.roll(quad, -1, 0), strict=True):
        cross = (b[0] - a[0]) * (pts[:, 1] - a[1]) - (b[1] - a[1]) * (pts[:, 0] - a[0])
        inside &= cross * turn >= 0
    pts = pts[inside]
    return mean_plane_depth(pts - pose.position[:2], scene.bed_depth(pts[:, 0], pts[:, 1]),
                            np.ones(len(pts)))


@pytest.mark.parametrize("name", ["relief_boulders", "relief_ripples_step",
                                  "relief_slope_change"])
def test_the_truth_is_the_mean_bed_under_the_lasers(name):
    """Altitude = camera to the bed's mean plane over the spots' quadrilateral (to
    0.3 mm), which on a tilted flat bed is the plane (the flat scenes' truth) even with
    roll and pitch; nadir = camera to the bed right below."""
    scene = make_scene(name)
    gaps = []
    for i in range(0, 300, 37):
        tr = scene.truth(i)
        pose = scene.motion.pose(tr.t)
        z = pose.position[2]
        assert tr.altitude_m == pytest.approx(_polygon_mean(scene, pose) - z, abs=3e-4)
        below = scene.bed_depth(pose.position[:1], pose.position[1:2])[0]
        assert tr.nadir_m == pytest.approx(below - z, abs=1e-9)
        gaps.append(abs(tr.altitude_m - tr.nadir_m))
    assert max(gaps) > 0.002  # the relief matters under the lasers


def test_on_a_flat_bed_the_truth_is_the_plane_scene_s():
    sc = dataclasses.replace(SCENARIOS["slope"], relief=Relief(),
                             trajectory=SCENARIOS["wobble"].trajectory)
    flat, plane = ReliefScene(sc), SyntheticScene(sc)
    for i in range(0, 300, 50):
        assert flat.truth(i).altitude_m == pytest.approx(plane.truth(i).altitude_m, abs=1e-9)


def test_a_laser_spot_on_a_boulder_is_drawn_at_its_true_pixel():
    """Where a laser ray meets a boulder (2 cm above the plane or more), the spot drawn
    (the frame less the same frame without lasers) is centred on the ray's pixel (to
    0.1 px), 1 px or more from where the plane would put it."""
    scene = make_scene("relief_boulders")
    dark = make_scene("relief_boulders")
    dark._add_lasers = lambda *args: None
    found = 0
    for i in range(0, 300, 3):
        pose = scene.motion.pose(i / scene.fps)
        pts = scene.laser_points(pose)
        R_nc = scene.R_cam_ned(pose).T
        ned = pose.position + pts @ R_nc.T
        up = scene.scenario.seabed.z(ned[:, 0], ned[:, 1]) - ned[:, 2]
        hits = np.flatnonzero(up > 0.02)
        if not len(hits):
            continue
        np.testing.assert_allclose(scene.bed_depth(ned[:, 0], ned[:, 1]), ned[:, 2], atol=1e-6)
        spot = scene.render(i)[0][..., 2].astype(float) - dark.render(i)[0][..., 2]
        true_px = scene.laser_pixels(i)
        for j in hits:
            x, y = np.round(true_px[j]).astype(int)
            win = np.clip(spot[y - 6:y + 7, x - 6:x + 7], 0, None)
            m = cv2.moments(win.astype(np.float32))
            centre = (x - 6 + m["m10"] / m["m00"], y - 6 + m["m01"] / m["m00"])
            assert np.hypot(*(np.array(centre) - true_px[j])) < 0.1
            on_plane = SyntheticScene.laser_points(scene, pose)[j]
            assert np.hypot(*(scene.model.project(on_plane[None])[0] - true_px[j])) > 1.0
            found += 1
        if found >= 3:
            break
    assert found >= 3


def test_a_spot_on_a_boulder_of_a_steep_bed_is_the_one_left_out():
    """On a 25 deg bed the four depths spread by 7 cm: the median rule would drop a good
    spot (the deepest) and keep the one 4 cm up a boulder; the last plane tells them
    apart, and the plane through the other three is the bed's."""
    from companion.config import load_config
    from companion.vision.camera import CameraModel, LaserParams
    from companion.vision.laser_triangulation import LaserAltimeter, fit_plane, spot_points

    config = load_config(None)
    lasers = LaserParams()
    alt = LaserAltimeter(config.altimeter, CameraModel(config.camera), lasers)
    origins = np.asarray(lasers.origins_m, float)
    bed = np.array([np.tan(np.radians(25.0)), 0.05, 0.8])  # Z = a X + b Y + c
    depth = bed[2] + bed[0] * origins[:, 0] + bed[1] * origins[:, 1]  # parallel rays
    depth[1] -= 0.04  # spot 1 is 4 cm up a boulder
    idx = [0, 1, 2, 3]
    spots3 = spot_points(depth, alt.origins, alt.slopes)
    assert alt._reject_outliers(idx, depth.tolist(), spots3) != idx  # no last plane: one goes
    alt._prior = bed + np.array([0.0, 0.0, 0.01])  # last frame's plane, 1 cm off
    kept = alt._reject_outliers(idx, depth.tolist(), spots3)
    assert kept == idx
    points = spot_points(depth, origins, np.zeros((4, 2)))
    odd = alt._odd_spot(kept, points, depth.tolist())
    assert odd == 1
    plane, rms = fit_plane(points[[0, 2, 3]])
    np.testing.assert_allclose(plane, bed, atol=1e-12)


@pytest.mark.parametrize("name", ["relief_boulders", "relief_slope_change"])
def test_the_estimates_hold_on_relief(name):
    """The pipeline over 150 frames of a relief scene, against the defined truth: the
    fused altitude within 5 mm RMS, no frame-to-frame jump of its error above 2 cm, the
    fused velocity at most half the best peer's (the peers given the true mean altitude)."""
    from companion.bench.report import metrics
    from companion.bench.run import run_scenario

    run = run_scenario(name, 150)
    m = metrics(run)
    assert m.altitude_rmse <= 0.005
    err = run.array("ours", "altitude_m") - run.array("truth", "altitude_m")
    ok = run.array("ours", "altitude_ok").astype(bool)
    assert np.abs(np.diff(err[ok])).max() <= 0.02
    best = min(v.rmse for k, v in m.velocity.items() if k not in ("ours", "tokens", "rate"))
    assert m.velocity["ours"].rmse <= 0.5 * best
