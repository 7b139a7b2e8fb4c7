"""Follow: the companion steers the vehicle along a world's line in GUIDED (issues 14, 33):
truth cross-track RMS ≤ 3 cm and max ≤ 10 cm (a corner under 90° included, a 90° one's
window left out: it has its own max; on arcs of radius ≥ 2 m too), ≤ 15 cm within 1.5 m
of a 90° corner, heading error RMS ≤ 3° on the straights (not near corners, not on arcs),
stop within 0.5 m past the line's end; through a buried stretch the line seen again
within 0.3 m after its end and the cross-track under 5 cm within 1 m after it; beside
extra lines (a crossing, a parallel rope) no frame off ours and nearer theirs. Optionally
in a water current (SITL's SIM_WIND_*, set once the vehicle holds at depth). On the murk
world (a passing 5 s cloud) it holds in the cloud and resumes by itself, and meets the
track targets outside the cloud and the re-acquisition after it."""

from __future__ import annotations

import csv
import math
import time
from pathlib import Path

import numpy as np

from companion.sim import features
from companion.sim.sitl_world import Anchor, Crossing, PolylinePath, Turn, World, place
from companion.sim.world_file import world_of
from companion.sitl_trials.harness import Figure, Session, TrialResult, prepare, yaw_offset

BEND_HALF_WIDTH_M = 1.5  # "outside the bend": further than this along the line from it
SHARP_CORNER_DEG = 90.0  # a corner this sharp has its own target (15 cm), not the max's
TRACK_MAX_M = 0.10  # the cross-track max's target
GAP_LOOK_M = 0.5  # a gap's line loss is looked for from this far before it
GAP_AFTER_M = 1.0  # the stretch after a gap left out of the track figures (its own)
GAP_REACQUIRE_M = 0.3  # the line seen again within this after a gap's end
GAP_SETTLE_M = 0.05  # the cross-track back under this ...
GAP_SETTLE_WITHIN_M = 1.0  # ... within this after a gap's end
GAP_SETTLE_SPAN_M = 2.0  # ... and staying under it to this far after the gap's end
CURRENT_SETTLE_S = 6.0  # the current builds up (SIM_WIND_TC 1 s) while POSHOLD holds
REACQUIRE_S = 3.0  # after a cloud: the EKF's return to the vision position, not the law's
TOML = "[follow]\nenabled = true\n"


def rows_of(path: Path) -> list[dict]:
    with open(path) as f:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]


