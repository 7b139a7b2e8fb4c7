"""The swept footprint as first written (issue 32): per-frame objects, one polyline search
per pair of spots, dense normal equations (one outer product per tie). Kept as the
reference :class:`companion.vision.swept_footprint.SweptFootprint` must equal bit for bit
(issue 34)."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from companion.vision.swept_footprint import (
    HEAVE_SIGMA_MPS,
    SHIFT_FLOOR_M,
    SHIFT_TIE_K,
    TIE_CLOSE_M,
    TIE_SIGMA_M,
)


@dataclass
class Sweep:
    serial: int
    t: float
    xy: np.ndarray
    z: np.ndarray
    ties: list[tuple[int, int, float, float, float]] = field(default_factory=list)
    e: float = 0.0


def polyline_nearest(path: np.ndarray, point: np.ndarray) -> tuple[float, float]:
    a, b = path[:-1], path[1:]
    ab = b - a
    f = np.einsum("ij,ij->i", point - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab),
                                                          1e-18)
    f = np.minimum(np.maximum(f, 0.0), 1.0)
    d = np.hypot(*(a + f[:, None] * ab - point).T)
    k = int(d.argmin())
    return float(d[k]), k + float(f[k])


def interpolate(values: np.ndarray, s: float) -> float:
    k = min(int(s), len(values) - 2)
    f = s - k
    return float((1.0 - f) * values[k] + f * values[k + 1])


def edge_mean(path: np.ndarray, r: np.ndarray, t: np.ndarray, s0: float, r_end0: float
              ) -> float:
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
        return 0.0
    rate = (r0 - r_end0) / span
    rs = rs - rate * (ts[-1] - ts)
    return float((seg * 0.5 * (rs[1:] + rs[:-1])).sum() / length)


class DenseFootprint:
    def __init__(self, window_s: float, match_m: float) -> None:
        self.window_s, self.match_m = window_s, match_m
        self.reset()

    def reset(self) -> None:
        self._history: deque[Sweep] = deque()
        self._serial = 0
        self._pos: np.ndarray | None = None
        self._down = 0.0
        self._t: float | None = None
        self._R = np.eye(2)
        self._registered = False
        self.tie_rms = 0.0
        self._plane = (0.0, 0.0, 0.0)
        self.edges = 0

    def update(self, t: float, hits: np.ndarray, yaw: float,
               velocity: np.ndarray | None, plane: tuple[float, float, float]) -> float:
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
        now = Sweep(self._serial, t, self._pos + hits[:, :2] @ R.T, hits[:, 2] + self._down)
        self._serial += 1
        self._history.append(now)
        c, gx, gy = self._plane = plane

        def residual(xy: np.ndarray, z: np.ndarray) -> np.ndarray:
            local = (xy - self._pos) @ R
            return z - self._down - (c + gx * local[:, 0] + gy * local[:, 1])

        seen = np.isfinite(now.z)
        edges = []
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
                if d >= self.match_m:
                    continue
                k = min(int(s0), len(track) - 2)
                f = s0 - k
                depth = (1 - f) * track[k].z[j] + f * track[k + 1].z[j]
                now.ties.append((int(i), track[k].serial, f, float(depth), d))
                if best is None or d < best[0]:
                    best = (d, s0, i)
            if best is not None:
                edges.append((j, track, path, best))
        self._register()
        r_now = residual(now.xy, now.z)
        shifts = []
        for j, track, path, (_, s0, i) in edges:
            z = np.array([s.z[j] + s.e for s in track])
            ts = np.array([s.t for s in track])
            shifts.append(edge_mean(path, residual(path, z), ts, s0, float(r_now[i])))
        self.edges = len(shifts)
        shift = float(np.mean(shifts)) if shifts else 0.0
        return shift if abs(shift) > max(SHIFT_FLOOR_M, SHIFT_TIE_K * self.tie_rms) else 0.0

    def _register(self) -> None:
        frames = list(self._history)
        m = len(frames)
        index = {s.serial: k for k, s in enumerate(frames)}
        N = np.zeros((m, m))
        r = np.zeros(m)
        for k in range(1, m):
            w = 1.0 / (HEAVE_SIGMA_MPS * (frames[k].t - frames[k - 1].t)) ** 2
            N[k, k] += w
            N[k - 1, k - 1] += w
            N[k, k - 1] -= w
            N[k - 1, k] -= w
        ties, rows, values = 0, [], []
        for a, s in enumerate(frames):
            for i, serial, f, depth, d in s.ties:
                b = index.get(serial)
                if b is None or b + 1 >= m:
                    continue
                row = np.zeros(m)
                row[a] += 1.0
                row[b] -= 1.0 - f
                row[b + 1] -= f
                w = 1.0 / (TIE_SIGMA_M + 0.1 * d) ** 2
                N += w * np.outer(row, row)
                r += w * (depth - s.z[i]) * row
                ties += 1
                if d < TIE_CLOSE_M:
                    rows.append(row)
                    values.append(depth - s.z[i])
        self._registered = ties > 0
        e = np.zeros(m)
        if ties and m > 1:
            e[:-1] = np.linalg.solve(N[:-1, :-1] + 1e-12 * np.eye(m - 1), r[:-1])
        for s, ek in zip(frames, e.tolist(), strict=True):
            s.e = ek
        self.tie_rms = float(np.sqrt(np.mean((np.array(rows) @ e - values) ** 2))) \
            if rows else 0.0

    def depth_at(self, xy: np.ndarray, radius: float) -> np.ndarray:
        out = np.full(len(xy), np.nan)
        if not self._registered or self._pos is None:
            return out
        pts = np.vstack([s.xy for s in self._history])
        z = np.concatenate([s.z + s.e for s in self._history])
        keep = np.isfinite(z)
        pts, z = pts[keep], z[keep]
        if not len(z):
            return out
        world = self._pos + xy @ self._R.T
        d2 = ((world[:, None, :] - pts[None, :, :]) ** 2).sum(axis=2)
        k = d2.argmin(axis=1)
        near = d2[np.arange(len(xy)), k] < radius * radius
        c, gx, gy = self._plane
        hit = (pts[k[near]] - self._pos) @ self._R
        r = z[k[near]] - self._down - (c + gx * hit[:, 0] + gy * hit[:, 1])
        out[near] = c + gx * xy[near, 0] + gy * xy[near, 1] + r
        return out
