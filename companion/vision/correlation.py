"""Tracking by normalized correlation near the predicted place (Caccia, seed 001, section 5:
a token "is searched in the proximity of its predicted position").

The measure is OpenCV's ``TM_CCOEFF_NORMED``, insensitive to gain and offset:

    r = sum T' W / sqrt(sum T'^2 * (sum W^2 - (sum W)^2 / n)),   T' = T - mean(T).

From the prediction the placements are climbed by steepest ascent over 3 x 3
neighbourhoods to the nearest local maximum. Linear-motion predictions mostly land within
a pixel of their peak, so a climb computes a few placements instead of the whole window's,
all tokens in one numpy step per ascent step rather than a ``cv2.matchTemplate`` call (and
its Fourier set-up) per token. No compiler: see docs/decisions.md (2026-12-15).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

FOUND, WEAK, BORDER, FLAT = 0, 1, 2, 3  # outcome of a token's search
_TUKEY_C = 4.685  # biweight constant, in deviations: 95 % efficiency under Gaussian noise
_MAD_TO_SIGMA = math.sqrt(math.pi / 2)  # mean absolute deviation to sigma, Gaussian noise

# The 3 x 3 neighbourhood, row by row: the first of equal maxima wins, the centre (index 4)
# only when no neighbour before it ties.
_DY = np.repeat(np.arange(-1, 2), 3)
_DX = np.tile(np.arange(-1, 2), 3)


class _Placements:
    """r of N templates at chosen placements in their windows.

    The numerator ``sum T' W`` is one batched product per placement; the window sums
    ``sum W`` and ``sum W^2`` come from integral images (float64: the term
    ``sum W^2 - (sum W)^2 / n`` cancels badly in float32 on bright, low-contrast patches).
    """

    def __init__(self, windows: np.ndarray, templates: np.ndarray) -> None:
        n, side, _ = windows.shape
        t = templates.shape[1]
        tz = templates.astype(np.float64)
        tz -= tz.mean(axis=(1, 2), keepdims=True)
        self.t_norm2 = np.einsum("kij,kij->k", tz, tz)
        self.tz = tz.astype(np.float32).reshape(n, t * t, 1)
        # One integral image of the windows stacked vertically: a box never spans two.
        s1, s2 = cv2.integral2(windows.reshape(n * side, side), sdepth=cv2.CV_64F,
                               sqdepth=cv2.CV_64F)
        self.s1 = _per_window(s1, n, side)
        self.s2 = _per_window(s2, n, side)
        self.views = sliding_window_view(windows, (t, t), axis=(1, 2))
        self.t = t

    def r(self, k: np.ndarray, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        t = self.t
        w = self.views[k, y, x].reshape(len(k), 1, t * t)
        num = np.matmul(w, self.tz[k]).ravel()
        s1 = _box(self.s1, k, y, x, t)
        var = np.maximum(_box(self.s2, k, y, x, t) - s1 * s1 / (t * t), 0.0)
        den = np.sqrt(var * self.t_norm2[k])
        return np.where(den > 1e-6, num / np.maximum(den, 1e-300), 0.0)


def _per_window(integral: np.ndarray, n: int, side: int) -> np.ndarray:
    """(n, side + 1, side + 1) views of a stacked integral image, one per window."""
    rows = np.arange(n)[:, None] * side + np.arange(side + 1)[None, :]
    return integral[rows]


def _box(c: np.ndarray, k: np.ndarray, y: np.ndarray, x: np.ndarray, t: int) -> np.ndarray:
    return c[k, y + t, x + t] - c[k, y, x + t] - c[k, y + t, x] + c[k, y, x]


def track(windows: np.ndarray, templates: np.ndarray, lo: np.ndarray, hi: np.ndarray,
          min_correlation: float, min_std: float
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Steepest ascent of r from the centre of each window (see the module docstring).

    Parameters
    ----------
    windows, templates : ndarray (N, S, S) and (N, t, t)
        Search windows and templates, any real dtype.
    lo, hi : ndarray (N, 2)
        Allowed template top-left placements in the window, ``[lo, hi]`` per axis (x, y):
        where the template lies inside the image.
    min_correlation, min_std : float
        Peaks below ``min_correlation`` are WEAK; a patch at the peak whose standard
        deviation is below ``min_std`` is FLAT.

    Returns
    -------
    outcome : ndarray (N,)
        FOUND; WEAK; BORDER (the ascent reached the border of the allowed placements,
        where the true peak may lie outside); FLAT.
    peak : ndarray (N, 2)
        Placement ``(x, y)`` where the ascent stopped.
    hood : ndarray (N, 3, 3) float32
        The coefficients around the peak (for the sub-pixel fit), valid where FOUND.
    cut : ndarray (N, t, t) float32
        The patch at the peak (the token's next template), valid where FOUND.
    """
    windows = np.asarray(windows, np.float32)
    n, side, _ = windows.shape
    t = templates.shape[1]
    o = side - t + 1
    place = _Placements(windows, np.asarray(templates))
    r = np.zeros((n, o, o))
    seen = np.zeros((n, o, o), bool)
    lo = np.asarray(lo, np.int64)
    hi = np.asarray(hi, np.int64)
    cx = np.clip(np.full(n, o // 2), lo[:, 0], hi[:, 0])
    cy = np.clip(np.full(n, o // 2), lo[:, 1], hi[:, 1])
    outcome = np.full(n, BORDER, np.int64)
    active = np.arange(n)
    for _ in range(o * o):  # each step climbs strictly: never more steps than placements
        inside = ((cx[active] > lo[active, 0]) & (cx[active] < hi[active, 0])
                  & (cy[active] > lo[active, 1]) & (cy[active] < hi[active, 1]))
        active = active[inside]  # the others stay BORDER
        if not active.size:
            break
        k = np.repeat(active, 9)
        y = (cy[active, None] + _DY).ravel()
        x = (cx[active, None] + _DX).ravel()
        new = ~seen[k, y, x]
        r[k[new], y[new], x[new]] = place.r(k[new], y[new], x[new])
        seen[k[new], y[new], x[new]] = True
        vals = r[k, y, x].reshape(-1, 9)
        best = vals.argmax(axis=1)
        stay = best == 4
        done = active[stay]
        outcome[done] = np.where(vals[stay, 4] >= min_correlation, FOUND, WEAK)
        moving, step = active[~stay], best[~stay]
        cx[moving] += _DX[step]
        cy[moving] += _DY[step]
        active = moving
    peak = np.stack([cx, cy], axis=1)
    hood = np.zeros((n, 3, 3), np.float32)
    cut = np.zeros((n, t, t), np.float32)
    found = np.flatnonzero(outcome == FOUND)
    if found.size:
        ky, kx = cy[found], cx[found]
        hood[found] = r[found[:, None, None], ky[:, None, None] + _DY.reshape(3, 3),
                        kx[:, None, None] + _DX.reshape(3, 3)]
        cut[found] = sliding_window_view(windows, (t, t), axis=(1, 2))[found, ky, kx]
        c = cut[found].astype(np.float64)
        flat = c.var(axis=(1, 2)) < min_std * min_std
        outcome[found[flat]] = FLAT
    return outcome, peak, hood, cut


def refine(windows: np.ndarray, templates: np.ndarray, start: np.ndarray,
           iterations: int, margin: int = 2) -> np.ndarray:
    """Sub-pixel template placements by Gauss-Newton on the squared difference.

    Parameters
    ----------
    windows, templates : ndarray (N, S, S) and (N, t, t)
        As for :func:`track`.
    start : ndarray (N, 2)
        Sub-pixel placements ``(x, y)`` to start from (the parabolic peaks), inside the
        allowed placements.
    iterations : int
        Gauss-Newton steps.
    margin : int
        Template rows and columns left out at each side (their central difference would
        read beyond the template).

    Returns
    -------
    ndarray (N, 2)
        The placements, each within one pixel of its start (a step beyond is refused).

    Notes
    -----
    A parabola through three correlation samples is biased toward the integer placement
    by a fraction of a pixel that depends on the fractional shift, and all tokens share
    the shift: the bias does not average out over them. The inverse-compositional
    Lucas-Kanade step (Baker & Matthews 2004) matches the template's own linearization
    ``T(x + D) ~ T(x) + grad T D`` against the window resampled bilinearly at the
    placement (bicubic resampling, on these textures, was biased more), gain and offset
    removed as in ``TM_CCOEFF_NORMED``. The pixels are weighted by Tukey's biweight: a
    marine-snow particle crossing the window is a few bright pixels the squared
    difference would follow, and a redescending weight drops them where Huber's only
    bounded their pull.

    References
    ----------
    S. Baker and I. Matthews, "Lucas-Kanade 20 years on: a unifying framework", IJCV 56(3),
    2004, section 3.2.
    """
    n, side, _ = windows.shape
    t = templates.shape[1]
    if n == 0:
        return np.zeros((0, 2))
    m = margin
    inner = t - 2 * m
    T = np.asarray(templates, np.float32)
    gx = 0.5 * (T[:, m:t - m, m + 1:t - m + 1] - T[:, m:t - m, m - 1:t - m - 1])
    gy = 0.5 * (T[:, m + 1:t - m + 1, m:t - m] - T[:, m - 1:t - m - 1, m:t - m])
    T0 = T[:, m:t - m, m:t - m].reshape(n, -1)
    T0 = T0 - T0.mean(axis=1, keepdims=True)
    t_norm = np.sqrt((T0 * T0).sum(axis=1))
    G = np.stack((gx.reshape(n, -1), gy.reshape(n, -1)), axis=2)  # (n, inner^2, 2)
    grid = np.arange(inner, dtype=np.float32) + m
    stack = np.asarray(windows, np.float32).reshape(n * side, side)
    rows = (np.arange(n, dtype=np.float32) * side)[:, None, None]
    p = np.array(start, np.float64)
    for _ in range(iterations):
        map_x = np.broadcast_to((p[:, 0, None, None] + grid[None, None, :]).astype(np.float32),
                                (n, inner, inner)).reshape(n * inner, inner)
        map_y = np.broadcast_to((p[:, 1, None, None] + grid[None, :, None]).astype(np.float32)
                                + rows, (n, inner, inner)).reshape(n * inner, inner)
        P = cv2.remap(stack, map_x, map_y, cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_REPLICATE).reshape(n, -1)
        P -= P.mean(axis=1, keepdims=True)
        P *= (t_norm / np.maximum(np.sqrt((P * P).sum(axis=1)), 1e-9))[:, None]
        e = P - T0
        a = np.abs(e)
        scale = _MAD_TO_SIGMA * a.mean(axis=1, keepdims=True) + 1e-6
        w = np.maximum(1.0 - (a / (_TUKEY_C * scale)) ** 2, 0.0) ** 2
        GwT = (G * w[:, :, None]).transpose(0, 2, 1)  # (n, 2, inner^2)
        H = GwT @ G
        ok = np.linalg.det(H) > 1e-9
        H[~ok] = np.eye(2)
        step = np.linalg.solve(H, GwT @ e[:, :, None])[..., 0]
        p -= np.where(ok[:, None], step, 0.0)
    far = np.any(np.abs(p - start) > 1.0, axis=1)
    p[far] = np.asarray(start, float)[far]
    return p
