"""No line where there is none (issue 32, item 4; issue 33, item 2), against ground truth.

The band regularity (step G, added) on profiles drawn here; then the bench's clutter
scenes through the whole pipeline (lasers' altitude, exact attitude): a plain rope, a
crack and a pipe's shadow beside the line with the vehicle drifting over them, dense
gravel with the line out of view — false positives (line reported where the truth has
none in view) and supervisor agreement — and second patterned lines crossing ours at 45
and 90 degrees, where the reported line must stay ours.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from companion.vision.line_geometry import REGULARITY_STATIONS, band_regularity

PERIOD_PX = 60.0


def pattern_profile(periods: int, light: np.ndarray | None = None) -> tuple[np.ndarray,
                                                                           np.ndarray]:
    """Grey levels along the patterned rope: white a third of each period, dark rope."""
    t = PERIOD_PX * (np.arange(periods * REGULARITY_STATIONS) + 0.5) / REGULARITY_STATIONS
    g = np.where((t % PERIOD_PX) < PERIOD_PX / 3, 230.0, 30.0)
    return (g if light is None else g * light), t


def test_band_regularity_of_the_pattern_and_of_chance():
    g, t = pattern_profile(7)
    assert band_regularity(g, t, PERIOD_PX) == pytest.approx(0.684, abs=0.02)  # 0.70 sampled
    # The light falling by half along the stretch, or a caustic cell of 1.5 periods.
    ramp = np.linspace(1.0, 0.5, len(t))
    cells = 1.0 + 0.5 * np.sin(2 * np.pi * t / (1.5 * PERIOD_PX))
    assert band_regularity(*pattern_profile(7, ramp), PERIOD_PX) > 0.6
    assert band_regularity(*pattern_profile(7, cells), PERIOD_PX) > 0.4
    # Stones that line up by chance: grey levels of blobs a third of a period long.
    rng = np.random.default_rng(0)
    chance = [band_regularity(np.repeat(rng.uniform(30, 230, 7 * 3), 4), t, PERIOD_PX)
              for _ in range(200)]
    assert np.percentile(chance, 95) < 0.3  # the zone's limit (0.6 on a whole-image search)
    assert band_regularity(np.full(len(t), 100.0), t, PERIOD_PX) == 0.0


@functools.cache
def scene_run(name: str, n_frames: int) -> dict[str, np.ndarray]:
    """The pipeline over the first frames of a bench scene: truth and estimate per frame."""
    from companion.bench.run import scenario_config
    from companion.pipeline import Pipeline
    from companion.sim import SyntheticScene
    from companion.types import Frame

    scene = SyntheticScene(name, seed=0)
    pipeline = Pipeline(scenario_config(scene))
    rows = []
    for i in range(n_frames):
        image, truth = scene.render(i)
        _, est = pipeline.process(Frame(i, i / scene.fps, image), scene.attitude(i / scene.fps))
        rows.append((truth.line_visible, est.line_ok, est.supervisor_ok,
                     est.line_offset_m - truth.line_offset_m,
                     np.angle(np.exp(1j * (est.line_angle_rad - truth.line_angle_rad)))))
    cols = list(zip(*rows, strict=True))
    return {k: np.array(c) for k, c in zip(("visible", "ok", "supervisor", "offset_err",
                                            "angle_err"), cols, strict=True)}


# Scene, frames (the first excursion: onto the clutter and back), most false positives.
# Our own line at the frame's edge with less than a third of the image height of its axis in
# view is not reported since companion/vision/rope_cut.py (plain_rope frame 92, gravel_offline
# frame 280 were, with 0.30 and 0.27 of it in view).
OFF_LINE = [("plain_rope", 240, 0), ("crack", 240, 0), ("pipe_shadow", 240, 0),
            ("gravel_offline", 300, 0)]


@pytest.mark.parametrize("name, n_frames, most_fp", OFF_LINE)
def test_clutter_is_not_a_line(name, n_frames, most_fp):
    r = scene_run(name, n_frames)
    hidden = ~r["visible"]
    assert hidden.sum() > 30 and r["visible"].sum() > 100
    assert r["ok"][hidden].sum() <= most_fp
    assert np.mean(r["supervisor"] == r["visible"]) >= 0.99
    assert r["ok"][r["visible"]].mean() >= 0.98  # the line itself is still found


@pytest.mark.parametrize("name", ["crossing_45", "crossing_90"])
def test_a_crossing_line_is_not_taken_for_ours(name):
    """Both crossings pass through the view (1.1 and 2.45 m along the line); in every
    frame the line reported is ours: within 2 cm and 2 degrees of its truth."""
    r = scene_run(name, 300)
    assert r["visible"].all() and r["ok"].all()
    assert np.abs(r["offset_err"]).max() < 0.02
    assert np.degrees(np.abs(r["angle_err"])).max() < 2.0
