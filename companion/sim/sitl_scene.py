"""The synthetic scene rendered from a pose given at each frame (the closed loop).

The renderer of companion.sim.render is reused; the pose comes from the simulator
(companion.sim.sitl_world.sim_pose), a sediment cloud replaces the image with murk, and
what lies on the bed is the world's (:func:`companion.sim.features.draw`: clutter, extra
lines, our line without its buried stretches). A world has the default perturbations
only: the frame is the warped albedo times the light, the rope, the spots and the sensor,
rendered in real time. Hence only the texels in view are warped, with OpenCV's fast
border path (the bench's scenes keep ``BORDER_WRAP``: its frames are unchanged to the
bit), the light (lamps and water) is kept while the altitude stays within
``LIGHT_STEP_M`` of where it was computed, the noise comes from a
:class:`companion.sim.perturb.NoiseBank`, and the float image is one buffer reused.
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from companion.sim import features, perturb
from companion.sim.render import SyntheticScene, Truth
from companion.sim.scenarios import Perturbations, Scenario
from companion.sim.sitl_world import Anchor, SimPose, World
from companion.sim.trajectory import Pose
from companion.vision.camera import CameraParams, LaserParams

# The light is computed at the altitude rounded to this: 5 mm moves the lamps' centre by
# 0.25 px at 1 m and changes the red channel's transmission by 0.35 % (0.2 DN).
LIGHT_STEP_M = 0.005


def _footprint(M: np.ndarray, size: tuple[int, int], tex_w: int, tex_h: int
               ) -> tuple[int, int, int, int] | None:
    """Texel box ``(x, y, w, h)`` holding every texel that bilinear sampling through ``M``
    (canvas -> texel) reads for a canvas of ``size``; None if the canvas sees the
    horizon or more than a period.

    The canvas rectangle maps to the convex quadrilateral of its corners' images as long
    as all four lie in front of the camera (the homogeneous scale is affine in the pixel).
    """
    w, h = size
    c = M @ np.array([[0.0, w - 1.0, 0.0, w - 1.0], [0.0, 0.0, h - 1.0, h - 1.0],
                      [1.0, 1.0, 1.0, 1.0]])
    if np.any(c[2] <= 0):
        return None
    xy = c[:2] / c[2]
    lo = np.floor(xy.min(1)).astype(int) - 2  # margin: fixed-point rounding, 2 x 2 taps
    span = np.ceil(xy.max(1)).astype(int) + 3 - lo
    if span[0] > tex_w or span[1] > tex_h:
        return None
    return int(lo[0]), int(lo[1]), int(span[0]), int(span[1])


def _wrap_slices(a: int, n: int, period: int) -> list[slice]:
    """Indices ``a .. a + n - 1`` modulo ``period`` (``n <= period``), as slices."""
    a %= period
    return [slice(a, a + n)] if a + n <= period else [slice(a, period),
                                                      slice(0, a + n - period)]


def _wrapped_crop(tex: np.ndarray, x: int, y: int, w: int, h: int) -> np.ndarray:
    """``tex[y:y+h, x:x+w]`` of the periodic tile: a view, or a copy across an edge."""
    rows = _wrap_slices(y, h, tex.shape[0])
    cols = _wrap_slices(x, w, tex.shape[1])
    if len(rows) == len(cols) == 1:
        return tex[rows[0], cols[0]]
    # Block copies: np.concatenate of the strided views costs 20 times as much.
    out = np.empty((h, w, *tex.shape[2:]), tex.dtype)
    top = 0
    for r in rows:
        left = 0
        for c in cols:
            block = tex[r, c]
            out[top : top + block.shape[0], left : left + block.shape[1]] = block
            left += block.shape[1]
        top += block.shape[0]
    return out


class _HeldMotion:
    """The one pose the next frame is rendered at (the scene asks by time; any time)."""

    def __init__(self) -> None:
        self.current: SimPose | None = None

    def pose(self, t: float) -> Pose:
        return self.current.pose

    def rates(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        return self.current.uvw, self.current.pqr


class SitlScene(SyntheticScene):
    """A world seen by the configured camera and lasers, one pose per ``render_pose``."""

    def __init__(self, world: World, anchor: Anchor, camera: CameraParams,
                 lasers: LaserParams, seed: int = 0) -> None:
        scenario = Scenario(
            f"sitl:{world.name}", world.description, fps=camera.fps, camera=camera,
            lasers=lasers, path=world.line(anchor), seabed=world.seabed(anchor),
            perturbations=Perturbations(), texture=world.texture,
        )
        super().__init__(scenario, seed=seed)
        self.world = world
        self.anchor_at(anchor)
        self.motion = _HeldMotion()
        self._cloud_entries: dict[int, float] = {}
        w, h = self._canvas.size
        self._img = np.empty((h, w, 3), np.float32)
        self._light: tuple[float, np.ndarray] | None = None  # (altitude, light)
        shape = (camera.height, camera.width, 3)
        self._noise = perturb.NoiseBank(shape, scenario.perturbations.noise_sigma, seed)

    def anchor_at(self, anchor: Anchor) -> None:
        """Pin the world (line, seabed, what lies on it) at ``anchor``."""
        self.anchor = anchor
        self.scenario = replace(self.scenario, path=self.world.line(anchor),
                                seabed=self.world.seabed(anchor))
        self._features = self.world.features(anchor)

    def _line_shown(self, xi: np.ndarray) -> np.ndarray:
        """Our line is not seen where it is buried."""
        return features.shown(xi, self.world.buried)

    def _draw_line(self, img: np.ndarray, factor: np.ndarray, pose: Pose) -> None:
        """The world's features, our line last (:meth:`World.features`)."""
        features.draw(img, factor, self._feature_view(pose), self._features)

    def _murk_kind(self, index: int) -> str | None:
        pose = self.motion.current.pose
        p = pose.position
        murky = self.world.murky(self.anchor, p[0], p[1], pose.t, self._cloud_entries)
        return "haze" if murky else None

    def _warp(self, texture: np.ndarray, H: np.ndarray,
              size: tuple[int, int] | None = None) -> np.ndarray:
        """render.py's warp of the periodic ``texture`` through ``H`` (texel -> canvas
        pixel), of only the texels the canvas sees, cut out of the tile (a view, or a copy
        across the period's edge), with ``BORDER_REPLICATE``: OpenCV's ``BORDER_WRAP``
        path costs twice as much. The same image but for the rounding of a few pixels
        by 1 DN (the two paths round the sample positions apart). Over the whole tile
        when the view spans a period or more (or the horizon)."""
        size = size or self._canvas.size
        M = np.linalg.inv(H)
        box = _footprint(M, size, texture.shape[1], texture.shape[0])
        if box is None:
            return super()._warp(texture, H, size)
        x, y, w, h = box
        shift = np.array([[1.0, 0.0, -x], [0.0, 1.0, -y], [0.0, 0.0, 1.0]])
        return cv2.warpPerspective(_wrapped_crop(texture, x, y, w, h), shift @ M, size,
                                   flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                   borderMode=cv2.BORDER_REPLICATE)

    def _light_at(self, altitude_m: float) -> np.ndarray:
        """The lamps' fall-off times the water's tint at ``altitude_m`` rounded to
        LIGHT_STEP_M (render.py's ``_lighting`` of the default perturbations)."""
        z = LIGHT_STEP_M * round(altitude_m / LIGHT_STEP_M)
        if self._light is None or self._light[0] != z:
            pose = replace(self.motion.current.pose, altitude_m=z)
            self._light = z, np.ascontiguousarray(
                self._lighting(pose, 0.0, perturb.water_tint(z)))
        return self._light[1]

    def _camera_image(self, index: int) -> tuple[np.ndarray, Truth]:
        """render.py's frame for the default perturbations: albedo x light, the rope, the
        spots, the sensor (no gain steps, haze, blur, snow or codec)."""
        truth = self.truth(index)
        rng = np.random.default_rng([self.seed, 3, index])
        if not truth.image_usable:
            shape = (self.camera.height, self.camera.width)
            haze = self.scenario.perturbations.haze_bgr
            return perturb.murk_image("haze", shape, rng, haze), truth
        pose = self.motion.current.pose
        light = self._light_at(pose.altitude_m)
        img = cv2.multiply(self._seabed_albedo(pose), light, dst=self._img, dtype=cv2.CV_32F)
        self._draw_line(img, light, pose)
        img = self._canvas.to_image(img)
        self._add_lasers(img, pose, 1.0, 0.0)
        return self._noise.sensor(img, rng), truth

    def render_pose(self, index: int, pose: SimPose) -> tuple[np.ndarray, Truth]:
        """BGR image and truth of frame ``index`` taken at ``pose``."""
        self.motion.current = pose
        return self.render(index)
