"""Fusion and gate on the synthetic scenes against ground truth (issue: Kalman fusion).

Every estimate is scored against the truth at its frame's time: the velocity the
autopilot is given for that instant. A raw channel measures the mean over the frame
interval, so scored so it also carries the half-interval lag that the fusion's
acceleration state removes. (Scored each on its own claim, the raw channel against the
interval mean, the token channel in clear water became more precise than the fused
estimate's velocity-now once the caustic filters were switched off in clear water —
1.51 vs 1.67 mm/s — while the fused estimate is half the error of the channel as a
velocity-now: 1.67 vs 3.57.)
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion.config import load_config
from companion.fusion import Fusion, FusionParams
from companion.pipeline import Pipeline
from companion.sim import SyntheticScene
from companion.types import Frame

N = 180


def run(name: str, n: int = N, attitude: bool = True):
    scene = SyntheticScene(name, seed=0)
    config = (load_config(None).replace("camera", **dataclasses.asdict(scene.camera))
              .replace("lasers", **dataclasses.asdict(scene.lasers)))
    pipeline = Pipeline(config)
    rows = []
    for i in range(n):
        image, truth = scene.render(i)
        m, e = pipeline.process(Frame(i, truth.t, image),
                                scene.attitude(truth.t) if attitude else None)
        rows.append((truth, m, e))
    return rows


@pytest.fixture(scope="module")
def scenes():
    return {name: run(name) for name in ("clear", "turbid", "caustics", "murk")}


def rmse(errors) -> float:
    e = np.asarray(errors, float)
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1)))) if len(e) else float("inf")


def channel_errors(rows):
    fused, tokens, rate = [], [], []
    for truth, m, e in rows[1:]:
        if m.tokens.ok:
            tokens.append((m.tokens.u - truth.u, m.tokens.v - truth.v))
        if m.rate.ok:
            rate.append((m.rate.u - truth.u, m.rate.v - truth.v))
        if e.speed_ok and truth.image_usable:
            fused.append((e.u - truth.u, e.v - truth.v))
    return rmse(fused), rmse(tokens), rmse(rate)


@pytest.mark.parametrize("name", ["turbid", "caustics"])
def test_fused_velocity_20_percent_below_best_channel(scenes, name):
    fused, tokens, rate = channel_errors(scenes[name])
    assert fused <= 0.8 * min(tokens, rate), (fused, tokens, rate)


def test_fused_velocity_no_worse_in_clear_water(scenes):
    fused, tokens, rate = channel_errors(scenes["clear"])
    assert fused <= min(tokens, rate), (fused, tokens, rate)


def test_manoeuvres_without_the_line_follow_the_tokens():
    """line_loss: 0.6 m/s^2 steps with the line out of view (tokens alone). A step's
    first innovations lie far from the quiet model and the mixture but near the manoeuvre
    model: gated against the model that explains them they pass (3.9 mm/s over these
    frames; gated against the mixture they were bounded, 4.6)."""
    rows = run("line_loss", 180)[15:]
    fused = [(e.u - t.u, e.v - t.v) for t, _, e in rows if e.speed_ok and t.image_usable]
    assert len(fused) > 150 and rmse(fused) < 0.0042, rmse(fused)


def test_heave_at_the_top_of_an_altitude_sweep_stays_out_of_the_velocity():
    """altitude_sweep near 1.5 m, where the vertical speed turns: the altitude's rate lags
    there by 2-4 cm/s, and when eq. 16 took it as the heave, off-centre tokens read the
    error as a translation (3.4 mm/s over these frames). Eq. 17, the rate only a prior:
    0.7."""
    rows = run("altitude_sweep", 180)[110:]
    assert max(t.altitude_m for t, _, _ in rows) > 1.45
    fused = [(e.u - t.u, e.v - t.v) for t, _, e in rows if e.speed_ok and t.image_usable]
    assert len(fused) > 60 and rmse(fused) < 0.0015, rmse(fused)


def test_filter_is_consistent_in_clear_water(scenes):
    nees = []
    for truth, _, e in scenes["clear"][10:]:
        if e.speed_ok:
            d = np.array([e.u - truth.u, e.v - truth.v])
            nees.append(float(d @ np.linalg.solve(e.cov_uv, d)))
    # Overconfidence is what misleads EKF3: at most 5 % beyond chi-square's 97.5 % (2 dof).
    # The covariance is conservative here (the tokens' sigma floor): bound how conservative
    # it may be, at most about ten times too wide (three in sigma; docs/decisions.md).
    assert len(nees) > 150
    assert np.mean(np.array(nees) > 7.378) <= 0.05
    assert np.mean(nees) >= 0.2, np.mean(nees)


def test_the_reported_covariance_owns_to_the_altitude_under_h264():
    # h264_fast: the fused altitude is millimetres off for tens of frames, and that error
    # scales the velocity (~2 mm/s at 0.8 m/s). Without its share in the reported
    # covariance 14 % of the frames fell beyond chi-square's 97.5 % (mean NEES 3.5).
    nees = []
    for truth, _, e in run("h264_fast", 300)[10:]:
        if e.speed_ok and truth.image_usable:
            d = np.array([e.u - truth.u, e.v - truth.v])
            nees.append(float(d @ np.linalg.solve(e.cov_uv, d)))
    assert len(nees) > 250
    assert np.mean(np.array(nees) > 7.378) <= 0.07
    assert np.mean(nees) < 2.6, np.mean(nees)


def test_camera_only_the_heave_owns_to_one_plane_s_tilt_noise():
    # Camera-only, H.264: the heave's a u + b v takes one frame's noisy plane. With that
    # plane's tilt variance in the heave's R (ConsecutiveNoise) h264_fast is 2.8 mm/s;
    # without it (R from the divergence alone) 3.2.
    rows = run("h264_fast", 300, attitude=False)
    fused = [(e.u - t.u, e.v - t.v) for t, _, e in rows if e.speed_ok and t.image_usable]
    assert len(fused) > 250 and rmse(fused) < 0.0030, rmse(fused)


def test_no_speed_during_murk_and_one_reset_per_reacquisition(scenes):
    rows = scenes["murk"]
    usable = np.array([t.image_usable for t, _, _ in rows])
    assert (~usable).sum() > 10 and usable.sum() > 10
    for truth, _, e in rows:
        if not truth.image_usable:
            assert not e.speed_ok and not e.altitude_ok
    gaps = int(np.sum(usable[1:] & ~usable[:-1]))  # re-acquisitions after murk
    resets = [e.reset_counter for _, _, e in rows]
    assert resets[-1] == gaps >= 1
    assert all(b - a in (0, 1) for a, b in zip(resets, resets[1:], strict=False))
    # Speed flows again right after each gap, from the restart's restart_frames-th frame:
    # the first pairs' errors are one measurement's.
    k = FusionParams().restart_frames
    since = np.zeros(len(rows), int)  # usable frames since the last gap, this one counted
    for i in range(len(rows)):
        since[i] = (since[i - 1] + 1 if i else 1) if usable[i] else 0
    ok = np.array([e.speed_ok for _, _, e in rows])
    assert not ok[(since > 0) & (since < k)].any()
    assert np.mean(ok[since > k]) >= 0.95


def test_measurement_timing_uses_real_intervals(scenes):
    """Dropped frames: the filter predicts over the real interval, never a fixed dt."""
    rows = scenes["clear"]
    f = Fusion(load_config(None).fusion)
    errs = []
    for k, (truth, m, _) in enumerate(rows):
        if k % 3 == 1:
            continue  # every third frame lost: dt alternates 1/30 and 2/30 s
        e = f.update(m)
        if e.speed_ok and k > 10:
            errs.append((e.u - truth.u, e.v - truth.v))
    fused_all, tokens, _ = channel_errors(rows)
    assert rmse(errs) < 1.5 * max(fused_all, 1e-3)


def _camera_only(name: str, n: int):
    scene = SyntheticScene(name, seed=0)
    config = (load_config(None).replace("camera", **dataclasses.asdict(scene.camera))
              .replace("lasers", **dataclasses.asdict(scene.lasers)))
    pipeline = Pipeline(config)
    return [(truth, *pipeline.process(Frame(i, truth.t, image), None))
            for i, (image, truth) in ((i, scene.render(i)) for i in range(n))]


def _channel_errors(rows):
    tok = [(m.tokens.u - t.u, m.tokens.v - t.v) for t, m, _ in rows if m.tokens.ok]
    line = [(m.rate.u - t.u, m.rate.v - t.v) for t, m, _ in rows
            if m.rate.ok and m.verdict.pattern_present]
    fused = [(e.u - t.u, e.v - t.v) for t, _, e in rows if e.speed_ok]
    return rmse(tok), rmse(line), rmse(fused)


@pytest.mark.parametrize("camera_only", [False, True])
def test_sway_steps_followed_within_a_frame(camera_only):
    """0.6 m/s^2 steps of the sway acceleration (sway_steps): in the half second after
    each, the fused sway error stays under what one frame interval of the step makes
    (0.6 x 1/30 = 20 mm/s; 11 mm/s measured), and the fused velocity is better than
    either raw channel (2.5 mm/s against tokens 5.9, line template 18)."""
    rows = (_camera_only("sway_steps", 300) if camera_only else run("sway_steps", 300))[10:]
    t = np.array([r[0].t for r in rows])
    err = np.array([abs(e.v - tr.v) if e.speed_ok else np.inf for tr, _, e in rows])
    for t0 in (1.5, 3.5, 4.5, 6.5, 7.5, 9.5):
        window = (t >= t0) & (t < t0 + 0.5)
        assert err[window].max() <= 0.6 / 30, t0
    tok, line, fused = _channel_errors(rows)
    assert fused <= min(tok, line)


def test_camera_only_line_rate_derotated_by_the_image_turn():
    """Camera-only, the line template is derotated by the tokens' turn: in yaw_turns its
    error is that of its configured sigma (10 mm/s; 28.8 mm/s and a 1.1 % scale error
    before), and the fused velocity beats both raw channels."""
    rows = _camera_only("yaw_turns", 150)[10:]
    tok, line, fused = _channel_errors(rows)
    assert line <= 0.013
    assert fused <= min(tok, line)


@pytest.mark.parametrize("camera_only", [False, True])
def test_frames_dropped_by_a_busy_computer_keep_the_velocity(camera_only):
    """A loaded companion drops 0-3 frames between two it processes (intervals of 1-4
    frames at random): tokens and line template predict over the real interval, so no
    token slips by a band period (it did: surge -0.3 to -0.9 m/s for 0.4 m/s, 98 mm/s
    worst error; now 1.3 mm/s RMS, under 7 worst)."""
    scene = SyntheticScene("clear", seed=0)
    config = (load_config(None).replace("camera", **dataclasses.asdict(scene.camera))
              .replace("lasers", **dataclasses.asdict(scene.lasers)))
    pipeline = Pipeline(config)
    rng = np.random.default_rng(1)
    i, errs = 0, []
    while i < 360:
        image, truth = scene.render(i)
        att = None if camera_only else scene.attitude(truth.t)
        _, e = pipeline.process(Frame(i, truth.t, image), att)
        if e.speed_ok and i > 10:
            errs.append((e.u - truth.u, e.v - truth.v))
        i += int(rng.choice([1, 2, 3, 4], p=[0.3, 0.2, 0.2, 0.3]))
    worst = np.max(np.hypot(*np.transpose(errs)))
    assert len(errs) > 120
    assert rmse(errs) < 0.003 and worst < 0.015, (rmse(errs), worst)


def test_intervals_come_from_the_camera_clock_not_the_arrival():
    """Frames that reach the pipeline 0-30 ms late at random (a busy computer) but carry
    their camera's clock (Frame.t_camera): the velocity is that of a run without the
    delays (1.07 mm/s in clear water; 114 mm/s when the arrival times are taken as
    capture times)."""
    scene = SyntheticScene("clear", seed=0)
    config = (load_config(None).replace("camera", **dataclasses.asdict(scene.camera))
              .replace("lasers", **dataclasses.asdict(scene.lasers)))
    late = np.random.default_rng(3).uniform(0.0, 0.03, 150)
    pipeline = Pipeline(config)
    errs = []
    for i in range(150):
        image, truth = scene.render(i)
        frame = Frame(i, truth.t + late[i], image, t_camera=100.0 + truth.t)
        _, e = pipeline.process(frame, scene.attitude(truth.t))
        if e.speed_ok and i > 10:
            errs.append((e.u - truth.u, e.v - truth.v))
    assert len(errs) > 120 and rmse(errs) < 0.0015, rmse(errs)
