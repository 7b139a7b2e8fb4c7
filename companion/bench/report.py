"""Bench metrics and the markdown report: accuracy table, timing table, targets.

Per scenario: velocity RMSE = sqrt(mean((u - u_true)^2 + (v - v_true)^2)), the 2-D body
error over usable frames where the method gave an estimate (ours: the fused estimate where
speed_ok), availability that count over the usable frames; altitude RMSE over usable frames
with altitude_ok; line offset and angle RMSE over frames with the line visible and line_ok,
recall = line_ok among visible frames, false positives = line_ok among the others (n/a when
none), the same for each line peer with its own ok flag; supervisor agreement =
mean(supervisor_ok == truth.line_visible), usable agreement = mean(verdict.image_usable ==
truth.image_usable). Pipeline frames/s count pipeline.process plus the MAVLink encoding,
token-velocity frames/s the lasers + tokens + motion stages; latency is capture to packed
messages. Raw channels: tokens (Measurement.tokens) and rate (the line template,
Measurement.rate), both unfused. Scene targets (issue 15): see :func:`scene_checks`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.bench.traces import STAGES, LineTrace, PeerTrace, ScenarioRun

PIPELINE_FPS_TARGET = 250.0
TOKEN_VS_DIS_TARGET = 2.0
TOKEN_STAGES = ("lasers", "tokens", "motion")
OURS = ("ours", "tokens", "rate")  # the fused estimate and the raw channels it fuses
RAW = ("tokens", "rate")
CAMERA_ONLY_VS_DIS = 1.0  # camera-only, no roll/pitch: fused <= this x DIS median flow
ATTITUDE_VS_BEST_PEER = 0.5  # with attitude: fused <= this x the best peer
REALISTIC_VS_EXACT = 1.5  # the autopilot's attitude: fused <= this x with the exact one
SUPERVISOR_AGREEMENT_MIN = 0.98  # in scenes with light changes
LINE_FP_MAX = 0.005  # of the frames without the line
LINE_RECALL_MIN = 0.98


def rmse(err: np.ndarray) -> float:
    """Root mean square of errors (N,) or of error vectors' norms (N, k); NaN if empty."""
    err = np.asarray(err, float)
    if err.size == 0:
        return math.nan
    sq = err ** 2 if err.ndim == 1 else (err ** 2).sum(axis=1)
    return float(np.sqrt(sq.mean()))


def fraction(mask: np.ndarray, among: np.ndarray) -> float:
    n = int(np.count_nonzero(among))
    return math.nan if n == 0 else float(np.count_nonzero(mask & among)) / n


@dataclass(frozen=True)
class Velocity:
    rmse: float  # m/s
    availability: float  # 0..1 of usable frames
    fps: float


@dataclass(frozen=True)
class LineAccuracy:
    offset_rmse: float  # m, where the line is visible and reported
    angle_rmse: float  # rad
    recall: float  # reported among visible frames
    false_positives: float  # reported among not-visible frames
    ms: float  # per frame


@dataclass(frozen=True)
class Metrics:
    name: str
    n_frames: int
    velocity: dict[str, Velocity]  # "ours" first, then the peers
    altitude_rmse: float
    offset_rmse: float
    angle_rmse: float
    recall: float
    false_positives: float
    supervisor_agreement: float
    usable_agreement: float
    stage_ms: dict[str, float]
    encode_ms: float
    latency_p50_ms: float
    latency_p99_ms: float
    peak_rss_mb: float
    line_peers: dict[str, LineAccuracy] = field(default_factory=dict)
    roll_pitch: bool = False
    light_changes: bool = False
    camera_only: bool = False
    frames_without_line: int = 0


