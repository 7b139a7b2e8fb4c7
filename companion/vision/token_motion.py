"""Motion from token displacements (Caccia, seed 001, section 6).

A seabed point at normalized ``x`` before and depth ``Z'`` after a camera translation ``d``
moves by (eq. 11, finite form) ``Z' (x' - x) = -dx + x dz``, ``Z' (y' - y) = -dy + y dz``,
each token's depth from the current laser plane (eq. 6). Eq. 17 solves for (u, v, w), with
the altitude's rate as a weighted prior on the heave (eq. 16 is its exact limit). The
camera's rotation, ``exp([w dt]x)`` from the body rates, is removed exactly from the rays
first; without fresh rates (camera-only), or when the image disagrees with them, the turn
about the optical axis is one more unknown (camera-only, roll and pitch too, once the laser
plane confirms them). Added: an exhaustive RANSAC over the single-token solutions picks the
largest coherent group (the rigid seabed, even when tokens caught by drifting caustics move
coherently too), then Tukey-biweight IRLS; and a floor for the errors all tokens share
(caustic leakage, derotation, depth), which do not shrink with N: von Neumann's second
difference of three estimates has covariance ``6 C`` for white errors ``C``, and its running
mean over 6, less the least-squares part, is added.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from companion.params import param
from companion.types import TokenVelocity
from companion.vision.attitude_match import GyroBias
from companion.vision.camera import CameraModel

FLOOR_CLIP = 9.0  # (3 sigma)^2: the common floor's bound on one second difference
DYNAMICS_S = 0.5  # the gyro's mean square rates over this long tell a roll or a pitch
DYNAMICS_K = 4.0  # ... once above this many times their noise's variance
EXACT_TURN_RAD = 1e-6  # a prior this tight about no turn beyond the gyro's: nothing to fuse
FIXED_INFO = 1e12  # (rad/s)^-2: a rotation rate held to its prior (1 urad/s)
REFIT_TURN_RAD = 3e-4  # a fused turn beyond this (0.15 px at the corner) is refitted
TURN_TOL_RAD = 1e-4  # a turn step below this moves an image corner by < 0.05 px
_TUKEY_C = 4.685  # biweight constant for 95 % efficiency under Gaussian noise
ANCHOR_SIGMAS = 2.0  # the anchored scale is applied once this many sigmas from 1
ANCHOR_FRAMES = 4.0  # ... averaged over about this many frames (a plane's error is slow)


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
    turn_iterations: int = param(
        5, "without the autopilot's rates: most passes that solve the turn about the "
        "optical axis with the translation (each re-derotates and refits; they stop once "
        "the turn changes by under 0.1 mrad); 0 = none", lo=0, hi=20,
    )
    tilt_window: int = param(
        20, "without the autopilot's rates: frames over which the roll and pitch the tokens "
        "show are checked against the laser plane's turn before they are used; 0 = never "
        "solved (taken as zero)", lo=0, hi=1000,
    )
    tilt_evidence: float = param(
        2.0, "... and only on frames where they cut the tokens' weighted mean squared "
        "residual this many times", lo=1.0, hi=1000.0,
    )
    tilt_tolerance_rad: float = param(
        0.02, "... they disagree where the two turns over the window differ by this plus a "
        "third of the plane's, agree where not and both exceed this; else the last "
        "verdict holds, rad",
        lo=0.0, hi=1.0,
    )
    turn_check_rps: float = param(
        0.05, "with the autopilot's rates: a turn rate about the optical axis left in the "
        "derotated token motion above this (rad/s) overrules the autopilot's", lo=0.0,
        hi=10.0,
    )
    rate_noise_rps: float = param(
        0.003, "standard deviation of the noise on the autopilot's body rates (ATTITUDE's "
        "rollspeed, pitchspeed, yawspeed), rad/s: their weight against the image's own "
        "rotation when both are fused", lo=1e-6, hi=10.0,
    )
    rate_bias_rps: float = param(
        0.002, "standard deviation of the gyro's bias at the start, rad/s per axis (it is "
        "then estimated from the image's rotation)", lo=0.0, hi=10.0,
    )
    rate_bias_walk: float = param(
        0.0005, "random walk of the gyro's bias, rad/s per sqrt(s)", lo=0.0, hi=10.0,
    )
    attitude_latency_s: float = param(
        0.0, "how much older the autopilot's ATTITUDE is than its stamp shows (the service "
        "dates it by its time_boot_ms and the fastest link delay), seconds; the frame is "
        "matched to the attitude stamped this much after its capture", lo=0.0, hi=1.0,
    )
    latency_estimate: bool = param(
        True, "estimate that latency from the image's own rotation (the delay that best "
        "aligns the gyro's rates with the tokens'); the configured one until the turns "
        "tell it",
    )
    attitude_max_age_s: float = param(
        0.2, "the autopilot's rates are used for derotation only while the ATTITUDE they "
        "come from lies within this of the frame's time, seconds; else camera-only",
        lo=0.0, hi=10.0,
    )
    heave_sigma_mps: float = param(
        0.008, "standard deviation of the heave prior (the altitude's rate) weighed against "
        "the tokens' divergence in eq. 17, m/s", lo=1e-5, hi=10.0,
    )
    noise_frames: int = param(
        30, "frames averaged by the common-mode error floor of the covariance (successive "
        "second differences of the estimate); 0 = least-squares covariance only", lo=0, hi=10000,
    )


def token_depths(xy: np.ndarray, plane: tuple[float, float, float]) -> np.ndarray:
    """Depth of the seabed seen at normalized coordinates ``xy`` (eq. 6)."""
    a, b, c = plane
    return c / (1.0 - a * xy[:, 0] - b * xy[:, 1])


def anchored_scale(Ab: np.ndarray, s: np.ndarray, z: np.ndarray, weights: np.ndarray,
                   z_known: np.ndarray, min_tokens: int) -> tuple[float, float] | None:
    """How much the fit's translation ``s`` of eq. 17 is too long, from the tokens whose
    depth is known (``z_known``, NaN where not; the depths ``z`` were the plane's):
    ``A_i s = k Z_i (x' - x)_i`` by least squares over them (``weights``, those beyond
    three robust sigmas of the median per-token ``k`` left out). A plane wrong over part
    of the image (a step tilts it) scales every token's share of ``s``; the tokens on bed
    the spots swept measure that scale whatever the others' depths. Returns ``k`` and its
    variance, None where fewer than ``min_tokens`` are known."""
    use = (weights > 0) & np.isfinite(z_known)
    if np.count_nonzero(use) < min_tokens:
        return None
    b = Ab[use, :, 3] * (z_known[use] / z[use])[:, None]  # the tokens' b at the known depth
    As = Ab[use, :, :3] @ s
    w = weights[use]
    bb = (b * b).sum(axis=1)
    k_i = (As * b).sum(axis=1) / np.maximum(bb, 1e-30)
    med = float(np.median(k_i))
    mad = 1.4826 * float(np.median(np.abs(k_i - med)))
    keep = np.abs(k_i - med) <= 3.0 * mad + 1e-9
    if np.count_nonzero(keep) < min_tokens:
        return None
    b, As, w, bb = b[keep], As[keep], w[keep], bb[keep]
    den = float(w @ bb)
    if den <= 0.0:
        return None
    k = float(w @ (As * b).sum(axis=1)) / den
    r2 = ((As - k * b) ** 2).sum(axis=1)
    var = float(w @ r2) / max(2.0 * float(w.sum()) - 1.0, 1.0) / den
    return (k, var) if k > 0 else None


def plane_depth_rate(plane: tuple[float, float, float], v_cam) -> float:
    """Rate of the plane's depth ``c`` (Z = aX + bY + c) as the camera moves at ``v_cam``
    (camera frame, m/s): ``dc/dt = a u + b v - w`` (Caccia section 6's ``w ~ -dZ/dt``,
    with a sloping seabed's share of the horizontal motion)."""
    return float(plane[0] * v_cam[0] + plane[1] * v_cam[1] - v_cam[2])


def rotation_matrix(rx: float, ry: float, rz: float) -> np.ndarray:
    """``exp([r]x)`` of the rotation vector ``r`` (Rodrigues' formula, as ``cv2.Rodrigues``,
    in plain floats: a 3-vector is not worth OpenCV's call)."""
    theta = math.sqrt(rx * rx + ry * ry + rz * rz)
    if theta < 1e-300:
        return np.eye(3)
    c, s = math.cos(theta), math.sin(theta)
    kx, ky, kz = rx / theta, ry / theta, rz / theta
    c1 = 1.0 - c
    return np.array([[c + c1 * kx * kx, c1 * kx * ky - s * kz, c1 * kx * kz + s * ky],
                     [c1 * ky * kx + s * kz, c + c1 * ky * ky, c1 * ky * kz - s * kx],
                     [c1 * kz * kx - s * ky, c1 * kz * ky + s * kx, c + c1 * kz * kz]])


def derotate(xy: np.ndarray, depth: np.ndarray, omega_cam: np.ndarray | None, dt: float
             ) -> tuple[np.ndarray, np.ndarray]:
    """Current normalized points and depths seen from the previous frame's orientation."""
    if omega_cam is None:
        return xy, depth
    wx, wy, wz = np.asarray(omega_cam, dtype=float).tolist()
    R = rotation_matrix(wx * dt, wy * dt, wz * dt)
    rays = np.dot(xy, R[:, :2].T)
    rays += R[:, 2]  # R (x, y, 1)
    z = rays[:, 2]
    return rays[:, :2] / z[:, None], depth * z


def translation_system(xy_prev: np.ndarray, xy_cur: np.ndarray, depth: np.ndarray
                       ) -> np.ndarray:
    """Per-token blocks of ``A d = b`` for the camera displacement ``d`` (eq. 17, finite
    form): token i's rows of ``A`` are ``(-1, 0, x_i)`` and ``(0, -1, y_i)``, its ``b_i``
    is ``Z' (x' - x, y' - y)``; returned is ``[A_i | b_i]`` (n, 2, 4)."""
    Ab = np.empty((len(xy_prev), 2, 4))
    Ab[:, 0, :2] = (-1.0, 0.0)
    Ab[:, 1, :2] = (0.0, -1.0)
    Ab[:, :, 2] = xy_prev
    np.subtract(xy_cur, xy_prev, out=Ab[:, :, 3])
    Ab[:, :, 3] *= depth[:, None]
    return Ab


def rotation_columns(xy: np.ndarray, depth: np.ndarray, yaw_only: bool = False
                     ) -> np.ndarray:
    """The image motion, times depth, of small rotations about the camera's x, y and z
    axes per unit angle, (n, 2, 3); ``yaw_only``: about z alone, (n, 2, 1).

    Notes
    -----
    The rotational flow (module docstring, the first-order field) of ``theta = w dt``:
    about x ``(x y, 1 + y^2)``, about y ``(-(1 + x^2), -x y)``, about the optical axis
    ``(y, -x)``. It does not depend on the depth; multiplied by ``Z'`` each joins the
    translation's rows of eq. 17 as one more unknown. About the optical axis it differs
    from a translation at first order; about x and y only by the ``x^2``, ``x y``, ``y^2``
    terms and the depths, so those two are weakly told from a translation.
    """
    x, y = xy[:, 0], xy[:, 1]
    if yaw_only:
        out = np.empty((len(xy), 2, 1))
        np.multiply(y, depth, out=out[:, 0, 0])
        np.multiply(x, -depth, out=out[:, 1, 0])
        return out
    out = np.empty((len(xy), 2, 3))
    out[:, 0, 0] = x * y
    out[:, 1, 0] = 1.0 + y * y
    out[:, 0, 1] = -(1.0 + x * x)
    out[:, 1, 1] = -out[:, 0, 0]
    out[:, 0, 2] = y
    out[:, 1, 2] = -x
    out *= depth[:, None, None]
    return out


def weighted_residual(Ab: np.ndarray, s: np.ndarray, weights: np.ndarray) -> float:
    """Weighted mean squared residual of ``A_i N s = b_i`` over the tokens."""
    r2 = _squared_residuals(Ab.reshape(-1, Ab.shape[2]), s)
    return float(np.dot(weights, r2)) / max(float(weights.sum()), 1e-12)


def _squared_residuals(Ab2: np.ndarray, s) -> np.ndarray:
    """Per token ``|b_i - A_i s|^2`` from the rows ``[A | b]`` (2n, k + 1), two per token."""
    r = np.dot(Ab2, [-float(x) for x in s] + [1.0])
    r *= r
    return r[0::2] + r[1::2]


def rotation_step(Ab: np.ndarray, columns: np.ndarray, weights: np.ndarray
                  ) -> np.ndarray | None:
    """The rotation ``theta`` (m,) left in ``A_i N s + C_i theta = b_i`` (weighted least
    squares over the translation ``s`` and ``theta`` together, per-token ``weights``), or
    None when the tokens cannot tell it from a translation (singular normal matrix).

    ``Ab`` as :func:`translation_system` returns it, ``columns`` (n, 2, m) from
    :func:`rotation_columns`.
    """
    n, _, k1 = Ab.shape
    k = k1 - 1
    M = np.concatenate((Ab[:, :, :k], columns), axis=2).reshape(2 * n, -1)  # (2n, k + m)
    Mw_T = (M * np.repeat(weights, 2)[:, None]).T
    normal = np.dot(Mw_T, M)
    rhs = np.dot(Mw_T, Ab[:, :, k].ravel())
    if k == 3 and columns.shape[2] == 1:
        return _one_rotation_step(normal.tolist(), rhs.tolist())
    try:
        sol = np.linalg.solve(normal, rhs)
    except np.linalg.LinAlgError:
        return None
    return sol[k:] if np.all(np.isfinite(sol[k:])) else None


@dataclass(frozen=True)
class FusedRotation:
    """:func:`gyro_fused_rotation`'s result (camera frame, over the frame interval)."""

    s: np.ndarray  # translation d, units of b
    theta: np.ndarray  # the rotation beyond the gyro's, fused, rad
    cov_s: np.ndarray  # covariance of s, the rotation's uncertainty included
    theta_image: np.ndarray | None  # the same from the image alone (None: undetermined)
    var_image: np.ndarray | None  # its variances, rad^2


def gyro_fused_rotation(Ab: np.ndarray, columns: np.ndarray, weights: np.ndarray,
                        prior_info: np.ndarray, prior_mean: np.ndarray,
                        heave: tuple[np.ndarray, float, float] | None = None,
                        min_var: float = 0.0, heave_var: float | None = None
                        ) -> FusedRotation | None:
    """The rotation ``theta`` left after the gyro's derotation and the translation ``s``
    of ``A_i s + C_i theta = b_i`` (eq. 17 with :func:`rotation_columns`), with a prior
    ``theta ~ N(prior_mean, diag(1 / prior_info))`` (rad, rad^-2), the heave ``e . s =
    value`` (``sigma``) as in :func:`robust_translation`, ``min_var`` the floor of the
    tokens' residual variance per axis (its ``min_scale``'s), ``heave_var`` the variance
    the heave's prior is weighed against (:func:`robust_translation`'s, from its residual
    scale; None: the tokens' here); None if singular.

    Notes
    -----
    The tokens' normal equations ``N = sum_i w_i M_i^T M_i``, ``M_i = [A_i | C_i]``, are in
    units of their residual variance ``sigma_e^2`` (from the image-alone solution): the
    fused solution is ``(N + sigma_e^2 diag(0, P)) x = r`` with ``P = prior_info``, the
    image-alone one ``N x = r``, whose covariance ``sigma_e^2 N^-1`` weighs the image's
    own turn in the bias and the latency (:mod:`companion.vision.attitude_match`). The
    rotation's uncertainty stays in ``s``'s covariance, so that the fusion trusts the
    tokens as much as the turn allows.
    """
    n = len(Ab)
    M = np.concatenate((Ab[:, :, :3], columns), axis=2).reshape(2 * n, 6)
    b = Ab[:, :, 3].ravel()
    w2 = np.repeat(weights, 2)
    Mw_T = M.T * w2
    normal = np.dot(Mw_T, M)
    rhs = np.dot(Mw_T, b)
    # By the Schur complement of the translation's block A (normal = [[A, B], [B', D]]):
    # theta = S^-1 (r_t - B' A^-1 r_s), S = D - B' A^-1 B, then s = A^-1 (r_s - B theta).
    A, B, D = normal[:3, :3], normal[:3, 3:], normal[3:, 3:]
    rs, rt = rhs[:3], rhs[3:]
    Ai = _inv3(A)
    S = None if Ai is None else D - np.dot(B.T, np.dot(Ai, B))
    Si = None if S is None else _inv3(S)
    if Si is None:
        return None
    theta0 = np.dot(Si, rt - np.dot(B.T, np.dot(Ai, rs)))
    s0 = np.dot(Ai, rs - np.dot(B, theta0))
    # the weighted residual sum of squares of a least-squares solution: b'Wb - x'r
    dof = max(2.0 * float(weights.sum()) - 9.0, 1.0)
    sigma2 = max((float(np.dot(w2, b * b)) - float(np.dot(s0, rs)) - float(np.dot(theta0, rt)))
                 / dof, min_var)
    if heave is not None:
        e, value, sigma = heave
        k = (sigma2 if heave_var is None else heave_var) / sigma**2
        e = np.asarray(e, dtype=float)
        A = A + k * (e[:, None] * e)
        rs = rs + (k * value) * e
        Ai = _inv3(A)
        S = None if Ai is None else D - np.dot(B.T, np.dot(Ai, B))
        Si = None if S is None else _inv3(S)
        if Si is None:
            return None
    g = rt - np.dot(B.T, np.dot(Ai, rs))
    theta_img, var_img = np.dot(Si, g), sigma2 * np.diagonal(Si)
    info = sigma2 * np.asarray(prior_info, dtype=float)
    Sf = S + np.diag(info)
    Sfi = _inv3(Sf)
    if Sfi is None:
        return None
    theta = np.dot(Sfi, g + info * prior_mean)
    s = np.dot(Ai, rs - np.dot(B, theta))
    AiB = np.dot(Ai, B)
    cov_s = sigma2 * (Ai + np.dot(AiB, np.dot(Sfi, AiB.T)))
    if not all(math.isfinite(c) for c in (*s.tolist(), *theta.tolist())):
        return None
    return FusedRotation(s, theta, cov_s, theta_img, var_img)


def _inv3(m: np.ndarray) -> np.ndarray | None:
    """Inverse of the symmetric 3 x 3 ``m`` (:func:`_inv_sym3`); None if singular."""
    (a, b, c), (_, d, e), (_, _, f) = m.tolist()
    i = _inv_sym3(a, b, c, d, e, f)
    return None if i is None else np.array([[i[0], i[1], i[2]], [i[1], i[3], i[4]],
                                            [i[2], i[4], i[5]]])


def residual_variance(Ab: np.ndarray, s, weights: np.ndarray, min_var: float) -> float:
    """Per-axis residual variance of the tokens in the fit (weight > 0) at ``s``, as
    :func:`robust_translation` weighs its prior: the median squared residual over
    ``2 ln 2`` (chi-square, two degrees of freedom), at least ``min_var``."""
    r2 = _squared_residuals(Ab.reshape(-1, Ab.shape[2]), s)[weights > 0]
    if len(r2) == 0:
        return min_var
    half = len(r2) // 2
    r2.partition(half)
    return max(float(r2[half]) / (2.0 * math.log(2.0)), min_var)


def _one_rotation_step(normal: list[list[float]], rhs: list[float]) -> np.ndarray | None:
    """:func:`rotation_step`'s solution for one rotation beside the translation (4 x 4
    normal equations), by the Schur complement of the translation's symmetric 3 x 3 block
    in plain floats: ``theta = (h - g' N^-1 g)^-1 (r_theta - g' N^-1 r_s)``."""
    (a, b, c, g0), (_, d, e, g1), (_, _, f, g2), (_, _, _, h) = normal
    inv = _inv_sym3(a, b, c, d, e, f)
    if inv is None:
        return None
    i00, i01, i02, i11, i12, i22 = inv
    r0, r1, r2, r3 = rhs
    u0, u1, u2 = (i00 * g0 + i01 * g1 + i02 * g2, i01 * g0 + i11 * g1 + i12 * g2,
                  i02 * g0 + i12 * g1 + i22 * g2)  # N^-1 g
    schur = h - (g0 * u0 + g1 * u1 + g2 * u2)
    if schur == 0.0:
        return None
    theta = (r3 - (u0 * r0 + u1 * r1 + u2 * r2)) / schur
    return np.array([theta]) if math.isfinite(theta) else None


def tukey_weights(r2: np.ndarray, scale: float) -> np.ndarray:
    """Tukey's biweight ``(1 - u^2)^2`` for ``|u| < 1``, else 0, at ``u = r / (c scale)``,
    from the squared residuals ``r2``."""
    t = r2 * (-1.0 / (_TUKEY_C * scale) ** 2)
    t += 1.0
    np.fmax(t, 0.0, out=t)  # fmax: a NaN residual gets weight 0, as |u| < 1 fails
    t *= t
    return t


def single_token_translations(Ab: np.ndarray, dz: float = 0.0) -> np.ndarray:
    """Every token's own rigid-seabed solution of eq. 17 with one token and ``dz`` given
    (``-dx + x dz = b_x``), rows x and y: (2, n)."""
    return (Ab[:, :, 2] * dz - Ab[:, :, 3]).T


def rigid_start(per_token: np.ndarray, consensus: float) -> np.ndarray:
    """Exhaustive RANSAC over the single-token solutions (2, n): the supporters (mask) of
    the one most tokens agree with within ``consensus``; ties go to the tighter group."""
    x, y = per_token
    d2 = x[:, None] - x
    d2 *= d2
    dy = y[:, None] - y
    dy *= dy
    d2 += dy
    support = d2 < consensus**2
    score = np.sqrt(d2)
    score *= -1e-9 / consensus
    score += support
    return support[int(score.sum(axis=1).argmax())]


def _solve_sym(m: list[float]) -> list[float] | None:
    """``M s = q`` from ``m = [M | q]`` (row-major, ``M`` symmetric 3 x 3); None if ``M``
    is singular."""
    inv = _inv_sym3(m[0], m[1], m[2], m[5], m[6], m[10])
    if inv is None:
        return None
    q0, q1, q2 = m[3], m[7], m[11]
    return [inv[0] * q0 + inv[1] * q1 + inv[2] * q2, inv[1] * q0 + inv[3] * q1 + inv[4] * q2,
            inv[2] * q0 + inv[4] * q1 + inv[5] * q2]


def _inv_sym3(a: float, b: float, c: float, d: float, e: float, f: float
              ) -> list[float] | None:
    """Upper triangle (00, 01, 02, 11, 12, 22) of the inverse of the symmetric
    ``[[a, b, c], [b, d, e], [c, e, f]]`` by its adjugate; None if singular."""
    c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
    det = a * c00 + b * c01 + c * c02
    if det == 0.0:
        return None
    return [c00 / det, c01 / det, c02 / det, (a * f - c * c) / det, (b * c - a * e) / det,
            (a * d - b * b) / det]


def _inv_sym(m: list[float]) -> np.ndarray | None:
    """Inverse of the symmetric ``M`` of ``m = [M | q]`` (see ``_solve_sym``)."""
    i = _inv_sym3(m[0], m[1], m[2], m[5], m[6], m[10])
    return None if i is None else np.array([[i[0], i[1], i[2]], [i[1], i[3], i[4]],
                                            [i[2], i[4], i[5]]])


def robust_translation(Ab: np.ndarray, iterations: int, min_scale: float, consensus: float,
                       prior: tuple[np.ndarray, float, float] | None = None
                       ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Tukey-IRLS solution ``d`` of ``A_i d = b_i`` over the tokens i (eq. 17).

    Parameters
    ----------
    Ab : (n, 2, 4) from :func:`translation_system`.
    iterations, min_scale : reweighting passes and the floor of the residual scale (units
        of ``b``).
    consensus : the RANSAC inlier distance, units of ``b``.
    prior : ``(e, value, sigma)``: ``e . d = value`` known to ``sigma`` (units of ``b``),
        one more equation of the normal equations, weighted against the tokens by their
        residual variance; None: the tokens alone.

    Returns
    -------
    ``d``, its covariance (None if the weighted normal matrix is singular), the
    per-token weights and the tokens' normal equations with them (as ``[M | q]`` of
    ``_solve_sym``, then the weights' sum; the prior left out).

    Notes
    -----
    The weighted normal equations ``sum_i w_i A_i^T [A_i | b_i]`` are one product of the
    weights with per-token terms formed once, the residuals ``[A_i | b_i] (-d, 1)`` one
    product, without the 2n x 3 matrix. The divergence that gives dz is the weakest part
    of the fit (a few tokens near the image's centre, a codec's blocks): the prior (the
    heave from the altitude's rate) holds it where the tokens cannot, and yields to them
    where they can.
    """
    Ab2 = Ab.reshape(-1, 4)
    terms = _normal_terms(Ab)
    prior_terms, dz = None, 0.0
    if prior is not None:
        e, value, sigma = prior
        e0, e1, e2 = (float(c) for c in e)
        prior_terms = np.array([e0 * e0, e0 * e1, e0 * e2, e0 * value, e1 * e0, e1 * e1,
                                e1 * e2, e1 * value, e2 * e0, e2 * e1, e2 * e2, e2 * value,
                                0.0]) / sigma**2  # e e^T | e value, then no weight
        if abs(e2) > 0.5:  # the camera looks along the body z: the prior's dz
            dz = float(value / e2)
    # Start: every token alone gives the rigid-seabed translation (eq. 17 with the prior's
    # dz, else 0: over a few dropped frames a heave's radial flow would split the tokens);
    # the hypothesis most tokens agree with within ``consensus`` wins (exhaustive
    # RANSAC), and the mean of its supporters starts the reweighting. Other coherent
    # groups (tokens following the caustic layers) then get zero weight, even when
    # together they outnumber the seabed's tokens.
    per_token = single_token_translations(Ab, dz)
    active = rigid_start(per_token, consensus)
    start = per_token[:, active]
    s = start.sum(axis=1) / start.shape[1]
    s = [float(s[0]), float(s[1]), dz]
    w_prev = None
    r2 = None
    for _ in range(iterations + 1):
        if r2 is None:
            r2 = _squared_residuals(Ab2, s)
        # Scale from the tokens in the fit (a majority of outliers must not inflate it).
        r_in = r2[active]
        half = len(r_in) // 2
        r_in.partition(half)
        scale = max(1.4826 * math.sqrt(r_in[half]), min_scale)
        w_tok = tukey_weights(r2, scale)
        active = w_tok > 0
        sums = np.dot(w_tok, terms)
        token_sums = sums.tolist()
        if token_sums[12] < 1e-9:
            break
        if prior_terms is not None:
            # A token's residual variance per axis: the median of chi-square with two
            # degrees of freedom is 2 ln 2.
            sums += ((scale / 1.4826) ** 2 / (2.0 * math.log(2.0))) * prior_terms
        if w_prev is not None and np.abs(w_tok - w_prev).max() < 1e-3:
            break  # converged: d already solves with these weights
        w_prev = w_tok
        # One token gives 2 equations: too few for (dx, dy, dz) without the prior.
        enough = prior is not None or np.count_nonzero(active) > 1
        sol = _solve_sym(sums.tolist()) if enough else None
        if sol is None:
            break  # too few tokens left for the unknowns: keep the last solution
        s = sol
        r2 = None
    return np.array(s), _fit_covariance(Ab2, s, w_tok, sums.tolist(), r2), w_tok, token_sums


def _normal_terms(Ab: np.ndarray) -> np.ndarray:
    """Per-token terms of the normal equations: ``[A_i^T A_i | A_i^T b_i]`` row-major,
    then 1 (the weights' sum), (n, 13)."""
    terms = np.empty((len(Ab), 13))
    terms[:, :-1] = (Ab[:, :, :3].transpose(0, 2, 1) @ Ab).reshape(len(Ab), -1)
    terms[:, -1] = 1.0
    return terms


def _fit_covariance(Ab2: np.ndarray, s, w_tok: np.ndarray, sums: list[float],
                    r2: np.ndarray | None = None) -> np.ndarray | None:
    """Covariance of the weighted solution ``s`` of the normal equations ``sums``: their
    inverse times the tokens' residual variance (``r2``, squared residuals, if known);
    None if singular."""
    if r2 is None:
        r2 = _squared_residuals(Ab2, s)
    sigma2 = float(np.dot(w_tok, r2)) / max(2.0 * sums[-1] - 3, 1.0)
    sums = list(sums)
    for i in (0, 5, 10):
        sums[i] += 1e-18
    inv = _inv_sym(sums)
    return None if inv is None else sigma2 * inv


def tokens_alone_dz(Ab: np.ndarray, w_tok: np.ndarray, sums: list[float]
                    ) -> tuple[float, float]:
    """The ``dz`` of eq. 17 from the tokens alone, with the robust fit's weights ``w_tok``
    and their normal equations ``sums`` (:func:`robust_translation`'s last), and its
    variance (units of ``b``); ``(nan, inf)`` where they do not determine it.

    Notes
    -----
    The fit holds ``dz`` with a prior, the altitude's rate; a filter fed that ``dz`` back
    as a measurement of its rate would count its own prediction again, and follow itself
    through a reversal of the vertical speed. What the tokens' divergence adds is this.
    """
    if np.count_nonzero(w_tok) < 2:
        return float("nan"), float("inf")
    sol = _solve_sym(sums)
    cov = None if sol is None else _fit_covariance(Ab.reshape(-1, 4), sol, w_tok, sums)
    if cov is None:
        return float("nan"), float("inf")
    return sol[2], float(cov[2, 2])


class TiltCheck:
    """Roll and pitch from the tokens, checked against the laser plane's turn.

    The tokens tell a roll or pitch from a translation only by second-order terms
    (:func:`rotation_columns`), which model errors mimic too (a drifting light layer,
    the plane's depths). A turn of the camera by ``theta`` turns the seabed's normal
    ``(-a, -b, 1)`` (eq. 6's plane) the other way: ``a`` grows by ``theta_y`` and ``b``
    falls by ``theta_x``. Over the last ``window`` frames (from a quarter of it after a
    reset) the tokens' summed roll and pitch are compared with the plane's change: they
    disagree when the two differ by ``tolerance`` plus a third of the plane's turn, agree
    when they do not and both turned by more than ``tolerance``; in between (a turn too
    small to tell, the window astride a reversal) the last verdict stands. Until a first
    agreement roll and pitch are taken as zero.
    """

    def __init__(self, window: int, tolerance: float) -> None:
        self.window = window
        self.tolerance = tolerance
        self._steps: list[tuple[float, float]] = []  # per frame: (theta_x, theta_y), tokens'
        self._planes: list[tuple[float, float]] = []  # per frame: the plane's (a, b)
        self._verdict = False

    def reset(self) -> None:
        self._steps, self._planes, self._verdict = [], [], False

    def agrees(self, theta_xy: np.ndarray, plane: tuple[float, float, float]) -> bool:
        """Record this frame's candidate turn and plane; whether the window agrees."""
        if self.window == 0 or plane[0] == 0.0 and plane[1] == 0.0:
            self.reset()  # no laser plane: a level seabed assumed, nothing to check
            return False
        tx, ty = (float(c) for c in theta_xy)
        self._steps = (self._steps + [(tx, ty)])[-self.window:]
        self._planes = (self._planes + [(float(plane[0]), float(plane[1]))])[-(self.window + 1):]
        n = len(self._planes) - 1
        if n < max(1, self.window // 4):
            return False
        # The plane's noise (a few mrad a frame) averaged over the window's two ends.
        m = max(1, n // 4)
        (a1, b1), (a0, b0) = _column_sums(self._planes[-m:]), _column_sums(self._planes[:m])
        da, db = a1 / m - a0 / m, b1 / m - b0 / m
        half = (m - 1) // 2
        steps = self._steps[-n:]  # the turns between the planes' frames
        ix, iy = _column_sums(steps[half:n - (m - 1 - half)])
        turned, seen = math.hypot(db, da), math.hypot(ix, iy)  # the plane's turn (-db, da)
        if math.hypot(ix + db, iy - da) >= self.tolerance + turned / 3.0:
            self._verdict = False
        elif turned > self.tolerance and seen > self.tolerance:
            self._verdict = True
        return self._verdict


def _column_sums(pairs: list[tuple[float, float]]) -> tuple[float, float]:
    """Sums of the first and of the second members of ``pairs``."""
    return sum(p[0] for p in pairs), sum(p[1] for p in pairs)


class MotionEstimator:
    """Translational velocity of the vehicle from token pairs, laser depth and heave."""

    def __init__(self, params: MotionParams, camera: CameraModel):
        self.params = params
        self.camera = camera
        self.R = camera.R_body_cam
        self._e = self.R[2]  # body z expressed in the camera frame
        self._f = 0.5 * (camera.params.fx + camera.params.fy)
        self._last: list[tuple[float, float, float]] = []  # up to two (u, v, dt): consecutive
        self._d2 = [0.0, 0.0, 0.0]  # running mean of the second differences' outer product
        self._ls = [0.0, 0.0, 0.0]  # running mean of the least-squares covariance (xx, xy, yy)
        self._n_d2 = 0
        self._image_rates = np.zeros(3)  # last rotation rates from the image (camera), rad/s
        self._tilt = TiltCheck(params.tilt_window, params.tilt_tolerance_rad)
        self.bias = GyroBias(params.rate_bias_rps, params.rate_bias_walk)
        # the gyro's mean square rates (camera frame), (rad/s)^2; None before the first
        self._g2: list[float] | None = None
        # the last interval's image-alone turn rate and its variances (camera frame), for
        # the latency fit; None where it was not solved
        self.image_turn: tuple[np.ndarray, np.ndarray] | None = None
        self.anchor_scale: float | None = None  # the last frame's (anchored_scale)
        self._anchor_info, self._anchor_mean = 0.0, 1.0  # its running average

    def common_floor(self) -> np.ndarray:
        """Covariance (2 x 2, (1/s)^2) of the errors shared by all tokens (module docstring)
        per unit depth: measured on the velocity divided by the laser plane's depth, it
        leaves out the lasers' own frame-to-frame jitter, which scales every token alike and
        which the fusion removes by rescaling to its smoothed altitude. The velocity's
        covariance adds it times the frame's depth squared.

        The projection onto the positive semi-definite cone in closed form: with the
        eigenvalues ``l1 >= l2`` of the symmetric excess ``E``, ``E`` itself when
        ``l2 >= 0``, zero when ``l1 <= 0``, else ``l1 v1 v1^T = l1 (E - l2 I) / (l1 - l2)``.
        """
        if self._n_d2 == 0:
            return np.zeros((2, 2))
        a, b, c = (d / 6.0 - ls for d, ls in zip(self._d2, self._ls, strict=True))
        mean, half = 0.5 * (a + c), math.hypot(0.5 * (a - c), b)
        l1, l2 = mean + half, mean - half
        if l2 >= 0.0:
            return np.array([[a, b], [b, c]])
        if l1 <= 0.0:
            return np.zeros((2, 2))
        g = l1 / (2.0 * half)
        return np.array([[g * (a - l2), g * b], [g * b, g * (c - l2)]])

    def _anchor(self, measured: tuple[float, float] | None) -> float | None:
        """The anchored scale (:func:`anchored_scale`) averaged over ``ANCHOR_FRAMES``
        by its information; None while it lies within ``ANCHOR_SIGMAS`` of 1."""
        beta = 1.0 - 1.0 / ANCHOR_FRAMES
        info, mean = self._anchor_info * beta, self._anchor_mean
        if measured is not None and measured[1] > 0:
            k, var = measured
            mean = (info * mean + k / var) / (info + 1.0 / var)
            info += 1.0 / var
        self._anchor_info, self._anchor_mean = info, mean
        if info <= 0 or abs(mean - 1.0) * math.sqrt(info) <= ANCHOR_SIGMAS:
            return None
        return mean

    def _observe(self, uv: tuple[float, float] | None, cov_ls: np.ndarray | None,
                 dt: float) -> None:
        """Feed one frame's estimate (None: no estimate) to the common-mode floor."""
        if uv is None or self.params.noise_frames == 0:
            self._last = []
            return
        if self._last and abs(self._last[-1][2] - dt) > 0.25 * dt:
            self._last = []  # a skipped or late frame: the differences would mix intervals
        if len(self._last) == 2:
            (u0, v0, _), (u1, v1, _) = self._last
            du, dv = uv[0] - 2.0 * u1 + u0, uv[1] - 2.0 * v1 + v0
            # One wild estimate (the tokens locked onto drifting snow) must not widen the
            # floor for a whole window: a second difference beyond FLOOR_CLIP times the
            # running mean square is shrunk onto that bound (a winsorised mean).
            ms, r2 = self._d2[0] + self._d2[2], du * du + dv * dv
            if self._n_d2 >= 3 and ms > 0 and r2 > FLOOR_CLIP * ms:
                k = math.sqrt(FLOOR_CLIP * ms / r2)
                du, dv = k * du, k * dv
            self._n_d2 += 1
            a = 1.0 / min(self._n_d2, self.params.noise_frames)
            (cxx, cxy), (cyx, cyy) = cov_ls.tolist()
            for acc, new in ((self._d2, (du * du, du * dv, dv * dv)),
                             (self._ls, (cxx, 0.5 * (cxy + cyx), cyy))):
                for i in range(3):
                    acc[i] += a * (new[i] - acc[i])
        self._last = (self._last + [(uv[0], uv[1], dt)])[-2:]

    def _rotation_prior(self, omega: np.ndarray, var: float, dt: float, tilt: bool
                        ) -> tuple[np.ndarray, np.ndarray]:
        """Information (rad^-2) and mean (rad) of the prior on the rotation beyond the
        derotation by ``omega`` (the gyro less its bias, camera frame) over ``dt``.

        The gyro's: ``N(0, (var + P_b) dt^2)``. Roll and pitch also the vehicle's: an ROV
        rests level, so while ``<g^2>``, the gyro's mean square over ``DYNAMICS_S``, stays
        within ``k (var + P_b)`` (``k = DYNAMICS_K``: it shows nothing above its noise)
        their true rate is held at zero (camera-only's level vehicle); where it rolls, the
        gyro's prior alone. Under a drifting light layer roll and pitch are the prior's
        alone (the image's are the light's).
        """
        w = omega.tolist()
        vg = [var + P for P in self.bias.P.tolist()]
        a = min(dt / DYNAMICS_S, 1.0) if self._g2 is not None else 1.0
        g2 = [x * x for x in w] if self._g2 is None else self._g2
        self._g2 = [g + a * (x * x - g) for g, x in zip(g2, w, strict=True)]
        dt2 = dt * dt
        info = [1.0 / (v * dt2) for v in vg]
        mean = [0.0, 0.0, 0.0]
        for k in (0, 1):
            if self._g2[k] <= DYNAMICS_K * vg[k]:  # level: held there
                mean[k], info[k] = -w[k] * dt, FIXED_INFO / dt2
            elif not tilt:
                info[k] = FIXED_INFO / dt2  # the gyro's alone
        return np.array(info), np.array(mean)

    def update(self, pairs: np.ndarray, dt: float,
               plane: tuple[float, float, float] | float,
               heave_w: float | None = None,
               rates: tuple[float, float, float] | None = None, tilt: bool = True,
               tilt_var: float = 0.0, rates_var: float | None = None,
               known_depth: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
               ) -> TokenVelocity:
        """Body-frame (u, v, w) from this frame's token pairs (see the module docstring).

        ``pairs`` (N, 2, 2) pixels (previous, current) as TokenTracker returns them;
        ``plane`` the current frame's laser plane ``(a, b, c)`` in the camera frame, or the
        scene depth (a level seabed); ``heave_w`` a prior for the body heave (m/s, down
        positive, e.g. minus the altitude's rate) of ``heave_sigma_mps``, or None: the
        tokens' divergence alone (eq. 17 either way); ``rates`` the body
        angular rates (p, q, r) over the interval, or None (camera-only); ``tilt`` whether
        roll and pitch may be solved from the image (not under a drifting light layer,
        whose flow is of their order); ``tilt_var`` the variance of the plane's ``a`` and
        ``b``, which the heave's ``a u + b v`` carries into ``altitude_rate_var``;
        ``rates_var`` the variance of the rates' noise, (rad/s)^2 (None: the
        ``rate_noise_rps`` key's); ``known_depth`` gives, for normalized points and their
        plane depths, the depths known otherwise (the spots' swept hits; NaN where not),
        which set the translation's scale (:func:`anchored_scale`).

        Notes
        -----
        Camera-only, the turn about the optical axis (the yaw of a downward camera) is an
        unknown of the fit beside the translation (:func:`rotation_step`, eqs. 16-17 with
        one more column), solved in ``turn_iterations`` passes that each derotate exactly
        and refit robustly; roll and pitch are solved likewise (two more columns) and
        used only where :class:`TiltCheck` and ``tilt_evidence`` confirm them, else taken
        as zero; where only the check is missing, the change they would make to the
        translation joins the covariance, so that the fusion trusts the tokens less while
        the check waits. With the autopilot's rates the image checks them: a turn left after
        derotation above ``turn_check_rps`` is solved for likewise (the image overrules
        the rates about the optical axis); below it, the rotation is fused: the gyro's
        (less its estimated bias, :class:`GyroBias`) is a prior on it of the rates' and the
        bias's variance (:func:`gyro_fused_rotation`), roll and pitch held to it under a
        drifting light layer. The result's ``rates`` are the body rates so used.
        """
        p = self.params
        self.image_turn = None
        pairs = np.asarray(pairs, dtype=float).reshape(-1, 2, 2)
        n = len(pairs)
        if n < p.min_tokens or not dt > 0:
            self._last = []
            return TokenVelocity(ok=False, n_tokens=n)
        if np.isscalar(plane):
            plane = (0.0, 0.0, float(plane))
        if not all(math.isfinite(x) for x in plane) or plane[2] <= 0:
            self._last = []
            return TokenVelocity(ok=False, n_tokens=n)
        xy = self.camera.normalize(pairs.reshape(-1, 2)).reshape(n, 2, 2)
        xy_prev, xy_cur = xy[:, 0], xy[:, 1]
        depth = token_depths(xy_cur, plane)
        omega = np.zeros(3) if rates is None else \
            self.R.T @ np.asarray(rates, dtype=float) - self.bias.b
        px_to_b = float(np.partition(depth, n // 2)[n // 2]) / self._f  # a pixel, in b's units
        prior = None if heave_w is None else \
            (self._e, float(heave_w) * dt, p.heave_sigma_mps * dt)

        yaw = slice(2, 3)

        def fit(theta: np.ndarray):
            """Derotate by the rates and ``theta`` (camera frame, over the interval), fit."""
            w_cam = omega + theta / dt
            cur, z = derotate(xy_cur, depth, w_cam if w_cam.any() else None, dt)
            Ab = translation_system(xy_prev, cur, z)
            return (Ab, z, *robust_translation(
                Ab, p.irls_iterations, p.min_scale_px * px_to_b, p.consensus_px * px_to_b,
                prior))

        def solve(axes: slice, theta: np.ndarray):
            """Passes that solve the rotation about ``axes`` with the translation."""
            out = fit(theta)
            for _ in range(p.turn_iterations):
                columns = rotation_columns(xy_prev, out[1], yaw_only=axes == yaw)
                step = rotation_step(out[0], columns, out[4])
                if step is None or np.abs(step).max() < TURN_TOL_RAD:
                    break
                theta = theta.copy()
                theta[axes] += step
                out = fit(theta)
            return theta, out

        from_image = rates is None and p.turn_iterations > 0
        unsolved = np.zeros(3)  # the translation's change had the roll and pitch been used
        theta = np.array([0.0, 0.0, self._image_rates[2] * dt]) if rates is None \
            else np.zeros(3)
        Ab, z, s, cov_s, w_tok, sums = fit(theta)
        if rates is not None:
            var = rates_var if rates_var is not None else p.rate_noise_rps**2
            info, mean = self._rotation_prior(omega, var, dt, tilt)
            exact = min(info.tolist()) * EXACT_TURN_RAD**2 >= 1.0 and \
                max(abs(c) for c in mean.tolist()) <= EXACT_TURN_RAD
        if rates is not None and exact and p.turn_check_rps > 0:
            # exact rates (a simulation's): the gyro's turn is the turn, the image only
            # checked about the optical axis
            step = rotation_step(Ab, rotation_columns(xy_prev, z, yaw_only=True), w_tok)
            from_image = step is not None and abs(step[0]) > p.turn_check_rps * dt
        elif rates is not None and not exact:
            min_var = (p.min_scale_px * px_to_b / 1.4826) ** 2 / (2.0 * math.log(2.0))
            heave_var = residual_variance(Ab, s, w_tok, min_var)
            fused = gyro_fused_rotation(Ab, rotation_columns(xy_prev, z), w_tok, info, mean,
                                        prior, min_var, heave_var)
            turn = None if fused is None or fused.theta_image is None else fused.theta_image
            from_image = p.turn_check_rps > 0 and turn is not None and \
                abs(turn[2]) > p.turn_check_rps * dt
            if fused is not None and not from_image and \
                    np.abs(fused.theta).max() > REFIT_TURN_RAD:
                # a turn the gyro missed by more than a fraction of a pixel: the tokens
                # reweighted with it removed, and the rest solved about it
                first = fused.theta
                Ab2, z2, _, _, w2, sums2 = fit(first)
                again = gyro_fused_rotation(Ab2, rotation_columns(xy_prev, z2), w2, info,
                                            mean - first, prior, min_var, heave_var)
                if again is not None and again.theta_image is not None:
                    Ab, z, w_tok, sums = Ab2, z2, w2, sums2
                    fused = FusedRotation(again.s, first + again.theta, again.cov_s,
                                          first + again.theta_image, again.var_image)
                    turn = fused.theta_image
            if fused is not None and not from_image:
                theta, s, cov_s = fused.theta, fused.s, fused.cov_s
                if turn is not None:
                    seen = fused.var_image.copy()
                    if not tilt:
                        seen[:2] = np.inf  # the image's roll and pitch are the light's
                    self.bias.update(turn, seen, dt, var)
                    self.image_turn = (omega + turn / dt, seen / dt**2)
        if from_image:
            if rates is not None:  # roll and pitch as their prior has them (its mean)
                theta = np.array([mean[0], mean[1], 0.0])
            theta, (Ab, z, s, cov_s, w_tok, sums) = solve(yaw, theta)
        if rates is None and p.tilt_window > 0 and tilt:
            tilted, fit3 = solve(slice(0, 3), np.append(self._image_rates[:2] * dt, theta[2]))
            better = weighted_residual(Ab, s, w_tok) >= p.tilt_evidence * weighted_residual(
                fit3[0], fit3[2], fit3[4])
            if self._tilt.agrees(tilted[:2], plane) and better:
                theta, (Ab, z, s, cov_s, w_tok, sums) = tilted, fit3
            elif better:
                unsolved = s - fit3[2]
        inliers = int(np.count_nonzero(w_tok))
        if inliers < p.min_tokens:
            self._image_rates = np.zeros(3)
            self._observe(None, None, dt)
            return TokenVelocity(ok=False, n_tokens=n, n_inliers=inliers)
        if rates is None:
            self._image_rates = theta / dt
        self.anchor_scale = None if known_depth is None else self._anchor(anchored_scale(
            Ab, s, z, w_tok, known_depth(xy_cur, depth) * (z / depth), p.min_tokens))
        if self.anchor_scale is not None:
            s = s / self.anchor_scale
            cov_s = None if cov_s is None else cov_s / self.anchor_scale**2
        w_body = self.R @ (omega + theta / dt)
        d_body = self.R @ s
        # d is in the previous frame's axes; the mean velocity of the interval lies in
        # the axes of its middle, half the turn on.
        if w_body.any():
            d_body = rotation_matrix(*(w_body * (-0.5 * dt)).tolist()) @ d_body
        u, v, w = (d_body / dt).tolist()
        if cov_s is None:
            cov_ls = np.full((2, 2), np.inf)
        else:
            T = self.R[:2]
            cov_ls = T @ cov_s @ T.T * (1.0 / dt**2)
        depth = plane[2]
        self._observe((u / depth, v / depth), cov_ls / depth**2, dt)
        v_cam = self.R.T @ (d_body / dt)
        if heave_w is None:  # the fit was the tokens' alone already
            dz = float(s[2])
            var_dz = float(cov_s[2, 2]) if cov_s is not None else float("inf")
        else:
            dz, var_dz = tokens_alone_dz(Ab, w_tok, sums)
        v_heave = np.array([v_cam[0], v_cam[1], dz / dt])
        tilt_uv = self.R[:2] @ unsolved / dt
        cov = cov_ls + self.common_floor() * depth**2 + np.outer(tilt_uv, tilt_uv)
        return TokenVelocity(ok=True, u=u, v=v, w=w, cov=cov,
                             n_tokens=n, n_inliers=inliers,
                             rates=tuple(float(c) for c in w_body), rates_from_image=from_image,
                             altitude_rate=plane_depth_rate(plane, v_heave),
                             altitude_rate_var=var_dz / dt**2
                             + tilt_var * float(v_cam[0]**2 + v_cam[1]**2))
