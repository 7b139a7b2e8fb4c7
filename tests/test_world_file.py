"""World files (issue 33 item 3): the TOML format, its one-line errors, the built-in worlds
as they were, and the arcs' geometry against the exact circle."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.sim.sitl_world import (
    ARC_SAGITTA_M,
    Anchor,
    Cloud,
    Crossing,
    Parallel,
    PolylinePath,
    Straight,
    Track,
    Turn,
    place,
)
from companion.sim.world_file import WORLDS, WorldFileError, load_world

GOOD = """
name = "site"
description = "a site"

[seabed]
depth_m = 4.5
slope_deg = -3.0
texture = "gravel"

[line]
start_m = [-0.5, 0.25]
heading_deg = 10.0
rope_width_m = 0.05
path = [
    { straight_m = 2.0 },
    { turn_deg = 45.0, radius_m = 3.0 },
    { turn_deg = -20.0 },
    { straight_m = 1.5 },
]
buried = [[1.0, 1.4], [3.0, 3.2]]

[[lines]]
pattern = "plain"
parallel = { offset_m = -0.5, from_m = 0.0, to_m = 3.0 }

[[lines]]
crossing = { at_m = 1.5, angle_deg = -60.0, length_m = 2.0 }

[[lines]]
start_m = [2.0, -1.0]
heading_deg = 90.0
path = [{ straight_m = 2.0 }]

[[clutter]]
crossing = { at_m = 2.5, angle_deg = 15.0, length_m = 1.0 }
width_m = 0.02
shade = 0.5
soft_m = 0.004

