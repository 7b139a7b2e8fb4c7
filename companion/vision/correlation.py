"""Tracking by normalized correlation near the predicted place (Caccia, seed 001, section 5:
a token "is searched in the proximity of its predicted position").

The measure is OpenCV's ``TM_CCOEFF_NORMED``, insensitive to gain and offset:

    r = sum T' W / sqrt(sum T'^2 * (sum W^2 - (sum W)^2 / n)),   T' = T - mean(T).

From the prediction the placements are climbed by steepest ascent over 3 x 3
neighbourhoods to the nearest local maximum. Linear-motion predictions mostly land within
a pixel of their peak, so a climb computes a few placements instead of the whole window's,
in one numba-compiled loop over all tokens rather than a ``cv2.matchTemplate`` call (and
its Fourier set-up) per token. The loop is compiled once per process, when the first
tracker is made, with no cache on disk (nothing depends on a writable directory).
"""

from __future__ import annotations

import numba
import numpy as np

FOUND, WEAK, BORDER, FLAT = 0, 1, 2, 3  # outcome of a token's search


@numba.njit(nogil=True, fastmath=True)
def _coefficient(win, y0, x0, tz, t_norm2):
    """r at the placement (x0, y0) of the zero-mean template ``tz`` in ``win``."""
    t = tz.shape[0]
    num = np.float32(0.0)
    s1 = np.float32(0.0)
    s2 = np.float32(0.0)
    for i in range(t):
        for j in range(t):
            w = win[y0 + i, x0 + j]
            num += tz[i, j] * w
            s1 += w
            s2 += w * w
    var = np.float64(s2) - np.float64(s1) * np.float64(s1) / (t * t)
    den = np.sqrt(max(var, 0.0) * t_norm2)
    return num / den if den > 1e-6 else 0.0


@numba.njit(nogil=True, fastmath=True)
def climb(windows, templates, lo, hi, min_correlation, min_std, peak, hood, cut, outcome):
    """Steepest ascent of r from the centre of each window (see the module docstring).

    ``windows`` (N, S, S) and ``templates`` (N, t, t) float32, C-contiguous; placements
    are template top-left pixels in the window, allowed in ``[lo[k], hi[k]]`` per axis
    (x, y) — where the template lies inside the image. Writes per token: ``outcome``
    (FOUND; WEAK: the peak is below ``min_correlation``; BORDER: the ascent reached the
    border of the allowed placements, where the true peak may lie outside; FLAT: the
    template cut at the peak has a standard deviation below ``min_std``), ``peak`` (x, y),
    the 3 x 3 coefficients around it in ``hood`` (for the sub-pixel fit) and the patch at
    the peak in ``cut`` (the token's next template).
    """
    n, side, _ = windows.shape
    t = templates.shape[1]
    o = side - t + 1
    tz = np.empty((t, t), np.float32)
    r = np.empty((o, o), np.float32)
    seen = np.empty((o, o), np.bool_)
    for k in range(n):
        mean = np.float32(0.0)
        for i in range(t):
            for j in range(t):
                mean += templates[k, i, j]
        mean /= t * t
        t_norm2 = 0.0
        for i in range(t):
            for j in range(t):
                v = templates[k, i, j] - mean
                tz[i, j] = v
                t_norm2 += v * v
        seen[:] = False
        cx = min(max(o // 2, lo[k, 0]), hi[k, 0])
        cy = min(max(o // 2, lo[k, 1]), hi[k, 1])
        outcome[k] = BORDER
        for _ in range(o * o):
            if cx <= lo[k, 0] or cx >= hi[k, 0] or cy <= lo[k, 1] or cy >= hi[k, 1]:
                break  # BORDER
            bx, by, best = cx, cy, -2.0
            for dy in range(-1, 2):
                for dx in range(-1, 2):
                    y, x = cy + dy, cx + dx
                    if not seen[y, x]:
                        r[y, x] = _coefficient(windows[k], y, x, tz, t_norm2)
                        seen[y, x] = True
                    if r[y, x] > best:
                        bx, by, best = x, y, r[y, x]
            if bx == cx and by == cy:
                outcome[k] = FOUND if best >= min_correlation else WEAK
                break
            cx, cy = bx, by
        peak[k, 0], peak[k, 1] = cx, cy
        if outcome[k] != FOUND:
            continue
        for dy in range(3):
            for dx in range(3):
                hood[k, dy, dx] = r[cy + dy - 1, cx + dx - 1]
        s1 = 0.0
        s2 = 0.0
        for i in range(t):
            for j in range(t):
                w = windows[k, cy + i, cx + j]
                cut[k, i, j] = w
                s1 += w
                s2 += w * w
        if s2 / (t * t) - (s1 / (t * t)) ** 2 < min_std * min_std:
            outcome[k] = FLAT


def track(windows: np.ndarray, templates: np.ndarray, lo: np.ndarray, hi: np.ndarray,
          min_correlation: float, min_std: float
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`climb` on N windows: outcome (N,), peak placements (N, 2) ``(x, y)``, 3 x 3
    neighbourhoods (N, 3, 3) and next templates (N, t, t) (valid where FOUND)."""
    n, t = len(windows), templates.shape[1]
    peak = np.zeros((n, 2), np.int64)
    hood = np.zeros((n, 3, 3), np.float32)
    cut = np.zeros((n, t, t), np.float32)
    outcome = np.zeros(n, np.int64)
    climb(np.ascontiguousarray(windows, dtype=np.float32),
          np.ascontiguousarray(templates, dtype=np.float32),
          np.ascontiguousarray(lo, dtype=np.int64), np.ascontiguousarray(hi, dtype=np.int64),
          float(min_correlation), float(min_std), peak, hood, cut, outcome)
    return outcome, peak, hood, cut


def compile_now() -> None:
    """Compile :func:`climb` before the first frame needs it."""
    track(np.zeros((1, 7, 7), np.float32), np.zeros((1, 5, 5), np.float32),
          np.zeros((1, 2), np.int64), np.full((1, 2), 2, np.int64), 0.5, 0.0)
