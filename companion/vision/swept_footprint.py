"""The bed's mean over the lasers' footprint from the profiles the spots swept (issue 32).

Four spots sample the bed at the corners of their footprint (Caccia, seed 001, eq. 7), not
its mean: over 20 cm ripples a 14 cm square's corners read the crests. As the vehicle moves,
a spot ahead sweeps the bed up to where a spot behind it now is; its past hits, carried
into the current frame by the odometry (the fused velocity, the attitude's yaw), are that
edge's profile. Their depths were measured from the camera's height at the time, which
the vehicle's heave has since changed: over the fraction of a second a sweep takes the
heave is a ramp in time, and the profile's two ends, tied to the two spots now at them,
fix it. The profile's residual to the frame's laser plane, less that ramp and averaged
along the edge, is the edges' mean bed beyond the plane; its mean over the swept edges
shifts the plane. Added to the paper, which fits each frame's spots alone.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

SHIFT_FLOOR_M = 0.003  # a flat bed's shifts stay below this (the spots' noise, the heave's)


@dataclass(frozen=True)
class Sweep:
    """One frame's spot hits: ``t`` (s), their world horizontal positions (n, 2) and their
    depths below the camera then (n,), NaN for a spot not seen, less how far the camera
    has heaved down since the odometry started."""

    t: float
    xy: np.ndarray
    z: np.ndarray


def polyline_nearest(path: np.ndarray, point: np.ndarray) -> tuple[float, float]:
    """Distance from ``point`` (2,) to the polyline ``path`` (m, 2) and where along it
    the nearest point lies, as a fractional vertex index in ``[0, m - 1]``."""
    a, b = path[:-1], path[1:]
    ab = b - a
    f = np.einsum("ij,ij->i", point - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab),
                                                          1e-18)
    f = np.minimum(np.maximum(f, 0.0), 1.0)
    d = np.hypot(*(a + f[:, None] * ab - point).T)
    k = int(d.argmin())
    return float(d[k]), k + float(f[k])


def interpolate(values: np.ndarray, s: float) -> float:
    """``values`` (m,) linearly at the fractional index ``s``."""
    k = min(int(s), len(values) - 2)
    f = s - k
    return float((1.0 - f) * values[k] + f * values[k + 1])


def edge_mean(path: np.ndarray, r: np.ndarray, t: np.ndarray, s0: float, r_end0: float
              ) -> tuple[float, float]:
    """Mean of the residuals ``r`` along ``path`` from the fractional index ``s0`` to its
    last vertex (the spot now), by arc length, less the ramp in time that takes the
    residual at ``s0`` to ``r_end0`` (the residual of the spot now there) and the last
    one to itself; and that ramp's rate (m/s, the camera's heave toward the bed since)."""
    k = min(int(s0), len(path) - 2)
    r0, t0 = interpolate(r, s0), interpolate(t, s0)
    p0 = path[k] + (s0 - k) * (path[k + 1] - path[k])
    pts = np.vstack((p0, path[k + 1:]))
    rs = np.concatenate(([r0], r[k + 1:]))
    ts = np.concatenate(([t0], t[k + 1:]))
    span = ts[-1] - t0
    seg = np.hypot(*np.diff(pts, axis=0).T)
    length = float(seg.sum())
    if span <= 0.0 or length <= 0.0:
        return 0.0, 0.0
    rate = (r0 - r_end0) / span
    rs = rs - rate * (ts[-1] - ts)
    return float((seg * 0.5 * (rs[1:] + rs[:-1])).sum() / length), rate


class SweptFootprint:
    """The shift of the laser plane to the footprint's mean bed (module docstring).

    Parameters
    ----------
    window_s : float
        How long the spots' past hits are kept (the longest sweep used).
    match_m : float
        A spot's past track counts as an edge where it passes within this of another
        spot's hit now (a hovering vehicle's never does: no shift).
    """

    def __init__(self, window_s: float, match_m: float) -> None:
        self.window_s = window_s
        self.match_m = match_m
        self.reset()

    def reset(self) -> None:
        self._history: deque[Sweep] = deque()
        self._pos: np.ndarray | None = None  # the camera's odometry position (world, m)
        self._down = 0.0  # ... and how far it has heaved down, m
        self._t: float | None = None
        self._R = np.eye(2)  # the current level frame to the world's horizontal
        self._rate: float | None = None  # the heave ramp's rate, m/s (None: no edge)
        self._plane = (0.0, 0.0, 0.0)  # the last frame's laser plane (level frame)
        self.edges = 0  # edges used on the last frame

    def update(self, t: float, hits: np.ndarray, yaw: float,
               velocity: np.ndarray | None, plane: tuple[float, float, float]) -> float:
        """Take this frame's hits and return the plane's shift (m, down positive).

        ``hits`` (n, 3): the spots in the vehicle's level frame (x forward, z down; NaN
        rows for a spot not seen), ``yaw`` that frame's heading, ``velocity`` the
        camera's (north, east, down) over the interval to ``t`` (m/s; the heave, the
        tokens', takes the ramp's curvature out; None: the odometry is lost and restarts),
        ``plane`` ``(c, gx, gy)``: the laser plane's depth ``c + gx x + gy y`` in the level
        frame.
        """
        self.edges = 0
        if velocity is None or self._t is None or not t > self._t \
                or t - self._t > self.window_s:
            self.reset()
            self._pos = np.zeros(2)
        else:
            dt = t - self._t
            self._pos = self._pos + dt * velocity[:2]
            self._down += dt * float(velocity[2])
        self._t = t
        while self._history and t - self._history[0].t > self.window_s:
            self._history.popleft()
        cy, sy = math.cos(yaw), math.sin(yaw)
        R = self._R = np.array(((cy, -sy), (sy, cy)))
        now = Sweep(t, self._pos + hits[:, :2] @ R.T, hits[:, 2] + self._down)
        self._history.append(now)
        c, gx, gy = self._plane = plane

        def residual(xy: np.ndarray, z: np.ndarray) -> np.ndarray:
            local = (xy - self._pos) @ R  # the current level frame
            return z - self._down - (c + gx * local[:, 0] + gy * local[:, 1])

        seen = np.isfinite(now.z)
        r_now = residual(now.xy, now.z)
        shifts, rates = [], []
        for j in np.flatnonzero(seen):
            track = [s for s in self._history if math.isfinite(s.z[j])]
            if len(track) < 2:
                continue
            path = np.array([s.xy[j] for s in track])
            best = None
            for i in np.flatnonzero(seen):
                if i == j:
                    continue
                d, s0 = polyline_nearest(path[:-1], now.xy[i]) if len(path) > 2 else \
                    (float(np.hypot(*(path[0] - now.xy[i]))), 0.0)
                if d < self.match_m and (best is None or d < best[0]):
                    best = (d, s0, i)
            if best is None:
                continue
            _, s0, i = best
            z = np.array([s.z[j] for s in track])
            ts = np.array([s.t for s in track])
            shift, rate = edge_mean(path, residual(path, z), ts, s0, float(r_now[i]))
            shifts.append(shift)
            rates.append(rate)
        self.edges = len(shifts)
        self._rate = float(np.mean(rates)) if rates else None
        shift = float(np.mean(shifts)) if shifts else 0.0
        return shift if abs(shift) > SHIFT_FLOOR_M else 0.0

    def depth_at(self, xy: np.ndarray, radius: float) -> np.ndarray:
        """The bed's depth below the camera now (m) at level-frame horizontal points
        ``xy`` (n, 2): the laser plane's there plus the residual to it of the nearest hit
        swept within ``radius`` (less the heave since); NaN where none, or before an edge
        has measured the heave's ramp."""
        out = np.full(len(xy), np.nan)
        if self._rate is None or self._pos is None or not self._history:
            return out
        pts = np.vstack([s.xy for s in self._history])
        z = np.concatenate([s.z for s in self._history])
        age = np.concatenate([np.full(len(s.z), self._t - s.t) for s in self._history])
        keep = np.isfinite(z)
        pts, z, age = pts[keep], z[keep], age[keep]
        if not len(z):
            return out
        world = self._pos + xy @ self._R.T
        d2 = ((world[:, None, :] - pts[None, :, :]) ** 2).sum(axis=2)
        k = d2.argmin(axis=1)
        near = d2[np.arange(len(xy)), k] < radius * radius
        c, gx, gy = self._plane
        hit = (pts[k[near]] - self._pos) @ self._R  # the current level frame
        r = z[k[near]] - self._down - self._rate * age[k[near]] \
            - (c + gx * hit[:, 0] + gy * hit[:, 1])
        out[near] = c + gx * xy[near, 0] + gy * xy[near, 1] + r
        return out
