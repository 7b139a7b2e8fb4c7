"""Calibration sequences with known truth: boards at varied poses, a flat laser target.

Boards (chessboard or ChArUco) are drawn by tracing every pixel's ray, through the true
camera's distortion, to the board plane (2 x 2 supersampled); the flat target carries the
laser spots of Caccia's eq. 1 rendered as :mod:`companion.sim.render` renders them. The
rangefinder route adds the tlog an echo sounder would leave (DISTANCE_SENSOR, 1 cm noise).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from companion.sim import perturb
from companion.vision import cv_compat
from companion.vision.camera import CameraModel, CameraParams, LaserParams, rotation_rpy
from mavlink_bridge.rangefinder import write_route_tlog

SUPERSAMPLE = 2
TEXTURE_PX_PER_SQUARE = 48
BOARD_WHITE, BOARD_BLACK, BACKGROUND = 225.0, 30.0, 120.0

# A camera with a principal point off centre and barrel distortion: what a calibration
# must find (not the defaults, which an estimator could fall back to).
TRUE_CAMERA = CameraParams(fx=612.0, fy=609.0, cx=327.4, cy=236.1,
                           distortion=[-0.18, 0.06, 0.0012, -0.0009, 0.0])
# Lasers not parallel, slopes up to 0.05, origins off the nominal square.
PERTURBED_LASERS = LaserParams(
    origins_m=[[-0.072, -0.066], [0.069, -0.071], [0.073, 0.068], [-0.067, 0.074]],
    slopes=[[-0.05, 0.02], [0.03, -0.05], [0.045, 0.04], [-0.02, 0.035]],
)


@dataclass(frozen=True)
class Board:
    """A printed board: ``cols`` x ``rows`` squares of ``square_m``; ChArUco markers inside."""

    kind: str = "chessboard"  # or "charuco"
    cols: int = 9
    rows: int = 7
    square_m: float = 0.03
    marker_m: float = 0.022
    dictionary: str = "DICT_4X4_50"

    def charuco(self) -> cv2.aruco.CharucoBoard:
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv_compat.charuco_board(self.cols, self.rows, self.square_m, self.marker_m, d)

    def texture(self) -> np.ndarray:
        """The board's picture, one square margin, ``TEXTURE_PX_PER_SQUARE`` a square."""
        s = TEXTURE_PX_PER_SQUARE
        size = ((self.cols + 2) * s, (self.rows + 2) * s)
        if self.kind == "charuco":
            return cv_compat.charuco_image(self.charuco(), size, s, border_bits=1)
        img = np.full(size[::-1], 255, np.uint8)
        for r in range(self.rows):
            for c in range(self.cols):
                if (r + c) % 2 == 0:
                    img[(r + 1) * s:(r + 2) * s, (c + 1) * s:(c + 2) * s] = 0
        return img


class BoardRenderer:
    """Renders a board seen by a camera at a pose (board frame: x right, y down, z = 0)."""

    def __init__(self, camera: CameraParams, board: Board):
        self.camera, self.board = camera, board
        self.model = CameraModel(camera)
        tex = board.texture().astype(np.float32) / 255.0
        self.texture = BOARD_BLACK + (BOARD_WHITE - BOARD_BLACK) * tex
        w, h, ss = camera.width, camera.height, SUPERSAMPLE
        u, v = np.meshgrid((np.arange(w * ss) + 0.5) / ss - 0.5,
                           (np.arange(h * ss) + 0.5) / ss - 0.5)
        pts = np.column_stack((u.ravel(), v.ravel())).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        und = cv_compat.undistort_points(pts, self.model.K, self.model.dist, None, crit)
        self.rays = np.column_stack((und.reshape(-1, 2), np.ones(len(pts))))

    def render(self, rvec: np.ndarray, tvec: np.ndarray, rng: np.random.Generator,
               noise_sigma: float = 1.5, blur_px: float = 0.5) -> np.ndarray:
        """BGR uint8 image of the board at pose (rvec, tvec): board -> camera."""
        R, _ = cv2.Rodrigues(np.asarray(rvec, float))
        t = np.asarray(tvec, float).reshape(3)
        n = R[:, 2]
        lam = (n @ t) / (self.rays @ n)
        pb = (self.rays * lam[:, None] - t) @ R  # board coordinates of each ray's hit
        s = TEXTURE_PX_PER_SQUARE / self.board.square_m
        mx = (s * pb[:, 0] + TEXTURE_PX_PER_SQUARE - 0.5).astype(np.float32)
        my = (s * pb[:, 1] + TEXTURE_PX_PER_SQUARE - 0.5).astype(np.float32)
        w, h, ss = self.camera.width, self.camera.height, SUPERSAMPLE
        big = cv2.remap(self.texture, mx.reshape(h * ss, w * ss), my.reshape(h * ss, w * ss),
                        cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=BACKGROUND)
        img = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)
        if blur_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), blur_px)
        bgr = np.ascontiguousarray(np.repeat(img[..., None], 3, axis=2))
        return perturb.sensor(bgr, rng, noise_sigma, 1.0)


