"""Fusion and gate on measurement sequences with known truth and noise."""

from __future__ import annotations

import numpy as np
import pytest

from companion.fusion import Fusion, FusionParams, chi2_quantile
from companion.types import (
    AltimeterFix,
    LineFix,
    LineRate,
    Measurement,
    SupervisorVerdict,
    TokenVelocity,
)

DT = 1 / 30


def truth(t: float) -> tuple[float, float, float]:
    return 0.3 + 0.1 * np.sin(0.5 * t), 0.05 * np.cos(0.7 * t), 0.8 + 0.1 * np.sin(0.3 * t)


def measurement(i: int, t: float, rng, *, usable=True, tokens=True, line=True,
                token_sigma=0.01, line_sigma=0.03, outlier=False) -> Measurement:
    u, v, h = truth(t)
    tv = TokenVelocity(ok=False)
    if tokens:
        zu, zv = u + rng.normal(0, token_sigma), v + rng.normal(0, token_sigma)
        if outlier:
            zu += 1.0
        tv = TokenVelocity(ok=True, u=zu, v=zv, w=0.0, cov=np.eye(2) * token_sigma**2,
                           n_tokens=20, n_inliers=20)
    rate = LineRate(ok=False)
    if line:
        rate = LineRate(ok=True, u=u + rng.normal(0, line_sigma), v=v + rng.normal(0, line_sigma))
    alt = AltimeterFix(ok=True, altitude_m=h + rng.normal(0, 0.002), quality=100, n_spots=4)
    verdict = SupervisorVerdict(image_usable=usable, pattern_present=usable and line)
    return Measurement(i, t, DT, verdict, LineFix(ok=line, offset_m=0.0, angle_rad=0.0),
                       rate, alt if usable else AltimeterFix(ok=False), tv)


def simulate(n, make, params=None):
    rng = np.random.default_rng(1)
    f = Fusion(params or FusionParams(line_rate_sigma_mps=0.03))
    return f, [f.update(make(i, i * DT, rng)) for i in range(n)]


def test_chi2_quantiles_match_tables():
    assert chi2_quantile(0.95, 1) == pytest.approx(3.841, abs=1e-3)
    assert chi2_quantile(0.999, 2) == pytest.approx(13.816, abs=1e-3)


def test_fused_velocity_beats_each_channel_and_is_consistent():
    n = 600
    f, est = simulate(n, lambda i, t, rng: measurement(i, t, rng))
    err, nees = [], []
    for i, e in enumerate(est[30:], start=30):
        u, v, _ = truth(i * DT)
        d = np.array([e.u - u, e.v - v])
        err.append(d)
        nees.append(float(d @ np.linalg.solve(e.cov_uv, d)))
        assert e.speed_ok
    rmse = float(np.sqrt(np.mean(np.sum(np.square(err), axis=1) / 2)))
    assert rmse < 0.01 * 0.8  # at least 20 % below the best channel's sigma of 1 cm/s
    lo, hi = 0.0506, 7.378  # 95 % two-sided band of chi-square with 2 dof
    inside = np.mean([(lo <= x <= hi) for x in nees])
    assert inside >= 0.90, inside


def test_altitude_fused_to_millimetres():
    f, est = simulate(300, lambda i, t, rng: measurement(i, t, rng))
    errs = [e.altitude_m - truth(i * DT)[2] for i, e in enumerate(est) if i > 10]
    assert np.sqrt(np.mean(np.square(errs))) < 0.002
    assert all(e.altitude_ok for e in est[1:])


