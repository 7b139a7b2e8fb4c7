"""A kinematic ROV over a polyline, with a camera footprint that fits the line it sees.

Test model for companion.follow (no autopilot can run in a unit test): the body
velocities and yaw rate follow the commands through first-order lags (ArduSub's velocity
and yaw loops), the sensor reports with a delay, and the line errors come from a
least-squares line through the stretch of polyline inside the camera's footprint, the
way the vision sensor fits the centroids it finds (companion.vision.camera.line_errors).
The line may have buried stretches the camera does not see, other lines (a crossing, a
parallel one) it may report instead (:func:`pick`), and ``legs``: one straight leg
fitted at a time, kept while in view (the detector's confidence zone), as at a corner.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from companion.follow import FollowController, FollowParams
from companion.types import FollowInput
from companion.vision.camera import line_errors


def polyline(start: tuple[float, float], heading: float, legs: list[tuple[float, float]]
             ) -> np.ndarray:
    """Vertices (north, east) from ``start``: each leg turns by its angle, then runs."""
    pts = [np.asarray(start, float)]
    psi = heading
    for turn, length in legs:
        psi += turn
        pts.append(pts[-1] + length * np.array([math.cos(psi), math.sin(psi)]))
    return np.array(pts)


def sample_legs(vertices: np.ndarray, step: float = 0.01
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points every ``step`` (at most), their arc length from the start and their leg."""
    pts, arc, leg, s0 = [], [], [], 0.0
    for i, (a, b) in enumerate(zip(vertices[:-1], vertices[1:], strict=True)):
        length = float(np.linalg.norm(b - a))
        n = max(1, int(np.ceil(length / step)))
        f = np.linspace(0.0, 1.0, n, endpoint=False)
        pts.append(a + (b - a) * f[:, None])
        arc.append(s0 + length * f)
        leg.append(np.full(n, i))
        s0 += length
    return np.vstack(pts), np.concatenate(arc), np.concatenate(leg)


def pick(fits: dict, report: str, last: tuple | None) -> tuple | None:
    """Which line in view the camera reports: ``fits`` maps (line, leg) to (offset, angle,
    end_ahead, visible length, middle). Among lines, "nearest" (the smallest |offset|)
    or "longest" (the most of it in view); of a line's legs, the one reported last while
    in view (the detector's confidence zone), else its longest."""
    if not fits:
        return None
    key = (lambda k: abs(fits[k][0])) if report == "nearest" else (lambda k: -fits[k][3])
    line = min(fits, key=key)[0]
    if last in fits and last[0] == line:
        return last
    return max((k for k in fits if k[0] == line), key=lambda k: fits[k][3])


def cross_track(vertices: np.ndarray, p: np.ndarray) -> tuple[float, int]:
    """Distance from ``p`` to the polyline and the index of the nearest segment."""
    best, seg = math.inf, 0
    for i, (a, b) in enumerate(zip(vertices[:-1], vertices[1:], strict=True)):
        d = b - a
        s = np.clip(np.dot(p - a, d) / np.dot(d, d), 0.0, 1.0)
        dist = float(np.linalg.norm(p - (a + s * d)))
        if dist < best:
            best, seg = dist, i
    return best, seg


@dataclass
class Run:
    t: np.ndarray
    pos: np.ndarray  # (n, 2) north, east
    heading: np.ndarray
    surge: np.ndarray  # true body velocity
    commands: list
    line_seen: np.ndarray  # the camera reported the vehicle's own line
    reported: np.ndarray  # which line it reported: -1 none, 0 own, i others[i - 1]


