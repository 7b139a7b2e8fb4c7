"""A recording made with the autopilot's ATTITUDE as it arrived replays to the live numbers
(issue 32 item 3): the frames matched from the same history the service held."""

from __future__ import annotations

import csv
import math

import numpy as np

from companion.bench.run import attitude_config, scenario_config
from companion.pipeline import Pipeline
from companion.runtime.recording import Recorder, read_attitude_journal, read_sidecar
from companion.runtime.replay import replay
from companion.sim import SyntheticScene
from companion.sim.autopilot_attitude import (
    AutopilotAttitudeParams,
    AutopilotLink,
    autopilot_stream,
)
from companion.types import Frame


def test_a_realistic_recording_replays_to_the_live_numbers(tmp_path):
    """The wobble scene, ATTITUDE from the autopilot model (25 Hz, 20-60 ms late, noisy,
    biased), run as the service runs it (a snapshot of the history per frame, each
    message journalled as it arrives): replayed, every estimate as live (the CSV's 1e-6 m/s),
    and
    both within 10 mm/s RMS of the truth."""
    n = 60
    scene = SyntheticScene("wobble", seed=0)
    params = AutopilotAttitudeParams()
    config = attitude_config(scenario_config(scene), params)
    link = AutopilotLink(autopilot_stream(scene.attitude, n / scene.fps, params, seed=4))
    rec = Recorder(tmp_path, config)
    link.history.journal = rec.write_attitude
    live, truth = Pipeline(config), []
    live_uv = []
    for i in range(n):
        image, tr = scene.render(i)
        frame = Frame(i, i / scene.fps, image)
        history = link.advance(frame.t).snapshot()
        _, est = live.process(frame, history=history)
        rec.write(frame, live.sensor.attitude, history.changes)
        live_uv.append((est.u, est.v) if est.speed_ok else (math.nan, math.nan))
        truth.append((tr.u, tr.v))
    rec.close()
    journal = read_attitude_journal(rec.video_path)
    rows = read_sidecar(rec.video_path)
    assert journal is not None and journal[0][0] == "add"
    assert rows[-1].attitude_changes == len(journal)  # all arrived by the last frame
    out = tmp_path / "replay.csv"
    replay(rec.video_path, config, out, progress=False)
    with open(out) as f:
        got = [(float(r["u_mps"]) if r["u_mps"] else math.nan,
                float(r["v_mps"]) if r["v_mps"] else math.nan) for r in csv.DictReader(f)]
    live_uv, got, truth = np.array(live_uv), np.array(got), np.array(truth)
    both = np.isfinite(live_uv[:, 0])
    assert both.sum() > 45
    assert np.array_equal(np.isfinite(got[:, 0]), both)
    assert np.abs(got[both] - live_uv[both]).max() < 1e-6  # the CSV's 6 decimals
    assert np.sqrt(np.mean(np.sum((got[both] - truth[both]) ** 2, axis=1))) < 0.01
