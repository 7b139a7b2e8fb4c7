"""companion/kalman.py against filterpy (the reference the design card names), on the
fusion's own models: the velocity IMM (quiet constant-jerk and manoeuvre constant-
acceleration models of u, v) and the altitude KF, over thousands of random steps.

Each step draws a frame interval, then none (a predict-only frame), one or two
measurements of the same moment (tokens, line rate; laser altitude, heave rate) with a
random R, a few of them outliers, gated the way companion.fusion gates them outside the
filter (beyond the chi-square gate: the IMM is updated as if the innovation lay on the
gate, the heave rate is left out). The reference's F and Q are built here independently
of the fusion's index placement (``np.kron`` of the one-axis models).

Tolerance ``RTOL = 1e-9``, relative to each quantity's largest magnitude. filterpy 2.0's
``KalmanFilter.update`` is Joseph's form too (``P = (I-KH) P (I-KH)' + K R K'``, with
``K = P H' inv(S)``, as here), so x, P and mu differ only by rounding in the order of
operations; the log-likelihood is computed by scipy's ``multivariate_normal.logpdf``
(an eigendecomposition of S) against ``slogdet`` and ``solve`` here. The figures
measured (seed 0; see docs/decisions.md) are 1e-13 to 1e-11; what a wrong sign,
transpose or mixing gives is 1e-3 or more (``test_a_wrong_filter_fails_the_comparison``).

filterpy's ``IMMEstimator`` keeps its model probabilities differently, and the comparison
reproduces that faithfully:

- its ``predict`` leaves ``mu`` at the posterior and keeps the predicted ones in
  ``cbar`` (computed after each update); companion's ``predict`` sets ``mu = cbar``. After a
  predict the per-model states and ``cbar`` are compared; the combined x, P after updates.
- a frame without a measurement: filterpy has no predict-only cycle (``update(None)``
  weighs the models by a stale S). The textbook's (Bar-Shalom et al. 11.6.6 with no
  measurement) is an update whose likelihoods are equal: ``mu = cbar``, done by hand.
- two measurements of one moment: filterpy recomputes ``cbar = mu M`` after the first,
  switching models again between them; companion applies the switching once per cycle,
  so the reference's ``cbar`` is set to its ``mu`` before the second update.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from filterpy.kalman import IMMEstimator as RefIMM
from filterpy.kalman import KalmanFilter as RefKF

from companion import kalman
from companion.fusion import (
    H_ALT,
    H_RATE,
    AltitudeFilter,
    FusionParams,
    VelocityFilter,
    chi2_quantile,
    h_mean_velocity,
    white_jerk_q,
    white_snap_q,
)

RTOL = 1e-9
STEPS = 3000
PARAMS = FusionParams()
GATE1 = chi2_quantile(PARAMS.gate_probability, 1)
GATE2 = chi2_quantile(PARAMS.gate_probability, 2)


def quiet_model(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """F, Q of the quiet model: constant jerk on each axis, state [u v a_u a_v j_u j_v]."""
    F3 = np.array([[1.0, dt, dt * dt / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    return np.kron(F3, np.eye(2)), np.kron(white_snap_q(dt, PARAMS.snap_noise_mps4**2),
                                           np.eye(2))


def manoeuvre_model(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """F, Q of the manoeuvre model: constant acceleration, the jerk held at zero."""
    F3 = np.array([[1.0, dt, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    Q3 = np.zeros((3, 3))
    Q3[:2, :2] = white_jerk_q(dt, PARAMS.maneuver_jerk_noise_mps3**2)
    return np.kron(F3, np.eye(2)), np.kron(Q3, np.eye(2))


def d2_ref(filters: list[RefKF], z: np.ndarray, R: np.ndarray, H: np.ndarray) -> float:
    """The fusion's gate distance, from the reference's filters: the best model's."""
    return min((y.T @ np.linalg.inv(H @ f.P @ H.T + R) @ y).item()
               for f in filters for y in [z.reshape(-1, 1) - H @ f.x])


def random_R(rng: np.random.Generator, dim: int) -> np.ndarray:
    """A random measurement covariance: sigmas 1 mm/s to 5 cm/s, correlated."""
    sig = np.exp(rng.uniform(np.log(1e-3), np.log(5e-2), dim))
    if dim == 1:
        return np.array([[sig[0] ** 2]])
    rho = rng.uniform(-0.8, 0.8)
    return np.array([[sig[0] ** 2, rho * sig[0] * sig[1]], [rho * sig[0] * sig[1],
                                                            sig[1] ** 2]])


