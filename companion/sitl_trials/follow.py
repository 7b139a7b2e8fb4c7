"""Follow: the companion steers the vehicle along the default world's line in GUIDED
(issue 14): truth cross-track RMS ≤ 3 cm and max ≤ 10 cm including the 30° bend, heading
error RMS ≤ 3° outside the bend, stop within 0.5 m past the line's end; on the murk world
(a passing 5 s cloud) it holds in the cloud and resumes by itself, and meets the track
targets outside the cloud and the re-acquisition after it."""

from __future__ import annotations

import csv
import math
import time
from pathlib import Path

import numpy as np

from companion.sim.sitl_world import Anchor
from companion.sim.world_file import WORLDS
from companion.sitl_trials.harness import Figure, Session, TrialResult, prepare, yaw_offset

BEND_HALF_WIDTH_M = 1.5  # "outside the bend": further than this along the line from it
REACQUIRE_S = 3.0  # after a cloud: the EKF's return to the vision position, not the law's
TOML = "[follow]\nenabled = true\n"


def rows_of(path: Path) -> list[dict]:
    with open(path) as f:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]


def follow_until_stopped(g, timeout_s: float = 150.0, hold_s: float = 8.0
                         ) -> tuple[float, float]:
    """GUIDED, then wait until the companion has been holding for ``hold_s`` on a lost
    line (the line's end) after having moved, or ``timeout_s``."""
    t0 = time.monotonic()  # before the request: the companion's "started" may come first
    if not g.set_mode("GUIDED", timeout=5.0):
        raise RuntimeError("GUIDED refused")
    moved = False
    while time.monotonic() - t0 < timeout_s:
        s = g.samples[-1]
        moved = moved or math.hypot(s.vn, s.ve) > 0.1
        texts = [(t, x) for t, x in g.texts if t >= t0 and x.startswith("follow:")]
        if moved and texts and texts[-1][1] == "follow: hold (line lost)" and (
                time.monotonic() - texts[-1][0] > hold_s):
            break
        time.sleep(0.1)
    return t0, time.monotonic()


def blind(rows: list[dict]) -> np.ndarray:
    """Frames in a cloud or within REACQUIRE_S after it: the vehicle has no aiding there,
    so where it goes is the autopilot's dead reckoning (murk_figures reports it)."""
    t = np.array([r["time_s"] for r in rows])
    cloud = np.array([r["in_cloud"] == 1.0 for r in rows])
    out = cloud.copy()
    for t_end in t[1:][cloud[:-1] & ~cloud[1:]]:
        out |= (t >= t_end) & (t < t_end + REACQUIRE_S)
    return out


def track_figures(rows: list[dict], world: str, anchor_yaw: float, result: TrialResult
                  ) -> dict:
    """Cross-track, heading and end figures of the truth against the world's line, over
    the frames where the vehicle can see (not :func:`blind`).

    ``anchor_yaw``: the heading of the companion's first frame, where the world was
    anchored (the vehicle sits still, disarmed, then).
    """
    line = WORLDS[world].line(Anchor(0.0, 0.0, anchor_yaw))
    corner = float(np.hypot(*np.subtract(line.vertices[1], line.vertices[0])))
    xi, eta, head_err = [], [], []
    for r in rows:
        p = np.array([r["north_m"], r["east_m"]])
        a, d = line.to_path(p)
        _, tangent = line.nearest(p)
        xi.append(a)
        eta.append(d)
        err = r["yaw_rad"] - math.atan2(tangent[1], tangent[0])
        head_err.append((err + math.pi) % (2 * math.pi) - math.pi)
    xi, eta, head_err = np.array(xi), np.array(eta), np.degrees(head_err)
    on = (xi <= line.length_m) & ~blind(rows)
    straight = on & (np.abs(xi - corner) > BEND_HALF_WIDTH_M)
    result.figures += [
        Figure("truth cross-track RMS", 100 * float(np.sqrt(np.mean(eta[on] ** 2))), 3.0, "cm"),
        Figure("truth cross-track max", 100 * float(np.abs(eta[on]).max()), 10.0, "cm"),
        Figure("heading error RMS outside the bend",
               float(np.sqrt(np.mean(head_err[straight] ** 2))), 3.0, "deg"),
        Figure("distance along the line short of its end",
               max(0.0, float(line.length_m - xi.max())), 0.0, "m"),
        Figure("stop past the line's end", float(xi.max() - line.length_m), 0.5, "m"),
    ]
    result.notes.append(
        f"{xi[0]:.2f} → {xi.max():.2f} m along the {line.length_m:.1f} m line; cross-track max "
        f"in the bend {100 * float(np.abs(eta[on & ~straight]).max(initial=0.0)):.1f} cm; "
        f"mean speed {speed_of(rows):.3f} m/s")
    return {"line": line, "xi": xi, "eta": eta}


