"""The trials' shared harness: ArduSub SITL, `setup-autopilot --reboot`, the companion on
``--source sitl``, and a ground-station link that arms, changes mode, flies by
MANUAL_CONTROL and records the simulator's truth next to the EKF's LOCAL_POSITION_NED.

SITL runs at sea level (SIM_OPOS_ALT 0) from a temporary directory; serial 0 (TCP 5760 +
10·instance) is the ground station's, serial 1 (+2) the companion's.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink import mavutil

from companion.sim.sitl_world import Anchor
from companion.types import SimState
from mavlink_bridge import messages

MODES = {"MANUAL": 19, "STABILIZE": 0, "ALT_HOLD": 2, "POSHOLD": 16, "GUIDED": 4,
         "SURFTRAK": 21}
HOME = (-35.363262, 149.165237)  # SITL's default SIM_OPOS_LAT / SIM_OPOS_LNG
# Message sets the trials compare: the companion's [mavlink] keys and the autopilot's
# EKF3 sources that go with them (see setup-autopilot --messages).
MESSAGE_SETS = ("odometry", "position")
# The companion's camera: rendered inside it (--source sitl), or served to it by a process
# of its own as MJPEG over HTTP or RTSP H.264 (companion.sitl_trials.camera_server).
CAMERAS = ("sitl", "mjpeg", "rtsp")
CAMERA_PORT = 8600  # + instance: the served camera's port


@dataclass
class Figure:
    label: str
    value: float
    target: float
    unit: str
    lower_is_better: bool = True

    @property
    def ok(self) -> bool:
        return bool(self.value <= self.target) if self.lower_is_better else bool(
            self.value >= self.target)

    def line(self) -> str:
        cmp = "≤" if self.lower_is_better else "≥"
        return (f"  {self.label:<34} {self.value:8.3f} {self.unit:<5} target {cmp} "
                f"{self.target:g} {self.unit}  {'PASS' if self.ok else 'FAIL'}")


@dataclass
class TrialResult:
    name: str
    figures: list[Figure] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return bool(self.figures) and all(f.ok for f in self.figures)

    def report(self) -> str:
        lines = [f"trial {self.name}: {'PASS' if self.ok else 'FAIL'}"]
        lines += [f.line() for f in self.figures] + [f"  {n}" for n in self.notes]
        lines += [f"  wrote {p}" for p in self.files]
        return "\n".join(lines)


@dataclass
class Sample:
    """One SIM_STATE with the newest LOCAL_POSITION_NED and mode at its arrival."""

    t: float
    north: float
    east: float
    depth: float
    yaw: float
    vn: float
    ve: float
    ekf: tuple[float, ...] | None  # x, y, z, vx, vy, vz
    ekf_age_s: float
    mode: int
    armed: bool


class GroundStation:
    """A GCS on SITL's serial 0: heartbeats, MANUAL_CONTROL at 10 Hz, and a recorder."""

    def __init__(self, conn: str, origin: tuple[float, float]) -> None:
        self.m = mavutil.mavlink_connection(conn, source_system=255, source_component=190,
                                            autoreconnect=True)
        self.anchor = Anchor(origin[0], origin[1], 0.0)
        self._lock = threading.Lock()
        self.samples: list[Sample] = []
        self.texts: list[tuple[float, str]] = []
        self.mode = -1
        self.armed = False
        self.sim: SimState | None = None
        self.ekf: tuple[float, ...] | None = None
        self.ekf_t = -math.inf
        self.rangefinder: float = math.nan
        self.companion_status = -1  # the companion's HEARTBEAT system_status (routed by SITL)
        self.stick = (0, 0, 500, 0)
        self._stop = threading.Event()
        hb = None
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and hb is None:
            m = self.m.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
            if m is not None and m.autopilot != mavutil.mavlink.MAV_AUTOPILOT_INVALID:
                hb = m
        if hb is None:
            raise RuntimeError(f"no autopilot HEARTBEAT on {conn}")
        self.target = (hb.get_srcSystem(), hb.get_srcComponent())
        self._threads = [threading.Thread(target=f, daemon=True) for f in (self._rx, self._tx)]
        for th in self._threads:
            th.start()
        for msg_id in (108, 32, 173):  # SIM_STATE, LOCAL_POSITION_NED, RANGEFINDER
            self.command(511, msg_id, 5e4)

    def send(self, msg) -> None:
        with self._lock:
            self.m.mav.send(msg)

    def command(self, cmd: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(self.m.mav.command_long_encode(*self.target, cmd, 0, *p))

    def _tx(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + 1.0
                self.send(self.m.mav.heartbeat_encode(6, 8, 0, 0, 4))
            x, y, z, r = self.stick
            self.send(self.m.mav.manual_control_encode(self.target[0], int(x), int(y), int(z),
                                                       int(r), 0))
            time.sleep(0.1)

    def _rx(self) -> None:
        while not self._stop.is_set():
            msg = self.m.recv_match(blocking=True, timeout=0.2)
            if msg is None:
                continue
            kind = msg.get_type()
            now = time.monotonic()
            if kind == "HEARTBEAT" and msg.get_srcSystem() == self.target[0] and \
                    msg.get_srcComponent() == self.target[1]:
                self.mode = msg.custom_mode
                self.armed = bool(msg.base_mode & 128)
            elif kind == "HEARTBEAT" and msg.type == mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER:
                self.companion_status = msg.system_status
            elif kind == "STATUSTEXT":
                self.texts.append((now, msg.text))
            elif kind == "LOCAL_POSITION_NED":
                self.ekf = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
                self.ekf_t = now
            elif kind == "RANGEFINDER":
                self.rangefinder = msg.distance
            elif kind == "SIM_STATE":
                s = messages.sim_state(msg, now)
                self.sim = s
                n, e = self.anchor.north_east(s.lat_deg, s.lon_deg)
                self.samples.append(Sample(now, n, e, -s.alt_m, s.yaw, s.vn, s.ve, self.ekf,
                                           now - self.ekf_t, self.mode, self.armed))

    def wait(self, predicate, timeout: float, step: float = 0.1) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(step)
        return bool(predicate())

    def set_param(self, name: str, value: float) -> None:
        self.send(self.m.mav.param_set_encode(*self.target, name.encode(), float(value),
                                              mavutil.mavlink.MAV_PARAM_TYPE_REAL32))
        time.sleep(0.05)

    def set_mode(self, name: str, timeout: float = 3.0) -> bool:
        """Ask for a mode (MAV_CMD_DO_SET_MODE) until the HEARTBEAT shows it or timeout."""
        mode = MODES[name]
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.command(176, 1, mode)
            if self.wait(lambda: self.mode == mode, 0.5, 0.05):
                return True
        return False

    def arm(self) -> bool:
        for force in (0, 21196):
            self.command(400, 1, force)
            if self.wait(lambda: self.armed, 3.0):
                return True
        return False

    def set_origin(self, origin: tuple[float, float]) -> None:
        """The EKF's origin (no GPS under water), as a ground station sets it."""
        self.send(self.m.mav.set_gps_global_origin_encode(
            self.target[0], int(origin[0] * 1e7), int(origin[1] * 1e7), 0))

    def depth(self) -> float:
        return -self.sim.alt_m if self.sim else math.nan

    def close(self) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(1.0)
        self.m.close()


def sub_parm(ardusub: Path) -> Path:
    """ArduPilot's Tools/autotest/default_params/sub.parm beside the build."""
    for up in ardusub.resolve().parents:
        p = up / "Tools" / "autotest" / "default_params" / "sub.parm"
        if p.is_file():
            return p
    raise FileNotFoundError(f"no Tools/autotest/default_params/sub.parm above {ardusub}")


class Session:
    """One SITL + companion run for one trial; ``start()`` brings it to armed-ready."""

    def __init__(self, ardusub: Path, out_dir: Path, name: str, world: str = "default",
                 message_set: str = "position", instance: int = 5,
                 sim_params: dict[str, float] | None = None,
                 companion_toml: str = "", camera: str = "sitl",
                 cpu_quota: float | None = None) -> None:
        self.ardusub = Path(ardusub)
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.name = name
        # a world file by its absolute path: the companion runs in a directory of its own
        self.world = str(Path(world).resolve()) if world.endswith(".toml") else world
        self.message_set = message_set
        self.instance = instance
        self.sim_params = sim_params or {}
        self.companion_toml = companion_toml
        self.camera = camera  # CAMERAS: rendered in the companion, or served to it
        self.cpu_quota = cpu_quota  # the companion's share of one core (--cpu-quota)
        self.tmp = Path(tempfile.mkdtemp(prefix=f"sitl-{name}-"))
        self.procs: list[subprocess.Popen] = []
        self.gcs: GroundStation | None = None
        self.companion: subprocess.Popen | None = None
        self.companion_started = math.nan

    @property
    def port(self) -> int:
        return 5760 + 10 * self.instance

    @property
    def tlog(self) -> Path:
        return self.out / f"{self.name}.tlog"

    @property
    def sitl_csv(self) -> Path:
        return self.out / f"{self.name}.sitl.csv"

    def _spawn(self, cmd: list[str], log: str) -> subprocess.Popen:
        f = open(self.tmp / log, "w")  # noqa: SIM115
        p = subprocess.Popen(cmd, cwd=self.tmp, stdout=f, stderr=subprocess.STDOUT,
                             env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.procs.append(p)
        return p

    def start_sitl(self) -> None:
        extra = self.tmp / "trial.parm"
        params = {"SIM_OPOS_ALT": 0, "GPS1_TYPE": 0, "SIM_WIND_T": 1, "SIM_WIND_SPD": 0,
                  **self.sim_params}
        extra.write_text("".join(f"{k} {v}\n" for k, v in params.items()))
        self._spawn([str(self.ardusub), "--model", "vectored", "-I", str(self.instance),
                     "--defaults", f"{sub_parm(self.ardusub)},{extra}"], "ardusub.log")

    def setup_autopilot(self) -> str:
        cmd = [sys.executable, "-m", "companion", "setup-autopilot", "--mavlink",
               f"tcp:127.0.0.1:{self.port}", "--yes", "--reboot", "--wait", "60",
               "--messages", self.message_set, "--save", str(self.tmp / "old.parm")]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
        (self.tmp / "setup.log").write_text(r.stdout + r.stderr)
        if r.returncode not in (0, 2):
            raise RuntimeError(f"setup-autopilot exit {r.returncode}:\n{r.stdout}{r.stderr}")
        return r.stdout

    def start_companion(self) -> None:
        cfg = self.tmp / "companion.toml"
        mav = {"position": "send_speed_estimate = true\nsend_position_delta = false\n"
               "send_position_estimate = true\n",
               "odometry": "send_speed_estimate = false\nsend_position_delta = true\n"
               "send_position_estimate = false\n"}[self.message_set]
        cfg.write_text(f"[mavlink]\n{mav}\n{self.companion_toml}")
        source = f"sitl:{self.world}" if self.camera == "sitl" else self._serve_camera(cfg)
        quota = [] if self.cpu_quota is None else ["--cpu-quota", f"{self.cpu_quota:g}"]
        self.companion_started = time.monotonic()
        self.companion = self._spawn(
            [sys.executable, "-m", "companion", "run", "--config", str(cfg), "--source",
             source, "--mavlink", f"tcp:127.0.0.1:{self.port + 2}", "--tlog",
             str(self.tlog), *quota], "companion.log")

    def _serve_camera(self, cfg: Path) -> str:
        """Start the network camera (:mod:`companion.sitl_trials.camera_server`) on SITL's
        serial 2 (TCP +3); it writes the truth CSV. Returns the stream's URL."""
        log = open(self.tmp / "camera.log", "w")  # noqa: SIM115
        p = subprocess.Popen(
            [sys.executable, "-m", "companion.sitl_trials.camera_server", "--mavlink",
             f"tcp:127.0.0.1:{self.port + 3}", "--config", str(cfg), "--world", self.world,
             "--serve", self.camera, "--port", str(CAMERA_PORT + self.instance),
             "--csv", str(self.sitl_csv)],
            cwd=self.tmp, stdout=subprocess.PIPE, stderr=log, text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.procs.append(p)
        ready = p.stdout.readline().split()
        if len(ready) != 2 or ready[0] != "READY":
            raise RuntimeError(f"the camera server did not start: {ready}; see camera.log")
        return ready[1]

    def stop_companion(self) -> None:
        if self.companion is not None and self.companion.poll() is None:
            self.companion.terminate()
            self.companion.wait(10)

    def start(self, companion: bool = True) -> GroundStation:
        self.start_sitl()
        time.sleep(1.0)
        self.setup_autopilot()
        if companion:
            self.start_companion()
        self.gcs = GroundStation(f"tcp:127.0.0.1:{self.port}", HOME)
        self.gcs.wait(lambda: self.gcs.sim is not None, 20)
        self.gcs.set_origin(HOME)
        return self.gcs

    def dive(self, depth: float, mode: str = "ALT_HOLD", timeout: float = 60.0) -> bool:
        """Descend with the throttle stick in a depth-holding mode, then centre it."""
        g = self.gcs
        if g.mode != MODES[mode]:
            g.set_mode(mode)
        g.stick = (0, 0, 250, 0)
        ok = g.wait(lambda: g.depth() >= depth - 0.05, timeout)
        g.stick = (0, 0, 500, 0)
        time.sleep(3.0)
        return ok

    def close(self) -> None:
        if self.gcs is not None:
            self.gcs.close()
        for p in reversed(self.procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
        for name in ("companion.log", "ardusub.log", "setup.log", "camera.log"):
            if (self.tmp / name).exists():
                shutil.copy(self.tmp / name, self.out / f"{self.name}.{name}")
        shutil.rmtree(self.tmp, ignore_errors=True)

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- figures ---------------------------------------------------------------------------

def window(samples: list[Sample], t0: float, t1: float) -> list[Sample]:
    return [s for s in samples if t0 <= s.t <= t1]


def yaw_offset(samples: list[Sample]) -> float:
    """Rotation (rad, clockwise) from true north to the EKF's north: the angle that best
    maps the truth's horizontal displacements onto the EKF's (least squares)."""
    pts = [(s.north, s.east, s.ekf[0], s.ekf[1]) for s in samples if s.ekf is not None]
    if len(pts) < 2:
        return 0.0
    a = np.array(pts)
    t = a[:, :2] - a[0, :2]
    e = a[:, 2:] - a[0, 2:]
    # EKF frame = truth rotated by -psi: e = R(-psi) t; psi = atan2(sum t×e ..)
    cross = np.sum(t[:, 0] * e[:, 1] - t[:, 1] * e[:, 0])
    dot = np.sum(t[:, 0] * e[:, 0] + t[:, 1] * e[:, 1])
    return float(-math.atan2(cross, dot))


def ekf_in_true_north(s: Sample, psi: float) -> tuple[float, float, float, float]:
    """EKF position and velocity rotated back by ``psi`` into true north."""
    c, sn = math.cos(psi), math.sin(psi)
    x, y, _, vx, vy, _ = s.ekf
    return (c * x - sn * y, sn * x + c * y, c * vx - sn * vy, sn * vx + c * vy)


def write_samples(path: Path, samples: list[Sample], psi: float = 0.0) -> Path:
    with open(path, "w") as f:
        f.write("time_s,north_m,east_m,depth_m,yaw_rad,vn_mps,ve_mps,ekf_north_m,ekf_east_m,"
                "ekf_down_m,ekf_vn_mps,ekf_ve_mps,ekf_north_true_m,ekf_east_true_m,mode,"
                "armed\n")
        t0 = samples[0].t if samples else 0.0
        for s in samples:
            ekf = s.ekf if s.ekf is not None else (math.nan,) * 6
            true = ekf_in_true_north(s, psi) if s.ekf is not None else (math.nan,) * 4
            f.write(",".join(f"{v:.4f}" for v in (s.t - t0, s.north, s.east, s.depth, s.yaw,
                                                   s.vn, s.ve, *ekf[:5], *true[:2]))
                    + f",{s.mode},{int(s.armed)}\n")
    return path


def prepare(session: Session, depth: float = 2.0, poshold_wait_s: float = 60.0,
            settle_s: float = 3.0) -> float:
    """Arm in MANUAL once the companion delivers, ask for POSHOLD every 0.5 s, dive to
    ``depth`` (in POSHOLD, or ALT_HOLD if it was refused). Returns the seconds from arming
    to POSHOLD accepted (NaN if never within ``poshold_wait_s``)."""
    g = session.start()
    if not g.wait(lambda: g.companion_status == mavutil.mavlink.MAV_STATE_ACTIVE, 90.0):
        raise RuntimeError("the companion did not start delivering within 90 s")
    time.sleep(settle_s)
    g.set_mode("MANUAL")
    if not g.arm():
        raise RuntimeError("SITL refused to arm")
    t_arm = time.monotonic()
    readiness = math.nan
    while time.monotonic() - t_arm < poshold_wait_s:
        if g.set_mode("POSHOLD", timeout=0.5):
            readiness = time.monotonic() - t_arm
            break
    if not session.dive(depth, "POSHOLD" if math.isfinite(readiness) else "ALT_HOLD"):
        raise RuntimeError(f"dive to {depth} m did not finish (depth {g.depth():.2f} m)")
    return readiness


def fly_transect(g: GroundStation, distance_m: float, speed_mps: float = 0.3,
                 mode: str = "ALT_HOLD", timeout_s: float = 150.0) -> tuple[float, float]:
    """Surge by MANUAL_CONTROL x (a PI on the true surge speed, as a pilot watching a
    speedometer would), heading held by the mode, until ``distance_m`` is covered; then
    stick centred and POSHOLD. Returns (t_start, t_stop) monotonic."""
    g.set_mode(mode)
    s0 = g.samples[-1]
    t0 = time.monotonic()
    integral = 0.0
    while time.monotonic() - t0 < timeout_s:
        s = g.samples[-1]
        if math.hypot(s.north - s0.north, s.east - s0.east) >= distance_m:
            break
        u = s.vn * math.cos(s.yaw) + s.ve * math.sin(s.yaw)
        err = speed_mps - u
        integral = min(max(integral + err * 0.1, -3.0), 3.0)
        x = 1000.0 * (0.6 * speed_mps + 1.5 * err + 0.4 * integral)
        g.stick = (min(max(x, -1000), 1000), 0, 500, 0)
        time.sleep(0.1)
    g.stick = (0, 0, 500, 0)
    t1 = time.monotonic()
    g.set_mode("POSHOLD")
    return t0, t1


def plot_track(path: Path, samples: list[Sample], psi: float, title: str) -> Path | None:
    """Truth and EKF (rotated into true north) tracks, east vs north (needs matplotlib)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    w = [s for s in samples if s.ekf is not None]
    if not w:
        return None
    ekf = np.array([ekf_in_true_north(s, psi)[:2] for s in w])
    truth = np.array([(s.north, s.east) for s in w])
    ekf += truth[0] - ekf[0]
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(truth[:, 1], truth[:, 0], label="truth (SIM_STATE)")
    ax.plot(ekf[:, 1], ekf[:, 0], "--", label=f"EKF, rotated {math.degrees(psi):.1f}°")
    ax.set_xlabel("east, m")
    ax.set_ylabel("north, m")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(title)
    ax.legend()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
