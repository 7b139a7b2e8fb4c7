"""The dead-reckoned line: the vehicle's line as last seen, carried by the vision odometry.

Odometry (north-east frame of its own, heading psi): ``x' = u cos psi - v sin psi``,
``y' = u sin psi + v cos psi``, ``psi' = r``. A fix (e, theta) at pose P anchors the line
at its foot point ``A = P + R(psi) e (-sin theta, cos theta)``, direction ``phi0 = psi +
theta``; it runs on as an arc of curvature kappa: ``phi(s) = phi0 + kappa s``, ``c(s) =
A + (sin phi - sin phi0, cos phi0 - cos phi) / kappa``. Predicted errors: s* the foot of
P on the arc (Newton on ``(P - c(s)).t(s) = 0``), ``e = (c(s*) - P).n(s*)`` with n =
(-sin phi, cos phi) to starboard, ``theta = phi(s*) - psi``. kappa: distance-weighted
low-pass of ``d phi / d s`` between anchors >= 0.1 m apart. The end seen ``a`` ahead
(LineFix.end_ahead_m) lies at ``s_end = (a + e sin theta) / cos theta``.
"""

from __future__ import annotations

import math

import numpy as np

CURVATURE_MAX = 1.0  # 1/m: twice the 2 m radius of the trials' tightest curve
CURVATURE_STEP_M = 0.1  # along-line distance between the anchors a curvature is taken over
CURVATURE_LENGTH_M = 0.3  # the low-pass's length


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def flipped(e: float, theta: float) -> tuple[float, float]:
    """The same line taken the other way round: the offset's sign flips with it."""
    return -e, wrap_pi(theta + math.pi)


