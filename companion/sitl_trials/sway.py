"""Sway: body-velocity steps in GUIDED (issue 33, item 4), sent as the follower sends them
(SET_POSITION_TARGET_LOCAL_NED, MAV_FRAME_BODY_NED, zero yaw rate): sway and surge of
±0.05, ±0.1, ±0.2 m/s from rest at 2 m depth, then sway while cruising at 0.3 m/s. Figures:
the truth's steady body velocity over the command (the last STEADY_FRACTION of each step),
the 63 % rise time; targets: the sway's ratio within 10 % of the surge's from 0.1 m/s up,
and the sway ratio from rest and cruising ≥ 0.85 (cruising ≤ 1.2). Below ~0.11 m/s from
rest the ESC deadband leaves no steady thrust (docs/follow.md "The sway"): 0.05 is noted."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.sitl_trials.harness import (
    Figure,
    GroundStation,
    Session,
    TrialResult,
    ekf_in_true_north,
    prepare,
    yaw_offset,
)
from companion.types import FollowCommand
from mavlink_bridge.follow import position_target

AMPLITUDES_MPS = (0.05, 0.1, 0.2)
STEP_S = 12.0
STEADY_FRACTION = 0.4  # of each step, at its end: the steady state
RATE_HZ = 15.0  # the follower's command_rate_hz
CRUISE_MPS = 0.3  # the follower's speed_mps


@dataclass(frozen=True)
class Step:
    """One commanded body velocity (surge ``u``, sway ``v``) and what the truth made of it
    along ``axis``."""

    axis: str  # "surge" or "sway": the one stepped
    u: float  # commanded surge, m/s
    v: float  # commanded sway, m/s
    achieved: float  # steady truth body velocity along the axis, m/s
    spread: float  # its standard deviation in the steady part (a limit cycle), m/s
    rise_s: float  # from the step to 63 % of the change, s (NaN if never)

    @property
    def commanded(self) -> float:
        return self.u if self.axis == "surge" else self.v

    @property
    def ratio(self) -> float:
        return self.achieved / self.commanded


def body(vn: float, ve: float, yaw: float) -> tuple[float, float]:
    """NED horizontal velocity to body surge, sway (starboard positive)."""
    return (vn * math.cos(yaw) + ve * math.sin(yaw), -vn * math.sin(yaw) + ve * math.cos(yaw))


def fly_step(g: GroundStation, axis: str, u: float, v: float, duration: float,
             before: float, log: list) -> Step:
    """Command (u, v) for ``duration`` at RATE_HZ; ``before``: the body velocity along
    ``axis`` when the step starts (the rise is measured from it)."""
    t0 = time.monotonic()
    k = 0
    while (now := time.monotonic()) < t0 + duration:
        cmd = FollowCommand(now, "hold", "step", u=u, v=v)  # no heading: yaw rate 0
        g.send(position_target(g.target, cmd, int(1000 * now), math.nan))
        k += 1
        time.sleep(max(0.0, t0 + k / RATE_HZ - time.monotonic()))
    i = 0 if axis == "surge" else 1
    w = [s for s in g.samples if t0 <= s.t <= t0 + duration]
    log += [(s, u, v) for s in w]
    t = np.array([s.t - t0 for s in w])
    truth = np.array([body(s.vn, s.ve, s.yaw)[i] for s in w])
    steady = t >= (1.0 - STEADY_FRACTION) * duration
    achieved = float(np.mean(truth[steady]))
    reached = np.flatnonzero((truth - before) * np.sign(achieved - before)
                             >= 0.63 * abs(achieved - before))
    return Step(axis, u, v, achieved, float(np.std(truth[steady])),
                float(t[reached[0]]) if reached.size else math.nan)


def fly_steps(g: GroundStation, amplitudes=AMPLITUDES_MPS, step_s: float = STEP_S,
              cruise_mps: float = CRUISE_MPS) -> tuple[list[Step], list]:
    """Sway, then surge, from rest: for each amplitude a, +a then -a, then zero for half
    a step; then sway ±a while cruising at ``cruise_mps`` (the follower's case)."""
    steps, log = [], []
    for axis, cruise in (("sway", 0.0), ("surge", 0.0), ("sway", cruise_mps)):
        if cruise:
            fly_step(g, "surge", cruise, 0.0, step_s / 2, 0.0, log)
        for a in amplitudes:
            before = 0.0
            for speed in (a, -a):
                u, v = (speed, 0.0) if axis == "surge" else (cruise, speed)
                steps.append(fly_step(g, axis, u, v, step_s, before, log))
                before = steps[-1].achieved
            fly_step(g, axis, cruise, 0.0, step_s / 2, before, log)
    return steps, log


def table(steps: list[Step]) -> list[str]:
    lines = ["axis   u       v        truth   ratio  spread  rise (63 %)"]
    lines += [f"{s.axis:<6} {s.u:+.3f}  {s.v:+.3f}   {s.achieved:+.3f}  {s.ratio:5.2f}  "
              f"{s.spread:.3f}   {s.rise_s:.1f} s" for s in steps]
    return lines


def ekf_body(log: list) -> np.ndarray:
    """The EKF's body velocity per logged sample (LOCAL_POSITION_NED rotated by the EKF's
    north offset into true north, then by the true yaw), NaN where it had none."""
    psi = yaw_offset([s for s, _, _ in log if s.ekf is not None])
    return np.array([body(*ekf_in_true_north(s, psi)[2:], s.yaw) if s.ekf is not None
                     else (math.nan, math.nan) for s, _, _ in log])


def write_log(path: Path, log: list) -> Path:
    ekf = ekf_body(log)
    with open(path, "w") as f:
        f.write("time_s,u_cmd,v_cmd,u_truth,v_truth,u_ekf,v_ekf,yaw_rad\n")
        t0 = log[0][0].t if log else 0.0
        for (s, u, v), e in zip(log, ekf, strict=True):
            row = (s.t - t0, u, v, *body(s.vn, s.ve, s.yaw), *e, s.yaw)
            f.write(",".join(f"{x:.4f}" for x in row) + "\n")
    return path


def figures(steps: list[Step], amplitudes) -> list[Figure]:
    """Sway against surge from rest (amplitudes from 0.1 m/s up), sway from rest and
    while cruising (its mean |ratio| per amplitude: the lowest, and cruising the highest)."""
    def mean_ratio(axis: str, a: float, cruising: bool = False) -> float:
        return float(np.mean([abs(x.ratio) for x in steps if x.axis == axis
                              and abs(x.commanded) == a
                              and (axis == "surge" or (x.u != 0.0) == cruising)]))

    big = [a for a in amplitudes if a >= 0.1]
    rest = [mean_ratio("sway", a) for a in big]
    cruise = [mean_ratio("sway", a, True) for a in amplitudes]
    out = [Figure(f"sway/surge ratio from rest at {a:g} m/s",
                  mean_ratio("sway", a) / mean_ratio("surge", a), 0.9, "",
                  lower_is_better=False) for a in big]
    out += [Figure("sway ratio from rest, lowest", min(rest), 0.85, "", lower_is_better=False),
            Figure("sway ratio cruising, lowest", min(cruise), 0.85, "", lower_is_better=False),
            Figure("sway ratio cruising, highest", max(cruise), 1.2, "")]
    return out


def run(ardusub: Path, out: Path, message_set: str = "position", instance: int = 5,
        amplitudes=AMPLITUDES_MPS, step_s: float = STEP_S, **options: object) -> TrialResult:
    result = TrialResult(f"sway[{message_set}]")
    with Session(ardusub, out, f"sway-{message_set}", message_set=message_set,
                 instance=instance, **options) as s:
        prepare(s)
        g = s.gcs
        if not g.set_mode("GUIDED", timeout=5.0):
            result.figures.append(Figure("GUIDED accepted", 0.0, 1.0, "", False))
            return result
        steps, log = fly_steps(g, amplitudes, step_s)
        g.set_mode("POSHOLD")
    result.figures += figures(steps, amplitudes)
    truth = np.array([body(x.vn, x.ve, x.yaw) for x, _, _ in log])
    err = ekf_body(log) - truth
    result.notes.append("EKF body velocity - truth, RMS: surge "
                        f"{np.sqrt(np.nanmean(err[:, 0] ** 2)):.3f}, sway "
                        f"{np.sqrt(np.nanmean(err[:, 1] ** 2)):.3f} m/s")
    result.notes += table(steps)
    path = out / f"sway-{message_set}.txt"
    path.write_text("\n".join(table(steps)) + "\n")
    result.files += [path, write_log(out / f"sway-{message_set}.csv", log)]
    return result
