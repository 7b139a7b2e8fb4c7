"""World geometry in NED: the seabed plane and the patterned line lying on it.

The seabed is the plane ``z = depth + gN * x + gE * y`` (NED, z down), tilted by
``slope_rad`` toward ``downhill_rad`` (the azimuth along which it deepens, clockwise from
north). The line follows a gently curving path ``eta = f(xi)`` in a path frame rotated by
``heading_rad`` from north: ``f(xi) = sum a_k sin(2 pi xi / L_k + phi_k)``. Its rope is
``rope_width_m`` wide and carries white bands of ``band_length_m`` every ``band_period_m``
of ``xi`` (the spacing along the rope is within 3 % of that for the gentle curves used).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Seabed:
    depth_m: float = 20.0  # seabed depth below the NED origin at x = y = 0
    slope_rad: float = 0.0
    downhill_rad: float = 0.0

    @property
    def gradient(self) -> np.ndarray:
        """(dz/dx, dz/dy) of the plane in NED."""
        g = np.tan(self.slope_rad)
        return np.array([g * np.cos(self.downhill_rad), g * np.sin(self.downhill_rad)])

    def z(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray | float:
        gn, ge = self.gradient
        return self.depth_m + gn * x + ge * y

    def ray_depth(self, origin_ned: np.ndarray, direction_ned: np.ndarray) -> float:
        """Parameter s where origin + s * direction meets the plane."""
        gn, ge = self.gradient
        n = np.array([-gn, -ge, 1.0])
        return float((self.depth_m - n @ origin_ned) / (n @ direction_ned))


@dataclass(frozen=True)
class LinePath:
    heading_rad: float = 0.3
    amplitudes_m: tuple[float, ...] = (0.25, 0.03)
    wavelengths_m: tuple[float, ...] = (7.0, 3.5)
    phases_rad: tuple[float, ...] = (0.0, 1.0)
    rope_width_m: float = 0.04
    band_period_m: float = 0.09
    band_length_m: float = 0.03

    def _terms(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a = np.asarray(self.amplitudes_m, float)
        k = 2 * np.pi / np.asarray(self.wavelengths_m, float)
        return a, k, np.asarray(self.phases_rad, float)

    def f(self, xi: np.ndarray | float, order: int = 0) -> np.ndarray:
        """``f`` (order 0) and its first and second derivatives (order 1, 2)."""
        a, k, ph = self._terms()
        arg = np.multiply.outer(np.asarray(xi, float), k) + ph
        if order == 0:
            return (a * np.sin(arg)).sum(-1)
        if order == 1:
            return (a * k * np.cos(arg)).sum(-1)
        return (-a * k * k * np.sin(arg)).sum(-1)

    @property
    def rotation(self) -> np.ndarray:
        """Path frame (xi, eta) to NED (x, y)."""
        c, s = np.cos(self.heading_rad), np.sin(self.heading_rad)
        return np.array([[c, -s], [s, c]])

    def to_path(self, xy_ned: np.ndarray) -> np.ndarray:
        return np.asarray(xy_ned, float) @ self.rotation

    def to_ned(self, xi_eta: np.ndarray) -> np.ndarray:
        return np.asarray(xi_eta, float) @ self.rotation.T

    def points(self, xi: np.ndarray, lateral_m: float = 0.0) -> np.ndarray:
        """NED (x, y) of the path at ``xi``, ``lateral_m`` to the right of its direction."""
        eta = self.f(xi)
        d = self.f(xi, 1)
        norm = np.hypot(1.0, d)
        pe = np.column_stack((xi - lateral_m * d / norm, eta + lateral_m / norm))
        return self.to_ned(pe)

    def nearest(self, xy_ned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest point of the path to a horizontal NED point and the unit tangent there.

        A 2 mm grid search around the point's abscissa, then Newton on
        ``g(xi) = (xi - px) + (f(xi) - py) f'(xi) = 0``.
        """
        px, py = self.to_path(xy_ned)
        grid = px + np.arange(-1.5, 1.5, 0.002)
        xi = grid[np.argmin((grid - px) ** 2 + (self.f(grid) - py) ** 2)]
        for _ in range(6):
            f0, f1, f2 = self.f(xi), self.f(xi, 1), self.f(xi, 2)
            xi -= ((xi - px) + (f0 - py) * f1) / (1.0 + f1 * f1 + (f0 - py) * f2)
        q = self.to_ned(np.array([xi, self.f(xi)]))
        t = np.array([1.0, self.f(xi, 1)])
        return q, self.to_ned(t / np.hypot(*t))
