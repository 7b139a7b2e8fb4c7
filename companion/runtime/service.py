"""`companion run`: capture, vision sensor, fusion, gate and MAVLink bridge as a service.

Capture runs in its own thread (latest frame wins); this loop processes each new frame,
hands the estimate to the bridge (which never blocks), pings the systemd watchdog from
here — so a stalled pipeline, or a source stuck inside its driver, gets restarted — and
writes a status line every few seconds. Each time the gate opens ("delivering") or closes
it logs one line, with the frame (the capture's index and time) that opened or closed it
and the frames it took in the state it leaves::

    gate open at frame 95 (t=T), reset_counter 1, after 40 frames closed
    gate closed at frame 210 (t=T), reset_counter 1, after 115 frames open: gate closed (corrupt)
    gate closed at no frame (t=T), reset_counter 1, after 80 frames open: camera lost
"""

from __future__ import annotations

import gc
import logging
import signal
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from companion.config import Config
from companion.follow import FollowController
from companion.pipeline import Pipeline
from companion.runtime import cpu_quota, load_shed
from companion.runtime.capture import Capture
from companion.runtime.faults import open_planned_source
from companion.runtime.load_shed import LoadShedder
from companion.runtime.recording import Recorder
from companion.runtime.sdnotify import Notifier
from companion.runtime.sitl_source import SitlSource, csv_path_for
from companion.runtime.sources import (
    clock_judged,
    clock_of,
    hidden_delay_s,
    is_simulated,
)
from companion.types import Attitude, Estimate, FollowInput, Measurement
from mavlink_bridge import MavlinkBridge, MavlinkConfigError

log = logging.getLogger("companion")

EXIT_CONFIG = 2  # as companion.cli: a configuration the service cannot use
SIM_STATE_HZ = 50.0  # the sitl source renders from the newest: keep it a few ms old
JUDGING = "gate closed (judging the camera's clock)"
DELIVERING = "delivering"  # the state while the gate is open


class LatencyWindow:
    """Capture-to-send latencies of the last status interval, for p50/p99."""

    def __init__(self) -> None:
        self.samples: list[float] = []

    def add(self, seconds: float) -> None:
        self.samples.append(seconds)

    def take(self) -> tuple[float, float]:
        if not self.samples:
            return float("nan"), float("nan")
        a = np.asarray(self.samples) * 1e3
        self.samples = []
        return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def closed_estimate(t: float, index: int, reset_counter: int) -> Estimate:
    nan = float("nan")
    return Estimate(
        index=index, t=t, dt=0.0, u=nan, v=nan, altitude_m=nan,
        cov_uv=np.full((2, 2), nan), var_altitude=nan, speed_ok=False, altitude_ok=False,
        altitude_quality=1, line_ok=False, line_offset_m=nan, line_angle_rad=nan,
        supervisor_ok=False, reset_counter=reset_counter, confidence=0,
    )


