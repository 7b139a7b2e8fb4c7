"""Seabed relief: a height field over the seabed plane of companion.sim.world (issue 32).

``U(x, y)``, metres up from the plane (NED ``z_bed = plane.z - U``), is the sum of
boulders (smooth bumps ``H (1 - r^2 / R^2)^2``, diameters 5-20 cm, ``H = height_ratio x
diameter``) and sand ripples (``A sin(k.x + wander)``), both drawn on a periodic tile
sampled bilinearly with ``cv2.remap``, a step (a smoothstep
riser of ``step_width_m``) and a change of slope (the gradient along ``slope_azimuth_rad``
grows by ``tan(slope_change_rad)`` through a smoothstep over ``slope_change_length_m``;
integrated in closed form). :meth:`Relief.sample` gives ``U`` and its gradient at any
points; :meth:`Relief.terrain` is the large-scale part (plane, slope change) the vehicle's
altitude hold follows. The features are kept below ~1.1 slope so that, for rays within
34 deg of the vertical, every ray meets the bed once (``|grad U| tan < 1``).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from companion.sim.world import Seabed

TILE_SIZE = 1024  # boulder tile, texels
TILE_TEXEL_M = 0.004  # 4.1 m tile


def smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


@dataclass(frozen=True)
class Relief:
    boulders_per_m2: float = 0.0
    boulder_diameter_m: tuple[float, float] = (0.05, 0.20)
    boulder_height_ratio: float = 0.35  # height / diameter (max slope 1.54 H / R = 1.08)
    ripple_height_m: float = 0.0  # crest to trough
    ripple_wavelength_m: float = 0.2
    ripple_azimuth_rad: float = 0.0  # of the crests' normal, clockwise from north
    step_height_m: float = 0.0  # > 0: the bed drops by this beyond the step
    step_at_m: float = 0.0  # distance of the step from the origin along step_azimuth_rad
    step_azimuth_rad: float = 0.0
    step_width_m: float = 0.15  # horizontal extent of the riser
    slope_change_rad: float = 0.0  # extra slope downward along slope_azimuth_rad
    slope_change_at_m: float = 0.0
    slope_change_length_m: float = 1.0
    slope_azimuth_rad: float = 0.0
    seed: int = 0

    @cached_property
    def tile(self) -> np.ndarray:
        """The boulders and ripples: height and gradient (TILE_SIZE^2 x 3 float32: U,
        dU/dx, dU/dy; x = north = column), periodic. The ripples' wave vector is rounded
        to the tile's lattice (a whole number of crests per period: < 2 % off)."""
        n, s = TILE_SIZE, TILE_TEXEL_M
        period = n * s
        u = np.zeros((n, n), np.float64)
        rng = np.random.default_rng([self.seed, 32])
        count = int(round(self.boulders_per_m2 * period ** 2))
        lo, hi = self.boulder_diameter_m
        for cx, cy, d in zip(rng.uniform(0, n, count), rng.uniform(0, n, count),
                             rng.uniform(lo, hi, count), strict=True):
            r = d / 2 / s  # texels
            k = int(np.ceil(r)) + 1
            cols = np.arange(int(cx) - k, int(cx) + k + 1)
            rows = np.arange(int(cy) - k, int(cy) + k + 1)
            rr = ((cols[None, :] - cx) ** 2 + (rows[:, None] - cy) ** 2) / (r * r)
            bump = self.boulder_height_ratio * d * np.clip(1.0 - rr, 0.0, None) ** 2
            ix = np.ix_(rows % n, cols % n)
            u[ix] = np.maximum(u[ix], bump)
        if self.ripple_height_m > 0:
            x, y = np.meshgrid(np.arange(n) * s, np.arange(n) * s)
            az = self.ripple_azimuth_rad
            m = np.round(period / self.ripple_wavelength_m * np.array([np.cos(az), np.sin(az)]))
            q = np.round(period / 0.9 * np.array([-np.sin(az), np.cos(az)]))  # crest wander
            phase = 2 * np.pi / period * (m[0] * x + m[1] * y)
            phase += 0.8 * np.sin(2 * np.pi / period * (q[0] * x + q[1] * y))
            u += self.ripple_height_m / 2 * np.sin(phase)
        gy, gx = (np.roll(u, -1, a) - np.roll(u, 1, a) for a in (0, 1))
        return np.ascontiguousarray(
            np.dstack((u, gx / (2 * s), gy / (2 * s))).astype(np.float32))

    @staticmethod
    def _along(x: np.ndarray, y: np.ndarray, azimuth: float) -> tuple[np.ndarray, float, float]:
        c, s = float(np.cos(azimuth)), float(np.sin(azimuth))  # keep float32 float32
        return c * x + s * y, c, s

    def _large(self, x, y) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The slope change: U and its gradient."""
        if self.slope_change_rad == 0.0:
            z = np.zeros_like(x)
            return z, z, z
        s, c, sn = self._along(x, y, self.slope_azimuth_rad)
        g, length = float(np.tan(self.slope_change_rad)), self.slope_change_length_m
        u = np.clip((s - self.slope_change_at_m) / length, 0.0, None)
        inside = np.minimum(u, 1.0)
        integral = length * (inside ** 3 - inside ** 4 / 2) + length * (u - inside)
        grad = -g * smoothstep(u)
        return -g * integral, grad * c, grad * sn

    def terrain(self, plane: Seabed) -> Terrain:
        return Terrain(plane, self)

    def sample(self, x: np.ndarray, y: np.ndarray, large: bool = True
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``U`` and ``dU/dx, dU/dy`` at NED points (any shape, float32 or 64)."""
        x = np.asarray(x)
        y = np.asarray(y)
        shape, n = x.shape, x.size
        if x.ndim != 2:  # cv2.remap takes 2-D maps of < 32767 columns: rows of 4096
            cols = max(1, min(n, 4096))
            pad = -n % cols
            xf, yf = (np.pad(a.ravel(), (0, pad)).reshape(-1, cols) for a in (x, y))
        else:
            xf, yf = x, y
        U = np.zeros(xf.shape, np.float32)
        Ux = np.zeros_like(U)
        Uy = np.zeros_like(U)
        if self.boulders_per_m2 > 0 or self.ripple_height_m > 0:
            scale = np.float32(1 / TILE_TEXEL_M)  # BORDER_WRAP takes any coordinate
            t = cv2.remap(self.tile, (xf * scale).astype(np.float32),
                          (yf * scale).astype(np.float32), cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_WRAP)
            U, Ux, Uy = t[..., 0], t[..., 1], t[..., 2]
        if self.step_height_m != 0:
            s, c, sn = self._along(xf, yf, self.step_azimuth_rad)
            u = (s - self.step_at_m) / self.step_width_m + 0.5
            U = U - self.step_height_m * smoothstep(u)
            inside = (u > 0) & (u < 1)
            d = -self.step_height_m * 6 * u * (1 - u) * inside / self.step_width_m
            Ux, Uy = Ux + d * c, Uy + d * sn
        if large:
            lu, lx, ly = self._large(xf, yf)
            U, Ux, Uy = U + lu, Ux + lx, Uy + ly
        return tuple(np.asarray(a).ravel()[:n].reshape(shape) for a in (U, Ux, Uy))


@dataclass(frozen=True)
class Terrain:
    """The plane and the slope change, without the small relief: the depth the vehicle's
    altitude hold follows (duck-types :class:`~companion.sim.world.Seabed` for
    :class:`~companion.sim.trajectory.VehicleMotion`)."""

    plane: Seabed
    relief: Relief

    def z(self, x, y):
        u, _, _ = self.relief._large(np.asarray(x, float), np.asarray(y, float))
        return self.plane.z(x, y) - u
