"""The synthetic scene rendered from a pose given at each frame (the closed loop).

The renderer of companion.sim.render (texture, rope and bands, lamps, water, lasers,
noise) is reused; instead of a closed-form trajectory, the pose comes from the simulator
(companion.sim.sitl_world.sim_pose), and a sediment cloud of the world replaces the image
with murk. A world has the default perturbations only (sensor noise, the lamps' fall-off,
the water's tint): the frame is the warped albedo times the light, the rope, the spots and
the sensor, rendered in real time beside the companion and the simulator. Hence the light
(lamps and water) is kept while the altitude stays within ``LIGHT_STEP_M`` of where it
was computed, the noise comes from a :class:`companion.sim.perturb.NoiseBank`, and the
float image is one buffer reused frame after frame.
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from companion.sim import perturb
from companion.sim.render import SyntheticScene, Truth
from companion.sim.scenarios import Perturbations, Scenario
from companion.sim.sitl_world import Anchor, SimPose, World
from companion.sim.trajectory import Pose
from companion.vision.camera import CameraParams, LaserParams

# The light is computed at the altitude rounded to this: 5 mm moves the lamps' centre by
# 0.25 px at 1 m and changes the red channel's transmission by 0.35 % (0.2 DN).
LIGHT_STEP_M = 0.005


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
            perturbations=Perturbations(),
        )
        super().__init__(scenario, seed=seed)
        self.world = world
        self.anchor = anchor
        self.motion = _HeldMotion()
        self._cloud_entries: dict[int, float] = {}
        w, h = self._canvas.size
        self._img = np.empty((h, w, 3), np.float32)
        self._light: tuple[float, np.ndarray] | None = None  # (altitude, light)
        shape = (camera.height, camera.width, 3)
        self._noise = perturb.NoiseBank(shape, scenario.perturbations.noise_sigma, seed)

    def _murk_kind(self, index: int) -> str | None:
        pose = self.motion.current.pose
        p = pose.position
        murky = self.world.murky(self.anchor, p[0], p[1], pose.t, self._cloud_entries)
        return "haze" if murky else None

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
