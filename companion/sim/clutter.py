"""Where the bench's clutter lies: paths beside or across the scene's line (issues 32-33).

:class:`ParallelPath` is a path shifted sideways (a second rope, a crack or a pipe's
shadow running beside the line); :func:`crossing` is a straight line crossing the
scene's line at a given abscissa and angle. Both are paths for
:class:`companion.sim.features.Rope` and :class:`~companion.sim.features.Stripe`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.sim.sitl_world import PolylinePath
from companion.sim.world import LinePath


@dataclass(frozen=True)
class ParallelPath:
    """``path`` shifted ``offset_m`` to its right (negative: to its left), normal to it."""

    path: LinePath
    offset_m: float

    def points(self, xi: np.ndarray, lateral_m: float = 0.0) -> np.ndarray:
        return self.path.points(xi, lateral_m + self.offset_m)

    def to_path(self, xy_ned: np.ndarray) -> np.ndarray:
        return self.path.to_path(xy_ned)


def crossing(path: LinePath, at_m: float, angle_deg: float, length_m: float = 4.0
             ) -> PolylinePath:
    """A straight line of ``length_m`` whose middle lies on ``path`` at abscissa ``at_m``,
    turned ``angle_deg`` clockwise from the path's direction there."""
    xi = np.array([at_m, at_m + 0.01])
    p = path.points(xi)
    t = (p[1] - p[0]) / np.hypot(*(p[1] - p[0]))
    a = np.radians(angle_deg)
    u = np.array([t[0] * np.cos(a) - t[1] * np.sin(a), t[0] * np.sin(a) + t[1] * np.cos(a)])
    half = 0.5 * length_m * u
    return PolylinePath((tuple(p[0] - half), tuple(p[0] + half)), path.rope_width_m,
                        path.band_period_m, path.band_length_m)
