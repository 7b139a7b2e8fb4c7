"""Motion from token displacements (Caccia, seed 001, section 6).

The camera translates by ``d = (dx, dy, dz)`` (camera frame) over the frame interval.
A seabed point at normalized image coordinates ``x`` in the previous frame and depth
``Z'`` in the current one moves in the image by (eq. 11, finite form, pure translation):

    Z' (x' - x) = -dx + x dz,     Z' (y' - y) = -dy + y dz,

which is exact for a finite translation when ``Z'`` is the point's depth in the current
frame. Each token's depth comes from the laser plane ``Z = aX + bY + c`` measured on the
current frame (eq. 6: ``Z = c / (1 - a x - b y)`` in normalized coordinates). With the
heave known, the least-squares translation is the mean of the tokens' estimates (eq. 16);
without it the 2N equations are solved for (u, v, w) (eq. 17).

Derotation: with the body rates over the interval the camera's rotation ``R = exp([w dt]x)``
(camera-frame rates ``w = R_body_cam^T (p, q, r)``) is removed exactly from the current
observation: the ray ``r' = (x', y', 1)`` becomes ``R r'`` and its depth ``Z' (R r')_z``.
To first order this subtracts the pinhole rotational flow ``dx_rot = x y wx - (1 + x^2) wy +
y wz``, ``dy_rot = (1 + y^2) wx - x y wy - x wz`` (times dt).

Robustness (added to the paper): the start is an exhaustive RANSAC over the single-token
solutions of eq. 16 (one token suffices, as the paper notes), the hypothesis most tokens
agree with within ``consensus_px`` — the rigid seabed when its tokens are the largest
coherent group, even if another group (tokens caught by drifting caustics) moves
coherently too; then iteratively reweighted least squares with Tukey's biweight, scale
from the median absolute deviation.

Covariance (added to the paper): the least-squares part, from the weighted residuals and
the number of inliers, only holds for errors independent from token to token; errors all
tokens share (a drifting caustic layer leaking into every match, derotation and depth
errors) do not shrink with N. Their size is measured on the output itself, after von
Neumann's successive differences: the second difference ``v_k - 2 v_{k-1} + v_{k-2}`` of
three consecutive estimates cancels the vehicle's velocity and acceleration and has
covariance ``6 C`` for white errors of covariance ``C``. Its running mean (over
``noise_frames``), divided by 6, less the running mean of the least-squares part, is the
common-mode floor added to every estimate's covariance (projected onto the positive
semi-definite cone).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from companion.camera import CameraModel
from companion.params import param
from companion.types import TokenVelocity

_TUKEY_C = 4.685  # biweight constant for 95 % efficiency under Gaussian noise


@dataclass(frozen=True)
class MotionParams:
    min_tokens: int = param(4, "no estimate below this many tokens (inliers)", lo=1, hi=1000)
    irls_iterations: int = param(4, "reweighting iterations of the robust fit", lo=0, hi=50)
    consensus_px: float = param(
        1.0, "RANSAC start: tokens whose displacements agree within this, pixels, support "
        "one rigid-seabed hypothesis", lo=0.01, hi=50.0,
    )
    min_scale_px: float = param(
        0.05, "floor of the robust residual scale, pixels (noise of a sub-pixel match)",
        lo=1e-4, hi=10.0,
    )
    noise_frames: int = param(
        30, "frames averaged by the common-mode error floor of the covariance (successive "
        "second differences of the estimate); 0 = least-squares covariance only", lo=0, hi=10000,
    )


def token_depths(xy: np.ndarray, plane: tuple[float, float, float]) -> np.ndarray:
    """Depth of the seabed seen at normalized coordinates ``xy`` (eq. 6)."""
    a, b, c = plane
    return c / (1.0 - a * xy[:, 0] - b * xy[:, 1])


def derotate(xy: np.ndarray, depth: np.ndarray, omega_cam: np.ndarray | None, dt: float
             ) -> tuple[np.ndarray, np.ndarray]:
    """Current normalized points and depths seen from the previous frame's orientation."""
    if omega_cam is None:
        return xy, depth
    R, _ = cv2.Rodrigues(np.asarray(omega_cam, dtype=float) * dt)
    rays = np.column_stack((xy, np.ones(len(xy)))) @ R.T
    return rays[:, :2] / rays[:, 2:3], depth * rays[:, 2]


