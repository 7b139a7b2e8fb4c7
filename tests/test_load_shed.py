"""Budget mode (issue 34): the CPU quota's cgroup and the order in which work is shed."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from companion.config import load_config
from companion.runtime import cpu_quota
from companion.runtime.load_shed import STEPS, LoadShedder, shed_token_params, token_limit


def _drive(shedder: LoadShedder, duty: float, seconds: float, t: float,
           interval: float = 1 / 30) -> tuple[float, list[tuple[float, int]]]:
    """Frames every ``interval`` with the loop busy ``duty`` of it; the level changes."""
    changes = []
    for _ in range(round(seconds / interval)):
        t += interval
        if shedder.update(duty * interval, t):
            changes.append((round(t, 2), shedder.level))
    return t, changes


def test_overload_sheds_one_step_a_second_in_order_and_calm_restores_them():
    shedder = LoadShedder(load_config(None).service)
    t, changes = _drive(shedder, 0.5, 3.0, 0.0)
    assert changes == [] and shedder.shed == ()
    t, changes = _drive(shedder, 0.97, 7.0, t)
    assert [lvl for _, lvl in changes] == [1, 2, 3, 4, 5, 6]
    steps = [b - a for (a, _), (b, _) in zip(changes, changes[1:], strict=False)]
    assert all(0.9 <= s <= 1.1 for s in steps), changes
    assert shedder.shed == STEPS == ("page", "tokens24", "tokens16", "line_rate", "refine",
                                     "line_half")
    # between the two thresholds nothing moves
    t, changes = _drive(shedder, 0.75, 10.0, t)
    assert changes == []
    # calm: one step back per 5 s, the last shed first
    t, changes = _drive(shedder, 0.3, 33.0, t)
    assert [lvl for _, lvl in changes] == [5, 4, 3, 2, 1, 0]
    steps = [b - a for (a, _), (b, _) in zip(changes, changes[1:], strict=False)]
    assert all(4.9 <= s <= 5.3 for s in steps), changes  # windows end on frames


def test_a_frame_that_takes_longer_than_a_second_counts_as_its_whole_duty():
    shedder = LoadShedder(load_config(None).service)
    assert shedder.update(1.5, 1.5)  # one frame, 1.5 s busy: duty 1.0
    assert shedder.duty == pytest.approx(1.0) and shedder.level == 1


def test_shedding_off_keeps_every_stage():
    config = load_config(None).replace("service", shed_load=False)
    shedder = LoadShedder(config.service)
    _drive(shedder, 1.0, 5.0, 0.0)
    assert shedder.level == 0 and shedder.duty == pytest.approx(1.0)


def test_token_limits_follow_the_shed_steps():
    tokens = load_config(None).tokens
    assert shed_token_params((), tokens) is tokens
    assert shed_token_params(("page",), tokens) is tokens
    fewer = shed_token_params(STEPS[:2], tokens)
    assert (fewer.max_tokens, fewer.spawn_interval) == (24, 2 * tokens.spawn_interval)
    assert token_limit(STEPS, tokens.max_tokens) == 16
    assert token_limit(STEPS, 10) == 10  # a configured limit below the steps' stays
    assert shed_token_params(STEPS[:4], tokens).subpixel_iterations == \
        tokens.subpixel_iterations > 0
    assert shed_token_params(STEPS, tokens).subpixel_iterations == 0  # refine: parabola only


def test_thresholds_must_leave_a_band():
    from companion.config import ConfigError

    with pytest.raises((ConfigError, ValueError)):
        load_config(None).replace("service", shed_above=0.5, restore_below=0.6)


def _writable_cpu_controller() -> str | None:
    if os.geteuid() != 0:
        return "needs root to create a cgroup"
    if not cpu_quota._mounts(cpu_quota.CGROUP_ROOT):
        return "no cgroup CPU controller (v2 cpu.max or v1 cpu.cfs_quota_us) on this machine"
    return None


@pytest.mark.skipif(_writable_cpu_controller() is not None,
                    reason=_writable_cpu_controller() or "")
def test_quota_holds_a_busy_process_to_its_share_and_the_group_goes_at_exit():
    code = (
        "import time, sys\n"
        "from companion.runtime import cpu_quota\n"
        "q = cpu_quota.enter(25)\n"
        "print(q.path, q.version, q.quota_us, flush=True)\n"
        "t0, c0 = time.monotonic(), time.process_time()\n"
        "while time.monotonic() - t0 < 2.0: pass\n"
        "share = (time.process_time() - c0) / (time.monotonic() - t0)\n"
        "mine = q.path.name in open('/proc/self/cgroup').read()\n"
        "th = cpu_quota.throttling(cpu_quota.own_cpu_stat())\n"
        "print(share, mine, th.throttled / th.periods)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True).stdout.split()
    path, version, quota, share, inside, throttled = out
    assert int(quota) == 2500  # of a 10 ms period
    assert float(share) <= 0.30, share  # 25 % of a core, never more
    assert inside == "True"  # the kernel lists the process in the group
    # busy: most 10 ms periods ran out of quota (99 % here; 90 % at a load of 22, when the
    # machine's other work keeps the group from using its 2.5 ms in some periods)
    assert float(throttled) >= 0.5, throttled
    assert not os.path.exists(path), "the cgroup outlived its process"


def test_throttling_is_read_from_the_process_own_cgroup(tmp_path):
    """``/proc/self/cgroup`` names the group; v1 counts ns, v2 us; a group without a quota
    (no bandwidth counters) or a missing file gives None."""
    v1 = tmp_path / "cpu,cpuacct" / "svc"
    v2 = tmp_path / "system.slice" / "companion.service"
    for d in (v1, v2):
        d.mkdir(parents=True)
    (v1 / "cpu.stat").write_text("nr_periods 200\nnr_throttled 150\nthrottled_time 900000000\n")
    (v2 / "cpu.stat").write_text("usage_usec 5\nnr_periods 40\nnr_throttled 10\n"
                                 "throttled_usec 250000\n")
    proc = tmp_path / "cgroup"
    proc.write_text("4:memory:/x\n2:cpu,cpuacct:/svc\n0::/system.slice/companion.service\n")
    assert cpu_quota.own_cpu_stat(tmp_path, proc) == v1 / "cpu.stat"
    assert cpu_quota.throttling(v1 / "cpu.stat") == cpu_quota.Throttling(200, 150, 0.9)
    proc.write_text("0::/system.slice/companion.service\n")
    assert cpu_quota.own_cpu_stat(tmp_path, proc) == v2 / "cpu.stat"
    assert cpu_quota.throttling(v2 / "cpu.stat") == cpu_quota.Throttling(40, 10, 0.25)
    (v2 / "cpu.stat").write_text("usage_usec 5\nuser_usec 3\n")  # no cpu controller
    assert cpu_quota.own_cpu_stat(tmp_path, proc) is None
    assert cpu_quota.own_cpu_stat(tmp_path, tmp_path / "none") is None


def test_quota_out_of_range_is_one_line():
    with pytest.raises(cpu_quota.QuotaUnavailable, match="out of range"):
        cpu_quota.quota_us(0.0)


def test_cli_quota_error_is_one_line_exit_2(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "companion", "replay", "none.avi",
                           "--config", "none.toml", "--cpu-quota", "-5"],
                          capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0, proc.stderr
    assert "CPU quota of -5 % is out of range" in proc.stderr


@pytest.mark.skipif(_writable_cpu_controller() is not None,
                    reason=_writable_cpu_controller() or "")
def test_service_on_a_pi_cores_budget_sheds_in_order_and_never_queues(tmp_path):
    """`companion run --cpu-quota 25` (a Raspberry Pi 4 core's worth) reading a 30 frames/s
    MJPEG-over-HTTP camera served by another process (outside the quota), which it cannot
    keep up with: it sheds in the documented order, says so in the status line, and
    processes the newest frame, so the true capture-to-message latency (frame k captured
    at ``t0 + k / 30`` by the server, its VISION_SPEED_ESTIMATE's arrival at the autopilot
    peer) stays within a few frame intervals and does not grow. The clip starts again every
    10 s, a jump the shed tokens must recover from: the velocity sent is checked against
    the scene's truth of each frame (the peer is level at yaw 0, so NED x, y are body u, v;
    16 tokens filling the image's top rows, where the frame code sits, once kept it near 0
    for ~4 s of every 10: 0.26 m/s RMS)."""
    import re

    from mav_peer import Peer, free_udp_port, wait_for
    from service_harness import ServiceProcess
    from test_stream_mjpeg import MjpegServer

    from companion.sim import SyntheticScene

    fps = 30.0
    server = MjpegServer(fps, frames=300)  # 10 s before the clip starts again
    autopilot = Peer(tmp_path, "--udpin", f"127.0.0.1:{free_udp_port()}", "--attitude-hz",
                     "50", "--duration", "200", name="autopilot")
    svc = ServiceProcess(tmp_path, "--source", server.url, "--mavlink",
                         f"udpout:{autopilot.address}", "--cpu-quota", "25",
                         config="[service]\nstatus_interval_s = 2.0\n")
    try:
        done = wait_for(lambda: svc.proc.poll() is not None or
                        len(re.findall(r"status fps", svc.stderr)) >= 20, 150.0, 0.5)
        assert done and svc.proc.poll() is None, svc.stderr[-3000:]
    finally:
        svc.stop()
        server.stop()
        autopilot.stop()
    assert "CPU quota: 25 % of one core" in svc.stderr
    shed = re.findall(r"CPU: shedding (\w+) .*?; shed now: (\S+)\)", svc.stderr)
    assert shed, svc.stderr[-3000:]
    assert [s for s, _ in shed] == list(STEPS[:len(shed)])  # in order, none restored
    lines = re.findall(r"status fps=(\S+) .*? shed=(\S+) throttled=(\d+)%", svc.stderr)
    assert lines[-1][1] == shed[-1][1] == ",".join(STEPS[:len(shed)])
    processed = np.array([float(f) for f, _, _ in lines[8:]])  # judged and settled (16 s)
    # the group's own cpu.stat: the share of 10 ms periods that ran out of quota
    throttled = np.array([int(p) for _, _, p in lines[8:]])
    assert np.all((throttled >= 0) & (throttled <= 100)), throttled
    vse = autopilot.messages("VISION_SPEED_ESTIMATE")
    mono = np.array([m["mono"] for m in vse])
    stamp = np.array([m["fields"]["usec"] * 1e-6 for m in vse])
    keep = mono > mono[0] + 16.0
    k = np.floor((stamp[keep] - server.t0) * fps + 0.1)  # stamps lie just after capture
    latency_ms = 1e3 * (mono[keep] - (server.t0 + k / fps))
    p50, p99 = np.percentile(latency_ms, [50, 99])
    half = len(latency_ms) // 2
    scene = SyntheticScene("clear", seed=0)
    truth = np.array([(t.u, t.v) for t in map(scene.truth, range(300))])
    sent = np.array([(m["fields"]["x"], m["fields"]["y"]) for m in vse])[keep]
    rms = float(np.sqrt(np.mean(np.sum((sent - truth[k.astype(int) % 300]) ** 2, axis=1))))
    print(f"\n25 % quota, 30 frames/s camera: processed {np.median(processed):.1f} frames/s "
          f"({processed.min():.1f}-{processed.max():.1f}), latency p50 {p50:.0f} ms p99 "
          f"{p99:.0f} ms, shed {lines[-1][1]}, throttled {np.median(throttled):.0f} % of the "
          f"periods, velocity sent {1e3 * rms:.1f} mm/s RMS")
    # the clip's restarts recovered from (0.26 with the tokens locked on the frame code);
    # 0.12, not 0.08: in 4 of ~20 runs at a load of 7-15 the velocity restarted after a
    # clip restart from one wrong pair (-0.06 m/s against 0.33) and the gate opened on it
    # for ~0.5 s, on main as here: 64-81 mm/s (docs/decisions.md, 2026-12-24, fourth)
    assert rms <= 0.12, rms
    # the newest frame each time: a frame's wait is at most about one processing time, so
    # the latency is bounded by a few frame intervals whatever the rate (a queue would
    # grow by the frames dropped: ~0.5 s every second here)
    assert p99 <= 2.0 * 1e3 / np.median(processed) + 100.0, (p50, p99, processed)
    # not growing: a queue grows by ~0.5 s a second; the halves' medians differ by less
    # than half a processing interval (CI once: 125 -> 143 ms at ~10 frames/s)
    growth_ms = max(15.0, 0.5 * 1e3 / np.median(processed))
    assert np.percentile(latency_ms[half:], 50) <= np.percentile(latency_ms[:half], 50) \
        + growth_ms


def test_a_shed_token_limit_spreads_new_tokens_over_the_image():
    """16 tokens of 40 sub-images: taken farthest first, not row by row from the top (where
    a static overlay, the test camera's frame code or a camera's OSD, would hold them)."""
    from companion.sim import SyntheticScene
    from companion.vision.camera import CameraModel
    from companion.vision.interest_areas import TokenTracker

    scene = SyntheticScene("clear", seed=0)
    config = load_config(None)
    tracker = TokenTracker(shed_token_params(STEPS[:3], config.tokens),
                           CameraModel(config.camera))
    tracker.update(scene.render(0)[0])
    rows = set((tracker.positions[:, 1] // (480 / config.tokens.grid_rows)).astype(int))
    assert 12 <= len(tracker.positions) <= 16
    assert rows == set(range(config.tokens.grid_rows)), rows  # every row of the grid


def test_line_half_finds_the_line_on_every_other_frame_and_holds_it():
    from companion.bench.run import scenario_config
    from companion.pipeline import Pipeline
    from companion.runtime import load_shed
    from companion.sim import SyntheticScene
    from companion.types import Frame

    scene = SyntheticScene("clear", seed=0)
    config = scenario_config(scene)
    pipeline = Pipeline(config)
    load_shed.apply(STEPS, pipeline.sensor, config)
    calls = []
    found = pipeline.sensor.line.update
    pipeline.sensor.line.update = lambda *a, **k: calls.append(1) or found(*a, **k)
    held, errors = [], []
    for i in range(40):
        image, truth = scene.render(i)
        m, est = pipeline.process(Frame(i, i / scene.fps, image), scene.attitude(i / scene.fps))
        held.append(pipeline.sensor.line_held)
        if i >= 10:
            assert est.line_ok
            errors.append(est.line_offset_m - truth.line_offset_m)
    assert held == [False, True] * 20 and len(calls) == 20
    assert np.sqrt(np.mean(np.square(errors))) < 0.02  # held a frame: still within 2 cm
    load_shed.apply((), pipeline.sensor, config)  # restored: found on every frame again
    for i in range(40, 44):
        pipeline.process(Frame(i, i / scene.fps, scene.render(i)[0]),
                         scene.attitude(i / scene.fps))
        assert not pipeline.sensor.line_held
    assert len(calls) == 24


def test_the_speed_budget_sends_at_once_or_not_at_all():
    """VISION_SPEED_ESTIMATE's vision_rate_hz as a budget spent when an estimate comes:
    25 estimates a second under 20 Hz go four in five, 30 two in three, none held back."""
    from mavlink_bridge.bridge import _Budget

    for fps, share in ((25.0, 0.8), (30.0, 2 / 3), (15.0, 1.0)):
        budget = _Budget(20.0)
        sent = [budget.take(k / fps) for k in range(int(10 * fps))]
        assert np.mean(sent) == pytest.approx(share, abs=0.02), fps
