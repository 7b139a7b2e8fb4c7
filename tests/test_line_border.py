"""The rope cut by the frame's border (issue 32 item 4): reported on its axis while at
least a third of the image height of its axis is in view, not reported below that.

The drawn world of tests/test_line.py (a straight patterned rope 4 cm wide, 0.8 m below
an exact camera): the vehicle drifts to starboard until the rope runs along the image's
left edge, its axis leaving the frame part way up, and holds there. Before
companion/vision/rope_cut.py the fit took the inner part of the rope's width for the
rope (25.6 mm / 3.2 deg off with 124 px of the axis in view, and reported).
"""

from __future__ import annotations

import numpy as np
import pytest
from test_line import CAM, World

from companion.vision.line_geometry import LineDetector, LineParams
from companion.vision.rope_cut import axis_in_view, cross_sections, crossing_sine

Z = 0.8  # m
ANGLE = 0.15  # rad: the rope's slant, so that its axis crosses the left edge
OFFSET_TOL_M = 0.002
ANGLE_TOL_DEG = 0.5


def axis_in_view_px(world: World, pos: np.ndarray) -> float:
    """Length of the rope's axis inside the frame, pixels (the truth's "visible": h/3)."""
    p = CAM.params
    t = np.linspace(-2.0, 2.0, 40001)
    pts = world.p0 + t[:, None] * world.d
    x = (pts[:, 1] - pos[1]) * p.fx / Z + p.cx
    y = -(pts[:, 0] - pos[0]) * p.fy / Z + p.cy
    inside = (x >= 0) & (x <= p.width - 1) & (y >= 0) & (y <= p.height - 1)
    q = np.column_stack((x, y))[inside]
    return float(np.hypot(*(q[-1] - q[0]))) if len(q) > 1 else 0.0


@pytest.fixture(scope="module")
def world() -> World:
    return World(angle=ANGLE, lateral=0.0, seed=7)


def drift_to(world: World, east: float):
    """A fresh detector through a drift of 1 cm a frame from 0.30 m to ``east`` m to
    starboard (the rope from mid-image to the left edge), then 4 frames held there (the
    statistical correction of step I settles); the last fix."""
    det = LineDetector(LineParams(), CAM)
    walk = list(np.arange(0.30, east, 0.01)) + [east] * 4
    for k, e in enumerate(walk):
        fix = det.update(world.render(np.array([0.0, e]), Z, seed=k), Z)
    return fix


@pytest.mark.parametrize("east, in_view", [(0.43, 225.0), (0.44, 175.0)])
def test_rope_cut_by_the_border_reported_on_its_axis(world, east, in_view):
    """The axis 225 and 175 px in view (h/3 = 160), the rope's outer edge beyond the
    border for most of it: reported within 2 mm and 0.5 deg (0.1 / 0.7 mm, 0.03 / 0.23
    deg measured; before: 5.2 mm / 1.6 deg, and not reported at 175 px)."""
    pos = np.array([0.0, east])
    assert axis_in_view_px(world, pos) == pytest.approx(in_view, abs=2.0)
    fix = drift_to(world, east)
    offset, angle = world.truth(pos)
    assert fix.ok
    assert abs(fix.offset_m - offset) < OFFSET_TOL_M
    assert np.degrees(abs(fix.angle_rad - angle)) < ANGLE_TOL_DEG


@pytest.mark.parametrize("east, in_view", [(0.445, 150.0), (0.45, 124.0), (0.46, 74.0)])
def test_rope_cut_by_the_border_not_reported(world, east, in_view):
    """150, 124 and 74 px of the axis in view, less than h/3 (160 px), though the inner
    part of the rope's width runs further up the edge: no line."""
    pos = np.array([0.0, east])
    assert axis_in_view_px(world, pos) == pytest.approx(in_view, abs=2.0)
    assert not drift_to(world, east).ok


def test_cross_sections_find_the_axis_beyond_the_border():
    """A dark band 14 px wide on a bright bed, its axis 3.5 px beyond the left border
    (4 px of it in view): the cut section puts the axis there, not at the middle of the
    dark pixels in view (1.5 px inside); a whole band's section at its middle; a band
    twice the width, and a sliver of 2 px at the border, give none. Working-scale
    pixels."""
    grey = np.full((60, 200), 150, np.uint8)
    grey[:, 0:4] = 30  # a band 14 px wide over pixels -10 ... 3: axis at -3.5
    grey[:, 93:107] = 30  # a whole band, axis at x = 99.5
    grey[:, 150:178] = 30  # a band twice the width
    stations = np.array([[6.0, 20.0], [97.0, 20.0], [164.0, 20.0]])
    sec = cross_sections(grey, stations, np.array([1.0, 0.0]), 14.0, 0.6, 8.0, 0.0)
    assert sec.station.tolist() == [0, 1]
    assert sec.cut.tolist() == [True, False]
    assert sec.centre[:, 0] == pytest.approx([-3.5, 99.5], abs=0.3)
    assert sec.centre[:, 1] == pytest.approx([20.0, 20.0])
    grey[:, 0:4] = 150
    grey[:, 0:2] = 30  # 2 px of a band shown: less than a quarter of its width
    sec = cross_sections(grey, stations[:1], np.array([1.0, 0.0]), 14.0, 0.6, 8.0, 0.0)
    assert len(sec.station) == 0


def test_axis_in_view_carried_to_the_border():
    """The axis points in view cover 0-100 px along the line. Towards an exit at 120 px
    with an axis point out of view at 130 px, the stretch ends at the exit; with the next
    point out of view at 110 px, there; with none, at the exit if within the reach (a
    patch's gap), else at the last point. A steep crossing carries, a grazing one not."""
    t_in = np.arange(0.0, 101.0, 6.25)
    assert axis_in_view(t_in, np.array([130.0]), [-50.0, 120.0], [0.0, 0.0]) == (0.0, 120.0)
    assert axis_in_view(t_in, np.array([110.0]), [-50.0, 120.0], [0.0, 0.0]) == (0.0, 110.0)
    assert axis_in_view(t_in, np.empty(0), [-20.0, 120.0], [30.0, 30.0]) == (-20.0, 120.0)
    assert axis_in_view(t_in, np.empty(0), [-50.0, 140.0], [30.0, 30.0]) == (0.0, 100.0)
    d = np.array([np.cos(0.1), np.sin(0.1)])  # 6 deg off the x axis
    assert crossing_sine(np.array([0.0, 200.0]), d, 639.0, 479.0) == pytest.approx(np.cos(0.1))
    assert crossing_sine(np.array([300.0, 0.0]), d, 639.0, 479.0) == pytest.approx(np.sin(0.1))
