"""The linear Kalman filter and the interacting multiple model estimator, on numpy alone.

Textbook notation (Bar-Shalom, Li & Kirubarajan, *Estimation with Applications to Tracking
and Navigation*, 2001, sections 5.2 and 11.6): state ``x``, covariance ``P``, transition
``F``, process noise ``Q``, measurement matrix ``H``, measurement noise ``R``.
Written here instead of imported from filterpy, whose import pulls scipy.stats in
(half a second at every start, see docs/decisions.md). The fusion's matrices are 6 x 6 at
most and its measurements of one or two components: numpy's per-call cost, not the
arithmetic, is what such a filter spends, so products are ``np.dot`` (cheaper than ``@``
on 2-D arrays) and the innovation covariance of one or two components is inverted in
closed form (:func:`inv_small`).
"""

from __future__ import annotations

import math
import sys

import numpy as np

_LOG_2PI = math.log(2.0 * math.pi)


def _nonzero(det: float) -> float:
    if det == 0.0:
        raise np.linalg.LinAlgError("Singular matrix")
    return det


def inv_small(S: np.ndarray) -> np.ndarray:
    """Inverse of a square ``S``: closed forms for 1 x 1 and 2 x 2 (the adjugate),
    ``np.linalg.inv`` beyond."""
    n = S.shape[0]
    if n == 1:
        return np.array([[1.0 / _nonzero(float(S[0, 0]))]])
    if n == 2:
        (a, b), (c, d) = S.tolist()
        det = _nonzero(a * d - b * c)
        return np.array([[d / det, -b / det], [-c / det, a / det]])
    return np.linalg.inv(S)


def quadratic_logdet(y: np.ndarray, S: np.ndarray) -> tuple[float, float]:
    """``y^T S^-1 y`` and ``log |det S|`` of a vector ``y`` (m,) or (m, 1) and a square
    ``S``: closed forms for m <= 2, ``np.linalg`` beyond."""
    v = y.ravel().tolist()
    if len(v) == 1:
        s = _nonzero(float(S[0, 0]))
        return v[0] * v[0] / s, math.log(abs(s))
    if len(v) == 2:
        (a, b), (c, d) = S.tolist()
        y0, y1 = v
        det = _nonzero(a * d - b * c)
        return (d * y0 * y0 - (b + c) * y0 * y1 + a * y1 * y1) / det, math.log(abs(det))
    y = y.ravel()
    return float(y @ np.linalg.solve(S, y)), float(np.linalg.slogdet(S)[1])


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
        self.x = np.dot(F, self.x)
        self.P = np.dot(np.dot(F, self.P), F.T) + Q

    def update(self, z: np.ndarray, R: np.ndarray | None = None,
               H: np.ndarray | None = None) -> None:
        """Correct with the measurement ``z`` (m, 1)."""
        R = self.R if R is None else R
        H = self.H if H is None else H
        self.y = z - np.dot(H, self.x)
        PHT = np.dot(self.P, H.T)
        self.S = np.dot(H, PHT) + R
        K = np.dot(PHT, inv_small(self.S))
        self.x = self.x + np.dot(K, self.y)
        I_KH = self._I - np.dot(K, H)
        self.P = np.dot(np.dot(I_KH, self.P), I_KH.T) + np.dot(np.dot(K, R), K.T)

    @property
    def log_likelihood(self) -> float:
        quadratic, logdet = quadratic_logdet(self.y, self.S)
        return -0.5 * (quadratic + logdet + len(self.y) * _LOG_2PI)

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
                                  self.mu.tolist())

    def predict(self) -> None:
        mu, M = self.mu.tolist(), self.M.tolist()
        n = len(mu)
        cbar = [sum(mu[i] * M[i][j] for i in range(n)) for j in range(n)]
        xs = [f.x for f in self.filters]
        Ps = [f.P for f in self.filters]
        for j, f in enumerate(self.filters):  # omega[:, j]
            f.x, f.P = _mixture(xs, Ps, [M[i][j] * mu[i] / cbar[j] for i in range(n)])
            f.predict()
        self.mu = np.array(cbar)  # the predicted model probabilities
        self._combine()

    def update(self, z: np.ndarray) -> None:
        weighted = []
        for f, mu in zip(self.filters, self.mu.tolist(), strict=True):
            f.update(z)
            weighted.append(mu * f.likelihood)
        total = sum(weighted)
        self.mu = np.array([w / total for w in weighted])
        self._combine()


def _mixture(xs: list[np.ndarray], Ps: list[np.ndarray], w: list[float]
             ) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of a Gaussian mixture with weights ``w``: ``x = X w`` of the
    means' columns ``X``, ``P = sum w_i P_i + D diag(w) D'`` with ``D = X - x``; of two,
    ``P = w0 P0 + w1 P1 + w0 w1 (w0 + w1) d d'`` with ``d = x0 - x1``."""
    if len(xs) == 2:
        (x0, x1), (P0, P1), (w0, w1) = xs, Ps, w
        d = x0 - x1
        return w0 * x0 + w1 * x1, w0 * P0 + w1 * P1 + (w0 * w1 * (w0 + w1)) * np.dot(d, d.T)
    X = np.hstack(xs)
    x = np.dot(X, w)[:, None]
    D = X - x
    P = np.dot(D * w, D.T)
    for wi, Pi in zip(w, Ps, strict=True):
        P += wi * Pi
    return x, P
