"""The follow trial's figures on hand-made tracks (no SITL needed)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.sim.sitl_world import Anchor
from companion.sim.world_file import WORLDS
from companion.sitl_trials.follow import REACQUIRE_S, murk_figures, track_figures
from companion.sitl_trials.harness import TrialResult

YAW0 = math.radians(20.0)


def rows_along(lateral_m: float, past_end_m: float, step: float = 0.05) -> list[dict]:
    """A vehicle on the default world's line, ``lateral_m`` to its starboard, heading
    along it, running ``past_end_m`` beyond the end."""
    line = WORLDS["default"].line(Anchor(0.0, 0.0, YAW0))
    xi = np.arange(1.0, line.length_m + past_end_m, step)
    pts = line.points(np.minimum(xi, line.length_m), lateral_m)
    _, t = line._segment(np.minimum(xi, line.length_m))
    end_t = t[-1]
    pts[xi > line.length_m] += (xi[xi > line.length_m] - line.length_m)[:, None] * end_t
    return [dict(time_s=0.1 * k, north_m=p[0], east_m=p[1], yaw_rad=math.atan2(d[1], d[0]),
                 vn_mps=0.3 * d[0], ve_mps=0.3 * d[1], in_cloud=0.0)
            for k, (p, d) in enumerate(zip(pts, t, strict=True))]


def test_a_track_2_cm_off_the_line_stopping_30_cm_past_its_end():
    result = TrialResult("t")
    track_figures(rows_along(0.02, 0.3), "default", YAW0, result)
    fig = {f.label: f.value for f in result.figures}
    assert fig["truth cross-track RMS"] == pytest.approx(2.0, abs=0.05)
    assert fig["truth cross-track max"] == pytest.approx(2.0, abs=0.05)
    assert fig["heading error RMS on the straights"] == pytest.approx(0.0, abs=1e-6)
    assert fig["stop past the line's end"] == pytest.approx(0.3, abs=0.06)
    assert fig["distance along the line short of its end"] == 0.0
    assert result.ok


def test_a_track_that_stops_short_fails():
    result = TrialResult("t")
    track_figures(rows_along(0.0, 0.0)[:200], "default", YAW0, result)
    assert not result.ok


def test_murk_figures_need_a_hold_in_the_cloud_and_a_resume_after_it():
    rows = rows_along(0.0, 0.3)
    for r in rows[100:150]:
        r["in_cloud"] = 1.0
    for r in rows[118:150]:
        r["vn_mps"] = r["ve_mps"] = 0.0  # stopped 1.8 s into the cloud
    c0, c1 = rows[100]["time_s"], rows[149]["time_s"]
    good, bad = TrialResult("good"), TrialResult("bad")
    track = track_figures(rows, "default", YAW0, TrialResult("track"))
    murk_figures(rows, [(c0 + 0.05, "follow: hold (image unusable)"),
                        (c1 + 0.2, "follow: resumed (line in view)")], track, good)
    murk_figures(rows, [(c0 + 0.05, "follow: hold (image unusable)")], track, bad)
    assert good.ok and not bad.ok
    crept = [dict(r, vn_mps=0.05) if r["in_cloud"] else r for r in rows]  # never stopped
    never = TrialResult("never")
    murk_figures(crept, [(c0 + 0.05, "follow: hold (image unusable)"),
                         (c1 + 0.2, "follow: resumed (line in view)")], track, never)
    assert not never.ok


def test_blind_drift_in_a_cloud_is_noted_not_counted_against_the_track():
    """12 cm off the line in the cloud and while the EKF re-acquires: the track figures
    (2 cm elsewhere) pass, the note names the 12 cm."""
    rows = rows_along(0.02, 0.3)
    off = rows_along(0.12, 0.3)
    for k in range(100, 150):
        rows[k] = dict(off[k], in_cloud=1.0)
    for k in range(150, 150 + int(REACQUIRE_S / 0.1)):
        rows[k] = off[k]
    result = TrialResult("t")
    track = track_figures(rows, "default", YAW0, result)
    assert result.ok
    assert {f.label: f.value for f in result.figures}["truth cross-track max"] == \
        pytest.approx(2.0, abs=0.05)
    murk_figures(rows, [], track, result)
    assert any("cross-track max there 12.0 cm" in n for n in result.notes)
