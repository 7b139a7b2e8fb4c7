"""``--source sitl[:WORLD]``: the camera of a simulated vehicle (DESIGN.md "Closed loop").

Each frame is rendered, at ``[camera] fps`` in real time, from the newest SIM_STATE the
bridge received, moved on by its velocity to the frame's time. The world is anchored at
the first SIM_STATE. With a tlog, ``TLOG.sitl.csv`` gets one row per processed frame: the
truth, the companion's estimate and the autopilot's LOCAL_POSITION_NED.

A frame is stamped with the time its pose is taken at: its slot of the configured rate,
or, when the renderer is late for it, the moment it starts. A renderer that cannot keep
the configured rate (its time per frame, the median of the first ``PACE_AFTER`` frames
then a running average, above the frame interval) is paced to what it can render,
``PACE_HEADROOM`` times its time per frame apart, with one warning saying the rate it
manages.
"""

from __future__ import annotations

import csv
import logging
import math
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path

import numpy as np

from companion.runtime.service_params import ServiceParams
from companion.runtime.sources import SourceError
from companion.sim.render import Truth
from companion.sim.sitl_scene import SitlScene
from companion.sim.sitl_world import Anchor, PositionSmoother, SimPose, moved, sim_pose
from companion.sim.world_file import WorldFileError, world_of
from companion.types import Estimate, LocalPosition, SimState
from companion.vision.camera import CameraParams, LaserParams

log = logging.getLogger("companion.runtime.sitl_source")

STALE_S = 0.5  # a SIM_STATE older than this is not a pose to render from
PACE_AFTER = 10  # frames rendered (their median time) before the source judges its pace
PACE_HEADROOM = 1.1  # a paced source's frames are this many render times apart
BUSY_SMOOTHING = 0.1  # weight of the newest frame in the average render time
CSV_COLUMNS = (
    "time_s,north_m,east_m,depth_m,yaw_rad,u_mps,v_mps,vn_mps,ve_mps,altitude_m,in_cloud,"
    "line_visible,speed_ok,est_u_mps,est_v_mps,altitude_ok,est_altitude_m,reset_counter,"
    "ekf_north_m,ekf_east_m,ekf_down_m,ekf_vn_mps,ekf_ve_mps,ekf_vd_mps,"
    "line_offset_m,est_line_ok,est_line_offset_m"
).split(",")


def csv_path_for(tlog: str) -> Path | None:
    return Path(tlog).with_suffix(".sitl.csv") if tlog else None