class Service:
    def __init__(self, config: Config, *, verbose: bool = False,
                 config_path: Path | None = None) -> None:
        self.config = config
        self.config_path = config_path
        self.verbose = verbose
        self.stop_event = threading.Event()
        svc = config.service
        if svc.opencv_threads:
            cv2.setNumThreads(svc.opencv_threads)
        self.pipeline = Pipeline(config)
        sitl = svc.source.startswith("sitl")
        self.bridge = MavlinkBridge(
            config.mavlink, connection=svc.mavlink,
            tlog_path=Path(svc.tlog) if svc.tlog else None,
            distance_limits_m=self.pipeline.sensor.altimeter.distance_limits(),
            sim_state_hz=SIM_STATE_HZ if sitl else 0.0,
            require_simulator=is_simulated(svc.source) and not svc.allow_simulated_on_real,
            simulator_wait_s=svc.simulator_wait_s,
            follow_rate_hz=config.follow.command_rate_hz if config.follow.enabled else None,
            follow_command_timeout_s=config.follow.command_timeout_s,
        )
        self.follow = FollowController(config.follow) if config.follow.enabled else None
        if sitl:
            self.source = SitlSource(svc.source, config.camera, config.lasers, svc,
                                     self.bridge.sim_state, csv_path_for(svc.tlog))
        else:
            self.source = open_planned_source(svc.source, config.camera, svc)
        self.capture = Capture(self.source, svc)
        self.recorder = Recorder(Path(svc.record_dir), config) if svc.record_dir else None
        if self.recorder is not None:  # each ATTITUDE as it arrives, for replay
            self.bridge.attitude_history.journal = self.recorder.write_attitude
        self.notifier = Notifier()
        self.latency = LatencyWindow()
        self.shedder = LoadShedder(svc)
        self._cpu_stat = cpu_quota.own_cpu_stat()  # a quota's counters, for the status line
        self._throttling = None if self._cpu_stat is None else \
            cpu_quota.throttling(self._cpu_stat)
        self.processed = 0
        self.skipped = 0
        self._gate_open = False
        self._gate_frames = 0  # frames taken since the gate last opened or closed
        self.web = None
        self.web_server = None
        self._page_start: threading.Thread | None = None

    def _start_page(self) -> None:
        """Start the commissioning page; run in its own thread, so that importing aiohttp
        and binding do not hold back the first frames. ``self.web`` is set last: the frame
        loop publishes only to a hub that is ready."""
        from companion.web import start_page

        try:
            web, self.web_server = start_page(
                self.config, source=self.source.name, mode="run", config_path=self.config_path)
        except Exception:
            log.exception("commissioning page not started; the sensor runs on")
            return
        if web is None:
            return
        cs = self.capture.stats
        web.link_stats = self.bridge.stats
        web.status = lambda: {"dropped": cs.dropped, "skipped": self.skipped,
                              "camera": "lost" if cs.lost else "ok",
                              "clock": clock_of(self.source), "reopens": cs.reopens}
        web.downloads = {
            "tlog": lambda: latest_file(self.config.service.tlog, "*.tlog*"),
            "recording": lambda: latest_file(self.config.service.record_dir, "*.avi", True),
        }
        self.web = web

    def request_stop(self, *_: object) -> None:
        self.stop_event.set()

    def run(self) -> int:
        svc = self.config.service
        self.bridge.start()
        self.capture.start()
        if self.config.web.listen:
            self._page_start = threading.Thread(target=self._start_page, name="web-start",
                                                daemon=True)
            self._page_start.start()
        ready = False
        last_status = last_watchdog = time.monotonic()
        last_frame_t = time.monotonic()
        frames_at_status = 0
        state = "starting"
        reset_counter = 0
        try:
            while not self.stop_event.is_set():
                frame = self.capture.latest(timeout=0.1)
                now = time.monotonic()
                if frame is not None and not clock_judged(self.source, frame.t):
                    # A live stream's first seconds: its frames may carry a made-up clock
                    # (companion.runtime.frame_time) that would make the velocity's dt
                    # wrong; held closed, and not processed, until it is judged.
                    last_frame_t = now
                    state = JUDGING
                    self._gate(False, frame.t, frame.index, state, reset_counter)
                    self._hold_closed(frame.t, frame.index, reset_counter, state)
                    if self.web is not None:
                        self.web.state = state
                elif frame is not None:
                    last_frame_t = now
                    busy_from = time.perf_counter() - self.capture.decode_s  # decoded: busy
                    history = self.bridge.attitude_history.snapshot()
                    m, est = self.pipeline.process(frame, history=history)
                    attitude = self.pipeline.sensor.attitude  # matched to the capture
                    if not m.verdict.image_usable and m.verdict.reason.startswith("corrupt"):
                        self.skipped += 1
                    self.bridge.submit(est)
                    if self.follow is not None and not self.pipeline.sensor.line_held:
                        # (a held line: the follower acts on the lines found only)
                        self.bridge.submit_follow(self.follow.update(
                            follow_input(est, m, attitude), self.bridge.follow_engaged()))
                    if isinstance(self.source, SitlSource):
                        self.source.log_estimate(frame.t, est, self.bridge.local_position())
                    reset_counter = est.reset_counter
                    now_latency = time.monotonic() - frame.t
                    self.latency.add(now_latency)
                    if self.recorder is not None:
                        self.recorder.write(frame, attitude, history.changes)
                    self.processed += 1
                    state = self._state(est, m.verdict.reason, self.bridge.nav_allowed())
                    self._gate(state == DELIVERING, frame.t, frame.index, state, reset_counter)
                    if self.web is not None:
                        self.web.state = state
                        self.web.publish(self.pipeline, frame, m, est, now_latency)
                    if self.shedder.update(time.perf_counter() - busy_from, time.monotonic()):
                        self._shed(self.shedder.shed)
                    self.bridge.set_health((est.speed_ok or est.altitude_ok)
                                           and self.bridge.nav_allowed(), state)
                    if not ready:
                        ready = True
                        # The start's objects (modules, the MAVLink dialect's classes:
                        # ~40k) out of the collector's reach: a full collection took
                        # 12 ms of CPU, ~50 ms of a frame's wall time in a 25 % quota.
                        gc.freeze()
                        self.notifier.notify("READY=1", f"STATUS={state}")
                        log.info("first frame processed from %s; sending on %s",
                                 self.source.name, svc.mavlink)
                elif now - last_frame_t > svc.frame_timeout_s:
                    state = "camera lost" if not self.capture.stats.finished else "end of video"
                    self._gate(False, now, -1, state, reset_counter)
                    self._hold_closed(now, -1, reset_counter, state)
                    if self.capture.stats.finished:
                        break
                if self.web is not None:
                    self.web.apply_changes(self.pipeline)
                if self._pipeline_alive(now, frame is not None) and \
                        self.notifier.watchdog_interval_s is not None and \
                        now - last_watchdog >= self.notifier.watchdog_interval_s:
                    self.notifier.notify("WATCHDOG=1")
                    last_watchdog = now
                if now - last_status >= svc.status_interval_s:
                    line = self._status_line(state, now - last_status, frames_at_status)
                    frames_at_status = self.processed
                    last_status = now
                    log.info("%s", line)
                    self.notifier.notify(f"STATUS={line}")
        finally:
            self.notifier.notify("STOPPING=1")
            if self._page_start is not None:
                self._page_start.join(timeout=5.0)
            if self.web_server is not None:
                self.web_server.stop()
            self.capture.stop(timeout=0.5)
            self.bridge.close(timeout=1.0)
            if isinstance(self.source, SitlSource):
                self.source.close_log()
            if self.recorder is not None:
                self.recorder.close()
            self.notifier.close()
            log.info("stopped after %d frames", self.processed)
        return 0

    def _shed(self, shed: tuple[str, ...]) -> None:
        """Apply the shed steps (:mod:`companion.runtime.load_shed`) to the stages."""
        load_shed.apply(shed, self.pipeline.sensor, self.config)
        if self.web is not None:
            self.web.shed_page = "page" in shed

    def _pipeline_alive(self, now: float, got_frame: bool) -> bool:
        """Watchdog condition: frames flow, or the capture thread is visibly retrying."""
        return got_frame or (self.capture.stats.lost and self.capture.alive(now))

    def _gate(self, open_: bool, t: float, index: int, state: str, reset_counter: int) -> None:
        """One line when the gate opens or closes; counts the frames (``index`` >= 0) it
        takes in each state."""
        if open_ != self._gate_open:
            at = f"frame {index}" if index >= 0 else "no frame"
            if open_:
                log.info("gate open at %s (t=%.6f), reset_counter %d, after %d frames closed",
                         at, t, reset_counter, self._gate_frames)
            else:
                log.info("gate closed at %s (t=%.6f), reset_counter %d, after %d frames "
                         "open: %s", at, t, reset_counter, self._gate_frames, state)
            self._gate_open, self._gate_frames = open_, 0
        self._gate_frames += index >= 0

    def _hold_closed(self, t: float, index: int, reset_counter: int, state: str) -> None:
        """The gate closed: a closed estimate for time ``t`` and the link unhealthy."""
        self.bridge.submit(closed_estimate(t, index, reset_counter))
        self.bridge.set_health(False, state)

    @staticmethod
    def _state(est: Estimate, reason: str, nav_allowed: bool = True) -> str:
        # Kept coarse: each change of this text goes to the autopilot as a STATUSTEXT.
        if not nav_allowed:
            return "simulated camera: waiting for a simulator"
        if est.speed_ok:
            return DELIVERING
        return f"gate closed ({reason})" if reason else "gate closed"

    def _status_line(self, state: str, interval: float, frames_before: int) -> str:
        fps = (self.processed - frames_before) / max(interval, 1e-6)
        p50, p99 = self.latency.take()
        st = self.bridge.stats()
        sent = st.get("sent", {})
        sent_s = ",".join(f"{k}:{v}" for k, v in sorted(sent.items()))
        cs = self.capture.stats
        line = (
            f"status fps={fps:.1f} latency_ms_p50={p50:.1f} latency_ms_p99={p99:.1f} "
            f"viso_delay_ms={p50 + 1e3 * hidden_delay_s(self.source):.0f} "
            f"state=\"{state}\" dropped={cs.dropped} skipped={self.skipped} "
            f"camera={'lost' if cs.lost else 'ok'} clock={clock_of(self.source)} "
            f"shed={','.join(self.shedder.shed) or '-'} throttled={self._throttled()} "
            f"link={'up' if st.get('link_up') else 'down'} "
            f"sent={sent_s or '-'}"
        )
        if self.verbose:
            stages = self.pipeline.sensor.stage_seconds
            per = {k: 1e3 * v / max(self.processed, 1) for k, v in stages.items()}
            line += " stage_ms=" + ",".join(f"{k}:{v:.2f}" for k, v in per.items())
            line += f" reopens={cs.reopens} bridge={st}"
        return line

    def _throttled(self) -> str:
        """The share of the CPU quota's periods since the last status line that ran out of
        quota (``cpu.stat``), as ``NN%``; ``-`` without a quota. Under a 10 ms period most
        do whenever a frame is being processed: overload shows in ``fps`` and ``shed``."""
        before = self._throttling
        now = None if self._cpu_stat is None else cpu_quota.throttling(self._cpu_stat)
        self._throttling = now
        if now is None or before is None or now.periods <= before.periods:
            return "-"
        return f"{100 * (now.throttled - before.throttled) / (now.periods - before.periods):.0f}%"