[[clouds]]
start_m = 3.0
end_m = 4.0
lasts_s = 2.0
"""


def write(tmp_path: Path, text: str, name: str = "w.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_a_good_file(tmp_path):
    w = load_world(write(tmp_path, GOOD))
    assert (w.name, w.description, w.seabed_depth_m, w.slope_deg, w.texture) == (
        "site", "a site", 4.5, -3.0, "gravel")
    assert w.track == Track((Straight(2.0), Turn(45.0, 3.0), Turn(-20.0), Straight(1.5)),
                            (-0.5, 0.25), 10.0)
    assert w.buried == ((1.0, 1.4), (3.0, 3.2)) and w.rope_width_m == 0.05
    assert [x.patterned for x in w.lines] == [False, True, True]
    assert w.lines[0].where == Parallel(-0.5, 0.0, 3.0)
    assert w.lines[1].where == Crossing(1.5, -60.0, 2.0)
    assert w.lines[2].where == Track((Straight(2.0),), (2.0, -1.0), 90.0)
    assert (w.clutter[0].width_m, w.clutter[0].shade, w.clutter[0].soft_m) == (0.02, 0.5, 0.004)
    assert w.clouds == (Cloud(3.0, 4.0, 2.0),)
    a = Anchor(0.0, 0.0, math.radians(30.0))
    line = w.line(a)
    # starts 0.5 m behind and 0.25 m to starboard of the anchor, heading 40° true
    np.testing.assert_allclose(line.vertices[0], (-0.5 * math.cos(a.heading_rad)
                                                  - 0.25 * math.sin(a.heading_rad),
                                                  -0.5 * math.sin(a.heading_rad)
                                                  + 0.25 * math.cos(a.heading_rad)))
    assert line.length_m == pytest.approx(2.0 + 3.0 * math.radians(45.0) + 1.5, abs=1e-4)
    t = line.tangent(line.length_m - 0.1)  # 40 + 45 - 20 = 65° true at the end
    assert math.degrees(math.atan2(t[1], t[0])) == pytest.approx(65.0, abs=1e-9)
    assert len(w.features(a)) == 1 + 3 + 1  # clutter, extra lines, ours
    # without a name, the world is named after its file
    unnamed = GOOD.replace('name = "site"', "")
    assert load_world(write(tmp_path, unnamed, "reef.toml")).name == "reef"
    # without a path, the line is DESIGN.md's
    assert load_world(write(tmp_path, "[seabed]\ndepth_m = 5.0\n")).track == WORLDS[
        "default"].track


@pytest.mark.parametrize(("text", "key", "why"), [
    ("[seabed]\ndepth_m = -1\n", "seabed.depth_m", "must be above 0"),
    ("[seabed]\ndepth_m = 'deep'\n", "seabed.depth_m", "expected a number"),
    ("[seabed]\nslope_deg = 60\n", "seabed.slope_deg", "within [-45, 45]"),
    ("[seabed]\ntexture = 'mud'\n", "seabed.texture", "expected one of sand, gravel"),
    ("[seabed]\ndepht_m = 3\n", "seabed.depht_m", "unknown key"),
    ("colour = 'red'\n", "colour", "unknown key"),
    ("[line]\npath = [{ straight_m = 0 }]\n", "line.path[0].straight_m", "above 0"),
    ("[line]\npath = [{ straight_m = 2, turn_deg = 3 }]\n", "line.path[0]", "a piece is"),
    ("[line]\npath = [{ turn_deg = 30 }]\n", "line.path", "at least one straight"),
    ("[line]\npath = []\n", "line.path", "at least one straight"),
    ("[line]\npath = [{ straight_m = 2 }, { turn_deg = 90, radius_m = -1 }]\n",
     "line.path[1].radius_m", "at least 0"),
    ("[line]\npath = [{ straight_m = 2 }, { turn_deg = 200 }]\n", "line.path[1].turn_deg",
     "within [-180, 180]"),
    ("[line]\npath = [{ straight_m = 2 }, { turn_deg = 9, radus_m = 2 }]\n",
     "line.path[1].radus_m", "unknown key"),
    ("[line]\npath = 'straight'\n", "line.path", "expected a list of tables"),
    ("[line]\nstart_m = [1]\n", "line.start_m", "expected two numbers"),
    ("[line]\nburied = [[2.0, 1.0]]\n", "line.buried[0]", "from < to"),
    ("[line]\nburied = 3\n", "line.buried", "expected a list"),
    ("[[lines]]\npattern = 'stripes'\ncrossing = { at_m = 1, angle_deg = 45, length_m = 2 }\n",
     "lines[0].pattern", "expected one of bands, plain"),
    ("[[lines]]\npattern = 'plain'\n", "lines[0]", "give one of crossing"),
    ("[[lines]]\ncrossing = { at_m = 1, angle_deg = 45 }\n", "lines[0].crossing.length_m",
     "missing"),
    ("[[lines]]\nparallel = { offset_m = 0.5, from_m = 3, to_m = 1 }\n",
     "lines[0].parallel.to_m", "above from_m"),
    ("[[lines]]\nparallel = { offset_m = 0.5, from_m = 3, to_m = 25 }\n",
     "lines[0].parallel.to_m", "within [0, 21]"),  # the default line is 21 m long
    ("[[lines]]\ncrossing = { at_m = 30, angle_deg = 45, length_m = 2 }\n",
     "lines[0].crossing.at_m", "within [0, 21]"),
    ("[[clutter]]\nshade = 2\ncrossing = { at_m = 1, angle_deg = 45, length_m = 2 }\n",
     "clutter[0].shade", "within [0, 1]"),
    ("[[clouds]]\nstart_m = 5\nend_m = 4\n", "clouds[0].end_m", "above start_m"),
    ("[[clouds]]\nstart_m = true\nend_m = 4\n", "clouds[0].start_m", "expected a number"),
    ("seabed = 3\n", "seabed", "expected a table"),
    ("[line\n", "", "not TOML"),
])
def test_a_wrong_value_is_one_line_naming_the_file_and_key(tmp_path, text, key, why):
    path = write(tmp_path, text)
    with pytest.raises(WorldFileError) as e:
        load_world(path)
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith(f"{path}: {key}") and why in msg, msg


def test_the_builtin_worlds_are_todays():
    """The default line as sitl_world.py computed it before the files, to the bit, at any
    anchor heading; the other three worlds' fields as they were."""
    for heading in (0.0, 0.3, math.radians(90.0), -2.0):
        h = heading
        a = np.array([-math.cos(h), -math.sin(h)])
        b = a + 11.0 * np.array([math.cos(h), math.sin(h)])
        h2 = h + math.radians(30.0)
        c = b + 10.0 * np.array([math.cos(h2), math.sin(h2)])
        old = PolylinePath(tuple(tuple(map(float, p)) for p in (a, b, c)))
        for name in ("default", "slope", "murk", "murk_passing"):
            assert WORLDS[name].line(Anchor(0.0, 0.0, heading)) == old
    d = WORLDS["default"]
    assert (d.seabed_depth_m, d.slope_deg, d.clouds, d.buried, d.lines, d.clutter,
            d.texture) == (3.0, 0.0, (), (), (), (), "sand")
    assert d.description == "flat seabed 3.0 m below the surface, the line with its 30° bend"
    assert WORLDS["slope"].slope_deg == 10.0 and WORLDS["slope"].clouds == ()
    assert WORLDS["murk"].clouds == (Cloud(9.25, 10.75),)
    assert WORLDS["murk_passing"].clouds == (Cloud(9.25, 10.75, lasts_s=5.0),)