def test_velocity_scaled_by_the_fused_altitude_not_by_one_frames_laser():
    # The tokens' velocity is proportional to the depth the frame's laser plane gave them:
    # a 1 % error of that frame's altitude (compressed video) is a 1 % error of its speed.
    rng = np.random.default_rng(4)
    f = Fusion(FusionParams())
    err, err_tokens = [], []
    for i in range(600):
        t = i * DT
        u, v, h = 0.8 + 0.1 * np.sin(0.5 * t), 0.1 * np.cos(0.7 * t), 1.0 + 0.1 * np.sin(0.3 * t)
        s = 1.0 + rng.normal(0, 0.01)  # this frame's laser altitude over the true one
        zu, zv = u * s + rng.normal(0, 0.002), v * s + rng.normal(0, 0.002)
        tokens = TokenVelocity(ok=True, u=zu, v=zv, w=0.0, cov=np.eye(2) * 0.002**2,
                               n_tokens=20, n_inliers=20)
        alt = AltimeterFix(ok=True, altitude_m=h * s, quality=20, n_spots=4)  # sigma 1 cm
        e = f.update(Measurement(i, t, DT, SupervisorVerdict(True, False), LineFix(ok=False),
                                 LineRate(ok=False), alt, tokens))
        if i >= 30:
            err.append((e.u - u, e.v - v))
            err_tokens.append((zu - u, zv - v))
    rmse = float(np.sqrt(np.mean(np.sum(np.square(err), axis=1))))
    rmse_tokens = float(np.sqrt(np.mean(np.sum(np.square(err_tokens), axis=1))))
    assert rmse_tokens > 0.0075
    assert rmse < 0.0075  # 0.011 m/s when each frame's laser altitude scales its velocity


def test_outlier_rejected_by_innovation_gate():
    f, est = simulate(200, lambda i, t, rng: measurement(i, t, rng, outlier=(i == 100)))
    u_true = truth(100 * DT)[0]
    assert abs(est[100].u - u_true) < 0.05  # the 1 m/s jump did not get in
    assert est[100].reset_counter == 0


def test_channel_rejected_many_times_reinitialises():
    def make(i, t, rng):
        m = measurement(i, t, rng, line=False)
        if i >= 100:  # the truth jumps by 1 m/s (e.g. after a collision): believe it
            tv = m.tokens
            m = Measurement(m.index, m.t, m.dt, m.verdict, m.line, m.rate, m.altimeter,
                            TokenVelocity(ok=True, u=tv.u + 1.0, v=tv.v, w=0.0, cov=tv.cov,
                                          n_tokens=20, n_inliers=20))
        return m

    p = FusionParams(max_rejections=5)
    f, est = simulate(200, make, p)
    assert abs(est[150].u - (truth(150 * DT)[0] + 1.0)) < 0.03
    assert est[-1].reset_counter == 1


def test_gate_closes_on_murk_and_reset_counter_counts_reacquisitions():
    murk = set(range(60, 75)) | set(range(120, 121)) | set(range(200, 230))
    f, est = simulate(300, lambda i, t, rng: measurement(i, t, rng, usable=i not in murk))
    for i, e in enumerate(est):
        if i in murk:
            assert not e.speed_ok and not e.altitude_ok and not e.supervisor_ok
    assert est[59].speed_ok and est[80].speed_ok
    assert est[0].reset_counter == 0
    assert est[80].reset_counter == 1
    assert est[130].reset_counter == 2
    assert est[-1].reset_counter == 3


def test_a_restart_from_one_wrong_pair_is_not_sent():
    """After a gap the velocity restarts from the first pair; when that one is wrong (a
    clip restart's, a drop's) the next ones are rejected against it until the channel is
    re-initialised. Rejected frames do not count toward ``restart_frames``: nothing of the
    wrong restart goes out, and the speed is back within the rejections' count."""
    p = FusionParams(line_rate_sigma_mps=0.03)
    gap = set(range(40, 50))
    f, est = simulate(120, lambda i, t, rng: measurement(
        i, t, rng, usable=i not in gap, line=False, outlier=(i == 50)), p)
    sent = [(i, e) for i, e in enumerate(est) if i >= 50 and e.speed_ok]
    assert all(abs(e.u - truth(i * DT)[0]) < 0.05 for i, e in sent)
    assert sent[0][0] <= 50 + 2 * p.max_rejections


def test_speed_keeps_flowing_without_the_line():
    f, est = simulate(200, lambda i, t, rng: measurement(i, t, rng, line=(i < 50)))
    assert all(e.speed_ok for e in est[50:])
    assert not any(e.line_ok for e in est[50:])
    assert est[-1].reset_counter == 0