class SitlSource:
    """Frames of the world seen from the simulator's pose; ``sim_state`` is the bridge's
    getter of the newest SIM_STATE."""

    def __init__(self, spec: str, camera: CameraParams, lasers: LaserParams,
                 service: ServiceParams, sim_state: Callable[[], SimState | None],
                 csv_path: Path | None = None) -> None:
        world = spec.partition(":")[2] or "default"
        try:
            self.world = world_of(world)
        except WorldFileError as e:
            raise SourceError(str(e)) from None
        self.name = f"sitl:{world}"
        self.fps = camera.fps  # the rate it delivers: the configured one, or paced
        self.configured_fps = camera.fps
        self.finished = False
        self.last_t = self.last_t_camera = 0.0
        self._sim_state = sim_state
        self._scene = SitlScene(self.world, Anchor(0.0, 0.0, 0.0), camera, lasers)
        self.anchor: Anchor | None = None
        self._next_t = 0.0  # when the next frame is due
        self._first_busy: list[float] = []
        self._busy_s: float | None = None  # the average time a frame takes to render
        self.paced = False
        self._truths: OrderedDict[float, tuple[SimPose, Truth]] = OrderedDict()
        self._csv_path = csv_path
        self._csv = None
        self._writer = None
        self._smoother = PositionSmoother()
        self.rendered = 0
        self.render_s = 0.0

    def open(self) -> None:
        self._next_t = time.monotonic()

    def _anchor(self, state: SimState) -> None:
        self.anchor = Anchor.at(state)
        self._scene.anchor_at(self.anchor)
        log.info("world %s anchored at lat %.7f lon %.7f heading %.1f deg", self.world.name,
                 self.anchor.lat_deg, self.anchor.lon_deg, math.degrees(self.anchor.heading_rad))

    def _wait(self) -> float:
        """Sleep until the next frame is due; its time: when it was due, or if late the
        latest slot of the current interval that has passed (a camera's frames keep to
        its clock: the slots missed are skipped, the pose is taken at the slot's time)."""
        now = time.monotonic()
        if now < self._next_t:
            time.sleep(self._next_t - now)
            return self._next_t
        return self._next_t + math.floor((now - self._next_t) * self.fps) / self.fps

    def _pace(self, t: float, busy_s: float) -> None:
        """Schedule the frame after the one taken at ``t`` that took ``busy_s`` to make:
        one configured interval later, or PACE_HEADROOM average render times later if
        the renderer cannot keep the configured rate (warned once)."""
        interval = 1.0 / self.configured_fps
        if self._busy_s is None:  # the first frames (slower: caches, allocations)
            self._first_busy.append(busy_s)
            if len(self._first_busy) == PACE_AFTER:
                self._busy_s = float(np.median(self._first_busy))
        else:
            self._busy_s += BUSY_SMOOTHING * (busy_s - self._busy_s)
        if self._busy_s is not None:
            interval = max(interval, PACE_HEADROOM * self._busy_s)
        self.fps = 1.0 / interval
        if interval > 1.0 / self.configured_fps and not self.paced:
            self.paced = True
            log.warning("%s: rendering takes %.0f ms a frame, too slow for [camera] fps "
                        "%g: paced to %.1f frames/s", self.name, 1e3 * self._busy_s,
                        self.configured_fps, self.fps)
        self._next_t = t + interval

    def read(self) -> np.ndarray | None:
        t = self._wait()
        t_busy = time.perf_counter()
        state = self._sim_state()
        if state is None or time.monotonic() - state.t > STALE_S:
            self._next_t = t + 1.0 / self.fps
            return None
        if self.anchor is None:
            self._anchor(state)
        seabed = self._scene.scenario.seabed
        pose = sim_pose(state, self.anchor, seabed, t)
        position = self._smoother.update(t, pose.pose.position, (state.vn, state.ve, state.vd))
        pose = moved(pose, position, seabed)
        t_render = time.perf_counter()
        image, truth = self._scene.render_pose(self.rendered, pose)
        done = time.perf_counter()
        self.render_s += done - t_render
        self.rendered += 1
        self._pace(t, done - t_busy)
        self.last_t = self.last_t_camera = t
        self._truths[t] = (pose, truth)
        while len(self._truths) > 64:
            self._truths.popitem(last=False)
        return image

    def close(self) -> None:
        if self.rendered:
            log.info("rendered %d frames, %.1f ms each (%.0f frames/s for the renderer alone), "
                     "%.1f frames/s delivered at the end", self.rendered,
                     1e3 * self.render_s / self.rendered, self.rendered / self.render_s,
                     self.fps)

    def log_estimate(self, t: float, est: Estimate, ekf: LocalPosition | None) -> None:
        """One CSV row for the frame taken at ``t`` (no-op without a CSV or its truth)."""
        got = self._truths.pop(t, None)
        if self._csv_path is None or got is None:
            return
        if self._writer is None:
            self._csv = open(self._csv_path, "w", newline="")  # noqa: SIM115
            self._writer = csv.writer(self._csv)
            self._writer.writerow(CSV_COLUMNS)
        pose, truth = got
        p = pose.pose
        vn, ve, _ = p.R_ned_body @ pose.uvw
        nan = float("nan")
        e = (ekf.x, ekf.y, ekf.z, ekf.vx, ekf.vy, ekf.vz) if ekf is not None else (nan,) * 6
        row = [t, *p.position, p.yaw, pose.uvw[0], pose.uvw[1], vn, ve, p.altitude_m,
               int(not truth.image_usable), int(truth.line_visible), int(est.speed_ok),
               est.u, est.v, int(est.altitude_ok), est.altitude_m, est.reset_counter, *e,
               truth.line_offset_m, int(est.line_ok), est.line_offset_m]
        self._writer.writerow([f"{x:.5f}" if isinstance(x, float) else x for x in row])

    def close_log(self) -> None:
        if self._csv is not None:
            self._csv.close()
            self._csv = None
            self._writer = None
