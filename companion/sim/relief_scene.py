"""The synthetic scene over a seabed with relief (issue 32): rays cast onto a height field.

The plane's homography no longer holds: each canvas pixel's ray ``P + s d`` (``s`` the
camera-frame depth) is cast onto ``z = plane(x, y) - U(x, y)`` (companion.sim.relief),
from the plane's intersection by Newton on ``F(s) = s (n.d) - n.P' + U(x(s), y(s))``
(``F' = n.d + grad U . d_xy > 0`` for the slopes used: one hit per ray), ``U`` sampled
bilinearly; the albedo is sampled at the hit points with ``cv2.remap`` (render.py's levels
and blend). The lamps' light is render.py's times ``cos i / cos i_plane (s_plane / s)^2``
and the water's extra attenuation over ``2 (s - s_plane) |d|``. The rope and its bands
are draped (their outline points raised to the bed), the laser spots are where each laser
ray meets the bed (the same Newton). Truth: ``altitude_m`` is the vertical distance from
the camera to the bed's mean plane over the laser footprint (the area-weighted
least-squares plane over the quadrilateral of the four spots, 12 x 12 samples weighted by
the bilinear map's Jacobian: level, it is the area-mean depth; on a flat bed, the plane),
``nadir_m`` to the bed right below the camera, ``slope_rad`` the large-scale slope there.
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from companion.sim import perturb
from companion.sim.render import SyntheticScene, Truth
from companion.sim.scenarios import SCENARIOS, Scenario
from companion.sim.trajectory import Pose, VehicleMotion

NEWTON_STEPS = 4  # per pixel: 3 at half resolution, 1 at full
QUAD_SAMPLES = 12  # per side of the laser footprint's area mean


def mean_plane_depth(xy: np.ndarray, depth: np.ndarray, weights: np.ndarray) -> float:
    """Weighted least-squares plane ``depth = c + a x + b y`` through samples at
    horizontal offsets ``xy`` (N, 2) from the camera: its ``c``."""
    A = np.column_stack((np.ones(len(xy)), xy)) * np.sqrt(weights)[:, None]
    coef, *_ = np.linalg.lstsq(A, depth * np.sqrt(weights), rcond=None)
    return float(coef[0])


class ReliefScene(SyntheticScene):
    """A scenario whose ``relief`` is set, rendered by ray casting."""

    def __init__(self, scenario: str | Scenario, seed: int = 0):
        super().__init__(scenario, seed)
        sc = self.scenario
        if sc.relief is None:
            raise ValueError(f"scene {sc.name!r} has no relief")
        self.relief = sc.relief
        self.motion = VehicleMotion(sc.trajectory, sc.path, self.relief.terrain(sc.seabed))
        w, h = self._canvas.size
        self._rays = self._pixel_rays(np.arange(w), np.arange(h))  # camera frame, z = 1
        # Half resolution: pixel i is full-resolution 2 i + 0.5, as cv2.resize assumes.
        self._rays_half = self._pixel_rays(2 * np.arange((w + 1) // 2) + 0.5,
                                           2 * np.arange((h + 1) // 2) + 0.5)
        self._ray_norm = np.linalg.norm(self._rays, axis=2)
        self._cast_cache: tuple[tuple, tuple] | None = None

    def _pixel_rays(self, cols: np.ndarray, rows: np.ndarray) -> np.ndarray:
        K = self._canvas.K
        gx, gy = np.meshgrid(((cols - K[0, 2]) / K[0, 0]).astype(np.float32),
                             ((rows - K[1, 2]) / K[1, 1]).astype(np.float32))
        return np.dstack((gx, gy, np.ones_like(gx)))

    # ----------------------------------------------------------------- geometry, truth

    def bed_depth(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """NED depth of the bed (relief included) at horizontal points."""
        return self.scenario.seabed.z(x, y) - self.relief.sample(x, y)[0]

    def _seabed_3d(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, float)
        return np.column_stack((xy, self.bed_depth(xy[:, 0], xy[:, 1])))

    def ray_depth(self, origin_ned: np.ndarray, direction_ned: np.ndarray) -> float:
        """Parameter s where origin + s * direction meets the bed (Newton from the plane)."""
        gn, ge = self.scenario.seabed.gradient
        n = np.array([-gn, -ge, 1.0])
        nd = float(n @ direction_ned)
        num = self.scenario.seabed.depth_m - float(n @ origin_ned)
        s = num / nd
        for _ in range(30):
            p = origin_ned + s * direction_ned
            u, ux, uy = (float(a[0]) for a in self.relief.sample(p[:1], p[1:2]))
            f = s * nd - num + u
            s -= f / max(nd + ux * direction_ned[0] + uy * direction_ned[1], 0.05 * nd)
            if abs(f) < 1e-9:
                break
        return float(s)

    def laser_points(self, pose: Pose) -> np.ndarray:
        """Camera-frame points (4, 3) where the laser rays meet the bed."""
        R_nc = self.R_cam_ned(pose).T
        out = []
        for (x0, y0), (ax, ay) in zip(self.lasers.origins_m, self.lasers.slopes, strict=True):
            o, d = np.array([x0, y0, 0.0]), np.array([ax, ay, 1.0])
            out.append(o + self.ray_depth(pose.position + R_nc @ o, R_nc @ d) * d)
        return np.array(out)

    def footprint_depth(self, pose: Pose) -> float:
        """Depth (NED) below the camera of the bed's mean plane over the laser footprint:
        the area-weighted least-squares plane of the bed over the quadrilateral of the
        four spots (through its centroid at the area-mean depth), at the camera's x, y."""
        R_nc = self.R_cam_ned(pose).T
        p = (pose.position + self.laser_points(pose) @ R_nc.T)[:, :2]
        g = (np.arange(QUAD_SAMPLES) + 0.5) / QUAD_SAMPLES
        u, v = (a.ravel()[:, None] for a in np.meshgrid(g, g))
        pts = (1 - u) * (1 - v) * p[0] + u * (1 - v) * p[1] + u * v * p[2] + (1 - u) * v * p[3]
        du = (1 - v) * (p[1] - p[0]) + v * (p[2] - p[3])
        dv = (1 - u) * (p[3] - p[0]) + u * (p[2] - p[1])
        jac = np.abs(du[:, 0] * dv[:, 1] - du[:, 1] * dv[:, 0])
        return mean_plane_depth(pts - pose.position[:2], self.bed_depth(pts[:, 0], pts[:, 1]),
                                jac)

    def truth(self, index: int) -> Truth:
        tr = super().truth(index)
        pose = self.motion.pose(tr.t)
        x, y, z = pose.position.tolist()
        _, gx, gy = self.relief._large(np.array([x]), np.array([y]))
        gn, ge = self.scenario.seabed.gradient
        slope = float(np.arctan(np.hypot(gn - gx[0], ge - gy[0])))
        return replace(tr, altitude_m=self.footprint_depth(pose) - z,
                       nadir_m=float(self.bed_depth(np.array([x]), np.array([y]))[0]) - z,
                       slope_rad=slope)

    def _image_motion(self, t: float, exposure_s: float) -> np.ndarray:
        """Pixel displacement, over the exposure, of the bed point seen at the centre."""
        pose = self.motion.pose(t)
        ray = self.R_cam_ned(pose).T @ np.array([0.0, 0.0, 1.0])
        point = pose.position + self.ray_depth(pose.position, ray) * ray
        ends = [self.model.project(self.to_camera(self.motion.pose(t + dt), [point]))[0]
                for dt in (-exposure_s / 2, exposure_s / 2)]
        return ends[1] - ends[0]

    # ----------------------------------------------------------------------- rendering

    def _newton(self, pose: Pose, rays: np.ndarray, steps: int,
                s: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
        """``steps`` Newton steps on the rays (from the plane's depth, or ``s``), then ``U``
        and its gradient sampled at the last depth: (s, s_plane, d_n, d_e, n.d, U_x, U_y)."""
        sb = self.scenario.seabed
        d = cv2.transform(rays, self.R_cam_ned(pose).T.astype(np.float32))
        dn, de, dd = d[..., 0], d[..., 1], d[..., 2]
        gn, ge = (float(g) for g in sb.gradient)
        P = pose.position
        nd = dd - np.float32(gn) * dn - np.float32(ge) * de
        num = np.float32(sb.depth_m + gn * P[0] + ge * P[1] - P[2])
        s_plane = num / nd
        s = s_plane if s is None else s
        px, py = np.float32(P[0]), np.float32(P[1])
        for k in range(steps + 1):
            u, ux, uy = self.relief.sample(px + s * dn, py + s * de)
            if k == steps:
                break
            slope = np.maximum(nd + ux * dn + uy * de, np.float32(0.05) * nd)
            s = s - (s * nd - num + u) / slope
        return s, s_plane, dn, de, nd, ux, uy

    def _cast(self, pose: Pose) -> tuple[np.ndarray, ...]:
        """Per canvas pixel: the hit's NED (x, y) relative to the camera, the shading
        ratio and the extra light path (float32), for this pose (cached). Newton runs at
        half resolution; its depth, enlarged, starts one more step at full resolution."""
        key = (pose.t, *pose.position.tolist(), pose.roll, pose.pitch, pose.yaw)
        if self._cast_cache is not None and self._cast_cache[0] == key:
            return self._cast_cache[1]
        s_half = self._newton(pose, self._rays_half, NEWTON_STEPS - 1)[0]
        w, h = self._canvas.size
        start = cv2.resize(s_half, (2 * s_half.shape[1], 2 * s_half.shape[0]),
                           interpolation=cv2.INTER_LINEAR)[:h, :w]
        s, s_plane, dn, de, nd, ux, uy = self._newton(pose, self._rays, 1, start)
        gn, ge = (float(g) for g in self.scenario.seabed.gradient)
        # cos i / cos i_plane: normals (-(gn - ux), -(ge - uy), 1) and (-gn, -ge, 1).
        n_dot = nd + ux * dn + uy * de
        n_norm = np.sqrt((gn - ux) ** 2 + (ge - uy) ** 2 + 1.0)
        lambert = np.abs(n_dot) / n_norm * np.float32(np.sqrt(gn * gn + ge * ge + 1.0)) / nd
        shading = np.clip(lambert * (s_plane / s) ** 2, 0.0, 3.0).astype(np.float32)
        extra = (2.0 * (s - s_plane) * self._ray_norm).astype(np.float32)
        out = (s * dn, s * de, shading, extra)
        self._cast_cache = (key, out)
        return out

    def _seabed_albedo(self, pose: Pose) -> np.ndarray:
        """render.py's texture levels and blend, sampled at the rays' hits."""
        tex = self._seabed
        ratio = pose.altitude_m / self._canvas.K[0, 0] / tex.texel_m
        blend = float(np.clip((ratio - 1.2) / 0.4, 0.0, 1.0))
        rx, ry = self._cast(pose)[:2]
        levels = []
        for texel, img, shift, use in ((tex.texel_m, tex.full, 0.0, blend < 1.0),
                                       (2 * tex.texel_m, tex.half, 0.5 * tex.texel_m,
                                        blend > 0.0)):
            if not use:
                continue
            span = tex.texel_m * tex.size
            o = span * np.floor((pose.position[:2] - shift) / span) + shift
            mx = (rx + np.float32(pose.position[0] - o[0])) * np.float32(1 / texel)
            my = (ry + np.float32(pose.position[1] - o[1])) * np.float32(1 / texel)
            levels.append(cv2.remap(img, mx, my, cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_WRAP))
        if len(levels) == 1:
            return levels[0]
        return cv2.addWeighted(levels[0], 1.0 - blend, levels[1], blend, 0.0)

    def _lighting(self, pose: Pose, t: float, scale_bgr: np.ndarray) -> np.ndarray:
        """render.py's light times the relief's shading and its extra water path."""
        light = super()._lighting(pose, t, scale_bgr)
        _, _, shading, extra = self._cast(pose)
        att = cv2.exp(-extra[..., None] * perturb.WATER_ATTENUATION_BGR[None, None, :])
        light *= shading[..., None] * att
        return light


def make_scene(scenario: str | Scenario, seed: int = 0) -> SyntheticScene:
    """The scene for ``scenario``: ray cast when it has relief, else render.py's."""
    sc = SCENARIOS[scenario] if isinstance(scenario, str) else scenario
    return ReliefScene(sc, seed) if sc.relief is not None else SyntheticScene(sc, seed)
