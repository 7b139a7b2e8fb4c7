"""The bed's mean over the lasers' footprint from the profiles the spots swept (issue 32).

Four spots sample the bed at the corners of their footprint (Caccia, seed 001, eq. 7), not
its mean: over 20 cm ripples a 14 cm square's corners read the crests. As the vehicle moves,
a spot ahead sweeps the bed up to where a spot behind it now is; its past hits, carried
into the current frame by the odometry (the fused velocity, the attitude), are that edge's
profile. Their depths were measured from the camera's height then: the odometry's heave
(the tokens') takes most of it out, and the hits are registered by least squares where one
spot's hit lies on another's earlier track (one bed point seen from two heights); what is
left over a sweep, a ramp in time, the profile's two ends fix. The profile's residual to
the frame's laser plane, averaged along the edge, is the edge's mean bed beyond the plane;
its mean over the swept edges is the footprint's shift. The registered hits also give the
bed's depth near them (``depth_at``). Added to the paper, which fits each frame's spots.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np

HEAVE_SIGMA_MPS = 0.02  # the odometry's heave (the tokens' w) is good to this, m/s
TIE_CLOSE_M = 0.02  # ties this close measure the spots' own noise (not the bed's relief)
TIE_SIGMA_M = 0.0015  # two spots' hits on one bed point agree to this, m
SHIFT_FLOOR_M = 0.003  # a flat bed's shifts stay below this (the spots' noise, the heave's)
SHIFT_TIE_K = 2.0  # ... and below this many times the close ties' rms (compressed video)


class Tracks(NamedTuple):
    """Every spot's hits in the frames kept, (m, n) per spot column: spot ``j``'s
    ``count[j]`` hits first, in time order (its last one now when seen now); ``order``
    the frames they come from (None: every spot in every frame, the frames' own order)."""

    order: np.ndarray | None
    count: list[int]
    xy: np.ndarray  # (m, n, 2) world, m
    z: np.ndarray  # depths below the camera's start, m
    t: np.ndarray  # s


def tracks_of(frames: np.ndarray, n: int, whole: bool) -> Tracks:
    """:class:`Tracks` of the frames' rows (:class:`SweptFootprint`; ``whole``: every
    spot seen in every one); a spot not seen now has none."""
    xy, z = frames[:, 5:5 + 2 * n].reshape(-1, n, 2), frames[:, 5 + 2 * n:]
    m = len(z)
    if whole:
        return Tracks(None, [m] * n, xy, z, np.repeat(frames[:, :1], n, axis=1))
    found = np.isfinite(z)
    order = np.argsort(~found, axis=0, kind="stable")
    spots = np.arange(n)
    return Tracks(order, np.where(found[-1], found.sum(axis=0), 0).tolist(), xy[order, spots],
                  z[order, spots], frames[order, 0])


def tracks_nearest(tracks: Tracks, px: np.ndarray, py: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distance from each point ``(px, py)`` (n,) to each spot's track before now, all
    at once (a track of one earlier hit is that point). Returns the distances (n_track,
    n_point), inf where a track has no earlier hit, the nearest segment ``k`` and the
    fraction ``f`` (segment, track, point) along each segment: the nearest point lies
    at the fractional vertex index ``k + f[k]``."""
    x, y = tracks.xy[..., 0], tracks.xy[..., 1]
    m = len(x)
    whole = m > 2 and tracks.order is None  # every track every frame: no mask
    s = m - 2 if whole else m - 1  # segments searched
    x0, y0 = x[:s, :, None], y[:s, :, None]
    ax, ay = x[1:s + 1, :, None] - x0, y[1:s + 1, :, None] - y0
    f = ((px - x0) * ax + (py - y0) * ay) / np.maximum(ax * ax + ay * ay, 1e-18)
    if whole:
        f = np.minimum(np.maximum(f, 0.0), 1.0)
    else:  # a track of two: its first hit
        count = np.array(tracks.count)
        f = np.minimum(np.maximum(f, 0.0), np.where(count > 2, 1.0, 0.0)[:, None])
    d = np.hypot(x0 + f * ax - px, y0 + f * ay - py)
    if not whole:  # beyond each track's last segment
        d[np.arange(s)[:, None] > np.where(count >= 2, np.maximum(count - 3, 0), -1)] = np.inf
    return d.min(axis=0), d.argmin(axis=0), f


@functools.cache
def other_spots(n: int) -> np.ndarray:
    """(n, n): True where the track's spot and the point's differ."""
    return ~np.eye(n, dtype=bool)


@functools.cache
def heave_places(m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where in the flattened (m, m) normal matrix the heave's terms go (per frame ``k``
    from 1: ``(k, k)``, ``(k-1, k-1)``, ``(k, k-1)``, ``(k-1, k)``), and the
    regularizer's (the diagonal but the last) with its terms."""
    k = np.arange(1, m)
    return (np.column_stack((k * (m + 1), (k - 1) * (m + 1), k * m + k - 1, k * m - m + k)
                            ).ravel(), np.arange(m - 1) * (m + 1), np.full(m - 1, 1e-12))


def edge_means(tracks: Tracks, r: np.ndarray, edges: list[tuple[int, float, int]]
               ) -> list[float]:
    """Per edge ``(j, s0, i)``, the mean of the residuals ``r[:, j]`` ((m, n), as the
    tracks) along spot ``j``'s track from the fractional index ``s0`` to its last vertex
    (the spot now), by arc length, less the ramp in time that takes the residual at
    ``s0`` to spot ``i``'s now and the last one to itself (the camera's heave toward the
    bed since). All edges' vertices at once; each sum over its own vertices, as one
    edge's alone."""
    x, y, t, count = tracks.xy[..., 0], tracks.xy[..., 1], tracks.t, tracks.count
    js, starts, firsts, ends, rates, seg0 = [], [], [], [], [], []
    for j, s, i in edges:
        k = min(int(s), count[j] - 2)
        f = s - k
        x1, y1 = x[k + 1, j], y[k + 1, j]
        r0 = (1.0 - f) * r[k, j] + f * r[k + 1, j]
        t0 = (1.0 - f) * t[k, j] + f * t[k + 1, j]
        end = t[count[j] - 1, j]
        js.append(j)
        starts.append(k)
        firsts.append((r0, t0))
        ends.append(end)
        rates.append((r0 - r[count[i] - 1, i]) / (end - t0) if end - t0 > 0.0 else 0.0)
        seg0.append((x1 - (x[k, j] + f * (x1 - x[k, j])), y1 - (y[k, j] + f * (y1 - y[k, j]))))
    at = np.arange(len(js)), starts
    seg = np.hypot(x[1:] - x[:-1], y[1:] - y[:-1]).T[js]
    seg[at] = np.hypot(*np.array(seg0).T)  # from s0's point
    rs, ts = r.T[js], t.T[js]
    rs[at], ts[at] = zip(*firsts, strict=True)
    rs = rs - np.array(rates)[:, None] * (np.array(ends)[:, None] - ts)
    area = seg * 0.5 * (rs[:, 1:] + rs[:, :-1])
    means = []
    for e, (j, k) in enumerate(zip(js, starts, strict=True)):
        length = float(seg[e, k:count[j] - 1].sum())
        means.append(float(area[e, k:count[j] - 1].sum() / length)
                     if ends[e] - firsts[e][1] > 0.0 and length > 0.0 else 0.0)
    return means


class SweptFootprint:
    """The shift of the laser plane to the footprint's mean bed (module docstring).

    The frames kept are rows of one array (``t``, the heave's terms to the frame
    before, the hits' world ``xy`` and depths ``z``), frame ``k`` with serial ``first +
    k``; the ties rows of another, each with its terms of the normal equations.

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
        self._frames = np.zeros((0, 0))  # per frame kept: t, heave terms (4), xy (2n), z (n)
        self._ties = np.zeros((0, 20))  # per tie: serials a, b, b + 1; terms; row; dz; d
        self._e = np.zeros(0)  # the registration's correction per frame kept, m
        self._solved = True  # _e is the registration of the frames and ties kept
        self._first = 0  # the first frame kept's serial
        self._missed: list[bool] = []  # per frame kept, whether a spot was not seen
        self._pos: np.ndarray | None = None  # the camera's odometry position (world, m)
        self._down = 0.0  # ... and how far it has heaved down, m
        self._t: float | None = None
        self._R = np.eye(2)  # the current level frame to the world's horizontal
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
        t_last, self._t = self._t, t
        cy, sy = math.cos(yaw), math.sin(yaw)
        R = self._R = np.array(((cy, -sy), (sy, cy)))
        xy_now, z_now = self._pos + hits[:, :2] @ R.T, hits[:, 2] + self._down
        self._add_frame(t, t_last, xy_now, z_now)
        self._plane = plane
        if len(self._frames) < 2:
            return 0.0
        tracks = tracks_of(self._frames, len(hits), not any(self._missed))
        edges = self._tie(tracks, xy_now, z_now)
        if not edges:  # no shift: the registration waits for depth_at
            return 0.0
        e = self._registration()
        r = self._residual(tracks.xy, tracks.z + (e[:, None] if tracks.order is None
                                                  else e[tracks.order]))
        shifts = edge_means(tracks, r, edges)
        self.edges = len(shifts)
        shift = float(np.add.reduce(np.array(shifts)) / len(shifts))  # np.mean's, unwrapped
        return shift if abs(shift) > SHIFT_FLOOR_M and abs(shift) > SHIFT_TIE_K * self.tie_rms \
            else 0.0

    def _residual(self, xy: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Depths ``z`` at world points ``xy`` (..., 2) less the laser plane's there, now
        (m; the points' level-frame offsets by one matrix product)."""
        c, gx, gy = self._plane
        local = (xy - self._pos) @ self._R  # the current level frame
        return z - self._down - (c + gx * local[..., 0] + gy * local[..., 1])

    def _add_frame(self, t: float, t_last: float | None, xy: np.ndarray, z: np.ndarray
                   ) -> None:
        """Drop the frames older than the window (and the ties to them), append this
        one's row with its heave terms to the frame before (:meth:`_registration`)."""
        frames = self._frames
        drop = 0
        while drop < len(frames) and t - frames[drop, 0] > self.window_s:
            drop += 1
        w = 1.0 / (HEAVE_SIGMA_MPS * (t - t_last)) ** 2 if drop < len(frames) else 0.0
        row = np.concatenate(((t, w, w, -w, -w), xy.ravel(), z))
        self._frames = np.concatenate((frames[drop:].reshape(-1, len(row)), row[None]))
        self._solved = False
        self._missed.append(not all(map(math.isfinite, z.tolist())))
        if drop:
            del self._missed[:drop]
            self._first += drop
            self._ties = self._ties[self._ties[:, 1] >= self._first]

    def _tie(self, tracks: Tracks, xy_now: np.ndarray, z_now: np.ndarray
             ) -> list[tuple[int, float, int]]:
        """This frame's ties: where a spot's hit now lies within ``match_m`` of another
        spot's earlier track, that track's depth there (interpolated between its hits)
        against the hit's. Appends them to the ties, each with its terms of the normal
        equations (:meth:`_registration`), and returns the edges: per spot whose track
        passes a spot now, ``(j, s0, i)`` for the nearest such spot ``i``, at the
        fractional index ``s0`` along the track."""
        n = len(z_now)
        d, near, frac = tracks_nearest(tracks, xy_now[:, 0], xy_now[:, 1])
        pairs = np.argwhere((d < self.match_m) & (np.isfinite(z_now) & other_spots(n)))
        if not len(pairs):
            return []
        count, order, z = tracks.count, tracks.order, tracks.z
        a = self._first + len(z) - 1  # this frame's serial
        rows, best = [], {}
        for j, i in pairs.tolist():
            dist, k = float(d[j, i]), int(near[j, i])
            s0 = k + float(frac[k, j, i])
            k = min(int(s0), count[j] - 2)
            f = s0 - k
            depth = (1 - f) * z[k, j] + f * z[k + 1, j]
            b = self._first + (k if order is None else int(order[k, j]))
            w = 1.0 / (TIE_SIGMA_M + 0.1 * dist) ** 2  # each row as the dense sum's:
            row = (1.0, 0.0 - (1.0 - f), 0.0 - f)  # +1 at a, -(1 - f) at b, -f at b + 1
            dz = depth - z_now[i]
            rows.append([a, b, b + 1, *[w * (u * v) for u in row for v in row],
                         *[w * dz * u for u in row], *row, dz, dist])
            if j not in best or dist < best[j][0]:
                best[j] = (dist, s0, i)
        self._ties = np.concatenate((self._ties, rows))
        return [(j, s0, i) for j, (_, s0, i) in best.items()]

    def _registration(self) -> np.ndarray:
        """The hits' heave registered by least squares (computed once per frame, when
        asked): per frame a correction ``e`` to the odometry's heave (now 0), its changes
        from frame to frame of the odometry's noise (``HEAVE_SIGMA_MPS`` dt), and every
        tie (a spot's hit where another spot's track passed earlier: the same bed point,
        seen from two heights) equal at both ends, to ``TIE_SIGMA_M`` plus a tenth of
        the miss distance. The normal equations are summed by one ``np.bincount`` of the
        terms kept with the frames and the ties, in the order of the dense sum of outer
        products it replaces."""
        if self._solved:
            return self._e
        ties, m = self._ties, len(self._frames)
        self._solved, self._e = True, np.zeros(m)
        if len(ties):
            cols = ties[:, :3].astype(np.intp) - self._first
            heave, regular, epsilon = heave_places(m)
            places = np.concatenate((heave, (cols[:, :, None] * m + cols[:, None, :]).ravel(),
                                     regular))
            terms = np.concatenate((self._frames[1:, 1:5].ravel(), ties[:, 3:12].ravel(),
                                    epsilon))
            N = np.bincount(places, terms, m * m).reshape(m, m)
            r = np.bincount(cols.ravel(), ties[:, 12:15].ravel(), m)
            self._e[:-1] = np.linalg.solve(N[:-1, :-1], r[:-1])
        return self._e

    @property
    def tie_rms(self) -> float:
        """The close ties' (within ``TIE_CLOSE_M``) rms residual after the registration,
        m, 0 without any: they measure the spots' noise, and a shift below
        ``SHIFT_TIE_K`` times it is not taken for relief. Computed when asked (only a
        shift above ``SHIFT_FLOOR_M`` needs it)."""
        close = self._ties[self._ties[:, 19] < TIE_CLOSE_M]
        if not len(close):
            return 0.0
        e = self._registration()
        m, rows = len(e), len(close)
        cols = close[:, :3].astype(np.intp) - self._first
        A = np.bincount((np.arange(rows)[:, None] * m + cols).ravel(), close[:, 15:18].ravel(),
                        rows * m).reshape(rows, m)  # the rows as the dense ones were built
        return float(np.sqrt(np.mean((A @ e - close[:, 18]) ** 2)))

    def depth_at(self, xy: np.ndarray, radius: float) -> np.ndarray:
        """The bed's depth below the camera now (m) at level-frame horizontal points
        ``xy`` (n, 2): the laser plane's there plus the residual to it of the nearest hit
        swept within ``radius`` (less the heave since); NaN where none, or before an edge
        has measured the heave's ramp."""
        out = np.full(len(xy), np.nan)
        if not len(self._ties) or self._pos is None:
            return out
        frames = self._frames
        n = (frames.shape[1] - 5) // 3
        pts = frames[:, 5:5 + 2 * n].reshape(-1, 2)
        z = (frames[:, 5 + 2 * n:] + self._registration()[:, None]).ravel()
        keep = np.isfinite(z)
        if not keep.all():
            pts, z = pts[keep], z[keep]
        world = self._pos + xy @ self._R.T
        d2 = (world[:, 0, None] - pts[:, 0]) ** 2 + (world[:, 1, None] - pts[:, 1]) ** 2
        k = d2.argmin(axis=1)
        near = d2.min(axis=1) < radius * radius
        c, gx, gy = self._plane
        hit = (pts[k[near]] - self._pos) @ self._R  # the current level frame
        r = z[k[near]] - self._down - (c + gx * hit[:, 0] + gy * hit[:, 1])
        out[near] = c + gx * xy[near, 0] + gy * xy[near, 1] + r
        return out
