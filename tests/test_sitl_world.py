"""The closed-loop world: anchoring, SIM_STATE → pose, the default line (hand-computed)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion.config import load_config
from companion.sim.sitl_scene import SitlScene
from companion.sim.sitl_world import LOCATION_SCALING_FACTOR, Anchor, sim_pose
from companion.sim.world_file import WORLDS
from companion.types import SimState
from mavlink_bridge import messages

LAT0, LON0 = -35.0, 149.0


def state(dlat_e7=0.0, dlon_e7=0.0, alt=-2.0, roll=0.0, pitch=0.0, yaw=0.0, vn=0.0, ve=0.0,
          vd=0.0, t=100.0) -> SimState:
    return SimState(t, LAT0 + dlat_e7 * 1e-7, LON0 + dlon_e7 * 1e-7, alt, roll, pitch, yaw,
                    vn, ve, vd, 0.01, 0.02, 0.03)


def test_north_east_from_lat_lon_as_ardupilot():
    a = Anchor.at(state(yaw=0.3))
    assert a.heading_rad == 0.3
    n, e = a.north_east(LAT0 + 100e-7, LON0 + 100e-7)
    assert n == pytest.approx(100 * 0.011131884502145034, abs=1e-9)  # 1.113 m
    # east scaled by cos(mean latitude): 1.1132 * cos(34.999995°) = 0.91187 m
    assert e == pytest.approx(1.1131884502145034 * math.cos(math.radians(34.999995)), abs=1e-7)
    n, e = a.north_east(LAT0, LON0 - 100e-7)
    assert (n, e) == (0.0, pytest.approx(-0.911869, abs=1e-5))


def test_pose_depth_altitude_and_extrapolation():
    world = WORLDS["default"]
    a = Anchor.at(state())
    p = sim_pose(state(dlat_e7=100, alt=-2.0), a, world.seabed(a))
    assert p.north == pytest.approx(1.1131884502, abs=1e-9)
    assert p.depth == 2.0
    assert p.pose.altitude_m == pytest.approx(1.0)  # bed 3.0 m below the surface
    # 0.1 s after the SIM_STATE at 0.3 m/s north and 0.1 m/s down
    p = sim_pose(state(alt=-2.0, vn=0.3, vd=0.1), a, world.seabed(a), t=100.1)
    assert p.north == pytest.approx(0.03)
    assert p.depth == pytest.approx(2.01)
    assert p.pose.altitude_m == pytest.approx(0.99)
    assert list(p.pqr) == [0.01, 0.02, 0.03]


def test_altitude_over_the_slope():
    world = WORLDS["slope"]  # deepens 10° along the anchor heading
    a = Anchor.at(state(yaw=math.radians(90)))
    p = sim_pose(state(dlon_e7=1000, alt=-2.0), a, world.seabed(a))
    east = 1000 * LOCATION_SCALING_FACTOR * math.cos(math.radians(LAT0))
    assert p.east == pytest.approx(east, rel=1e-6)  # 9.12 m east, downhill
    assert p.pose.altitude_m == pytest.approx(1.0 + math.tan(math.radians(10)) * east, rel=1e-6)
    p = sim_pose(state(dlat_e7=1000, alt=-2.0), a, world.seabed(a))  # across: level
    assert p.pose.altitude_m == pytest.approx(1.0)


@pytest.mark.parametrize(("yaw_deg", "pitch_deg", "vel", "uvw"), [
    (90, 0, (0.0, 0.3, 0.0), (0.3, 0.0, 0.0)),  # heading east, moving east: surge
    (90, 0, (0.3, 0.0, 0.0), (0.0, -0.3, 0.0)),  # moving north = to port
    (0, 0, (0.0, 0.0, 0.2), (0.0, 0.0, 0.2)),  # sinking
    # nose 10° up moving level north: u = 0.3 cos 10°, w = +0.3 sin 10° (below the nose)
    (0, 10, (0.3, 0.0, 0.0), (0.3 * math.cos(math.radians(10)), 0.0,
                              0.3 * math.sin(math.radians(10)))),
])
def test_body_velocity(yaw_deg, pitch_deg, vel, uvw):
    a = Anchor.at(state())
    s = state(yaw=math.radians(yaw_deg), pitch=math.radians(pitch_deg), vn=vel[0], ve=vel[1],
              vd=vel[2])
    np.testing.assert_allclose(sim_pose(s, a, WORLDS["default"].seabed(a)).uvw, uvw, atol=1e-12)


def test_default_line_and_cloud():
    a = Anchor.at(state(yaw=math.radians(90)))
    line = WORLDS["default"].line(a)
    # 1 m behind the anchor (west), 11 m east, then 30° to starboard (heading 120°) 10 m
    np.testing.assert_allclose(line.vertices, [(0, -1), (0, 10), (-5, 10 + 5 * math.sqrt(3))],
                               atol=1e-12)
    assert line.length_m == pytest.approx(21.0)
    q, t = line.nearest(np.array([0.5, 3.0]))
    np.testing.assert_allclose(q, (0.0, 3.0), atol=1e-12)
    np.testing.assert_allclose(t, (0.0, 1.0), atol=1e-12)
    np.testing.assert_allclose(line.points(np.array([30.0]))[0], line.vertices[-1])  # ends
    murk = WORLDS["murk"]
    assert murk.in_cloud(a, 0.0, 10.0) and not murk.in_cloud(a, 0.0, 8.0)
    assert not WORLDS["default"].in_cloud(a, 0.0, 10.0)


def test_scene_truth_of_the_line():
    cfg = load_config(None)
    a = Anchor.at(state(yaw=math.radians(90)))
    scene = SitlScene(WORLDS["murk"], a, cfg.camera, cfg.lasers)
    seabed = WORLDS["murk"].seabed(a)
    # 0.2 m north of the line, facing east: the line lies 0.2 m to starboard
    north = 0.2 / LOCATION_SCALING_FACTOR
    image, truth = scene.render_pose(0, sim_pose(state(dlat_e7=north, yaw=math.radians(90)),
                                                 a, seabed))
    assert image.shape == (cfg.camera.height, cfg.camera.width, 3)
    assert truth.line_visible and truth.image_usable
    assert truth.line_offset_m == pytest.approx(0.2, abs=1e-6)
    assert truth.line_angle_rad == pytest.approx(0.0, abs=1e-9)
    # the rope (dark) crosses the image's right half, 0.2 m * 600 px/m right of centre
    col = int(cfg.camera.cx + 0.2 * cfg.camera.fx)
    rope = np.median(image[:, col - 2:col + 3].mean(axis=(1, 2)))  # bands are white
    assert rope < 0.5 * np.median(image[:, : col - 40].mean(axis=(1, 2)))
    dlon = 10.0 / (LOCATION_SCALING_FACTOR * math.cos(math.radians(LAT0)))
    _, truth = scene.render_pose(1, sim_pose(state(dlon_e7=dlon, yaw=math.radians(90)), a,
                                             seabed))
    assert not truth.image_usable  # in the sediment cloud


def test_sim_state_message_to_si():
    lat, lon = -35.3632621, 149.1652374
    msg = mavlink2.MAVLink_sim_state_message(
        1, 0, 0, 0, 0.1, -0.2, 1.5, 0, 0, -9.8, 0.01, 0.02, 0.03, lat * 1e7, lon * 1e7, -2.5,
        0, 0, 0.3, -0.1, 0.05, int(round(lat * 1e7)), int(round(lon * 1e7)))
    msg = mavlink2.MAVLink(None).decode(bytearray(msg.pack(mavlink2.MAVLink(None))))
    s = messages.sim_state(msg, 7.0)
    assert (s.lat_deg, s.lon_deg) == (pytest.approx(lat, abs=1e-9), pytest.approx(lon, abs=1e-9))
    assert (s.alt_m, s.vn, s.ve, s.vd) == pytest.approx((-2.5, 0.3, -0.1, 0.05))
    assert (s.roll, s.pitch, s.yaw, s.r, s.t) == pytest.approx((0.1, -0.2, 1.5, 0.03, 7.0))


def test_quantised_lat_lon_do_not_shake_the_camera():
    from companion.sim.sitl_world import PositionSmoother

    sm = PositionSmoother(tau_s=2.0)
    t = np.arange(0.0, 20.0, 1 / 15)
    true = 0.3 * t
    step = 100 * LOCATION_SCALING_FACTOR * 1e-2  # 1e-7° of latitude = 1.1 cm
    got = np.array([sm.update(tk, (np.round(x / step) * step, 0.0, 2.0), (0.3, 0.0, 0.0))[0]
                    for tk, x in zip(t, true, strict=True)])
    raw_speed = np.diff(np.round(true / step) * step) * 15
    speed = np.diff(got) * 15
    assert raw_speed.std() > 0.05  # what rendering the raw positions would show
    assert speed.std() < 0.005 and abs(speed.mean() - 0.3) < 0.002
    assert np.abs(got - true).max() < 0.012  # and stays on the reported track


def test_a_passing_cloud_clears_five_seconds_after_entry():
    from companion.sim.sitl_world import Anchor as _Anchor
    w, a, entered = WORLDS["murk_passing"], _Anchor(0.0, 0.0, 0.0), {}
    assert not w.murky(a, 9.0, 0.0, 0.0, entered)
    assert w.murky(a, 9.5, 0.0, 1.0, entered)  # entered at t = 1 s
    assert w.murky(a, 9.6, 0.0, 5.9, entered)
    assert not w.murky(a, 9.6, 0.0, 6.0, entered)  # cleared, though still inside
    assert WORLDS["murk"].murky(a, 9.6, 0.0, 100.0, {})  # the stationary patch stays



def test_the_fast_frame_is_the_renderers_frame_but_for_its_noise():
    """SitlScene's frame (light kept per 5 mm of altitude, noise from a bank) differs from
    render.py's for the same pose as two of render.py's noise draws differ."""
    from companion.sim.render import SyntheticScene

    cfg = load_config(None)
    a = Anchor.at(state(yaw=math.radians(90)))
    scene = SitlScene(WORLDS["default"], a, cfg.camera, cfg.lasers)
    seabed = WORLDS["default"].seabed(a)
    north = 0.1 / LOCATION_SCALING_FACTOR
    for i, alt in enumerate((-2.0, -1.77, -1.55)):  # 1.0, 1.23 (two levels), 1.45 m up
        pose = sim_pose(state(dlat_e7=north, alt=alt, roll=0.05, pitch=-0.03,
                              yaw=math.radians(80)), a, seabed)
        fast, truth = scene.render_pose(i, pose)
        assert truth.line_visible
        slow = [SyntheticScene._camera_image(scene, j)[0].astype(np.float32)
                for j in (i, i + 100)]
        for d in (fast - slow[0], slow[1] - slow[0]):
            assert abs(d.mean()) < 0.01  # DN
            assert np.abs(cv2.blur(d, (15, 15))).mean() < 0.11  # nothing but noise
            assert 1.8 < d.std() < 1.9  # two draws of 1.5 DN (0.5 + I/256)
