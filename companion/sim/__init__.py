"""Synthetic seabed scene with the patterned line and the four laser spots, exact truth."""

from companion.sim.dataset import write_dataset
from companion.sim.render import SyntheticScene, Truth
from companion.sim.scenarios import SCENARIOS, Perturbations, Scenario

__all__ = ["SCENARIOS", "Perturbations", "Scenario", "SyntheticScene", "Truth", "write_dataset"]
