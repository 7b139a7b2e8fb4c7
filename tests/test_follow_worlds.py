"""The follow trial's figures on issue 33's worlds, from hand-made tracks (no SITL): the
90° corner's window, the arcs, a gap's re-acquisition and settling, a vehicle that takes
the crossing line; and the trials' --current-from spelling."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.sim.sitl_world import Anchor, place
from companion.sim.world_file import WORLDS
from companion.sitl_trials.__main__ import compass, main
from companion.sitl_trials.follow import track_figures
from companion.sitl_trials.harness import TrialResult

YAW0 = math.radians(-35.0)
ANCHOR = Anchor(0.0, 0.0, YAW0)


def rows_on(path, xi: np.ndarray, lateral_m) -> list[dict]:
    """A vehicle at abscissae ``xi`` of ``path``, ``lateral_m`` (a number or one per
    frame) to starboard, heading along it, the companion seeing the line."""
    lateral = np.broadcast_to(np.asarray(lateral_m, float), xi.shape)
    rows = []
    for k, (x, d) in enumerate(zip(xi, lateral, strict=True)):
        p = path.points(np.array([x]), float(d))[0]
        t = path.tangent(float(np.clip(x, 0.0, path.length_m)))
        rows.append(dict(time_s=0.1 * k, north_m=p[0], east_m=p[1],
                         yaw_rad=math.atan2(t[1], t[0]), vn_mps=0.3 * t[0],
                         ve_mps=0.3 * t[1], in_cloud=0.0, est_line_ok=1.0, line_visible=1.0))
    return rows


def figures(rows, world) -> tuple[dict, TrialResult]:
    result = TrialResult("t")
    track_figures(rows, world, YAW0, result)
    return {f.label: f for f in result.figures}, result


def test_the_90_degree_corner_has_its_own_window():
    line = WORLDS["corner90"].line(ANCHOR)
    xi = np.arange(1.0, line.length_m + 0.3, 0.03)
    lateral = np.where(np.abs(xi - 6.0) < 1.0, 0.12, 0.02)  # 12 cm off near the corner
    fig, result = figures(rows_on(line, xi, lateral), "corner90")
    assert fig["cross-track max at the 90° corner"].value == pytest.approx(12.0, abs=0.05)
    assert fig["cross-track max at the 90° corner"].ok  # ≤ 15 cm there
    assert fig["truth cross-track max"].value == pytest.approx(2.0, abs=0.05)
    lateral = np.where(np.abs(xi - 6.0) < 1.0, 0.16, 0.02)
    fig, result = figures(rows_on(line, xi, lateral), "corner90")
    assert not fig["cross-track max at the 90° corner"].ok and not result.ok
    # a vehicle that holds at the corner has no figure there: NaN, a FAIL
    fig, _ = figures(rows_on(line, np.arange(1.0, 6.1, 0.03), 0.02), "corner90")
    assert math.isnan(fig["cross-track max at the 90° corner"].value)
    assert not fig["cross-track max at the 90° corner"].ok


def test_the_arcs_of_the_s_curve():
    line = WORLDS["s_curve"].line(ANCHOR)
    xi = np.arange(1.0, line.length_m + 0.2, 0.03)
    on_arc = (xi > 3.0) & (xi < 3.0 + 2 * math.pi)
    fig, result = figures(rows_on(line, xi, np.where(on_arc, -0.04, 0.01)), "s_curve")
    assert fig["cross-track RMS on the arcs (R ≥ 2 m)"].value == pytest.approx(4.0, abs=0.05)
    assert fig["cross-track max on the arcs (R ≥ 2 m)"].value == pytest.approx(4.0, abs=0.05)
    assert not fig["cross-track RMS on the arcs (R ≥ 2 m)"].ok and result.figures


@pytest.mark.parametrize(("seen_from", "settle_at", "again", "settle", "ok"), [
    (6.2, 6.5, 0.2, 0.5, True),  # seen 0.2 m after the gap, under 5 cm 0.5 m after it
    (6.5, 6.5, 0.5, 0.5, False),  # seen too late
    (6.2, 7.3, 0.2, 1.3, False),  # settles too late
])
def test_a_gap(seen_from, settle_at, again, settle, ok):
    line = WORLDS["gap_1_0"].line(ANCHOR)  # buried 5.0-6.0 m
    xi = np.arange(1.0, line.length_m + 0.3, 0.01)
    lateral = np.where((xi > 5.0) & (xi <= settle_at), 0.08, 0.02)
    rows = rows_on(line, xi, lateral)
    for r, x in zip(rows, xi, strict=True):
        r["est_line_ok"] = float(not 5.1 <= x < seen_from)
    fig, result = figures(rows, "gap_1_0")
    assert fig["gap 1 (1.0 m): seen again after its end"].value == pytest.approx(again, abs=0.011)
    assert fig["gap 1 (1.0 m): cross-track < 5 cm from"].value == pytest.approx(settle, abs=0.011)
    # the gap and 1 m after it are its own figures, not the track's
    expected_max = 2.0 if settle_at <= 7.0 else 8.0
    assert fig["truth cross-track max"].value == pytest.approx(expected_max, abs=0.05)
    assert result.ok is ok


def test_a_vehicle_that_holds_at_the_gap_fails_it():
    line = WORLDS["gap_0_5"].line(ANCHOR)
    xi = np.concatenate((np.arange(1.0, 5.15, 0.01), np.full(80, 5.15)))
    rows = rows_on(line, xi, 0.01)
    for r, x in zip(rows, xi, strict=True):
        r["est_line_ok"] = float(x < 5.12)
    fig, result = figures(rows, "gap_0_5")
    assert math.isnan(fig["gap 1 (0.5 m): seen again after its end"].value)
    assert not fig["gap 1 (0.5 m): seen again after its end"].ok and not result.ok


def test_taking_the_crossing_line_is_counted():
    w = WORLDS["crossing45"]
    line = w.line(ANCHOR)
    other = place(w.lines[0].where, line, ANCHOR)
    ours = rows_on(line, np.arange(1.0, line.length_m + 0.2, 0.02), 0.01)
    fig, result = figures(ours, w)
    assert fig["frames following extra line 1 (patterned)"].value == 0.0
    assert fig["cross-track max at the 45° crossing"].value == pytest.approx(1.0, abs=0.05)
    assert result.ok
    # on ours to the crossing (6 m), then along the other to its end (2 m on)
    taken = [r for r in ours if r["time_s"] < 2.5] + [
        dict(r, time_s=2.5 + r["time_s"]) for r in rows_on(other, np.arange(2.0, 4.0, 0.02),
                                                            0.0)]
    fig, result = figures(taken, w)
    assert fig["frames following extra line 1 (patterned)"].value > 50
    assert not result.ok


def test_current_directions():
    assert [compass(x) for x in ("N", "e", "S", "W", "45", "-90", "450")] == [
        0.0, 90.0, 180.0, 270.0, 45.0, 270.0, 90.0]
    with pytest.raises(SystemExit) as e:
        main(["--ardusub", "/nowhere", "--trial", "follow", "--current-mps", "0.2",
              "--current-from", "NE"])
    assert e.value.code == 2
    assert main(["--ardusub", "/nowhere", "--trial", "station", "--world", "corner90"]) == 2
    assert main(["--ardusub", "/nowhere", "--trial", "follow", "--world", "atlantis"]) == 2