def murk_figures(rows: list[dict], texts: list[tuple[float, str]], track: dict,
                 result: TrialResult) -> None:
    """In a passing cloud: the hold stops the vehicle (its slowest truth speed in the
    cloud) and the companion resumes by itself once the image is back; the blind drift
    after the stop (the autopilot's dead reckoning) and the cross-track it leaves are
    noted."""
    k = [i for i, r in enumerate(rows) if r["in_cloud"] == 1.0]
    if not k:
        result.figures.append(Figure("frames in the cloud", 0.0, 1.0, "", False))
        return
    murk = [rows[i] for i in k]
    c0, c1 = murk[0]["time_s"], murk[-1]["time_s"]
    speed = np.array([math.hypot(r["vn_mps"], r["ve_mps"]) for r in murk])
    held = [t for t, x in texts if x == "follow: hold (image unusable)" and t >= c0 - 0.5]
    resumed = [t for t, x in texts if x.startswith("follow: resumed") and t > c1]
    result.figures += [
        Figure("slowest truth speed in the cloud", float(speed.min()), 0.03, "m/s"),
        Figure("resumed after the cloud", float(bool(held and resumed)), 1.0, "", False),
    ]
    j = int(np.argmin(speed))
    p = np.array([(r["north_m"], r["east_m"]) for r in murk])
    gone = blind(rows)
    result.notes.append(
        f"blind (cloud + {REACQUIRE_S:.0f} s): stopped {murk[j]['time_s'] - c0:.1f} s into "
        f"the cloud, then drifted {100 * float(np.hypot(*(p[-1] - p[j]))):.1f} cm to its end "
        f"at up to {float(speed[j:].max()):.3f} m/s (unaided EKF); cross-track max there "
        f"{100 * float(np.abs(track['eta'][gone]).max()):.1f} cm")
    result.notes.append(
        f"cloud {c1 - c0:.1f} s; hold {held[0] - c0:.2f} s after it began; resumed "
        f"{resumed[0] - c1:.2f} s after it cleared" if held and resumed else
        f"cloud {c1 - c0:.1f} s; hold texts {held}, resumed texts {resumed}")


def speed_of(rows: list[dict]) -> float:
    t = np.array([r["time_s"] for r in rows])
    p = np.array([(r["north_m"], r["east_m"]) for r in rows])
    moving = np.hypot(*np.array([(r["vn_mps"], r["ve_mps"]) for r in rows]).T) > 0.05
    d = np.hypot(*np.diff(p, axis=0).T)
    return float(d[moving[1:]].sum() / max(np.diff(t)[moving[1:]].sum(), 1e-9))


def plot(path: Path, rows: list[dict], track: dict, psi: float, title: str) -> Path | None:
    """The line, the truth track and the EKF track (rotated by the EKF's north offset);
    beside it the truth cross-track along the line."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    truth = np.array([(r["north_m"], r["east_m"]) for r in rows])
    ekf = np.array([(r["ekf_north_m"], r["ekf_east_m"]) for r in rows])
    ok = np.isfinite(ekf).all(axis=1)
    c, s = math.cos(psi), math.sin(psi)
    ekf = ekf @ np.array([[c, s], [-s, c]])
    k = int(np.argmax(ok))
    ekf += truth[k] - ekf[k]
    line = track["line"]
    v = np.asarray(line.vertices)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 6), width_ratios=(1, 1.4))
    ax.plot(v[:, 1], v[:, 0], color="0.6", lw=4, label="line")
    ax.plot(truth[:, 1], truth[:, 0], label="truth (SIM_STATE)")
    ax.plot(ekf[ok, 1], ekf[ok, 0], "--", label=f"EKF, rotated {math.degrees(psi):.1f}°")
    ax.set_xlabel("east of the anchor, m")
    ax.set_ylabel("north of the anchor, m")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(title)
    ax.legend()
    on = track["xi"] <= line.length_m + 1.0
    bx.plot(track["xi"][on], 100 * track["eta"][on])
    corner = float(np.hypot(*np.subtract(line.vertices[1], line.vertices[0])))
    for x in (corner, line.length_m):
        bx.axvline(x, color="0.6", ls=":")
    bx.set_xlabel("along the line, m (dotted: the 30° bend, the end)")
    bx.set_ylabel("truth cross-track, cm (+ starboard of the line)")
    bx.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def run(ardusub: Path, out: Path, message_set: str = "odometry", instance: int = 5,
        world: str = "default", **options: object) -> TrialResult:
    name = f"follow-{world}-{message_set}"
    result = TrialResult(f"follow[{world},{message_set}]")
    with Session(ardusub, out, name, world=world, message_set=message_set,
                 instance=instance, companion_toml=TOML, **options) as s:
        prepare(s)
        g = s.gcs
        time.sleep(2.0)
        t0, t1 = follow_until_stopped(g)
        g.set_mode("POSHOLD")
        texts = [(t, x) for t, x in g.texts if x.startswith("follow:") and t >= t0]
        psi = yaw_offset([x for x in g.samples if t0 <= x.t <= t1 and x.ekf is not None])
        csv_path = s.sitl_csv
    rows = [r for r in rows_of(csv_path) if t0 <= r["time_s"] <= t1]
    if not rows:
        result.figures.append(Figure("frames while following", 0.0, 1.0, "", False))
        return result
    track = track_figures(rows, world, rows_of(csv_path)[0]["yaw_rad"], result)
    if WORLDS[world].clouds:
        murk_figures(rows, texts, track, result)
    result.notes.append("STATUSTEXT: " + "; ".join(f"{t - t0:.1f} s {x}" for t, x in texts))
    png = plot(out / f"{name}.png", rows, track, psi, f"follow, {world} world")
    result.files += [csv_path] + ([png] if png else [])
    return result
