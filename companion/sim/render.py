"""The synthetic scene: renders frames of the seabed, line and lasers with exact truth.

Per frame, all geometry exact: (1) the seabed albedo, the periodic world texture warped by
the plane-induced homography ``H = K R_cam_ned (A - C e3^T)`` with ``BORDER_WRAP`` (its
2 x 2 average from high up, blended, so the grain does not alias); (2) the rope and its
white bands, projected outlines filled anti-aliased; (3) light: the lamps' fall-off,
caustics drifting on the seabed, gain steps; (4) water: per-channel attenuation over the
2 h light path, backscatter veil, forward-scatter blur; (5) lens distortion, by remapping
the ideal pinhole canvas; (6) Gaussian laser spots at the ray/plane intersections; (7)
motion blur (the truth is the pose at mid-exposure), marine snow, sensor noise,
quantisation, gamma; (8) the camera's compression, JPEG or H.264. Murk frames replace the
image before (8).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from companion.sim import features, perturb
from companion.sim.codec import H264Stream
from companion.sim.scenarios import SCENARIOS, Scenario, require_extra
from companion.sim.seabeds import seabed
from companion.sim.texture import CAUSTIC_SIZE, CAUSTIC_TEXEL_M, caustic_texture
from companion.sim.trajectory import Pose, VehicleMotion
from companion.types import Attitude
from companion.vision import cv_compat
from companion.vision.camera import CameraModel, line_errors

LIGHT_SIGMA_PX = 330.0  # angular width of the lamps' beam, in pixels
NAN = float("nan")


@dataclass(frozen=True)
class Truth:
    index: int
    t: float  # t = index / fps
    image_usable: bool  # False on murk / blackout / whiteout frames
    line_visible: bool  # usable image and >= 1/3 image height of the line in view
    line_offset_m: float  # DESIGN.md signs, NaN when the line is not visible
    line_angle_rad: float
    u: float  # body-frame (FRD) velocity of the camera, m/s
    v: float
    w: float
    altitude_m: float  # camera to seabed along the vertical
    roll: float
    pitch: float
    yaw: float
    p: float  # body rates, rad/s
    q: float
    r: float
    slope_rad: float  # seabed slope
    north_m: float = NAN  # camera position, NED
    east_m: float = NAN
    down_m: float = NAN


class _Canvas:
    """Ideal pinhole image the geometry is drawn in, and its remap to the real image.

    Without distortion it is the image itself. With distortion it is a larger undistorted
    image covering the whole field of view; ``map`` gives, for each real pixel, its
    undistorted position on the canvas (iterative undistortion to 1e-10).
    """

    def __init__(self, model: CameraModel):
        p = model.params
        self.K = model.K.copy()
        self.size = (p.width, p.height)
        self.map: np.ndarray | None = None
        if not model.has_distortion:
            return
        xs, ys = np.meshgrid(np.arange(p.width, dtype=np.float64),
                             np.arange(p.height, dtype=np.float64))
        pts = np.column_stack((xs.ravel(), ys.ravel())).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        und = cv_compat.undistort_points(pts, model.K, model.dist, model.K, crit)
        und = und.reshape(p.height, p.width, 2)
        lo = np.floor(und.reshape(-1, 2).min(0)) - 2
        hi = np.ceil(und.reshape(-1, 2).max(0)) + 2
        self.K[0, 2] -= lo[0]
        self.K[1, 2] -= lo[1]
        self.size = (int(hi[0] - lo[0]), int(hi[1] - lo[1]))
        self.map = (und - lo).astype(np.float32)

    def to_image(self, canvas: np.ndarray) -> np.ndarray:
        if self.map is None:
            return canvas
        return cv2.remap(canvas, self.map[..., 0], self.map[..., 1], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)


class SyntheticScene:
    """A scenario rendered frame by frame; ``render(i)`` is a pure function of (seed, i)."""

    def __init__(self, scenario: str | Scenario = "clear", seed: int = 0):
        self.scenario = SCENARIOS[scenario] if isinstance(scenario, str) else scenario
        sc = self.scenario
        self.seed = int(seed)
        self.camera = sc.camera
        self.lasers = sc.lasers
        self.fps = float(sc.fps)
        self.n_frames = int(sc.n_frames)
        self.model = CameraModel(sc.camera)
        self.motion = VehicleMotion(sc.trajectory, sc.path, sc.seabed)
        require_extra(sc)
        self._seabed = seabed(sc.texture, self.seed)
        pt = sc.perturbations
        self._h264 = (H264Stream(sc.camera.width, sc.camera.height, sc.fps, pt.h264_kbps,
                                 pt.h264_gop) if pt.h264_kbps else None)
        self._caustics = caustic_texture(self.seed) if sc.perturbations.caustics > 0 else None
        self._canvas = _Canvas(self.model)

    # ----------------------------------------------------------------- geometry, truth

    def attitude(self, t: float) -> Attitude:
        """What the autopilot would report at time ``t`` (exact, no noise)."""
        pose = self.motion.pose(t)
        _, (p, q, r) = self.motion.rates(t)
        return Attitude(t, pose.roll, pose.pitch, pose.yaw, float(p), float(q), float(r))

    def R_cam_ned(self, pose: Pose) -> np.ndarray:
        """Rotation taking NED vectors to camera-frame vectors."""
        return (pose.R_ned_body @ self.model.R_body_cam).T

    def to_camera(self, pose: Pose, points_ned: np.ndarray) -> np.ndarray:
        return (np.asarray(points_ned, float) - pose.position) @ self.R_cam_ned(pose).T

    def laser_points(self, pose: Pose) -> np.ndarray:
        """Camera-frame points (4, 3) where the laser rays meet the seabed (Caccia eq. 1)."""
        R_nc = self.R_cam_ned(pose).T
        out = []
        for (x0, y0), (ax, ay) in zip(self.lasers.origins_m, self.lasers.slopes, strict=True):
            o, d = np.array([x0, y0, 0.0]), np.array([ax, ay, 1.0])
            z = self.scenario.seabed.ray_depth(pose.position + R_nc @ o, R_nc @ d)
            out.append(o + z * d)
        return np.array(out)

    def laser_pixels(self, index: int) -> np.ndarray:
        """Exact (distorted) pixel positions (4, 2) of the laser spots in frame ``index``."""
        return self.model.project(self.laser_points(self.motion.pose(index / self.fps)))

    def _line_window(self, pose: Pose) -> np.ndarray:
        """Path abscissae (1 cm apart) covering the field of view with margin."""
        return features.window(self.scenario.path, self._feature_view(pose))

    def _feature_view(self, pose: Pose) -> features.View:
        """The bed as this frame sees it, for :func:`companion.sim.features.draw`."""
        return features.View(lambda xy: self._project_canvas(pose, xy), pose.position[:2],
                             1.2 * pose.altitude_m + 0.4,
                             float(self._canvas.K[0, 0]) / pose.altitude_m)

    def _line_shown(self, xi: np.ndarray) -> np.ndarray:
        """Where the line's rope is there to see (all of it here; a world's buried
        stretches are not)."""
        return np.ones(np.shape(xi), bool)

    def _seabed_3d(self, xy: np.ndarray) -> np.ndarray:
        return np.column_stack((xy, self.scenario.seabed.z(xy[:, 0], xy[:, 1])))

    def _line_truth(self, pose: Pose, usable: bool) -> tuple[bool, float, float]:
        """Visibility, offset and angle from the world path (not from pixels).

        Offset and angle are taken in the vehicle's level (yaw-only) frame: the
        perpendicular from the point vertically below the camera to the path, and the
        path's tangent at the nearest point.
        """
        if not usable:
            return False, NAN, NAN
        path = self.scenario.path
        xi = self._line_window(pose)
        pts = self.to_camera(pose, self._seabed_3d(path.points(xi)))
        front = pts[:, 2] > 1e-3
        px = np.full((len(pts), 2), np.nan)
        px[front] = self.model.project(pts[front])
        w, h = self.camera.width, self.camera.height
        inside = (px[:, 0] >= 0) & (px[:, 0] <= w - 1) & (px[:, 1] >= 0) & (px[:, 1] <= h - 1)
        inside &= self._line_shown(xi)
        seg = inside[1:] & inside[:-1]
        length = np.hypot(*(px[1:] - px[:-1])[seg].T).sum()
        if length < h / 3:
            return False, NAN, NAN
        q, tangent = path.nearest(pose.position[:2])
        c, s = np.cos(pose.yaw), np.sin(pose.yaw)
        level = np.array([[c, s], [-s, c]])  # NED horizontal -> level body (x fwd, y stbd)
        p0 = level @ (q - pose.position[:2])
        offset, angle = line_errors(p0, p0 + level @ tangent)
        return True, offset, angle

    def truth(self, index: int) -> Truth:
        t = index / self.fps
        pose = self.motion.pose(t)
        (u, v, w), (p, q, r) = self.motion.rates(t)
        usable = self._murk_kind(index) is None
        visible, offset, angle = self._line_truth(pose, usable)
        return Truth(
            index, t, usable, visible, offset, angle, float(u), float(v), float(w),
            pose.altitude_m, pose.roll, pose.pitch, pose.yaw, float(p), float(q), float(r),
            float(self.scenario.seabed.slope_rad), *map(float, pose.position),
        )

    def _murk_kind(self, index: int) -> str | None:
        for start, end, kind in self.scenario.perturbations.murk:
            if start <= index < end:
                return kind
        return None

    # ----------------------------------------------------------------------- rendering

    def _plane_homography(self, pose: Pose, texel_m: float, period: int,
                          drift_m: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
        """Homography taking texel coordinates (col, row) of a periodic seabed texture to
        canvas pixels. Texel (a, b) lies at NED (oN + s a + dN, oE + s b + dE) on the plane;
        the origin is shifted by whole periods to keep texel coordinates small."""
        gn, ge = self.scenario.seabed.gradient
        s = texel_m
        span = s * period
        o = span * np.floor((pose.position[:2] - drift_m) / span) + np.asarray(drift_m)
        A = np.array([
            [s, 0.0, o[0]],
            [0.0, s, o[1]],
            [gn * s, ge * s, self.scenario.seabed.depth_m + gn * o[0] + ge * o[1]],
        ])
        A[:, 2] -= pose.position
        return self._canvas.K @ self.R_cam_ned(pose) @ A

    def _warp(self, texture: np.ndarray, H: np.ndarray,
              size: tuple[int, int] | None = None) -> np.ndarray:
        return cv2.warpPerspective(
            texture, np.linalg.inv(H), size or self._canvas.size,
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_WRAP,
        )

    def _seabed_albedo(self, pose: Pose) -> np.ndarray:
        """Warp of the texture level whose texel best matches a pixel's footprint.

        Level 0 (1.5 mm for the procedural beds) while a pixel covers up to 1.2 texels,
        the 2 x 2 average beyond 1.6, a blend between (no aliasing of the grain, no sudden
        change of sharpness during an altitude sweep).
        """
        tex = self._seabed
        ratio = pose.altitude_m / self._canvas.K[0, 0] / tex.texel_m
        blend = float(np.clip((ratio - 1.2) / 0.4, 0.0, 1.0))
        levels = []
        if blend < 1.0:
            H = self._plane_homography(pose, tex.texel_m, tex.size)
            levels.append(self._warp(tex.full, H))
        if blend > 0.0:
            # Half-resolution texel a is centred at level-0 coordinate 2a + 0.5.
            shift = (0.5 * tex.texel_m, 0.5 * tex.texel_m)
            H = self._plane_homography(pose, 2 * tex.texel_m, tex.size // 2, shift)
            levels.append(self._warp(tex.half, H))
        if len(levels) == 1:
            return levels[0]
        return cv2.addWeighted(levels[0], 1.0 - blend, levels[1], blend, 0.0)

    def _project_canvas(self, pose: Pose, xy: np.ndarray) -> np.ndarray:
        pts = self.to_camera(pose, self._seabed_3d(xy))
        uvw = pts @ self._canvas.K.T
        return uvw[:, :2] / uvw[:, 2:3]

    def _draw_line(self, img: np.ndarray, factor: np.ndarray, pose: Pose) -> None:
        """Composite the dark rope and its white bands, anti-aliased, onto the lit image
        (``factor`` is the light reaching each pixel per unit albedo)."""
        path = self.scenario.path
        features.draw_rope(img, factor, self._feature_view(pose), features.Rope(
            path, path.rope_width_m, True, path.band_period_m, path.band_length_m, ends=False))

    def _lighting(self, pose: Pose, t: float, scale_bgr: np.ndarray) -> np.ndarray:
        """Light per unit albedo reaching each canvas pixel, HxWx3 float32: the lamps'
        fall-off, caustics, and ``scale_bgr`` (water transmission, gain)."""
        pt = self.scenario.perturbations
        K = self._canvas.K
        ox, oy = pt.light_offset_m
        ox += pt.light_swing_m * np.sin(2 * np.pi * t / pt.light_swing_period_s)
        oy += 0.5 * pt.light_swing_m * np.cos(2 * np.pi * t / (1.7 * pt.light_swing_period_s))
        z = pose.altitude_m
        centre = (K[0, 2] + K[0, 0] * ox / z, K[1, 2] + K[1, 1] * oy / z)
        w, h = self._canvas.size
        light = perturb.illumination((h, w), centre, pt.vignetting, LIGHT_SIGMA_PX, scale_bgr)
        if pt.hotspot_gain > 0 and pt.hotspots_m:
            spots = [(K[0, 2] + K[0, 0] * x / z, K[1, 2] + K[1, 1] * y / z)
                     for x, y in pt.hotspots_m]
            light += perturb.hotspots((h, w), spots, pt.hotspot_gain, pt.hotspot_sigma_px,
                                      scale_bgr)
        if self._caustics is not None:
            # The network is smooth at the pixel scale: warp it at half resolution
            # (half-res pixel i is full-res 2 i + 0.5, as cv2.resize assumes).
            half = np.array([[0.5, 0.0, -0.25], [0.0, 0.5, -0.25], [0.0, 0.0, 1.0]])
            size = ((w + 1) // 2, (h + 1) // 2)
            net = np.zeros(size[::-1], np.float32)
            v = pt.caustic_speed_mps * t
            for layer, drift in zip(self._caustics, ((v, 0.3 * v), (-0.4 * v, v)), strict=True):
                H = half @ self._plane_homography(pose, CAUSTIC_TEXEL_M, CAUSTIC_SIZE, drift)
                net += self._warp(layer, H, size)
            net = cv2.resize(net, (2 * size[0], 2 * size[1]), interpolation=cv2.INTER_LINEAR)
            light *= (1.0 + np.float32(0.4 * pt.caustics) * (0.5 * net[:h, :w] - 1.0))[..., None]
        return light

    def _gain(self, t: float, steps: tuple[tuple[float, float], ...] | None = None) -> float:
        """The factor of the last step ``(t_start, factor)`` begun by ``t`` (gain steps
        by default), 1 before the first."""
        gain = 1.0
        for start, g in self.scenario.perturbations.gain_steps if steps is None else steps:
            if t >= start:
                gain = g
        return gain

    def render(self, index: int) -> tuple[np.ndarray, Truth]:
        """BGR uint8 image of frame ``index`` and its ground truth."""
        image, truth = self._camera_image(index)
        if self._h264 is not None:
            image = self._h264.frame(index, image, lambda j: self._camera_image(j)[0])
        return image, truth

    def _camera_image(self, index: int) -> tuple[np.ndarray, Truth]:
        """Frame ``index`` as the sensor (and an MJPEG encoder) gives it, before H.264."""
        truth = self.truth(index)
        pt = self.scenario.perturbations
        rng = np.random.default_rng([self.seed, 3, index])
        kind = self._murk_kind(index)
        if kind is not None:
            shape = (self.camera.height, self.camera.width)
            return perturb.murk_image(kind, shape, rng, pt.haze_bgr), truth
        t = truth.t
        pose = self.motion.pose(t)
        gain = self._gain(t)
        lamp = gain * self._gain(t, pt.lamp_steps)
        veil = 1.0 - np.exp(-2.0 * pt.turbidity_per_m * pose.altitude_m)
        albedo = self._seabed_albedo(pose)
        factor = self._lighting(pose, t, perturb.water_tint(pose.altitude_m) * lamp * (1 - veil))
        img = cv2.multiply(albedo, factor, dtype=cv2.CV_32F)
        self._draw_line(img, factor, pose)
        if veil > 0:
            img = cv2.add(img, (*(np.asarray(pt.haze_bgr) * veil * lamp), 0.0))
        if pt.blur_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), pt.blur_px * pose.altitude_m)
        img = self._canvas.to_image(img)
        self._add_lasers(img, pose, gain, veil)

        if pt.exposure_s > 0:
            img = perturb.motion_blur(img, self._image_motion(t, pt.exposure_s))
        gamma = 1.0 + pt.gamma_amp * np.sin(2 * np.pi * t / pt.gamma_period_s)
        perturb.marine_snow(img, index, self.seed, pt.marine_snow, pt.snow_drift_px)
        out = perturb.sensor(img, rng, pt.noise_sigma, gamma)
        return (perturb.jpeg(out, pt.jpeg_quality) if pt.jpeg_quality else out), truth

    def _add_lasers(self, img: np.ndarray, pose: Pose, gain: float, veil: float) -> None:
        """The four laser spots, Gaussian, at their exact (distorted) pixels, in place."""
        spots_cam = self.laser_points(pose)
        spots_px = self.model.project(spots_cam)
        sigma = np.maximum(self.camera.fx * perturb.LASER_DOT_M / spots_cam[:, 2], 1.0)
        sigma = np.hypot(sigma, self.scenario.perturbations.blur_px * pose.altitude_m)
        amp = perturb.LASER_BGR * np.float32(gain * (1.0 - 0.6 * veil))
        perturb.add_spots(img, spots_px, sigma, amp)

    def _image_motion(self, t: float, exposure_s: float) -> np.ndarray:
        """Pixel displacement, over the exposure, of the seabed point seen at the centre."""
        pose = self.motion.pose(t)
        ray = self.R_cam_ned(pose).T @ np.array([0.0, 0.0, 1.0])
        s = self.scenario.seabed.ray_depth(pose.position, ray)
        point = pose.position + s * ray
        ends = []
        for dt in (-exposure_s / 2, exposure_s / 2):
            p = self.motion.pose(t + dt)
            ends.append(self.model.project(self.to_camera(p, [point]))[0])
        return ends[1] - ends[0]