def simulate(vertices: np.ndarray, start: np.ndarray, heading: float, seconds: float,
             params: FollowParams | None = None, *, fps: float = 30.0, delay_s: float = 0.1,
             tau_uv: float = 0.4, tau_r: float = 0.25, half_fov: tuple[float, float] = (
                 0.4, 0.533), noise: tuple[float, float] = (0.002, math.radians(0.3)),
             min_visible_m: float = 0.25, blind: tuple[float, float] | None = None,
             sway_bias: float = 0.0, velocity_gain: tuple[float, float] = (1.0, 1.0),
             buried: list[tuple[float, float]] = (), others: list[np.ndarray] = (),
             report: str = "nearest", legs: bool = False,
             dropout: tuple[float, float] | None = None, seed: int = 1) -> Run:
    """Close the loop for ``seconds``; ``blind`` = (t0, t1) when the image is unusable;
    ``sway_bias`` (m/s) is added to the sway the vehicle makes (an autopilot whose
    velocity estimate is off); ``velocity_gain`` scales the surge and sway it makes (an
    autopilot that reaches only part of its target, as ArduSub SITL's sway in GUIDED).
    ``buried``: (from, to) arc lengths of the line the camera does not see; ``others``:
    more lines it sees and may report instead (:func:`pick` with ``report``); ``legs``:
    each straight leg is a line of its own to the camera; ``dropout`` = (t0, t1) when it
    reports no line in a usable image (the detector missing it)."""
    rng = np.random.default_rng(seed)
    ctrl = FollowController(params or FollowParams(enabled=True))
    lines = []
    for i, v in enumerate([vertices, *others]):
        pts, arc, leg = sample_legs(v)
        keep = np.ones(len(pts), bool)
        for s0, s1 in buried if i == 0 else ():
            keep &= (arc < s0) | (arc > s1)
        lines.append((pts[keep], leg[keep] if legs else np.zeros(keep.sum(), int)))
    dt = 1.0 / fps
    pos, psi = np.asarray(start, float).copy(), heading
    vel = np.zeros(3)  # u, v, r
    pending: deque = deque()
    n_delay = int(round(delay_s / dt))
    log_t, log_p, log_h, log_u, cmds, seen_log, reported = [], [], [], [], [], [], []
    cmd = None
    last = None
    for k in range(int(seconds * fps)):
        t = k * dt
        c, s = math.cos(psi), math.sin(psi)
        usable = not (blind and blind[0] <= t < blind[1])
        fits = {}
        for i, (pts, leg) in enumerate(lines):
            rel = pts - pos
            body = np.column_stack([c * rel[:, 0] + s * rel[:, 1],
                                    -s * rel[:, 0] + c * rel[:, 1]])
            inside = (np.abs(body[:, 0]) <= half_fov[0]) & (np.abs(body[:, 1]) <= half_fov[1])
            for j in np.unique(leg[inside]) if usable else ():
                seg = body[inside & (leg == j)]
                if len(seg) * 0.01 < min_visible_m:
                    continue
                # the line stops in the view (more than 1.5 periods of 9 cm short of its edge)
                end = float(seg[:, 0].max())
                mean = seg.mean(axis=0)
                _, _, vt = np.linalg.svd(seg - mean, full_matrices=False)
                fits[(i, int(j))] = (*line_errors(mean, mean + vt[0]),
                                     end if half_fov[0] - end > 1.5 * 0.09 else math.inf,
                                     len(seg) * 0.01, (float(mean[0]), float(mean[1])))
        last = None if dropout and dropout[0] <= t < dropout[1] else pick(fits, report, last)
        ok = last is not None
        offset, angle, end_ahead, _, middle = (fits[last] if ok else (
            math.nan, math.nan, math.inf, 0.0, (math.nan, math.nan)))
        if ok:
            offset += noise[0] * rng.standard_normal()
            angle += noise[1] * rng.standard_normal()
        pending.append(FollowInput(
            t=t, line_ok=ok, line_offset_m=offset, line_angle_rad=angle, speed_ok=usable,
            u=float(vel[0]), v=float(vel[1]), altitude_ok=usable, altitude_m=1.0,
            image_usable=usable, heading_rad=psi, yaw_rate_rps=float(vel[2]),
            line_end_ahead_m=end_ahead, line_middle_m=middle))
        if len(pending) > n_delay:
            cmd = ctrl.update(pending.popleft(), engaged=True)
            cmds.append(cmd)
        target = np.zeros(3) if cmd is None else np.array([cmd.u, cmd.v, cmd.yaw_rate_rps])
        target[:2] *= velocity_gain
        tau = np.array([tau_uv, tau_uv, tau_r])
        vel += (target - vel) * (1.0 - np.exp(-dt / tau))
        v_true = vel[1] + sway_bias
        pos += dt * np.array([c * vel[0] - s * v_true, s * vel[0] + c * v_true])
        psi += dt * vel[2]
        log_t.append(t)
        log_p.append(pos.copy())
        log_h.append(psi)
        log_u.append(vel[0])
        seen_log.append(ok and last[0] == 0)
        reported.append(-1 if last is None else last[0])
    return Run(np.array(log_t), np.array(log_p), np.array(log_h), np.array(log_u), cmds,
               np.array(seen_log), np.array(reported))
