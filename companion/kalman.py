"""The linear Kalman filter and the interacting multiple model estimator, on numpy alone.

Textbook notation (Bar-Shalom, Li & Kirubarajan, *Estimation with Applications to Tracking
and Navigation*, 2001, sections 5.2 and 11.6): state ``x``, covariance ``P``, transition
``F``, process noise ``Q``, measurement matrix ``H``, measurement noise ``R``.
Written here instead of imported from filterpy, whose import pulls scipy.stats in
(half a second at every start, see docs/decisions.md).
"""

from __future__ import annotations

import math
import sys

import numpy as np


class KalmanFilter:
    """Linear Kalman filter with column-vector state ``x`` (n, 1).

    Notes
    -----
    The covariance update is Joseph's form, ``P = (I - K H) P (I - K H)' + K R K'``,
    symmetric and positive semi-definite for any gain. :attr:`log_likelihood` is that of
    the last innovation ``y`` under ``N(0, S)`` (what the IMM weighs its models by).
    """

    def __init__(self, dim_x: int, dim_z: int) -> None:
        self.x = np.zeros((dim_x, 1))
        self.P = np.eye(dim_x)
        self.F = np.eye(dim_x)
        self.Q = np.eye(dim_x)
        self.H = np.zeros((dim_z, dim_x))
        self.R = np.eye(dim_z)
        self.y = np.zeros((dim_z, 1))
        self.S = np.eye(dim_z)
        self._I = np.eye(dim_x)

    def predict(self, F: np.ndarray | None = None, Q: np.ndarray | None = None) -> None:
        """``x = F x``, ``P = F P F' + Q`` (with the filter's own F, Q unless given)."""
        F = self.F if F is None else F
        Q = self.Q if Q is None else Q
        self.x = F @ self.x
        self.P = F @ self.P @ F.T + Q

    def update(self, z: np.ndarray, R: np.ndarray | None = None,
               H: np.ndarray | None = None) -> None:
        """Correct with the measurement ``z`` (m, 1)."""
        R = self.R if R is None else R
        H = self.H if H is None else H
        self.y = z - H @ self.x
        PHT = self.P @ H.T
        self.S = H @ PHT + R
        K = PHT @ np.linalg.inv(self.S)
        self.x = self.x + K @ self.y
        I_KH = self._I - K @ H
        self.P = I_KH @ self.P @ I_KH.T + K @ R @ K.T

    @property
    def log_likelihood(self) -> float:
        y = self.y[:, 0]
        _, logdet = np.linalg.slogdet(self.S)
        return -0.5 * (float(y @ np.linalg.solve(self.S, y)) + logdet
                       + len(y) * math.log(2 * math.pi))

    @property
    def likelihood(self) -> float:
        """``exp(log_likelihood)``, never 0 (a zero would remove the model for good)."""
        return max(math.exp(self.log_likelihood), sys.float_info.min)


class IMMEstimator:
    """Interacting multiple model estimator of models sharing one state.

    Parameters
    ----------
    filters : list of KalmanFilter
        The models (same state), each with its own ``F`` and ``Q``.
    mu : ndarray (N,)
        Model probabilities.
    M : ndarray (N, N)
        Markov switching matrix, ``M[i, j]`` the probability of going from model i to j.

    Notes
    -----
    One cycle (Bar-Shalom et al. 11.6.6): mixing probabilities
    ``omega[i, j] = M[i, j] mu[i] / cbar[j]`` with ``cbar = mu M``; each model starts
    its prediction from the mixture of all models' states weighted by ``omega[:, j]``,
    and ``cbar`` is the predicted ``mu``; each update multiplies ``mu`` by the models'
    likelihoods and normalises (several updates in one cycle: independent measurements
    of the same moment, the switching applied once); the output ``x``, ``P`` is
    the probability-weighted combination, spread of the means included.
    """

    def __init__(self, filters: list[KalmanFilter], mu: np.ndarray, M: np.ndarray) -> None:
        self.filters = filters
        self.M = np.asarray(M, float)
        self.mu = np.asarray(mu, float) / np.sum(mu)
        self.x = np.zeros_like(filters[0].x)
        self.P = np.zeros_like(filters[0].P)
        self._combine()

    def _combine(self) -> None:
        self.x, self.P = _mixture([f.x for f in self.filters], [f.P for f in self.filters],
                                  self.mu)

    def predict(self) -> None:
        cbar = self.mu @ self.M
        omega = self.M * self.mu[:, None] / cbar[None, :]
        xs = [f.x for f in self.filters]
        Ps = [f.P for f in self.filters]
        for j, f in enumerate(self.filters):
            f.x, f.P = _mixture(xs, Ps, omega[:, j])
            f.predict()
        self.mu = cbar  # the predicted model probabilities
        self._combine()

    def update(self, z: np.ndarray) -> None:
        likelihood = np.empty(len(self.filters))
        for i, f in enumerate(self.filters):
            f.update(z)
            likelihood[i] = f.likelihood
        self.mu = self.mu * likelihood
        self.mu /= np.sum(self.mu)
        self._combine()


def _mixture(xs: list[np.ndarray], Ps: list[np.ndarray], w: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of a Gaussian mixture with weights ``w``."""
    x = sum(wi * xi for wi, xi in zip(w, xs, strict=True))
    P = np.zeros_like(Ps[0])
    for wi, xi, Pi in zip(w, xs, Ps, strict=True):
        d = xi - x
        P += wi * (d @ d.T + Pi)
    return x, P
