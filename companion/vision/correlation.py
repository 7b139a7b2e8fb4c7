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

FOUND, WEAK, BORDER, FLAT = 0, 1, 2, 3  # outcome of a token's search
_TUKEY_C = 4.685  # biweight constant, in deviations: 95 % efficiency under Gaussian noise
_MAD_TO_SIGMA = math.sqrt(math.pi / 2)  # mean absolute deviation to sigma, Gaussian noise

# The 3 x 3 neighbourhood, row by row: the first of equal maxima wins, the centre (index 4)
# only when no neighbour before it ties.
_DY = np.repeat(np.arange(-1, 2), 3)
_DX = np.tile(np.arange(-1, 2), 3)
_D3 = np.arange(-1, 2)


class _Placements:
    """r of N templates at 3 x 3 blocks of placements in their windows.

    The numerator ``sum T' W`` of a block is one product per token: the window's
    ``(t + 2) x (t + 2)`` patch under the block, read as a flat row, holds each placement's
    ``t x t`` patch as a stretch of ``(t - 1) (t + 2) + t`` values with the template's rows
    padded to that width, so a strided view (no copy) makes the nine dot products one
    ``einsum``. The window sums ``sum W`` and ``sum W^2`` of every placement come once from
    integral images (float64: the term ``sum W^2 - (sum W)^2 / n`` cancels badly in
    float32 on bright, low-contrast patches).
    """

    def __init__(self, windows: np.ndarray, templates: np.ndarray) -> None:
        n, side, _ = windows.shape
        t = templates.shape[1]
        o = side - t + 1
        tz = templates.astype(np.float64)
        tz -= tz.mean(axis=(1, 2), keepdims=True)
        t_norm2 = np.einsum("kij,kij->k", tz, tz)
        self.width = t + 2  # of a block's patch
        self.length = (t - 1) * self.width + t
        padded = np.zeros((n, t, self.width), np.float32)
        padded[:, :, :t] = tz
        self.tz = padded.reshape(n, -1)[:, :self.length]
        # One integral image of the windows stacked vertically: a box never spans two
        # (the float32 pixels summed and squared in float64 by OpenCV: no float64 copy).
        s1, s2 = cv2.integral2(windows.reshape(n * side, side), sdepth=cv2.CV_64F,
                               sqdepth=cv2.CV_64F)
        box1, box2 = (_boxes(c, n, t, o) for c in (s1, s2))
        self.spread = np.maximum(box2 - box1 * box1 / (t * t), 0.0)  # sum (W - mean W)^2
        den = np.sqrt(self.spread * t_norm2[:, None, None])
        self.inv_den = np.where(den > 1e-6, 1.0 / np.maximum(den, 1e-300), 0.0)
        s = windows.strides
        self.patches = _view(windows, (n, o - 2, o - 2, self.width, self.width),
                             (s[0], s[1], s[2], s[1], s[2]))
        self.t = t

    def block(self, k: np.ndarray, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        """r at the 3 x 3 placements centred on ``(x, y)`` of tokens ``k``, (K, 3, 3)."""
        patch = self.patches[k, y - 1, x - 1]
        s = patch.strides
        view = _view(patch, (len(k), 3, 3, self.length), (s[0], s[1], s[2], s[2]))
        num = np.einsum("kyxm,km->kyx", view, self.tz[k])
        rows, cols = (y[:, None] + _D3)[:, :, None], (x[:, None] + _D3)[:, None, :]
        return num * self.inv_den[k[:, None, None], rows, cols]


def _view(a: np.ndarray, shape: tuple[int, ...], strides: tuple[int, ...]) -> np.ndarray:
    """A strided view of the C-contiguous ``a`` (numpy's ``as_strided`` without its
    per-call cost), read-only."""
    view = np.ndarray(shape, a.dtype, a, 0, strides)
    view.flags.writeable = False
    return view


def _boxes(integral: np.ndarray, n: int, t: int, o: int) -> np.ndarray:
    """Sums of the t x t boxes at the (o, o) placements of each of n stacked windows, from
    their integral image."""
    side = integral.shape[1] - 1
    rows, cols = integral.strides
    top, bottom = (_view(integral[y:], (n, o, side + 1), (side * rows, rows, cols))
                   for y in (0, t))
    return bottom[..., t:t + o] - bottom[..., :o] - top[..., t:t + o] + top[..., :o]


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
    windows = np.ascontiguousarray(windows, np.float32)
    n, side, _ = windows.shape
    t = templates.shape[1]
    o = side - t + 1
    if n == 0:  # every token has left the image
        return (np.zeros(0, np.int64), np.zeros((0, 2), np.int64),
                np.zeros((0, 3, 3), np.float32), np.zeros((0, t, t), np.float32))
    place = _Placements(windows, np.asarray(templates))
    lo = np.asarray(lo, np.int64)
    hi = np.asarray(hi, np.int64)
    cx = np.clip(np.full(n, o // 2), lo[:, 0], hi[:, 0])
    cy = np.clip(np.full(n, o // 2), lo[:, 1], hi[:, 1])
    outcome = np.full(n, BORDER, np.int64)
    hood = np.zeros((n, 3, 3), np.float32)
    active = np.arange(n)
    for _ in range(o * o):  # each step climbs strictly: never more steps than placements
        inside = ((cx[active] > lo[active, 0]) & (cx[active] < hi[active, 0])
                  & (cy[active] > lo[active, 1]) & (cy[active] < hi[active, 1]))
        active = active[inside]  # the others stay BORDER
        if not active.size:
            break
        r = place.block(active, cy[active], cx[active])
        vals = r.reshape(-1, 9)
        best = vals.argmax(axis=1)
        stay = best == 4
        done = active[stay]
        outcome[done] = np.where(vals[stay, 4] >= min_correlation, FOUND, WEAK)
        hood[done] = r[stay]
        moving, step = active[~stay], best[~stay]
        cx[moving] += _DX[step]
        cy[moving] += _DY[step]
        active = moving
    found = np.flatnonzero(outcome == FOUND)
    flat = place.spread[found, cy[found], cx[found]] < min_std * min_std * t * t
    outcome[found[flat]] = FLAT
    cut = np.empty((n, t, t), np.float32)  # the patches at the peaks: the found ones'
    s = windows.strides
    cut[found] = _view(windows, (n, o, o, t, t), s + s[1:])[found, cy[found], cx[found]]
    return outcome, np.stack([cx, cy], axis=1), hood, cut


def refine(windows: np.ndarray, templates: np.ndarray, start: np.ndarray,
           iterations: int, margin: int = 2, rows: np.ndarray | None = None) -> np.ndarray:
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
    rows : ndarray (N,), optional
        Which of the windows and templates are refined (default: all, in order): the
        windows are then read in place, not copied.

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
    rows = np.arange(len(windows)) if rows is None else np.asarray(rows)
    n, t = len(rows), templates.shape[1]
    if n == 0 or iterations == 0:
        return np.array(start, float).reshape(n, 2)
    m = margin
    inner = t - 2 * m
    # Every per-pixel array is laid out on the (inner + 1)^2 grid the resampling leaves
    # (its last row and column are dropped): zero template, gradient and ``valid`` there.
    grid = (n, inner + 1, inner + 1)
    T = np.ascontiguousarray(templates[rows], np.float32)
    flat = T.reshape(-1)
    T0, gx, gy = (np.zeros(grid, np.float32) for _ in range(3))
    inside = (slice(None), slice(m, t - m), slice(m, t - m))
    for g, step in ((gx, 1), (gy, t)):  # central differences
        diff = np.zeros_like(flat)
        np.subtract(flat[2 * step:], flat[:-2 * step], out=diff[step:-step])
        g[:, :inner, :inner] = diff.reshape(T.shape)[inside]
        g *= 0.5
    T0[:, :inner, :inner] = T[inside]
    valid = np.zeros(grid[1:], np.float32)
    valid[:inner, :inner] = 1.0 / (inner * inner)  # means as products
    valid = valid.reshape(-1)
    T0 = T0.reshape(n, -1)
    T0 -= (T0 @ valid)[:, None]
    T0 *= valid > 0
    t_norm = np.sqrt((T0 * T0).sum(axis=1))
    gx, gy = gx.reshape(n, -1), gy.reshape(n, -1)
    G = np.stack((gx, gy), axis=1)  # (n, 2, pixels)
    GG = np.stack((gx * gx, gx * gy, gy * gy), axis=1)
    windows = np.ascontiguousarray(windows, np.float32)
    zero = np.zeros_like(T0)
    p = np.array(start, np.float64)
    for _ in range(iterations):
        P = _bilinear(windows, rows, p, inner, m)
        P -= (P @ valid)[:, None]
        e = P * (t_norm / np.maximum(np.sqrt((P * P) @ valid * (inner * inner)), 1e-9))[:, None]
        e -= T0
        # Tukey's biweight (1 - u^2)^2 for |u| < 1, u the residual over C sigma.
        u = e * (1.0 / (_TUKEY_C * _MAD_TO_SIGMA * (np.abs(e) @ valid) + 1e-6))[:, None]
        w = np.subtract(1.0, u * u, out=u)
        np.maximum(w, zero, out=w)  # (an array: the scalar's broadcast is slower)
        w *= w
        a, b, c = (GG @ w[:, :, None])[..., 0].T  # the weighted Hessian's entries
        w *= e
        gx_e, gy_e = (G @ w[:, :, None])[..., 0].T
        det = a * c - b * b
        ok = det > 1e-9
        det = np.where(ok, det, 1.0)
        step = np.stack(((c * gx_e - b * gy_e) / det, (a * gy_e - b * gx_e) / det), axis=1)
        p -= np.where(ok[:, None], step, 0.0)
    far = np.any(np.abs(p - start) > 1.0, axis=1)
    p[far] = np.asarray(start, float)[far]
    return p


def _bilinear(windows: np.ndarray, rows: np.ndarray, p: np.ndarray, side: int, margin: int
              ) -> np.ndarray:
    """The windows ``rows`` (N,) resampled bilinearly at ``p + margin + [0, side)`` per axis,
    beyond a window's edge its border pixels repeat: (N, (side + 1)^2), the patch's rows of
    ``side + 1`` whose last value, and last row, are not the resampling's.

    The patches one pixel larger are read, then interpolated as one flat row (a patch's
    last column and row mix with its neighbour's): long rows for numpy's loops.
    """
    base = np.floor(p)
    f = (p - base).astype(np.float32)
    corner = base.astype(np.int64) + margin
    pad = max(0, -int(corner.min()), int(corner.max()) + side + 1 - windows.shape[1])
    if pad:
        windows = np.pad(windows, ((0, 0), (pad, pad), (pad, pad)), mode="edge")
    n, width = len(p), side + 1
    s = windows.strides
    views = _view(windows, (len(windows), windows.shape[1] - side, windows.shape[2] - side,
                            width, width), (s[0], s[1], s[2], s[1], s[2]))
    flat = views[rows, corner[:, 1] + pad, corner[:, 0] + pad].reshape(-1)
    for step, frac in ((1, f[:, :1]), (width, f[:, 1:])):  # along x, then along y
        diff = np.empty_like(flat)
        np.subtract(flat[step:], flat[:-step], out=diff[:-step])
        diff[-step:] = 0.0
        rows = diff.reshape(n, -1)
        rows *= frac
        diff += flat
        flat = diff
    return flat.reshape(n, -1)