def line_metrics(truth: dict[str, np.ndarray], ok: np.ndarray, offset: np.ndarray,
                 angle: np.ndarray) -> tuple[float, float, float, float]:
    """Offset RMSE, angle RMSE (wrapped), recall and false positives of one line method."""
    visible = truth["line_visible"].astype(bool)
    sel = visible & ok
    angle_err = np.angle(np.exp(1j * (angle - truth["line_angle_rad"])))
    return (rmse((offset - truth["line_offset_m"])[sel]), rmse(angle_err[sel]),
            fraction(ok, visible), fraction(ok, ~visible))


def velocity_metrics(run: ScenarioRun, ok: np.ndarray, u: np.ndarray, v: np.ndarray,
                     seconds: float) -> Velocity:
    usable = run.array("truth", "image_usable").astype(bool)
    sel = usable & ok & np.isfinite(u) & np.isfinite(v)
    err = np.column_stack((u - run.array("truth", "u"), v - run.array("truth", "v")))[sel]
    fps = run.n_frames / seconds if seconds > 0 else math.nan
    return Velocity(rmse(err), fraction(sel, usable), fps)


def metrics(run: ScenarioRun) -> Metrics:
    truth = {k: run.array("truth", k) for k in run.truth}
    ours = {k: run.array("ours", k) for k in run.ours}
    usable = truth["image_usable"].astype(bool)
    visible = truth["line_visible"].astype(bool)
    line_ok = ours["line_ok"].astype(bool)
    latency = np.asarray(run.process_s) + np.asarray(run.encode_s)
    n = run.n_frames
    token_s = sum(run.stage_seconds.get(s, 0.0) for s in TOKEN_STAGES)
    velocity = {
        "ours": velocity_metrics(run, ours["speed_ok"].astype(bool), ours["u"], ours["v"],
                                 float(latency.sum())),
        "tokens": velocity_metrics(run, np.asarray(run.tokens.ok, bool),
                                   np.asarray(run.tokens.u, float),
                                   np.asarray(run.tokens.v, float), token_s),
        "rate": velocity_metrics(run, np.asarray(run.rate.ok, bool),
                                 np.asarray(run.rate.u, float), np.asarray(run.rate.v, float),
                                 run.stage_seconds.get("rate", 0.0)),
    }
    for name, trace in run.peers.items():
        velocity[name] = velocity_metrics(run, np.asarray(trace.ok, bool),
                                          np.asarray(trace.u, float),
                                          np.asarray(trace.v, float), trace.seconds)
    alt_sel = usable & ours["altitude_ok"].astype(bool)
    offset_rmse, angle_rmse, recall, false_positives = line_metrics(
        truth, line_ok, ours["line_offset_m"], ours["line_angle_rad"])
    line_peers = {
        name: LineAccuracy(*line_metrics(truth, np.asarray(trace.ok, bool),
                                         np.asarray(trace.offset_m, float),
                                         np.asarray(trace.angle_rad, float)),
                           ms=1e3 * trace.seconds / n)
        for name, trace in run.line_peers.items()
    }
    return Metrics(
        name=run.name,
        n_frames=n,
        velocity=velocity,
        altitude_rmse=rmse((ours["altitude_m"] - truth["altitude_m"])[alt_sel]),
        offset_rmse=offset_rmse,
        angle_rmse=angle_rmse,
        recall=recall,
        false_positives=false_positives,
        supervisor_agreement=float(np.mean(ours["supervisor_ok"].astype(bool) == visible)),
        usable_agreement=float(np.mean(np.asarray(run.verdict_usable, bool) == usable)),
        stage_ms={s: 1e3 * run.stage_seconds.get(s, 0.0) / n for s in STAGES},
        encode_ms=1e3 * float(np.sum(run.encode_s)) / n,
        latency_p50_ms=1e3 * float(np.percentile(latency, 50)),
        latency_p99_ms=1e3 * float(np.percentile(latency, 99)),
        peak_rss_mb=run.peak_rss_mb,
        line_peers=line_peers,
        roll_pitch=run.roll_pitch,
        light_changes=run.light_changes,
        camera_only=run.camera_only,
        frames_without_line=int(np.count_nonzero(~visible)),
    )