def test_arcs_follow_the_exact_circle():
    """An S of two 2 m arcs: points of the exact arcs lie on the path (eta < 0.05 mm) at
    xi = their arc length (to 0.1 mm); each chord's sagitta stays under ARC_SAGITTA_M."""
    w = WORLDS["s_curve"]
    a = Anchor(0.0, 0.0, 0.4)
    line = w.line(a)
    r = 2.0
    start = np.array(line.vertices[0])
    u = np.array([math.cos(0.4), math.sin(0.4)])  # along the first straight
    right = np.array([-u[1], u[0]])  # starboard
    p1 = start + 3.0 * u
    c1 = p1 + r * right  # the first arc turns to starboard about c1
    phi = np.linspace(0.0, math.pi / 2, 37)
    for k, f in enumerate(phi):
        q = c1 - r * (math.cos(f) * right - math.sin(f) * u)
        xi, eta = line.to_path(q)
        assert abs(eta) < 5e-5 and xi == pytest.approx(3.0 + r * f, abs=1e-4), k
    # the second arc (to port) starts at the first's end, heading 90° to starboard
    p2 = c1 + r * u
    c2 = p2 + r * u  # its centre: to port of the heading there (along ``right``)
    for f in phi[1:]:
        q = c2 - r * (math.cos(f) * u - math.sin(f) * right)
        xi, eta = line.to_path(q)
        assert abs(eta) < 5e-5 and xi == pytest.approx(3.0 + r * (math.pi / 2 + f), abs=1e-4)
    v = np.asarray(line.vertices)
    mids = 0.5 * (v[1:] + v[:-1])
    on_arc1 = [m for m in mids if np.linalg.norm(m - c1) < r and np.dot(m - p1, u) > 0
               and np.dot(m - c1, right) < 0]
    assert len(on_arc1) > 20
    sag = max(r - float(np.linalg.norm(m - c1)) for m in on_arc1)
    assert 0.0 < sag < ARC_SAGITTA_M
    assert line.length_m == pytest.approx(6.0 + 2 * math.pi, abs=2e-4)


def test_placed_lines():
    """A crossing is centred on our line at at_m, turned by angle_deg; a parallel runs
    offset_m beside it."""
    line = WORLDS["default"].line(Anchor(0.0, 0.0, 0.0))
    x = place(Crossing(6.0, 45.0, 4.0), line, Anchor(0.0, 0.0, 0.0))
    np.testing.assert_allclose(0.5 * np.add(*np.asarray(x.vertices)), (5.0, 0.0), atol=1e-12)
    d = np.subtract(x.vertices[1], x.vertices[0])
    assert math.degrees(math.atan2(d[1], d[0])) == pytest.approx(45.0)
    p = place(Parallel(0.5, 0.0, 12.0), line, Anchor(0.0, 0.0, 0.0))
    assert p.to_path(np.array([3.0, 0.5]))[1] == pytest.approx(0.0, abs=1e-12)
    assert line.to_path(np.array(p.vertices[100]))[1] == pytest.approx(0.5)


def test_run_with_a_bad_world_file_is_one_line_and_exit_2(tmp_path):
    bad = write(tmp_path, "[line]\npath = [{ straight_m = -2 }]\n", "bad.toml")
    r = subprocess.run([sys.executable, "-m", "companion", "run", "--source", f"sitl:{bad}"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        f"companion: {bad}: line.path[0].straight_m: must be above 0, got -2"]
    r = subprocess.run([sys.executable, "-m", "companion", "run", "--source", "sitl:nowhere"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "unknown world; known: clutter, corner90" in r.stderr