def test_no_velocity_channel_closes_the_speed_gate_after_max_gap():
    f, est = simulate(100, lambda i, t, rng: measurement(i, t, rng, tokens=i < 40,
                                                         line=False))
    gap = FusionParams().max_gap_s
    open_until = max(i for i, e in enumerate(est) if e.speed_ok)
    assert 0 < (open_until - 39) * DT <= gap + 1e-9  # coasts a little, never past the gap
    assert est[-1].altitude_ok  # altitude is a separate gate


def test_a_channel_disagreeing_with_a_supported_state_is_the_one_reset():
    def make(i, t, rng):
        m = measurement(i, t, rng)
        if i >= 100:  # the line template locks onto the wrong patch: +0.3 m/s
            r = m.rate
            m = Measurement(m.index, m.t, m.dt, m.verdict, m.line,
                            LineRate(ok=True, u=r.u + 0.3, v=r.v), m.altimeter, m.tokens)
        return m

    rng = np.random.default_rng(1)
    f = Fusion(FusionParams(max_rejections=5))
    resets = []
    for i in range(200):
        e = f.update(make(i, i * DT, rng))
        resets.append("line_rate" in f.channels_to_reset)
        assert "tokens" not in f.channels_to_reset
    assert any(resets[100:110]) and not any(resets[:100])
    assert e.reset_counter == 0  # the fused state was never thrown away
    assert abs(e.u - truth(199 * DT)[0]) < 0.01


def test_thruster_step_is_followed_without_a_reset():
    """The acceleration jumps from 0 to 0.4 m/s^2 for 1 s (a thruster step): the IMM's
    manoeuvre model follows it; a single quiet model would lag and reject."""
    def u_of(t):
        return 0.3 + 0.4 * min(max(t - 2.0, 0.0), 1.0)

    def make(i, t, rng):
        mean_u = (u_of(t) + u_of(t - DT)) / 2  # the channels measure the interval mean
        tv = TokenVelocity(ok=True, u=mean_u + rng.normal(0, 0.002),
                           v=rng.normal(0, 0.002), w=0.0, cov=np.eye(2) * 0.002**2,
                           n_tokens=20, n_inliers=20)
        alt = AltimeterFix(ok=True, altitude_m=0.8, quality=100, n_spots=4)
        return Measurement(i, t, DT, SupervisorVerdict(True, False), LineFix(ok=False),
                           LineRate(ok=False), alt, tv)

    f, est = simulate(150, make)
    errs = [e.u - u_of(i * DT) for i, e in enumerate(est) if 55 <= i <= 100]
    assert np.sqrt(np.mean(np.square(errs))) < 0.01
    k = FusionParams().restart_frames  # the gate opens on the k-th frame pair
    assert all(e.speed_ok for e in est[k - 1:]) and est[-1].reset_counter == 0
    assert not any(e.speed_ok for e in est[:k - 1])


def test_a_smooth_sway_is_followed_without_the_lag_of_constant_acceleration():
    """A sway of 0.1 m/s at 4 s period (its acceleration turning steadily, jerk 0.25
    m/s^3) under 2 mm/s of token noise: the quiet constant-jerk model follows the turning
    acceleration that a constant-acceleration model lags behind."""
    w = 2 * np.pi / 4.0

    def v_of(t):
        return 0.1 * np.sin(w * t)

    def make(i, t, rng):
        mean_v = (v_of(t) + v_of(t - DT)) / 2
        tv = TokenVelocity(ok=True, u=0.3 + rng.normal(0, 0.002),
                           v=mean_v + rng.normal(0, 0.002), w=0.0,
                           cov=np.eye(2) * 0.002**2, n_tokens=20, n_inliers=20)
        alt = AltimeterFix(ok=True, altitude_m=0.8, quality=100, n_spots=4)
        return Measurement(i, t, DT, SupervisorVerdict(True, False), LineFix(ok=False),
                           LineRate(ok=False), alt, tv)

    f, est = simulate(300, make)
    errs = [e.v - v_of(i * DT) for i, e in enumerate(est) if i >= 60]
    assert np.sqrt(np.mean(np.square(errs))) < 0.0014  # constant acceleration: 1.53 mm/s


