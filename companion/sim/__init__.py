"""Synthetic seabed scene with the patterned line and the four laser spots, exact truth.

``SyntheticScene(name_or_scenario, seed)`` renders 640x480 BGR frames of the downward
camera of DESIGN.md over a textured seabed (sand, gravel, photographs) carrying a
dark rope with white bands (seed 000, Fig. 1/3), lit by the vehicle's lamps and tinted by
seawater (red absorbed), with the lasers' red spots (seed 001, eq. 1) and the scenario's
perturbations. ``render(i)`` returns ``(image, Truth)`` and depends only on (seed, i).

Truth conventions: velocities ``u, v, w`` are the camera's (= body origin's) FRD velocity;
``altitude_m`` is the vertical distance from the camera to the seabed plane; the line
errors are measured in the vehicle's level (yaw-only) frame from the point vertically below
the camera (so roll and pitch do not change them), DESIGN.md signs, NaN unless
``line_visible``; over relief ``altitude_m`` is to the bed's mean plane under the lasers.
Modules: texture, seabeds, world, relief, trajectory, perturb, codec, render, relief_scene
(ray cast), scenarios (three families), dataset (video + config.toml + truth.csv).
"""

from companion.sim.dataset import write_dataset
from companion.sim.render import SyntheticScene, Truth
from companion.sim.scenarios import SCENARIOS, Perturbations, Scenario

__all__ = ["SCENARIOS", "Perturbations", "Scenario", "SyntheticScene", "Truth", "write_dataset"]