def board_poses(camera: CameraParams, board: Board, n: int, seed: int = 0
                ) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` poses spread over the image, 0.3-0.55 m away, tilted up to 30 degrees each way.

    The board's centre aims at the cells of a 4 x 3 grid in turn (jittered); a pose is
    kept only when every corner of the board projects 15 px inside the image.
    """
    rng = np.random.default_rng(seed)
    model = CameraModel(camera)
    cells = [(i, j) for j in range(3) for i in range(4)]  # board centres spread on a 4 x 3 grid
    centre = np.array([board.cols * board.square_m / 2, board.rows * board.square_m / 2, 0])
    outline = np.array([[0, 0, 0], [board.cols, 0, 0], [board.cols, board.rows, 0],
                        [0, board.rows, 0]], float) * board.square_m
    poses: list[tuple[np.ndarray, np.ndarray]] = []
    tries = 0
    while len(poses) < n:
        tries += 1
        R = rotation_rpy(*np.radians(rng.uniform([-30, -30, -30], [30, 30, 30])))
        i, j = cells[(len(poses) + tries // 50) % len(cells)]  # a cell too hard: the next
        target = np.array([(i + rng.uniform(0.2, 0.8)) / 4 * camera.width,
                           (j + rng.uniform(0.2, 0.8)) / 3 * camera.height])
        ray = np.append(model.normalize(target[None])[0], 1.0)
        t = rng.uniform(0.3, 0.55) * ray - R @ centre
        px = model.project(outline @ R.T + t)
        m = 15
        if (px[:, 0].min() < m or px[:, 1].min() < m or px[:, 0].max() > camera.width - m
                or px[:, 1].max() > camera.height - m):
            continue
        poses.append((cv2.Rodrigues(R)[0].ravel(), t))
    return poses


def write_board_views(out_dir: Path, camera: CameraParams, board: Board, n: int = 20,
                      seed: int = 0, video: bool = False) -> Path:
    """Board views as ``view_NN.png`` files (or one FFV1 ``board.avi`` with 3 frames a pose,
    the middle one sharp, the others blurred, for the frame picker). Returns the path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    renderer = BoardRenderer(camera, board)
    rng = np.random.default_rng([seed, 7])
    poses = board_poses(camera, board, n, seed)
    if not video:
        for i, (r, t) in enumerate(poses):
            cv2.imwrite(str(out_dir / f"view_{i:02d}.png"), renderer.render(r, t, rng))
        return out_dir
    path = out_dir / "board.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 10.0,
                             (camera.width, camera.height))
    for r, t in poses:
        for blur in (2.5, 0.5, 3.0):
            writer.write(renderer.render(r, t, rng, blur_px=blur))
    writer.release()
    return path


def flat_target_image(camera: CameraParams, lasers: LaserParams, depth_m: float,
                      rng: np.random.Generator, blocked: tuple[int, ...] = (),
                      tilt_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """A flat textured target at ``depth_m`` (along the optical axis, perpendicular to it
    unless ``tilt_rpy`` in rad) with the laser spots where the rays meet it (eq. 1)."""
    model = CameraModel(camera)
    h, w = camera.height, camera.width
    small = rng.normal(0.0, 1.0, (h // 16 + 2, w // 16 + 2)).astype(np.float32)
    tex = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    albedo = 100.0 + 18.0 * tex
    light = perturb.illumination((h, w), (w / 2, h / 2), 0.15, 330.0,
                                 perturb.water_tint(depth_m))
    img = np.ascontiguousarray(albedo[..., None] * light, np.float32)
    spots = laser_points(lasers, depth_m, tilt_rpy)
    px = model.project(spots)
    sigma = np.maximum(camera.fx * perturb.LASER_DOT_M / spots[:, 2], 1.0)
    keep = [j for j in range(len(px)) if j not in blocked]
    perturb.add_spots(img, px[keep], sigma[keep], perturb.LASER_BGR)
    return perturb.sensor(img, rng, 1.5, 1.0)


def laser_points(lasers: LaserParams, depth_m: float,
                 tilt_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Camera-frame points (N, 3) where the rays meet the plane through (0, 0, depth_m)
    whose normal is the camera z axis turned by ``tilt_rpy``."""
    n = rotation_rpy(*tilt_rpy) @ np.array([0.0, 0.0, 1.0])
    out = []
    for (x0, y0), (ax, ay) in zip(lasers.origins_m, lasers.slopes, strict=True):
        o, d = np.array([x0, y0, 0.0]), np.array([ax, ay, 1.0])
        z = (depth_m * n[2] - n @ o) / (n @ d)
        out.append(o + z * d)
    return np.array(out)


def write_target_sequence(out_dir: Path, camera: CameraParams, lasers: LaserParams,
                          distances_m: list[float], frames_per_distance: int = 3,
                          seed: int = 0, blocked: tuple[int, ...] = (),
                          video: bool = False) -> Path:
    """The flat target at each distance: ``d_NN/frame_MM.png`` folders, or one FFV1
    ``target.avi`` with ``frames_per_distance`` frames a distance in order."""
    out_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([seed, 11])
    writer = None
    if video:
        path = out_dir / "target.avi"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 10.0,
                                 (camera.width, camera.height))
    for i, z in enumerate(distances_m):
        for k in range(frames_per_distance):
            img = flat_target_image(camera, lasers, z, rng, blocked)
            if writer is not None:
                writer.write(img)
            else:
                (out_dir / f"d_{i:02d}").mkdir(exist_ok=True)
                cv2.imwrite(str(out_dir / f"d_{i:02d}" / f"frame_{k:02d}.png"), img)
    if writer is not None:
        writer.release()
        return path
    return out_dir


@dataclass(frozen=True)
class Route:
    """A level flight over a flat bed, altitude ``lo``-``hi`` and back every ``period_s``."""

    duration_s: float = 60.0
    fps: float = 10.0
    lo_m: float = 0.60
    hi_m: float = 1.05
    period_s: float = 30.0
    sonar_hz: float = 10.0
    sonar_noise_m: float = 0.01
    clock_t0_s: float = 5321.25  # the recording's monotonic clock at the first frame
    boot_t0_s: float = 812.5  # the autopilot's time since boot at the first frame
    epoch_s: float = 1.8e9  # Unix time at the first frame

    def altitude(self, t: np.ndarray | float) -> np.ndarray:
        mid, amp = (self.hi_m + self.lo_m) / 2, (self.hi_m - self.lo_m) / 2
        return mid - amp * np.cos(2 * np.pi * np.asarray(t) / self.period_s)

    def attitude(self, t: np.ndarray | float) -> tuple[np.ndarray, ...]:
        """roll, pitch, yaw (rad) and their rates: a slow yaw swing, a faint wobble."""
        t = np.asarray(t, float)
        roll = 0.002 * np.sin(2 * np.pi * t / 7.3)
        pitch = 0.002 * np.sin(2 * np.pi * t / 5.1 + 1.0)
        yaw = 0.4 * np.sin(2 * np.pi * t / 23.0) + 0.05 * np.sin(2 * np.pi * t / 3.7)
        rates = (0.002 * 2 * np.pi / 7.3 * np.cos(2 * np.pi * t / 7.3),
                 0.002 * 2 * np.pi / 5.1 * np.cos(2 * np.pi * t / 5.1 + 1.0),
                 0.4 * 2 * np.pi / 23.0 * np.cos(2 * np.pi * t / 23.0)
                 + 0.05 * 2 * np.pi / 3.7 * np.cos(2 * np.pi * t / 3.7))
        return roll, pitch, yaw, *rates


def write_route(out_dir: Path, camera: CameraParams, lasers: LaserParams,
                route: Route = Route(), seed: int = 0) -> Path:
    """``route.avi`` (FFV1) + ``route.frames.csv`` (a recording's sidecar, monotonic
    clock) + ``route.tlog`` (ATTITUDE 20 Hz, the sonar's DISTANCE_SENSOR). Returns the
    video's path; the tlog lies beside it."""
    out_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([seed, 13])
    video = out_dir / "route.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"FFV1"), route.fps,
                             (camera.width, camera.height))
    n = int(route.duration_s * route.fps)
    with open(out_dir / "route.frames.csv", "w", newline="") as fh:
        rows = csv.writer(fh)
        rows.writerow(["index", "t", "roll", "pitch", "yaw", "p", "q", "r"])
        for i in range(n):
            t = i / route.fps
            att = [float(a) for a in route.attitude(t)]
            tilt = (att[0], att[1], 0.0)
            writer.write(_route_frame(camera, lasers, float(route.altitude(t)), tilt, rng))
            rows.writerow([i, repr(route.clock_t0_s + t), *map(repr, att)])
    writer.release()
    t_att = np.arange(-1.0, route.duration_s + 1.0, 0.05)
    t_son = np.arange(-1.0, route.duration_s + 1.0, 1.0 / route.sonar_hz)
    sonar = route.altitude(t_son) + rng.normal(0.0, route.sonar_noise_m, len(t_son))
    write_route_tlog(
        out_dir / "route.tlog",
        attitude=[(route.boot_t0_s + t, *map(float, route.attitude(t))) for t in t_att],
        sonar=[(route.boot_t0_s + t, float(d)) for t, d in zip(t_son, sonar, strict=True)],
        unix_minus_boot=route.epoch_s - route.boot_t0_s, delay_s=0.004,
    )
    return video


def _route_frame(camera: CameraParams, lasers: LaserParams, altitude_m: float,
                 tilt: tuple[float, float, float], rng: np.random.Generator) -> np.ndarray:
    # The bed is level: seen from the tilted camera, its normal is turned by -tilt.
    return flat_target_image(camera, lasers, altitude_m / math.cos(tilt[0]) / math.cos(tilt[1]),
                             rng, tilt_rpy=(-tilt[0], -tilt[1], 0.0))


def write_calibration_set(out_dir: Path, seed: int = 0) -> Path:
    """Everything to try `companion calibrate` on: ``config.toml`` (the true camera, the
    nominal lasers), ``truth.toml`` (the true camera and lasers), ``chessboard/`` (20
    views), ``charuco/board.avi``, ``target/`` (8 distances 0.60-0.95 m) and ``route/``
    (video, sidecar, tlog)."""
    from companion.calibrate.report import section_toml

    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "config.toml").write_text(section_toml("camera", TRUE_CAMERA)
                                         + section_toml("lasers", LaserParams()))
    (out_dir / "truth.toml").write_text(section_toml("camera", TRUE_CAMERA)
                                        + section_toml("lasers", PERTURBED_LASERS))
    write_board_views(out_dir / "chessboard", TRUE_CAMERA, Board(), 20, seed)
    write_board_views(out_dir / "charuco", TRUE_CAMERA, Board(kind="charuco"), 14, seed,
                      video=True)
    distances = [round(float(z), 3) for z in np.linspace(0.60, 0.95, 8)]
    write_target_sequence(out_dir / "target", TRUE_CAMERA, PERTURBED_LASERS, distances, 3, seed)
    write_route(out_dir / "route", TRUE_CAMERA, PERTURBED_LASERS, seed=seed)
    return out_dir