def _extend(dst: PeerTrace, src: PeerTrace) -> None:
    dst.ok.extend(src.ok)
    dst.u.extend(src.u)
    dst.v.extend(src.v)
    dst.seconds += src.seconds


def _extend_line(dst: LineTrace, src: LineTrace) -> None:
    dst.ok.extend(src.ok)
    dst.offset_m.extend(src.offset_m)
    dst.angle_rad.extend(src.angle_rad)
    dst.seconds += src.seconds


def pooled(runs: list[ScenarioRun]) -> ScenarioRun:
    """All scenarios' frames as one run (for the "all" rows)."""
    out = ScenarioRun("all", peers={name: PeerTrace() for name in runs[0].peers},
                      line_peers={name: LineTrace() for name in runs[0].line_peers},
                      camera_only=runs[0].camera_only)
    for run in runs:
        for group in ("truth", "ours"):
            for key, values in getattr(run, group).items():
                getattr(out, group)[key].extend(values)
        out.verdict_usable.extend(run.verdict_usable)
        _extend(out.tokens, run.tokens)
        _extend(out.rate, run.rate)
        out.process_s.extend(run.process_s)
        out.encode_s.extend(run.encode_s)
        for name, trace in run.peers.items():
            _extend(out.peers[name], trace)
        for name, line_trace in run.line_peers.items():
            _extend_line(out.line_peers[name], line_trace)
        for stage, s in run.stage_seconds.items():
            out.stage_seconds[stage] = out.stage_seconds.get(stage, 0.0) + s
    out.peak_rss_mb = max(r.peak_rss_mb for r in runs)
    return out


def fmt(x: float, digits: int = 1, scale: float = 1.0) -> str:
    return "n/a" if not math.isfinite(x) else f"{x * scale:.{digits}f}"


def pct(x: float) -> str:
    return fmt(x, 0, 100.0)