class LineMemory:
    def __init__(self) -> None:
        self.x = self.y = self.psi = 0.0
        self.forget()

    def forget(self) -> None:
        self.valid = False
        self.anchor = np.zeros(2)
        self.phi0 = self.kappa = 0.0
        self.s = 0.0  # the vehicle's foot on the arc, from the anchor, m
        self.s_end: float | None = None  # the line's last seen end, from the anchor, m
        self.end_point: np.ndarray | None = None  # the last end seen, kept as it runs on
        self._ref: tuple[float, float] | None = None  # (phi, s) the curvature is taken from
        self._arrival: float | None = None  # the direction the line came in on, a corner's

    def move(self, u: float, v: float, r: float, dt: float) -> None:
        """Dead-reckon the pose over ``dt`` on body velocity (u, v) and yaw rate r."""
        c, s = math.cos(self.psi), math.sin(self.psi)
        self.x += (u * c - v * s) * dt
        self.y += (u * s + v * c) * dt
        self.psi += r * dt
        if self.valid:
            self.s = self._foot(self.s)

    def _point(self, s: float) -> tuple[np.ndarray, float]:
        phi = self.phi0 + self.kappa * s
        if abs(self.kappa) < 1e-6:
            d = s * np.array([math.cos(self.phi0), math.sin(self.phi0)])
        else:
            d = np.array([math.sin(phi) - math.sin(self.phi0),
                          math.cos(self.phi0) - math.cos(phi)]) / self.kappa
        return self.anchor + d, phi

    def _foot(self, s: float) -> float:
        p = np.array([self.x, self.y])
        for _ in range(3):
            c, phi = self._point(s)
            s += float(np.dot(p - c, (math.cos(phi), math.sin(phi))))
        return s

    def predict(self) -> tuple[float, float]:
        """(offset, angle) of the dead-reckoned line from the vehicle now, the angle the
        way the vehicle goes along it, in (-pi, pi]."""
        c, phi = self._point(self.s)
        d = c - np.array([self.x, self.y])
        return float(np.dot(d, (-math.sin(phi), math.cos(phi)))), wrap_pi(phi - self.psi)

    def unwrap(self, offset: float, angle: float) -> tuple[float, float]:
        """A fix (angle in (-pi/2, pi/2]) taken the way of the dead-reckoned line: of
        (e, theta) and (-e, theta + pi), the one whose angle is nearer the prediction's."""
        if not self.valid:
            return offset, angle
        _, th = self.predict()
        return flipped(offset, angle) if abs(wrap_pi(angle - th)) > math.pi / 2 else (
            offset, angle)

    def innovation(self, offset: float, angle: float) -> tuple[float, float]:
        """(offset, angle) of the unwrapped fix less the prediction."""
        e, th = self.predict()
        e_fix, th_fix = self.unwrap(offset, angle)
        return e_fix - e, wrap_pi(th_fix - th)

    def leg_way(self, offset: float, angle: float, middle: tuple[float, float]
                ) -> tuple[float, float]:
        """A corner's new leg taken the way it runs from the line's last seen end toward
        the middle of its patches in view (body x, y); as it is without them."""
        if self.end_point is None or not all(map(math.isfinite, middle)):
            return offset, angle
        end = self.end_point
        c, s = math.cos(self.psi), math.sin(self.psi)
        d = end - np.array([self.x, self.y])
        end_b = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
        ahead = float(np.dot(np.asarray(middle) - end_b, (math.cos(angle), math.sin(angle))))
        return flipped(offset, angle) if ahead < 0 else (offset, angle)

    def backwards(self, angle: float, tol: float = math.radians(45.0)) -> bool:
        """Whether a leg at ``angle`` (the way it was taken) runs back the way the line
        runs in (or ran in before the last corner): the old leg, still in view behind a
        corner, is no new leg."""
        came = [self._point(self.s if self.s_end is None else self.s_end)[1]]
        if self._arrival is not None:
            came.append(self._arrival)
        return any(abs(wrap_pi(self.psi + angle - a - math.pi)) < tol for a in came)

    def distance_to_end(self, offset: float, angle: float) -> float:
        """How far the line of a fix passes from the last end seen (inf if none)."""
        if not self.valid or self.end_point is None:
            return math.inf
        end = self.end_point
        a, phi = self._anchor_of(offset, angle)
        return abs(float(np.dot(end - a, (-math.sin(phi), math.cos(phi)))))

    def past_end(self) -> float:
        """How far the vehicle's foot on the line is past its last seen end (or, none
        seen, past the last fix's foot), m."""
        return self.s - (self.s_end if self.s_end is not None else 0.0)

    def _anchor_of(self, offset: float, angle: float) -> tuple[np.ndarray, float]:
        phi = self.psi + angle
        foot = offset * np.array([-math.sin(phi), math.cos(phi)])
        return np.array([self.x, self.y]) + foot, phi

    def accept(self, offset: float, angle: float, end_ahead: float,
               new_leg: bool = False) -> None:
        """Anchor on a fix of the vehicle's line; ``new_leg``: a corner's new leg (the
        curvature starts afresh)."""
        anchor, phi = self._anchor_of(offset, angle)
        s_then = self.s
        if self.valid and new_leg:
            self._arrival = self._point(self.s if self.s_end is None else self.s_end)[1]
        if self.valid and not new_leg:
            _, phi_then = self._point(s_then)
            phi = phi_then + wrap_pi(phi - phi_then)  # continuous, no 2 pi jumps
            ref_phi, ref_s = self._ref if self._ref else (phi_then, s_then)
            moved = s_then - ref_s  # along the line since the curvature's reference
            if abs(moved) >= CURVATURE_STEP_M:
                a = min(1.0, abs(moved) / CURVATURE_LENGTH_M)
                raw = (phi - ref_phi) / moved
                self.kappa = float(np.clip(self.kappa + a * (raw - self.kappa),
                                           -CURVATURE_MAX, CURVATURE_MAX))
                self._ref = (phi, 0.0)
            else:
                self._ref = (ref_phi, ref_s - s_then)  # re-expressed from the new anchor
        else:
            self.kappa = 0.0
            self._ref = (phi, 0.0)
            self.s_end = None
        self.valid = True
        self.anchor, self.phi0, self.s = anchor, phi, 0.0
        cos_t = math.cos(angle)
        if not math.isfinite(end_ahead):
            self.s_end = None  # it runs on out of the view
        elif abs(cos_t) > 0.3:
            self.s_end = (end_ahead + offset * math.sin(angle)) / cos_t
        elif self.s_end is not None:  # across the view: the end seen before is kept
            self.s_end -= s_then
        if self.s_end is not None:
            self.end_point = self._point(self.s_end)[0]