def latest_file(where: str, pattern: str, is_dir: bool = False) -> Path | None:
    """The newest file matching ``pattern`` next to ``where`` (or in it, for a directory):
    the current tlog and its rotated parts, or the last recording."""
    if not where:
        return None
    folder = Path(where) if is_dir else Path(where).parent
    files = [p for p in folder.glob(pattern) if p.is_file()] if folder.is_dir() else []
    return max(files, key=lambda p: p.stat().st_mtime, default=None)


def follow_input(est: Estimate, m: Measurement, att: Attitude | None) -> FollowInput:
    """What the line-following controller reads from one frame's results."""
    nan = float("nan")
    return FollowInput(
        t=est.t, line_ok=est.line_ok, line_offset_m=est.line_offset_m,
        line_angle_rad=est.line_angle_rad, speed_ok=est.speed_ok, u=est.u, v=est.v,
        altitude_ok=est.altitude_ok, altitude_m=est.altitude_m,
        image_usable=m.verdict.image_usable, heading_rad=nan if att is None else att.yaw,
        yaw_rate_rps=nan if att is None else att.r,
        line_end_ahead_m=m.line.end_ahead_m if est.line_ok else float("inf"),
        line_middle_m=m.line.middle_m if est.line_ok else (nan, nan),
    )


def run_service(config: Config, *, verbose: bool = False,
                config_path: Path | None = None) -> int:
    try:
        service = Service(config, verbose=verbose, config_path=config_path)
    except MavlinkConfigError as e:  # a bad connection string or signing key file
        print(f"companion: {e}", file=sys.stderr)
        return EXIT_CONFIG
    signal.signal(signal.SIGTERM, service.request_stop)
    signal.signal(signal.SIGINT, service.request_stop)
    return service.run()