class Worst:
    """The largest relative discrepancy seen per quantity."""

    def __init__(self) -> None:
        self.err: dict[str, float] = {}

    def add(self, name: str, ours, ref) -> None:
        ours, ref = np.asarray(ours, float), np.asarray(ref, float)
        e = float(np.max(np.abs(ours - ref)) / max(np.max(np.abs(ref)), 1e-300))
        self.err[name] = max(self.err.get(name, 0.0), e if np.isfinite(e) else np.inf)


def compare_imm(steps: int, seed: int, M: np.ndarray | None = None) -> dict[str, float]:
    """Run the fusion's VelocityFilter and filterpy's IMM side by side; worst errors."""
    rng = np.random.default_rng(seed)
    ours = VelocityFilter(PARAMS)
    if M is not None:
        ours.imm.M = M
    truth = np.zeros(6)  # [u v a_u a_v j_u j_v] of the simulated vehicle
    truth[:2] = 0.3, 0.05
    ours.init(truth[:2] + rng.normal(0, 0.01, 2), random_R(rng, 2))
    refs = [RefKF(dim_x=6, dim_z=2) for _ in ours.filters]
    for r, f in zip(refs, ours.filters, strict=True):
        r.x, r.P = f.x.copy(), f.P.copy()
    ref = RefIMM(refs, mu=ours.imm.mu.copy(), M=ours.imm.M.copy())
    worst = Worst()
    n_updates = {0: 0, 1: 0, 2: 0}
    for _ in range(steps):
        dt = rng.uniform(1 / 60, 0.2)
        if rng.random() < 0.03:  # a thruster step: the manoeuvre model's business
            truth[2:4] += rng.normal(0, 0.3, 2)
        truth[4:] = rng.normal(0, 0.05, 2)
        F3 = np.array([[1.0, dt, dt * dt / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
        truth = np.kron(F3, np.eye(2)) @ truth
        truth[:2] = np.clip(truth[:2], -1.0, 1.0)
        ours.predict(dt)
        (refs[0].F, refs[0].Q), (refs[1].F, refs[1].Q) = quiet_model(dt), manoeuvre_model(dt)
        ref.predict()
        for j, (f, r) in enumerate(zip(ours.filters, refs, strict=True)):
            worst.add(f"model {j} x after predict", f.x, r.x)
            worst.add(f"model {j} P after predict", f.P, r.P)
        worst.add("mu after predict (filterpy's cbar)", ours.imm.mu, ref.cbar)
        k = rng.choice(3, p=[0.2, 0.5, 0.3])
        n_updates[k] += 1
        if k == 0:  # no measurement: equal likelihoods
            ref.mu = ref.cbar.copy()
            ref._compute_mixing_probabilities()
            ref._compute_state_estimate()
        H = h_mean_velocity(dt)
        for i in range(k):
            R = random_R(rng, 2)
            z = H @ truth + rng.multivariate_normal(np.zeros(2), R)
            if rng.random() < 0.05:
                z += rng.normal(0, 0.3, 2)  # an outlier: beyond the gate
            d2, d2r = ours.distance(z, R, H), d2_ref(refs, z, R, H)
            worst.add("gate distance", d2, d2r)
            ours.update(z, R if d2 <= GATE2 else R * (d2 / GATE2), H)
            for r in refs:
                r.H, r.R = H, (R if d2r <= GATE2 else R * (d2r / GATE2))
            if i > 0:
                ref.cbar = ref.mu.copy()  # one moment: no switching between the two
            ref.update(z.reshape(2, 1))
            for j, (f, r) in enumerate(zip(ours.filters, refs, strict=True)):
                worst.add("log-likelihood", f.log_likelihood, r.log_likelihood)
                worst.add(f"model {j} P after update", f.P, r.P)
        worst.add("x", ours.imm.x, ref.x)
        worst.add("P", ours.imm.P, ref.P)
        worst.add("mu", ours.imm.mu, ref.mu)
    assert min(n_updates.values()) > steps // 10  # every kind of step happened
    return worst.err


def compare_altitude(steps: int, seed: int) -> dict[str, float]:
    """Run the fusion's AltitudeFilter and filterpy's KalmanFilter side by side."""
    rng = np.random.default_rng(seed)
    ours = AltitudeFilter(PARAMS)
    h, rate = 1.0, 0.0
    ours.init(h, 1e-4)
    ref = RefKF(dim_x=2, dim_z=1)
    ref.x, ref.P = ours.kf.x.copy(), ours.kf.P.copy()
    worst = Worst()
    for _ in range(steps):
        dt = rng.uniform(1 / 60, 0.2)
        rate = float(np.clip(rate + rng.normal(0, 0.02), -0.3, 0.3))
        h = float(np.clip(h + rate * dt, 0.3, 3.0))
        ours.predict(dt)
        ref.predict(F=np.array([[1.0, dt], [0.0, 1.0]]),
                    Q=white_jerk_q(dt, PARAMS.vertical_accel_noise_mps2**2))
        if rng.random() < 0.8:  # the lasers: a bounded update beyond the gate
            R = np.array([[(PARAMS.altitude_sigma_m * 100.0 / rng.integers(1, 101)) ** 2]])
            z = np.array([h + rng.normal(0, np.sqrt(R[0, 0]))])
            if rng.random() < 0.05:
                z += rng.normal(0, 0.1)
            d2, d2r = ours.distance(z, R, H_ALT), d2_ref([ref], z, R, H_ALT)
            worst.add("gate distance", d2, d2r)
            ours.update(z, R if d2 <= GATE1 else R * (d2 / GATE1), H_ALT)
            ref.update(z.reshape(1, 1), R=R if d2r <= GATE1 else R * (d2r / GATE1), H=H_ALT)
            worst.add("log-likelihood", ours.kf.log_likelihood, ref.log_likelihood)
        if rng.random() < 0.5:  # the heave rate: left out beyond the gate
            R = random_R(rng, 1)
            z = np.array([rate + rng.normal(0, np.sqrt(R[0, 0]))])
            d2, d2r = ours.distance(z, R, H_RATE), d2_ref([ref], z, R, H_RATE)
            if d2 <= GATE2:
                ours.update(z, R, H_RATE)
            if d2r <= GATE2:
                ref.update(z.reshape(1, 1), R=R, H=H_RATE)
                worst.add("log-likelihood", ours.kf.log_likelihood, ref.log_likelihood)
        worst.add("x", ours.kf.x, ref.x)
        worst.add("P", ours.kf.P, ref.P)
    return worst.err


def test_velocity_imm_agrees_with_filterpy():
    err = compare_imm(STEPS, seed=0)
    assert max(err.values()) < RTOL, err


def test_velocity_imm_agrees_with_filterpy_on_an_asymmetric_switching_matrix():
    """The fusion's M is symmetric, which would hide a transposed M."""
    err = compare_imm(STEPS // 5, seed=1, M=np.array([[0.99, 0.01], [0.2, 0.8]]))
    assert max(err.values()) < RTOL, err


def test_altitude_filter_agrees_with_filterpy():
    err = compare_altitude(STEPS, seed=2)
    assert max(err.values()) < RTOL, err


def _innovation_sign(mp: pytest.MonkeyPatch) -> None:
    update = kalman.KalmanFilter.update

    def wrong(self, z, R=None, H=None):
        Hm = self.H if H is None else H
        update(self, 2 * Hm @ self.x - z, R, H)  # y = H x - z
    mp.setattr(kalman.KalmanFilter, "update", wrong)


def _transposed_transition(mp: pytest.MonkeyPatch) -> None:
    predict = kalman.KalmanFilter.predict

    def wrong(self, F=None, Q=None):
        predict(self, (self.F if F is None else F).T, Q)
    mp.setattr(kalman.KalmanFilter, "predict", wrong)


def _mixture_without_spread(mp: pytest.MonkeyPatch) -> None:
    def wrong(xs, Ps, w):
        return (sum(wi * xi for wi, xi in zip(w, xs, strict=True)),
                sum(wi * Pi for wi, Pi in zip(w, Ps, strict=True)))
    mp.setattr(kalman, "_mixture", wrong)


def _transposed_switching(mp: pytest.MonkeyPatch) -> None:
    predict = kalman.IMMEstimator.predict

    def wrong(self):
        M = self.M
        self.M = M.T
        predict(self)
        self.M = M
    mp.setattr(kalman.IMMEstimator, "predict", wrong)


def _no_switching_on_predict(mp: pytest.MonkeyPatch) -> None:
    predict = kalman.IMMEstimator.predict

    def wrong(self):
        mu = self.mu
        predict(self)
        self.mu = mu  # filterpy's own bookkeeping, without the faithful reproduction
    mp.setattr(kalman.IMMEstimator, "predict", wrong)


@pytest.mark.parametrize("mutant", [_innovation_sign, _transposed_transition,
                                    _mixture_without_spread, _transposed_switching,
                                    _no_switching_on_predict])
def test_a_wrong_filter_fails_the_comparison(monkeypatch, mutant):
    mutant(monkeypatch)
    try:
        err = compare_imm(150, seed=3, M=np.array([[0.99, 0.01], [0.2, 0.8]]))
    except (OverflowError, np.linalg.LinAlgError):
        return  # diverged: the comparison fails as well
    assert max(err.values()) > 1e3 * RTOL, err


def test_the_runtime_imports_neither_filterpy_nor_scipy():
    code = ("import sys, companion.runtime.service, companion.pipeline, companion.fusion; "
            "bad = [m for m in ('filterpy', 'scipy') if m in sys.modules]; "
            "assert not bad, bad")
    got = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert got.returncode == 0, got.stderr