def table(headers: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(headers) + " |",
             "|" + "|".join("---:" if i else ":---" for i in range(len(headers))) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def accuracy_table(all_metrics: list[Metrics]) -> str:
    methods = list(all_metrics[0].velocity)
    line_peers = list(all_metrics[0].line_peers)
    headers = (["scenario", "frames"] + [f"vel RMSE {m} mm/s" for m in methods]
               + [f"avail {m} %" for m in methods]
               + ["alt RMSE mm", "offset RMSE mm", "angle RMSE deg", "line recall %",
                  "line FP %"]
               + [h for k in line_peers for h in (f"offset RMSE {k} mm", f"angle RMSE {k} deg",
                                                  f"line recall {k} %", f"line FP {k} %")]
               + ["supervisor agree %", "usable agree %"])
    rows = []
    for m in all_metrics:
        rows.append(
            [m.name, str(m.n_frames)]
            + [fmt(m.velocity[k].rmse, 1, 1e3) for k in methods]
            + [pct(m.velocity[k].availability) for k in methods]
            + [fmt(m.altitude_rmse, 1, 1e3), fmt(m.offset_rmse, 1, 1e3),
               fmt(m.angle_rmse, 2, 180.0 / math.pi), pct(m.recall), pct(m.false_positives)]
            + [c for k in line_peers for c in _line_cells(m.line_peers[k])]
            + [pct(m.supervisor_agreement), pct(m.usable_agreement)]
        )
    return table(headers, rows)


def _line_cells(line: LineAccuracy) -> list[str]:
    return [fmt(line.offset_rmse, 1, 1e3), fmt(line.angle_rmse, 2, 180.0 / math.pi),
            pct(line.recall), pct(line.false_positives)]


def _stage_columns(line_peers: list[str]) -> list[str]:
    """Our stages with each line peer right after our "line" stage."""
    out = []
    for s in STAGES:
        out.append(s)
        if s == "line":
            out += [f"line peer {k}" for k in line_peers]
    return out


def timing_table(all_metrics: list[Metrics]) -> str:
    methods = list(all_metrics[0].velocity)
    line_peers = list(all_metrics[0].line_peers)
    columns = _stage_columns(line_peers)
    headers = (["scenario"] + [f"ms/frame: {s}" for s in columns] + ["encoding"]
               + [f"fps {m}" for m in methods]
               + ["latency p50 ms", "latency p99 ms", "peak RSS MB"])
    rows = []
    for m in all_metrics:
        rows.append(
            [m.name] + [fmt(_stage_ms(m, s), 2) for s in columns] + [fmt(m.encode_ms, 3)]
            + [fmt(m.velocity[k].fps, 0) for k in methods]
            + [fmt(m.latency_p50_ms, 2), fmt(m.latency_p99_ms, 2), fmt(m.peak_rss_mb, 0)]
        )
    return table(headers, rows)


def _stage_ms(m: Metrics, column: str) -> float:
    if column.startswith("line peer "):
        return m.line_peers[column.removeprefix("line peer ")].ms
    return m.stage_ms[column]


def targets(per_scenario: list[Metrics], overall: Metrics, cpu_quota: float | None = None
            ) -> list[tuple[bool, str]]:
    """The three targets of the bench, each (met, explanation); under a CPU quota the
    frame rate's target is its share of the one-core target."""
    out = []
    fps = {m.name: m.velocity["ours"].fps for m in per_scenario}
    worst = min(fps, key=lambda k: fps[k] if math.isfinite(fps[k]) else -1.0)
    share = 1.0 if cpu_quota is None else cpu_quota / 100.0
    where = "on one core" if cpu_quota is None else f"on {cpu_quota:g} % of one core"
    out.append((all(f >= share * PIPELINE_FPS_TARGET for f in fps.values()),
                f"whole pipeline >= {share * PIPELINE_FPS_TARGET:.0f} frames/s {where}: "
                f"{overall.velocity['ours'].fps:.0f} overall, worst {worst} {fps[worst]:.0f}"))
    ratios = {m.name: m.velocity["tokens"].fps / m.velocity["dis"].fps for m in per_scenario}
    worst = min(ratios, key=lambda k: ratios[k] if math.isfinite(ratios[k]) else -1.0)
    overall_ratio = overall.velocity["tokens"].fps / overall.velocity["dis"].fps
    out.append((all(r >= TOKEN_VS_DIS_TARGET for r in ratios.values()),
                f"token velocity (lasers+tokens+motion) >= {TOKEN_VS_DIS_TARGET:.0f}x DIS "
                f"ultrafast frames/s: {overall_ratio:.2f}x overall, worst {worst} "
                f"{ratios[worst]:.2f}x"))
    lost = []
    for m in per_scenario:
        ours = m.velocity["ours"].rmse
        beaten = [k for k, vel in m.velocity.items()
                  if k not in OURS and not (ours < vel.rmse or not math.isfinite(vel.rmse))]
        if not math.isfinite(ours) or beaten:
            lost.append(f"{m.name} ({', '.join(beaten) or 'no estimate'})")
    out.append((not lost, "velocity RMSE below every peer's in every scenario"
                + (f": beaten in {'; '.join(lost)}" if lost else "")))
    return out


@dataclass(frozen=True)
class Check:
    """One scene target on one scene: ``applies`` False when the target excludes it."""

    applies: bool
    ok: bool = True
    text: str = "n/a"


def _mm(x: float) -> str:
    return fmt(x, 2, 1e3)


def _compare(value: float, limit: float, what: str = "", unit: str = "") -> Check:
    """``value <= limit`` (NaN fails); the figures in mm/s unless ``unit`` says %."""
    if not (math.isfinite(value) and math.isfinite(limit)):
        return Check(True, False, f"fail: no estimate {what}".rstrip())
    ok = value <= limit
    shown = (fmt(value, 2, 100.0), fmt(limit, 1, 100.0)) if unit == "%" else (
        _mm(value), _mm(limit))
    return Check(True, ok, f"{'pass' if ok else 'fail'} {shown[0]}{unit} "
                           f"{'<=' if ok else '>'} {shown[1]}{unit}{f' ({what})' if what else ''}")


def scene_checks(m: Metrics) -> dict[str, Check]:
    """The issue-15 targets on one scene, each where it applies.

    Camera-only runs: fused velocity RMSE <= DIS median flow's (given the true altitude)
    where the vehicle neither rolls nor pitches. Runs with attitude: fused <= half the best
    peer's. Both: fused <= the better raw channel (tokens, line rate); supervisor agreement
    >= 98 % where the light changes; line false positives <= 0.5 % of the frames without
    the line (where there are some), recall >= 98 %.
    """
    vel = {k: v.rmse for k, v in m.velocity.items()}
    ours = vel["ours"]
    out: dict[str, Check] = {}
    if m.camera_only:
        out["fused <= DIS, camera-only"] = (
            Check(False, text="n/a (roll/pitch)") if m.roll_pitch
            else _compare(ours, CAMERA_ONLY_VS_DIS * vel["dis"], "DIS"))
    else:
        peers = {k: v for k, v in vel.items() if k not in OURS and math.isfinite(v)}
        best = min(peers, key=peers.get) if peers else "none"
        out["fused <= 1/2 best peer"] = _compare(
            ours, ATTITUDE_VS_BEST_PEER * peers.get(best, math.nan),
            f"{best} {_mm(peers.get(best, math.nan))}")
    raw = {k: vel[k] for k in RAW if math.isfinite(vel[k])}
    best_raw = min(raw, key=raw.get) if raw else "none"
    out["fused <= best raw"] = _compare(ours, raw.get(best_raw, math.nan), best_raw)
    out["supervisor >= 98 %"] = (
        _at_least(m.supervisor_agreement, SUPERVISOR_AGREEMENT_MIN) if m.light_changes
        else Check(False, text="n/a (light steady)"))
    out["line FP <= 0.5 %"] = (
        Check(False, text="n/a (line always in view)") if m.frames_without_line == 0
        else _compare(m.false_positives, LINE_FP_MAX, f"of {m.frames_without_line}", "%"))
    out["line recall >= 98 %"] = _at_least(m.recall, LINE_RECALL_MIN)
    return out


def _at_least(value: float, limit: float) -> Check:
    """A fraction ``value >= limit`` (NaN fails), shown in %."""
    ok = math.isfinite(value) and value >= limit
    return Check(True, ok, f"{'pass' if ok else 'fail'} {fmt(value, 1, 100.0)} %")


def scene_targets(per_scenario: list[Metrics]) -> str:
    """The issue-15 targets per scene (a table) and, per target, how many scenes pass."""
    checks = [(m.name, scene_checks(m)) for m in per_scenario]
    names = list(checks[0][1])
    rows = [[name] + [c[k].text for k in names] for name, c in checks]
    lines = [table(["scenario"] + names, rows), "\n"]
    for k in names:
        applied = [(n, c[k]) for n, c in checks if c[k].applies]
        failed = [n for n, check in applied if not check.ok]
        if not applied:
            lines.append(f"- {k}: no scene it applies to\n")
            continue
        lines.append(f"- {k}: {len(applied) - len(failed)} of {len(applied)} scenes pass"
                     + (f"; fail: {', '.join(failed)}" if failed else "") + "\n")
    return "".join(lines)


def render(runs: list[ScenarioRun], cpu_quota: float | None = None) -> str:
    """The whole report: accuracy table, timing table and the targets; ``cpu_quota``:
    the percentage of one core the bench ran on (``--cpu-quota``), None for a whole one."""
    per = [metrics(r) for r in runs]
    overall = metrics(pooled(runs))
    rows = per + [overall] if len(per) > 1 else per
    peers = ", ".join(k for k in per[0].velocity if k not in OURS)
    parts = [
        "## Accuracy\n\n",
        "ours = fused estimate (speed_ok), tokens = the raw token velocity (Measurement."
        "tokens.ok, unfused, a diagnostic), rate = the line template's raw velocity "
        f"(Measurement.rate.ok); peers ({peers}) given the true altitude"
        + ("" if runs[0].camera_only else " and true body rates (derotated)")
        + (", no attitude for anyone (camera-only)" if runs[0].camera_only else "")
        + "; velocity RMSE is of the 2-D body error over usable frames "
        "with an estimate; availability over usable frames. Line columns without a name "
        f"are ours (line_ok); line peers ({', '.join(per[0].line_peers) or 'none'}) are "
        "given the true altitude and true image_usable, roll/pitch/slope ignored.\n\n",
        accuracy_table(rows),
        "\n## Speed (one OpenCV thread"
        + ("" if cpu_quota is None else f", under a CPU quota of {cpu_quota:g} % of one core")
        + ")\n\n",
        timing_table(rows),
        "\npeak RSS (getrusage) is the whole process, the synthetic renderer included: "
        f"building the first scene raised it from {runs[0].scene_rss_mb[0]:.0f} to "
        f"{runs[0].scene_rss_mb[1]:.0f} MB.\n",
        "\n## Targets\n\n",
    ]
    parts += [f"- {'MET' if ok else 'MISSED'}: {text}\n"
              for ok, text in targets(per, overall, cpu_quota)]
    parts += ["\n## Scene targets (issue 15, "
              + ("camera-only" if runs[0].camera_only else "with attitude") + ")\n\n",
              scene_targets(per)]
    return "".join(parts)


def attitude_table(by_mode: dict[str, list[ScenarioRun]]) -> str:
    """The fused velocity RMSE per scene with the exact attitude, the autopilot's
    (realistic) and none side by side, and issue 32's targets: realistic <= 1.5x exact and
    never above camera-only."""
    modes = [m for m in ("exact", "realistic", "camera-only") if m in by_mode]
    fused = {m: {r.name: metrics(r).velocity["ours"].rmse for r in by_mode[m]} for m in modes}
    names = [r.name for r in by_mode[modes[0]]]
    headers = ["scenario"] + [f"fused {m} mm/s" for m in modes]
    checks = []
    if "realistic" in fused and "exact" in fused:
        checks.append(("realistic <= 1.5x exact", "exact", REALISTIC_VS_EXACT))
    if "realistic" in fused and "camera-only" in fused:
        checks.append(("realistic <= camera-only", "camera-only", 1.0))
    headers += [c[0] for c in checks]
    rows, passed = [], {c[0]: [] for c in checks}
    for name in names:
        row = [name] + [_mm(fused[m].get(name, math.nan)) for m in modes]
        for label, other, k in checks:
            c = _compare(fused["realistic"].get(name, math.nan),
                         k * fused[other].get(name, math.nan))
            passed[label].append(c.ok)
            row.append("pass" if c.ok else "fail")
        rows.append(row)
    lines = ["## Attitude: exact, the autopilot's (realistic), none\n\n",
             "Fused velocity RMSE, mm/s. realistic: ATTITUDE as an autopilot gives it "
             "(companion.sim.autopilot_attitude's defaults), matched to each capture by the "
             "pipeline.\n\n", table(headers, rows), "\n"]
    for label, ok in passed.items():
        failed = [n for n, o in zip(names, ok, strict=True) if not o]
        lines.append(f"- {label}: {sum(ok)} of {len(ok)} scenes pass"
                     + (f"; fail: {', '.join(failed)}" if failed else "") + "\n")
    return "".join(lines)
