"""The bench's records: per-frame truth, our estimate, the peers' outputs and timings.

One :class:`ScenarioRun` per scenario, filled by :mod:`companion.bench.run` and read by
:mod:`companion.bench.report` and :mod:`companion.bench.plots`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

STAGES = ("lasers", "line", "supervisor", "rate", "tokens", "motion", "fusion")
TRUTH_FIELDS = ("t", "image_usable", "line_visible", "line_offset_m", "line_angle_rad", "u",
                "v", "altitude_m")
OURS_FIELDS = ("u", "v", "altitude_m", "speed_ok", "altitude_ok", "line_ok", "line_offset_m",
               "line_angle_rad", "supervisor_ok")


@dataclass
class PeerTrace:
    ok: list[bool] = field(default_factory=list)
    u: list[float] = field(default_factory=list)
    v: list[float] = field(default_factory=list)
    seconds: float = 0.0


@dataclass
class LineTrace:
    ok: list[bool] = field(default_factory=list)
    offset_m: list[float] = field(default_factory=list)
    angle_rad: list[float] = field(default_factory=list)
    seconds: float = 0.0


@dataclass
class ScenarioRun:
    """Per-frame truth, our estimate and the peers' velocities, and the timings."""

    name: str
    truth: dict[str, list] = field(default_factory=lambda: {k: [] for k in TRUTH_FIELDS})
    ours: dict[str, list] = field(default_factory=lambda: {k: [] for k in OURS_FIELDS})
    verdict_usable: list[bool] = field(default_factory=list)
    tokens: PeerTrace = field(default_factory=PeerTrace)  # the raw token velocity, unfused
    rate: PeerTrace = field(default_factory=PeerTrace)  # the line template's, unfused
    peers: dict[str, PeerTrace] = field(default_factory=dict)
    line_peers: dict[str, LineTrace] = field(default_factory=dict)
    process_s: list[float] = field(default_factory=list)  # pipeline.process per frame
    encode_s: list[float] = field(default_factory=list)  # MAVLink messages per frame
    stage_seconds: dict[str, float] = field(default_factory=dict)
    peak_rss_mb: float = float("nan")
    scene_rss_mb: tuple[float, float] = (float("nan"), float("nan"))  # peak before/after scene
    family: int = 1  # the scene's (companion.sim.scenarios)
    roll_pitch: bool = False  # the vehicle rolls or pitches in the scene
    light_changes: bool = False  # the light level changes in the scene
    camera_only: bool = False  # neither we nor the peers had the attitude

    @property
    def n_frames(self) -> int:
        return len(self.process_s)

    def array(self, group: str, key: str) -> np.ndarray:
        return np.asarray(getattr(self, group)[key], dtype=float)
