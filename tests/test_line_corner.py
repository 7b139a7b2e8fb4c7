"""A corner's new leg is found over the corner, not after it (issue 33, item 3's 90° corner).

SitlScene frames of the built-in worlds along the first leg, at 0.87 m, the trials'
altitude, up to a stop: at the 90° corner the detector gives the new leg while the
vehicle is still short of the vertex (the old leg, half in view, used to stay the fix
until the vehicle had overrun the corner by ~11 cm and lost it); at the start of a
buried stretch, where the line only stops, and at a crossing, no other leg is given.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import load_config
from companion.sim.sitl_scene import SitlScene
from companion.sim.sitl_world import Anchor, SimPose
from companion.sim.trajectory import Pose
from companion.sim.world_file import WORLDS
from companion.types import Attitude
from companion.vision.camera import CameraModel
from companion.vision.line_geometry import LineDetector

YAW = math.radians(-7.0)
ALTITUDE = 0.87


def fixes_along(world: str, along_m: np.ndarray) -> list:
    """The detector's fixes with the camera above ``along_m`` of the line (the anchor 1 m
    along it), heading along the first leg."""
    cfg = load_config(None)
    scene = SitlScene(WORLDS[world], Anchor(0.0, 0.0, YAW), cfg.camera, cfg.lasers)
    det = LineDetector(cfg.line, CameraModel(cfg.camera))
    out = []
    for i, a in enumerate(along_m):
        d = a - 1.0
        pose = Pose(0.05 * i, np.array([d * math.cos(YAW), d * math.sin(YAW), 2.13]),
                    ALTITUDE, 0.0, 0.0, YAW)
        image, _ = scene.render_pose(i, SimPose(pose, np.array([0.1, 0.0, 0.0]),
                                                np.zeros(3)))
        out.append(det.update(image, ALTITUDE, Attitude(0.05 * i, 0.0, 0.0, YAW, 0.0, 0.0,
                                                        0.0)))
    return out


def test_the_new_leg_of_a_90_degree_corner_is_found_short_of_the_vertex():
    along = np.r_[np.arange(5.5, 5.95, 0.01), np.full(10, 5.95)]  # the vertex at 6.0
    fixes = fixes_along("corner90", along)
    assert all(f.ok for f in fixes)
    angle = np.degrees([f.angle_rad for f in fixes])
    first = int(np.argmax(angle > 45.0))
    assert angle[first:] == pytest.approx(90.0, abs=2.0)  # to starboard, and kept
    assert 5.8 <= along[first] <= 5.92  # the old leg's end about a patch period ahead
    assert np.abs(angle[:first]).max() < 1.0 and math.isfinite(fixes[first - 1].end_ahead_m)
    # the new leg, seen across the bow 5-13 cm ahead, and running on out of the frame
    assert 0.05 <= -fixes[first].offset_m <= 0.13
    assert math.isinf(fixes[-1].end_ahead_m)


@pytest.mark.parametrize("world, stop", [("gap_1_0", 4.98), ("crossing45", 6.0)])
def test_where_the_line_only_stops_or_is_crossed_no_other_leg_is_given(world, stop):
    along = np.r_[np.arange(stop - 0.4, stop, 0.01), np.full(10, stop)]
    fixes = fixes_along(world, along)
    ok = [f for f in fixes if f.ok]
    assert len(ok) >= 0.9 * len(fixes)
    assert max(abs(math.degrees(f.angle_rad)) for f in ok) < 2.0
    assert max(abs(f.offset_m) for f in ok) < 0.01