def translation_system(xy_prev: np.ndarray, xy_cur: np.ndarray, depth: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Rows of ``A d = b`` for the displacement ``d`` (eq. 17, finite form), 2 per token.

    Rows are interleaved: token i's x-equation at 2i, its y-equation at 2i + 1.
    """
    n = len(xy_prev)
    A = np.zeros((2 * n, 3))
    A[0::2, 0] = -1.0
    A[1::2, 1] = -1.0
    A[0::2, 2] = xy_prev[:, 0]
    A[1::2, 2] = xy_prev[:, 1]
    b = ((xy_cur - xy_prev) * depth[:, None]).reshape(-1)
    return A, b


def tukey_weights(r: np.ndarray, scale: float) -> np.ndarray:
    u = r / (_TUKEY_C * scale)
    return np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)


def robust_translation(A: np.ndarray, b: np.ndarray, d0: np.ndarray, N: np.ndarray,
                       iterations: int, min_scale: float, consensus: float
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tukey-IRLS solution of ``A (d0 + N s) = b`` over s, per-token weights.

    ``d0`` fixes the known part of ``d`` (the heave, eq. 16) and the columns of ``N``
    span the unknown part (eq. 16: dx, dy; eq. 17: dx, dy, dz). Returns ``d``, its
    covariance and the per-token weights. ``consensus`` is the RANSAC inlier distance in
    the units of ``b``.
    """
    An, bn = A @ N, b - A @ d0
    n_tok = len(b) // 2
    # Start: every token alone gives the rigid-seabed translation (eq. 16 with one token,
    # eq. 17 with dz = 0); the hypothesis most tokens agree with within ``consensus``
    # wins (exhaustive RANSAC), and the mean of its supporters starts the reweighting.
    # Other coherent groups (tokens following the caustic layers) then get zero weight,
    # even when together they outnumber the seabed's tokens.
    k = An.shape[1]
    blocks = An.reshape(n_tok, 2, k)[:, :, :2]
    per_token = np.linalg.solve(blocks, bn.reshape(n_tok, 2, 1))[:, :, 0]
    d2 = ((per_token[:, None, :] - per_token[None, :, :]) ** 2).sum(axis=2)
    support = d2 < consensus**2
    count = support.sum(axis=1) - np.sqrt(d2).sum(axis=1) * 1e-9 / consensus  # ties: tighter
    s = np.zeros(k)
    active = support[int(np.argmax(count))]
    s[:2] = per_token[active].mean(axis=0)
    w_prev = None
    for _ in range(iterations + 1):
        r = (bn - An @ s).reshape(-1, 2)
        r_tok = np.hypot(r[:, 0], r[:, 1])
        # Scale from the tokens in the fit (a majority of outliers must not inflate it).
        r_in = r_tok[active]
        scale = max(1.4826 * float(np.partition(r_in, len(r_in) // 2)[len(r_in) // 2]),
                    min_scale)
        w_tok = tukey_weights(r_tok, scale)
        active = w_tok > 0
        if w_tok.sum() < 1e-9:
            break
        if w_prev is not None and np.abs(w_tok - w_prev).max() < 1e-3:
            break  # converged: s already solves with these weights
        w_prev = w_tok
        w = np.repeat(w_tok, 2)
        AtW = An.T * w
        s = np.linalg.solve(AtW @ An, AtW @ bn)
    r = bn - An @ s
    w = np.repeat(w_tok, 2)
    dof = max(float(w.sum()) - An.shape[1], 1.0)
    sigma2 = float((w * r * r).sum()) / dof
    AtW = An.T * w
    cov_s = sigma2 * np.linalg.inv(AtW @ An + 1e-18 * np.eye(An.shape[1]))
    return d0 + N @ s, N @ cov_s @ N.T, w_tok


class MotionEstimator:
    """Translational velocity of the vehicle from token pairs, laser depth and heave."""

    def __init__(self, params: MotionParams, camera: CameraModel):
        self.params = params
        self.camera = camera
        self.R = camera.R_body_cam
        self._e = self.R[2]  # body z expressed in the camera frame
        self._N_heave = np.linalg.svd(self._e[None, :])[2][1:].T  # its orthogonal complement
        self._f = 0.5 * (camera.params.fx + camera.params.fy)
        self._last: list[tuple[np.ndarray, float]] = []  # up to two (u, v), dt: consecutive
        self._d2 = np.zeros((2, 2))  # running mean of the second differences' outer product
        self._ls = np.zeros((2, 2))  # running mean of the least-squares covariance
        self._n_d2 = 0

    def common_floor(self) -> np.ndarray:
        """Covariance (2 x 2, (m/s)^2) of the errors shared by all tokens (module docstring)."""
        if self._n_d2 == 0:
            return np.zeros((2, 2))
        excess = self._d2 / 6.0 - self._ls
        val, vec = np.linalg.eigh(0.5 * (excess + excess.T))
        return (vec * np.maximum(val, 0.0)) @ vec.T

    def _observe(self, uv: np.ndarray | None, cov_ls: np.ndarray, dt: float) -> None:
        """Feed one frame's estimate (None: no estimate) to the common-mode floor."""
        if uv is None or self.params.noise_frames == 0:
            self._last = []
            return
        if self._last and abs(self._last[-1][1] - dt) > 0.25 * dt:
            self._last = []  # a skipped or late frame: the differences would mix intervals
        if len(self._last) == 2:
            d2 = uv - 2.0 * self._last[1][0] + self._last[0][0]
            self._n_d2 += 1
            a = 1.0 / min(self._n_d2, self.params.noise_frames)
            self._d2 += a * (np.outer(d2, d2) - self._d2)
            self._ls += a * (cov_ls - self._ls)
        self._last = (self._last + [(uv, dt)])[-2:]

    def update(self, pairs: np.ndarray, dt: float,
               plane: tuple[float, float, float] | float,
               heave_w: float | None = None,
               rates: tuple[float, float, float] | None = None) -> TokenVelocity:
        """Body-frame (u, v, w) from this frame's token pairs (see the module docstring).

        ``pairs`` (N, 2, 2) pixels (previous, current) as TokenTracker returns them;
        ``plane`` the current frame's laser plane ``(a, b, c)`` in the camera frame, or the
        scene depth (a level seabed); ``heave_w`` the body heave (m/s, down positive, e.g.
        minus the altitude's rate), or None to solve for it (eq. 17); ``rates`` the body
        angular rates (p, q, r) over the interval, or None for no derotation.
        """
        p = self.params
        pairs = np.asarray(pairs, dtype=float).reshape(-1, 2, 2)
        n = len(pairs)
        if n < p.min_tokens or not dt > 0:
            self._last = []
            return TokenVelocity(ok=False, n_tokens=n)
        if np.isscalar(plane):
            plane = (0.0, 0.0, float(plane))
        if not np.all(np.isfinite(plane)) or plane[2] <= 0:
            self._last = []
            return TokenVelocity(ok=False, n_tokens=n)
        xy = self.camera.normalize(pairs.reshape(-1, 2)).reshape(n, 2, 2)
        xy_prev, xy_cur = xy[:, 0], xy[:, 1]
        depth = token_depths(xy_cur, plane)
        omega = None if rates is None else self.R.T @ np.asarray(rates, dtype=float)
        xy_cur, depth = derotate(xy_cur, depth, omega, dt)
        A, b = translation_system(xy_prev, xy_cur, depth)
        if heave_w is None:  # eq. 17: all three components unknown
            d0, N = np.zeros(3), np.eye(3)
        else:  # eq. 16: the body heave fixes one direction of the camera displacement
            d0, N = self._e * float(heave_w) * dt, self._N_heave
        px_to_b = float(np.partition(depth, n // 2)[n // 2]) / self._f  # a pixel, in b's units
        d, cov, w_tok = robust_translation(A, b, d0, N, p.irls_iterations,
                                           p.min_scale_px * px_to_b, p.consensus_px * px_to_b)
        inliers = int(np.count_nonzero(w_tok > 0))
        if inliers < p.min_tokens:
            self._observe(None, cov, dt)
            return TokenVelocity(ok=False, n_tokens=n, n_inliers=inliers)
        vel = self.R @ d / dt
        cov_ls = (self.R @ cov @ self.R.T / dt**2)[:2, :2]
        self._observe(vel[:2], cov_ls, dt)
        return TokenVelocity(ok=True, u=float(vel[0]), v=float(vel[1]), w=float(vel[2]),
                             cov=cov_ls + self.common_floor(), n_tokens=n, n_inliers=inliers)