def test_the_tokens_heave_lets_the_altitude_average_the_lasers_longer():
    """Lasers 4 mm off a frame and 2 mm more that wanders over ~10 frames (compressed
    video's spots), the altitude rising and falling 0.15 m over 10 s; the tokens' heave,
    10 mm/s off, measures the rate: with it the fused altitude is under 0.7 of without."""
    def h_of(t):
        return 1.0 - 0.15 * np.cos(2 * np.pi * t / 10.0)

    def run(heave_sigma):
        rng = np.random.default_rng(4)
        f = Fusion(FusionParams(heave_sigma_mps=heave_sigma))
        wander, errs = 0.0, []
        for i in range(450):
            t = i * DT
            wander = 0.9 * wander + rng.normal(0, 0.002 * np.sqrt(1 - 0.9**2))
            rate = (h_of(t) - h_of(t - DT)) / DT + rng.normal(0, 0.01)
            tv = TokenVelocity(ok=True, u=0.3, v=0.0, w=0.0, cov=np.eye(2) * 1e-6,
                               n_tokens=20, n_inliers=20, altitude_rate=rate)
            laser = h_of(t) + wander + rng.normal(0, 0.004)
            alt = AltimeterFix(ok=True, altitude_m=laser, quality=100, n_spots=4)
            e = f.update(Measurement(i, t, DT, SupervisorVerdict(True, False),
                                     LineFix(ok=False), LineRate(ok=False), alt, tv))
            if i >= 30:
                errs.append(e.altitude_m - h_of(t))
        return np.sqrt(np.mean(np.square(errs)))

    assert run(0.015) < 0.7 * run(0.0)


def test_a_pair_with_a_starved_frame_leaves_the_velocity_and_keeps_the_lasers():
    """The frame after an H.264 keyframe's starved ones: its tokens were measured against
    a starved frame (the encoder's motion, here 5 cm/s off), its own laser spots are
    fine. The velocity is left as predicted, the altitude takes the laser."""
    def run(after_settling):
        rng = np.random.default_rng(1)
        f = Fusion(FusionParams(line_rate_sigma_mps=0.03))
        for i in range(60):
            f.update(measurement(i, i * DT, rng))
        t = 60 * DT
        m = measurement(60, t, rng, line=False)
        u, v, h = truth(t)
        m = Measurement(
            60, t, DT,
            SupervisorVerdict(True, False, after_settling=after_settling), m.line, m.rate,
            AltimeterFix(ok=True, altitude_m=h + 0.004, quality=100, n_spots=4),
            TokenVelocity(ok=True, u=u + 0.05, v=v, w=0.0, cov=np.eye(2) * 0.01**2,
                          n_tokens=20, n_inliers=20))
        before = f.altitude
        e = f.update(m)
        return e.u - u, e.altitude_m - before

    du_left, dh_left = run(True)
    du_fused, dh_fused = run(False)
    assert abs(du_left) < 0.004 < du_fused
    assert dh_left > 0.0005 and dh_left == pytest.approx(dh_fused, rel=0.2)


def test_the_heave_weighs_less_while_the_tilt_under_it_is_uncertain():
    """The heave's a u + b v carries the plane's tilt error times the speed: 30 mm/s off
    for a second (a tilt 0.04 off at 0.75 m/s). Fused with that variance in R, the
    altitude follows the lasers; without it, the bias drags it off."""
    def run(rate_var):
        rng = np.random.default_rng(2)
        f = Fusion(FusionParams())
        errs = []
        for i in range(90):
            t = i * DT
            m = measurement(i, t, rng, line=False)
            h_rate = 0.03 * np.cos(0.3 * t)  # the truth's dh/dt
            tv = TokenVelocity(ok=True, u=m.tokens.u, v=m.tokens.v, w=0.0, cov=m.tokens.cov,
                               n_tokens=20, n_inliers=20, altitude_rate=h_rate + 0.03,
                               altitude_rate_var=rate_var)
            e = f.update(Measurement(i, t, DT, m.verdict, m.line, m.rate, m.altimeter, tv))
            if i >= 30:
                errs.append(e.altitude_m - truth(t)[2])
        return float(np.sqrt(np.mean(np.square(errs))))

    assert run(0.03**2) < 0.7 * run(0.0)