# the companion's holds at the line's end: lost (gap search off), or back at it after one
STOPPED_TEXTS = ("follow: hold (line lost)", "follow: hold (at the line's end)")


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
        if moved and texts and texts[-1][1] in STOPPED_TEXTS and (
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


def worst(values: np.ndarray) -> float:
    """The largest magnitude, NaN if there is none (no frame there)."""
    return float(np.abs(values).max()) if values.size else math.nan


def world_named(world: str | World) -> World:
    return world if isinstance(world, World) else world_of(world)


def _off_line(rows: list[dict], on: np.ndarray, line: PolylinePath, eta: np.ndarray,
              world: World, anchor: Anchor) -> list[tuple[str, int]]:
    """For each extra line: how many seen frames were further than TRACK_MAX_M from ours
    and nearer that one (the vehicle following the other line)."""
    out = []
    p = np.array([(r["north_m"], r["east_m"]) for r in rows])
    for k, x in enumerate(world.lines):
        other = place(x.where, line, anchor)
        d = []
        for q in p:
            xi, e = other.to_path(q)
            d.append(abs(e) if 0.0 <= xi <= other.length_m else math.inf)
        count = int(np.sum(on & (np.abs(eta) > TRACK_MAX_M) & (np.array(d) < np.abs(eta))))
        kind = "patterned" if x.patterned else "plain"
        out.append((f"frames following extra line {k + 1} ({kind})", count))
    return out


def _gap_figures(k: int, gap: tuple[float, float], xi: np.ndarray, eta: np.ndarray,
                 seen: np.ndarray, length_m: float, result: TrialResult) -> None:
    """Through a buried stretch (a, b): where the line was seen again after b (the
    vehicle's abscissa at the first seen frame after the last unseen one near the gap;
    −(b − a) if it was never lost), and from how far after b the cross-track stayed
    under GAP_SETTLE_M (to GAP_SETTLE_SPAN_M after b)."""
    a, b = gap
    width = b - a
    near = np.flatnonzero((xi >= a - GAP_LOOK_M) & (xi <= b + GAP_AFTER_M))
    lost = near[~seen[near]]
    if lost.size == 0:
        again = -width
        note = "never lost"
    else:
        later = np.flatnonzero(seen[lost[-1]:]) + lost[-1]
        again = float(xi[later[0]] - b) if later.size else math.nan
        note = (f"lost at {xi[lost[0]] - a:+.2f} m from its start, seen again at "
                f"{again:+.2f} m from its end" if later.size else
                f"lost at {xi[lost[0]] - a:+.2f} m from its start, never seen again")
    span = (xi >= b) & (xi <= min(b + GAP_SETTLE_SPAN_M, length_m))
    if xi.max() < min(b + GAP_SETTLE_SPAN_M, length_m) - 0.1:
        settle = math.nan
    else:
        bad = span & (np.abs(eta) >= GAP_SETTLE_M)
        settle = float(xi[bad].max() - b) if bad.any() else 0.0
    label = f"gap {k + 1} ({width:.1f} m)"
    result.figures += [
        Figure(f"{label}: seen again after its end", again, GAP_REACQUIRE_M, "m"),
        Figure(f"{label}: cross-track < 5 cm from", settle, GAP_SETTLE_WITHIN_M, "m"),
    ]
    result.notes.append(f"{label} at {a:.2f}-{b:.2f} m: {note}; cross-track max from its "
                        f"start to {GAP_AFTER_M:g} m after it "
                        f"{100 * worst(eta[(xi >= a) & (xi <= b + GAP_AFTER_M)]):.1f} cm")


def track_figures(rows: list[dict], world: str | World, anchor_yaw: float,
                  result: TrialResult, companion_saw: bool = True) -> dict:
    """Cross-track, heading and end figures of the truth against the world's line, over
    the frames where the vehicle can see (not :func:`blind`), and the figures of its
    corners, arcs, gaps and extra lines (module docstring).

    ``anchor_yaw``: the heading of the companion's first frame, where the world was
    anchored (the vehicle sits still, disarmed, then). ``companion_saw``: the CSV's
    ``est_line_ok`` is the companion's (the camera rendered inside it); else the gaps'
    re-acquisition is the truth's ``line_visible``.
    """
    w = world_named(world)
    anchor = Anchor(0.0, 0.0, anchor_yaw)
    line = w.line(anchor)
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
    gaps = np.zeros(len(rows), bool)
    for a, b in w.buried:
        gaps |= (xi >= a) & (xi <= b + GAP_AFTER_M)
    marks = w.track.marks()
    corners = [(p.turn_deg, x0) for p, x0, _ in marks
               if isinstance(p, Turn) and p.radius_m <= 0.0]
    near_corner = np.zeros(len(rows), bool)
    sharp = np.zeros(len(rows), bool)  # near a corner of SHARP_CORNER_DEG or more
    for turn, x0 in corners:
        near = np.abs(xi - x0) <= BEND_HALF_WIDTH_M
        near_corner |= near
        sharp |= near & (abs(turn) >= SHARP_CORNER_DEG)
    track = on & ~gaps
    on_arcs = np.zeros(len(rows), bool)
    for p, x0, x1 in marks:
        if isinstance(p, Turn) and p.radius_m > 0.0:
            on_arcs |= (xi >= x0) & (xi <= x1)
    straight = track & ~near_corner & ~on_arcs  # the heading target is the straights'
    result.figures += [
        # A 90° corner has a target of its own (its max, below): left out here, as there
        Figure("truth cross-track RMS",
               100 * float(np.sqrt(np.mean(eta[track & ~sharp] ** 2))), 3.0, "cm"),
        Figure("truth cross-track max", 100 * float(np.abs(eta[track & ~sharp]).max()),
               100 * TRACK_MAX_M, "cm"),
        Figure("heading error RMS on the straights",
               float(np.sqrt(np.mean(head_err[straight] ** 2))), 3.0, "deg"),
        Figure("distance along the line short of its end",
               max(0.0, float(line.length_m - xi.max())), 0.0, "m"),
        # where it holds: after a gap search past the end (gap_max_m) it comes back
        Figure("stop past the line's end", float(xi[-1] - line.length_m), 0.5, "m"),
    ]
    result.notes.append(f"furthest past the line's end {xi.max() - line.length_m:+.2f} m")
    if sharp.any():
        result.notes.append("cross-track RMS with the sharp corners' windows "
                            f"{100 * float(np.sqrt(np.mean(eta[track] ** 2))):.2f} cm")

    def passed(x: float) -> np.ndarray:
        """Frames within BEND_HALF_WIDTH_M of ``x``, if the vehicle got that far past it
        (none otherwise: a figure of a place never passed is NaN, a FAIL)."""
        if xi.max() < min(x + BEND_HALF_WIDTH_M, line.length_m) - 0.05:
            return np.zeros(len(rows), bool)
        return track & (np.abs(xi - x) <= BEND_HALF_WIDTH_M)

    for turn, x0 in corners:
        if abs(turn) >= SHARP_CORNER_DEG:
            near = passed(x0)
            result.figures.append(Figure(
                f"cross-track max at the {abs(turn):.0f}° corner",
                100 * worst(eta[near]), 15.0, "cm"))
    arcs = [(p, x0, x1) for p, x0, x1 in marks if isinstance(p, Turn) and p.radius_m > 0.0]
    if arcs:
        on_arc = np.zeros(len(rows), bool)
        for _, x0, x1 in arcs:
            on_arc |= track & (xi >= x0) & (xi <= x1) & (xi.max() >= x1 - 0.05)
        radius = min(p.radius_m for p, _, _ in arcs)
        result.figures += [
            Figure(f"cross-track RMS on the arcs (R ≥ {radius:g} m)",
                   100 * float(np.sqrt(np.mean(eta[on_arc] ** 2))) if on_arc.any()
                   else math.nan, 3.0, "cm"),
            Figure(f"cross-track max on the arcs (R ≥ {radius:g} m)",
                   100 * worst(eta[on_arc]), 10.0, "cm"),
        ]
    seen_col = "est_line_ok" if companion_saw else "line_visible"
    seen = np.array([r.get(seen_col, math.nan) == 1.0 for r in rows])
    for k, gap in enumerate(w.buried):
        _gap_figures(k, gap, xi, eta, seen, line.length_m, result)
    for label, count in _off_line(rows, on, line, eta, w, anchor):
        result.figures.append(Figure(label, float(count), 0.0, "", True))
    for x in w.lines:
        if isinstance(x.where, Crossing):
            near = passed(x.where.at_m)
            result.figures.append(Figure(
                f"cross-track max at the {abs(x.where.angle_deg):g}° crossing",
                100 * worst(eta[near]), 100 * TRACK_MAX_M, "cm"))
    result.notes.append(
        f"{xi[0]:.2f} → {xi.max():.2f} m along the {line.length_m:.1f} m line; cross-track max "
        f"in the bends {100 * float(np.abs(eta[track & near_corner]).max(initial=0.0)):.1f} "
        f"cm; mean speed {speed_of(rows):.3f} m/s")
    return {"line": line, "xi": xi, "eta": eta, "world": w, "anchor": anchor}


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
    """Our line (buried stretches dotted), the extra lines, the truth track and the EKF
    track (rotated by the EKF's north offset); beside it the truth cross-track along the
    line, the corners, gaps and the end marked."""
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
    line, w = track["line"], track["world"]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 6), width_ratios=(1, 1.4))
    xs = np.arange(0.0, line.length_m, 0.01)
    shown = features.shown(xs, w.buried)
    pts = line.points(xs)
    ax.plot(np.where(shown, pts[:, 1], np.nan), pts[:, 0], color="0.6", lw=4, label="line")
    if w.buried:
        ax.plot(np.where(shown, np.nan, pts[:, 1]), pts[:, 0], color="0.6", lw=1, ls=":",
                label="buried")
    for x in w.lines:
        v = np.asarray(place(x.where, line, track["anchor"]).vertices)
        ax.plot(v[:, 1], v[:, 0], color="0.8", lw=3)
    ax.plot(truth[:, 1], truth[:, 0], label="truth (SIM_STATE)")
    ax.plot(ekf[ok, 1], ekf[ok, 0], "--", label=f"EKF, rotated {math.degrees(psi):.1f}°")
    ax.set_xlabel("east of the anchor, m")
    ax.set_ylabel("north of the anchor, m")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(title)
    ax.legend()
    on = track["xi"] <= line.length_m + 1.0
    bx.plot(track["xi"][on], 100 * track["eta"][on])
    for p, x0, x1 in w.track.marks():
        if isinstance(p, Turn) and p.radius_m > 0:
            bx.axvspan(x0, x1, color="0.85")
        elif isinstance(p, Turn):
            bx.axvline(x0, color="0.6", ls="--")
    for a, b in w.buried:
        bx.axvspan(a, b, color="tan", alpha=0.4)
    bx.axvline(line.length_m, color="0.6", ls=":")
    bx.set_xlabel("along the line, m (dashed: corners, grey: arcs, tan: buried, dotted: end)")
    bx.set_ylabel("truth cross-track, cm (+ starboard of the line)")
    bx.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def current_name(current_mps: float, current_from_deg: float) -> str:
    return f"{current_mps:g} m/s from {current_from_deg:03.0f}°" if current_mps else ""


