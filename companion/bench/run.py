"""The bench runner: every scenario through the pipeline and the peers, same frames.

Each frame is rendered once (not timed) and handed to the pipeline, then to the MAVLink
encoding of its estimate, then to each velocity peer and each line peer; each is timed
with ``time.perf_counter``.
OpenCV runs on one thread (``cv2.setNumThreads(1)``), restored afterwards.
``--family 1|2|3|4|all`` picks the scene families (default all; 1 is the bench as it was,
3 the seabeds with relief, 4 clutter and other lines),
``--mode exact|realistic|camera-only|all`` what the pipeline is given: the scene's exact
attitude at each frame's time, the autopilot's ATTITUDE as it arrives
(:mod:`companion.sim.autopilot_attitude`, matched by the pipeline), or none
(``attitude`` = exact, ``both`` = exact and camera-only, ``--camera-only``); the peers get
the true rates but camera-only. With more than one (family, mode) the report has one part
each, and with more than one mode a table of the fused velocity side by side.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import sys
import time
from pathlib import Path

import cv2
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion.bench import plots, report
from companion.bench.peers import LINE_PEERS, PEERS, HoughLine, Peer
from companion.bench.traces import (
    OURS_FIELDS,
    STAGES,
    TRUTH_FIELDS,
    LineTrace,
    PeerTrace,
    ScenarioRun,
)
from companion.config import Config, load_config
from companion.pipeline import Pipeline
from companion.sim import SCENARIOS, SyntheticScene
from companion.sim.autopilot_attitude import (
    AutopilotAttitudeParams,
    AutopilotLink,
    autopilot_stream,
)
from companion.sim.relief_scene import make_scene
from companion.sim.scenarios import MissingExtra, require_extra
from companion.types import Attitude, Estimate, Frame
from mavlink_bridge import messages

DEFAULT_SCENARIOS = ("clear", "turbid", "caustics", "light_change", "line_loss", "slope",
                     "fast", "altitude_sweep", "wobble", "murk", "lamp_dimmed",
                     "gravel_drift", "yaw_turns", "sway_steps", "snow_mjpeg")
FAMILIES = ("1", "2", "3", "4", "all")
EXACT_RATE_NOISE_RPS = 1e-5  # the scenes' rates are exact: the key's floor, near enough
MODES = ("exact", "realistic", "camera-only", "all", "attitude", "both")
MODE_PASSES = {"exact": ["exact"], "attitude": ["exact"], "realistic": ["realistic"],
               "camera-only": ["camera-only"], "both": ["exact", "camera-only"],
               "all": ["exact", "realistic", "camera-only"]}
MODE_TITLES = {"exact": "with attitude", "realistic": "with the autopilot's attitude",
               "camera-only": "camera-only"}


def scenario_config(scene: SyntheticScene) -> Config:
    """The scene's camera and lasers; its attitude's rates exact (no noise, no bias)."""
    config = load_config(None)
    config = config.replace("camera", **dataclasses.asdict(scene.camera))
    config = config.replace("motion", rate_noise_rps=EXACT_RATE_NOISE_RPS, rate_bias_rps=0.0,
                            rate_bias_walk=0.0)
    return config.replace("lasers", **dataclasses.asdict(scene.lasers))


class MessageEncoder:
    """What the bridge would send for one estimate, packed by a MAVLink 2 encoder.

    Per frame: VISION_SPEED_ESTIMATE and VISION_POSITION_DELTA while the gate is open,
    DISTANCE_SENSOR always, the three line NAMED_VALUE_FLOATs while the line is seen.
    No rate limiting (every frame is encoded), so this is an upper bound on the cost.
    """

    def __init__(self, config: Config) -> None:
        self.params = config.mavlink
        self._null = open(os.devnull, "wb")  # noqa: SIM115 - closed in close()
        self.mav = mavlink2.MAVLink(self._null, srcSystem=1,
                                    srcComponent=self.params.source_component)
        self.delta = messages.PositionDelta()
        self._attitude: Attitude | None = None

    def encode(self, est: Estimate, att: Attitude) -> int:
        """Pack and write the messages for ``est``; returns the number of bytes."""
        p = self.params
        boot_ms = int(est.t * 1000)
        msgs = [messages.distance_sensor(est, boot_ms, (20, 300), p.rangefinder_orientation)]
        if est.speed_ok:
            msgs.append(messages.speed_estimate(est, att, p.heave_sigma_mps ** 2))
        self._attitude = att
        self.delta.add(est, self._attitude_at)
        if self.delta.ready():
            msgs.append(self.delta.take())
        if est.line_ok:
            msgs += [messages.named_value(boot_ms, p.name_line_offset, est.line_offset_m),
                     messages.named_value(boot_ms, p.name_line_angle, est.line_angle_rad),
                     messages.named_value(boot_ms, p.name_line_ok, 1.0)]
        n = 0
        for msg in msgs:
            buf = msg.pack(self.mav)
            self._null.write(buf)
            n += len(buf)
        return n

    def _attitude_at(self, t: float) -> Attitude | None:
        return self._attitude

    def close(self) -> None:
        self._null.close()


def attitude_config(config: Config, realistic: AutopilotAttitudeParams | None) -> Config:
    """The gyro's noise as the pipeline is told it: the autopilot model's (``realistic``),
    else ``config``'s (:func:`scenario_config`'s exact one)."""
    if realistic is None:
        return config
    return config.replace("motion", rate_noise_rps=realistic.rate_noise_rps,
                          rate_bias_rps=realistic.bias_rps, rate_bias_walk=realistic.bias_walk)


def run_scenario(name: str, n_frames: int, seed: int = 0, camera_only: bool = False,
                 realistic: AutopilotAttitudeParams | None = None) -> ScenarioRun:
    """One scenario through the pipeline and the peers. ``camera_only``: neither the
    pipeline nor the peers get the attitude and rates (a plain video, an autopilot that
    does not stream ATTITUDE); the peers still get the true altitude. ``realistic``: the
    pipeline gets the ATTITUDE history the service would hold at each capture (the
    messages arrived by then), made by the autopilot model, instead of the exact
    attitude."""
    rss_before = peak_rss_mb()
    scene = make_scene(name, seed=seed)
    rss_after = peak_rss_mb()
    config = attitude_config(scenario_config(scene), realistic)
    link = None if realistic is None or camera_only else AutopilotLink(
        autopilot_stream(scene.attitude, n_frames / scene.fps, realistic, seed))
    pipeline = Pipeline(config)
    encoder = MessageEncoder(config)
    peers: list[Peer] = [cls(scene.model) for cls in PEERS.values()]
    line_peers: list[HoughLine] = [cls(scene.model) for cls in LINE_PEERS.values()]
    sc = scene.scenario
    run = ScenarioRun(name, peers={p.name: PeerTrace() for p in peers},
                      line_peers={p.name: LineTrace() for p in line_peers},
                      scene_rss_mb=(rss_before, rss_after), family=sc.family,
                      roll_pitch=sc.roll_pitch, light_changes=sc.light_changes,
                      camera_only=camera_only)
    try:
        for i in range(n_frames):
            image, truth = scene.render(i)
            frame = Frame(i, i / scene.fps, image)
            attitude = scene.attitude(frame.t)
            t0 = time.perf_counter()
            if link is not None:
                m, est = pipeline.process(frame, history=link.advance(frame.t))
            else:
                m, est = pipeline.process(frame, None if camera_only else attitude)
            t1 = time.perf_counter()
            encoder.encode(est, attitude)
            t2 = time.perf_counter()
            run.process_s.append(t1 - t0)
            run.encode_s.append(t2 - t1)
            for key in TRUTH_FIELDS:
                run.truth[key].append(getattr(truth, key))
            for key in OURS_FIELDS:
                run.ours[key].append(getattr(est, key))
            run.verdict_usable.append(m.verdict.image_usable)
            run.tokens.ok.append(m.tokens.ok)
            run.tokens.u.append(m.tokens.u)
            run.tokens.v.append(m.tokens.v)
            run.rate.ok.append(m.rate.ok)
            run.rate.u.append(m.rate.u)
            run.rate.v.append(m.rate.v)
            rates = None if camera_only else (truth.p, truth.q, truth.r)
            for peer in peers:
                t0 = time.perf_counter()
                out = peer.update(image, frame.t, truth.altitude_m, rates, truth.image_usable)
                trace = run.peers[peer.name]
                trace.seconds += time.perf_counter() - t0
                trace.ok.append(out.ok)
                trace.u.append(out.u)
                trace.v.append(out.v)
            for line_peer in line_peers:
                t0 = time.perf_counter()
                fix = line_peer.update(image, truth.altitude_m, truth.image_usable)
                line_trace = run.line_peers[line_peer.name]
                line_trace.seconds += time.perf_counter() - t0
                line_trace.ok.append(fix.ok)
                line_trace.offset_m.append(fix.offset_m)
                line_trace.angle_rad.append(fix.angle_rad)
    finally:
        encoder.close()
    run.stage_seconds = {s: pipeline.sensor.stage_seconds.get(s, 0.0) for s in STAGES}
    run.peak_rss_mb = peak_rss_mb()
    return run


def peak_rss_mb() -> float:
    """Peak resident set size of this process (Linux reports ru_maxrss in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def scenario_names(spec: str, family: str = "1") -> list[str]:
    """The scenes of ``spec`` (comma-separated), else of ``family`` ("1" ... "4", "all")."""
    if not spec:
        first = [s for s in DEFAULT_SCENARIOS if s in SCENARIOS]
        second = [s for s, sc in SCENARIOS.items() if sc.family == 2]
        third = [s for s, sc in SCENARIOS.items() if sc.family == 3]
        fourth = [s for s, sc in SCENARIOS.items() if sc.family == 4]
        return {"1": first, "2": second, "3": third, "4": fourth,
                "all": first + second + third + fourth}[family]
    names = [s.strip() for s in spec.split(",") if s.strip()]
    unknown = [s for s in names if s not in SCENARIOS]
    if unknown:
        raise ValueError(f"unknown scenario(s) {', '.join(unknown)}; known: "
                         f"{', '.join(SCENARIOS)}")
    return names


def _modes(args: argparse.Namespace) -> list[str]:
    """The passes (exact, realistic, camera-only) from --mode (--camera-only wins)."""
    if getattr(args, "camera_only", False):
        return ["camera-only"]
    return MODE_PASSES[getattr(args, "mode", "exact")]


def main(args: argparse.Namespace) -> int:
    try:
        names = scenario_names(getattr(args, "scenarios", ""), getattr(args, "family", "1"))
        for name in names:
            require_extra(SCENARIOS[name])
    except (ValueError, MissingExtra) as e:
        print(f"companion bench: {e}", file=sys.stderr)
        return 2
    n_frames = int(getattr(args, "frames", 300))
    if n_frames < 2:
        print("companion bench: --frames must be at least 2", file=sys.stderr)
        return 2
    families = sorted({SCENARIOS[n].family for n in names})
    groups: list[tuple[str, list]] = []
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    by_mode: dict[str, list[ScenarioRun]] = {}
    try:
        for mode in _modes(args):
            title = MODE_TITLES[mode]
            for family in families:
                runs = []
                for name in (n for n in names if SCENARIOS[n].family == family):
                    print(f"bench: {name} ({n_frames} frames, {title})", file=sys.stderr,
                          flush=True)
                    runs.append(run_scenario(
                        name, n_frames, camera_only=mode == "camera-only",
                        realistic=AutopilotAttitudeParams() if mode == "realistic" else None))
                groups.append((f"family {family}, {title}", runs))
                by_mode.setdefault(mode, []).extend(runs)
    finally:
        cv2.setNumThreads(threads)
    for title, runs in groups:
        if len(groups) > 1:
            sys.stdout.write(f"# Scenes of {title}\n\n")
        sys.stdout.write(report.render(runs, getattr(args, "cpu_quota", None))
                         + ("\n" if len(groups) > 1 else ""))
    if len(by_mode) > 1:
        sys.stdout.write(report.attitude_table(by_mode) + "\n")
    web_frames = int(getattr(args, "web_frames", min(n_frames, 50)))
    if web_frames >= 2:
        from companion.web.bench import measure, render

        print(f"bench: commissioning page ({web_frames} frames)", file=sys.stderr, flush=True)
        scene = SyntheticScene("clear", seed=0)
        sys.stdout.write("\n" + render(measure(web_frames, scene, scenario_config(scene))))
    sys.stdout.flush()
    starts = int(getattr(args, "startup", 0))
    if starts > 0:
        from companion.bench import startup

        print(f"bench: start-up ({starts} starts per source)", file=sys.stderr, flush=True)
        sys.stdout.write(startup.measure(starts))
        sys.stdout.flush()
    if not getattr(args, "no_plots", False):
        out = Path(getattr(args, "out", "bench_out"))
        written = []
        for title, runs in groups:
            sub = out / title.replace(", ", "_").replace(" ", "") if len(groups) > 1 else out
            written += plots.write_all(runs, sub)
        print(f"bench: {len(written)} plots in {out}", file=sys.stderr)
    return 0
