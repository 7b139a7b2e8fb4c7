"""The synthetic scene rendered from a pose given at each frame (the closed loop).

The renderer of companion.sim.render (texture, rope and bands, lamps, water, lasers,
noise) is reused unchanged; instead of a closed-form trajectory, the pose comes from the
simulator (companion.sim.sitl_world.sim_pose), and a sediment cloud of the world
replaces the image with murk.
"""

from __future__ import annotations

import numpy as np

from companion.sim.render import SyntheticScene, Truth
from companion.sim.scenarios import Perturbations, Scenario
from companion.sim.sitl_world import Anchor, SimPose, World
from companion.sim.trajectory import Pose
from companion.vision.camera import CameraParams, LaserParams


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

    def _murk_kind(self, index: int) -> str | None:
        pose = self.motion.current.pose
        p = pose.position
        murky = self.world.murky(self.anchor, p[0], p[1], pose.t, self._cloud_entries)
        return "haze" if murky else None

    def render_pose(self, index: int, pose: SimPose) -> tuple[np.ndarray, Truth]:
        """BGR image and truth of frame ``index`` taken at ``pose``."""
        self.motion.current = pose
        return self.render(index)