def run(ardusub: Path, out: Path, message_set: str = "odometry", instance: int = 5,
        world: str = "default", current_mps: float = 0.0, current_from_deg: float = 0.0,
        **options: object) -> TrialResult:
    """``world``: a built-in world's name or a world file. ``current_mps`` from
    ``current_from_deg`` (true; SITL's SIM_WIND_SPD and SIM_WIND_DIR, the direction the
    water comes from): set once the vehicle holds at depth, CURRENT_SETTLE_S before
    GUIDED (a current from the start would carry the disarmed vehicle off the line)."""
    w = world_named(world)
    current = current_name(current_mps, current_from_deg)
    name = f"follow-{w.name}-{message_set}" + (
        f"-current{current_mps:g}from{current_from_deg:03.0f}" if current_mps else "")
    result = TrialResult(f"follow[{w.name},{message_set}{', ' + current if current else ''}]")
    sim = {"SIM_WIND_DIR": current_from_deg, "SIM_WIND_TC": 1.0} if current_mps else {}
    with Session(ardusub, out, name, world=world, message_set=message_set,
                 instance=instance, companion_toml=TOML, sim_params=sim, **options) as s:
        prepare(s)
        g = s.gcs
        if current_mps:
            g.set_param("SIM_WIND_SPD", current_mps)
            p0 = g.samples[-1]
            time.sleep(CURRENT_SETTLE_S)
            p1 = g.samples[-1]
            dn, de = p1.north - p0.north, p1.east - p0.east
            result.notes.append(
                f"current {current}: POSHOLD gave way {100 * math.hypot(dn, de):.1f} cm "
                f"toward {math.degrees(math.atan2(de, dn)) % 360:.0f}° in "
                f"{CURRENT_SETTLE_S:g} s (downstream: "
                f"{(current_from_deg + 180) % 360:.0f}°)")
        time.sleep(2.0)
        t0, t1 = follow_until_stopped(g)
        g.set_mode("POSHOLD")
        texts = [(t, x) for t, x in g.texts if x.startswith("follow:") and t >= t0]
        psi = yaw_offset([x for x in g.samples if t0 <= x.t <= t1 and x.ekf is not None])
        csv_path = s.sitl_csv
        camera = s.camera
    rows = [r for r in rows_of(csv_path) if t0 <= r["time_s"] <= t1]
    if not rows:
        result.figures.append(Figure("frames while following", 0.0, 1.0, "", False))
        return result
    track = track_figures(rows, w, rows_of(csv_path)[0]["yaw_rad"], result,
                          companion_saw=camera == "sitl")
    if w.clouds:
        murk_figures(rows, texts, track, result)
    result.notes.append("STATUSTEXT: " + "; ".join(f"{t - t0:.1f} s {x}" for t, x in texts))
    png = plot(out / f"{name}.png", rows, track, psi,
               f"follow, {w.name} world" + (f", current {current}" if current else ""))
    result.files += [csv_path] + ([png] if png else [])
    return result
