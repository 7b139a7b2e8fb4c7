"""A kinematic ROV over a polyline, with a camera footprint that fits the line it sees.

Test model for companion.follow (no autopilot can run in a unit test): the body
velocities and yaw rate follow the commands through first-order lags (ArduSub's velocity
and yaw loops), the sensor reports with a delay, and the line errors come from a
least-squares line through the stretch of polyline inside the camera's footprint, the
way the vision sensor fits the centroids it finds (companion.vision.camera.line_errors).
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


def sample(vertices: np.ndarray, step: float = 0.01) -> np.ndarray:
    out = []
    for a, b in zip(vertices[:-1], vertices[1:], strict=True):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.append(a + (b - a) * np.linspace(0.0, 1.0, n, endpoint=False)[:, None])
    out.append(vertices[-1:])
    return np.vstack(out)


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
    line_seen: np.ndarray


def simulate(vertices: np.ndarray, start: np.ndarray, heading: float, seconds: float,
             params: FollowParams | None = None, *, fps: float = 30.0, delay_s: float = 0.1,
             tau_uv: float = 0.4, tau_r: float = 0.25, half_fov: tuple[float, float] = (
                 0.4, 0.533), noise: tuple[float, float] = (0.002, math.radians(0.3)),
             min_visible_m: float = 0.25, blind: tuple[float, float] | None = None,
             sway_bias: float = 0.0, velocity_gain: tuple[float, float] = (1.0, 1.0),
             seed: int = 1) -> Run:
    """Close the loop for ``seconds``; ``blind`` = (t0, t1) when the image is unusable;
    ``sway_bias`` (m/s) is added to the sway the vehicle makes (an autopilot whose
    velocity estimate is off); ``velocity_gain`` scales the surge and sway it makes (an
    autopilot that reaches only part of its target, as ArduSub SITL's sway in GUIDED)."""
    rng = np.random.default_rng(seed)
    ctrl = FollowController(params or FollowParams(enabled=True))
    pts = sample(vertices)
    dt = 1.0 / fps
    pos, psi = np.asarray(start, float).copy(), heading
    vel = np.zeros(3)  # u, v, r
    pending: deque = deque()
    n_delay = int(round(delay_s / dt))
    log_t, log_p, log_h, log_u, cmds, seen_log = [], [], [], [], [], []
    cmd = None
    for k in range(int(seconds * fps)):
        t = k * dt
        c, s = math.cos(psi), math.sin(psi)
        rel = pts - pos
        body = np.column_stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]])
        inside = body[(np.abs(body[:, 0]) <= half_fov[0]) & (np.abs(body[:, 1]) <= half_fov[1])]
        usable = not (blind and blind[0] <= t < blind[1])
        ok = usable and len(inside) * 0.01 >= min_visible_m
        offset = angle = math.nan
        end_ahead = math.inf
        if ok:
            # the line stops in the view (more than 1.5 periods of 9 cm short of its edge)
            last = float(inside[:, 0].max())
            end_ahead = last if half_fov[0] - last > 1.5 * 0.09 else math.inf
            mean = inside.mean(axis=0)
            _, _, vt = np.linalg.svd(inside - mean, full_matrices=False)
            offset, angle = line_errors(mean, mean + vt[0])
            offset += noise[0] * rng.standard_normal()
            angle += noise[1] * rng.standard_normal()
        pending.append(FollowInput(
            t=t, line_ok=ok, line_offset_m=offset, line_angle_rad=angle, speed_ok=usable,
            u=float(vel[0]), v=float(vel[1]), altitude_ok=usable, altitude_m=1.0,
            image_usable=usable, heading_rad=psi, yaw_rate_rps=float(vel[2]),
            line_end_ahead_m=end_ahead))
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
        seen_log.append(ok)
    return Run(np.array(log_t), np.array(log_p), np.array(log_h), np.array(log_u), cmds,
               np.array(seen_log))
