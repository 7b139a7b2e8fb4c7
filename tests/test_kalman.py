"""companion.kalman against closed forms: the information filter, a one-model IMM."""

from __future__ import annotations

import numpy as np
import pytest

from companion.kalman import IMMEstimator, KalmanFilter


def test_static_state_posterior_is_the_information_form():
    """A constant seen n times: 1/P = 1/P0 + n/R and x = P (x0/P0 + sum z / R)."""
    rng = np.random.default_rng(3)
    kf = KalmanFilter(dim_x=1, dim_z=1)
    kf.x[:] = 0.5
    kf.P[:] = 4.0
    kf.H[:] = 1.0
    R = np.array([[0.09]])
    zs = 2.0 + 0.3 * rng.standard_normal(50)
    for z in zs:
        kf.predict(F=np.eye(1), Q=np.zeros((1, 1)))
        kf.update(np.array([[z]]), R=R)
    P = 1.0 / (1 / 4.0 + len(zs) / 0.09)
    assert kf.P[0, 0] == pytest.approx(P, rel=1e-9)
    assert kf.x[0, 0] == pytest.approx(P * (0.5 / 4.0 + zs.sum() / 0.09), rel=1e-9)


def _cv_filter(q: float) -> KalmanFilter:
    f = KalmanFilter(dim_x=2, dim_z=1)
    dt = 0.1
    f.F = np.array([[1.0, dt], [0.0, 1.0]])
    f.Q = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    f.H = np.array([[1.0, 0.0]])
    f.R = np.array([[0.01]])
    return f


def test_imm_of_identical_models_is_the_kalman_filter():
    rng = np.random.default_rng(4)
    single = _cv_filter(0.5)
    imm = IMMEstimator([_cv_filter(0.5), _cv_filter(0.5)], mu=np.array([0.3, 0.7]),
                       M=np.array([[0.9, 0.1], [0.2, 0.8]]))
    for k in range(40):
        z = np.array([[0.2 * k * 0.1 + 0.1 * rng.standard_normal()]])
        single.predict()
        single.update(z)
        imm.predict()
        imm.update(z)
    assert np.allclose(imm.x, single.x) and np.allclose(imm.P, single.P)
    assert imm.mu.sum() == pytest.approx(1.0)


def test_imm_moves_to_the_manoeuvre_model_after_a_step():
    """Constant speed, then an acceleration step: the high-noise model takes over."""
    imm = IMMEstimator([_cv_filter(0.01), _cv_filter(50.0)], mu=np.array([0.9, 0.1]),
                       M=np.array([[0.98, 0.02], [0.02, 0.98]]))
    pos, vel, quiet, after = 0.0, 0.3, [], []
    for k in range(80):
        if k >= 40:
            vel += 2.0 * 0.1  # 2 m/s^2 from frame 40
        pos += vel * 0.1
        imm.predict()
        imm.update(np.array([[pos]]))
        (quiet if k < 40 else after).append(imm.mu[1])
    assert max(quiet[10:]) < 0.2 and max(after[:10]) > 0.8


def _stacked_filter(q: float) -> KalmanFilter:
    """A constant-velocity model measured twice per cycle: position and velocity."""
    f = _cv_filter(q)
    f.H, f.R = np.eye(2), np.diag([0.01, 0.04])
    return f


def test_imm_updates_of_one_cycle_are_one_stacked_update():
    """Two channels measured at the same moment, one after the other, are the stacked
    measurement: the Markov switching is applied once per cycle, not once per update."""
    rng = np.random.default_rng(6)
    M = np.array([[0.9, 0.1], [0.3, 0.7]])
    seq = IMMEstimator([_cv_filter(0.05), _cv_filter(20.0)], mu=np.array([0.6, 0.4]), M=M)
    stacked = IMMEstimator([_stacked_filter(0.05), _stacked_filter(20.0)],
                           mu=np.array([0.6, 0.4]), M=M)
    for k in range(30):
        z = np.array([0.3 * k * 0.1, 0.3]) + rng.normal(0, [0.1, 0.2])
        seq.predict()
        for f in seq.filters:
            f.H, f.R = np.array([[1.0, 0.0]]), np.array([[0.01]])
        seq.update(z[:1, None])
        for f in seq.filters:
            f.H, f.R = np.array([[0.0, 1.0]]), np.array([[0.04]])
        seq.update(z[1:, None])
        stacked.predict()
        stacked.update(z[:, None])
        assert np.allclose(seq.mu, stacked.mu) and np.allclose(seq.x, stacked.x)
