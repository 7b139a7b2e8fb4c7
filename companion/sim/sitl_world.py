"""The closed-loop world: a seabed and line anchored where the simulated vehicle starts.

DESIGN.md "Closed loop with ArduSub SITL": the world is fixed in NED relative to the
anchor (the vehicle's north, east and heading when the source starts); depth is −alt of
SIM_STATE (the simulator at sea level). Positions from latitude and longitude use
ArduPilot's flat-earth scaling (Location::get_distance_NE), as the EKF does. The line is
a :class:`Track` of straights, sharp corners and arcs (arcs as chords whose sagitta is
under ``ARC_SAGITTA_M``), with buried stretches, extra lines and clutter beside it; the
built-in worlds are files (:mod:`companion.sim.world_file` has them, docs/worlds.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from companion.sim import features
from companion.sim.trajectory import Pose
from companion.sim.world import Seabed
from companion.types import SimState
from companion.vision.camera import rotation_rpy

# ArduPilot's LOCATION_SCALING_FACTOR: metres per 1e-7 degree of latitude.
LOCATION_SCALING_FACTOR = 0.011131884502145034
SURFACE_DEPTH_M = 3.0  # the default world's seabed below the surface
ARC_SAGITTA_M = 5e-5  # an arc's chords stray from it by less than this


@dataclass(frozen=True)
class Anchor:
    """Where the world is pinned: the vehicle's position and heading at the source's start."""

    lat_deg: float
    lon_deg: float
    heading_rad: float

    @classmethod
    def at(cls, state: SimState) -> Anchor:
        return cls(state.lat_deg, state.lon_deg, state.yaw)

    def north_east(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """Metres north and east of the anchor (ArduPilot's Location::get_distance_NE).

        Notes
        -----
        ``dN = dlat·1e7·s``, ``dE = dlon·1e7·s·cos(lat_mid)`` with ``s`` =
        LOCATION_SCALING_FACTOR; the longitude scale at the mean latitude.
        """
        scale = math.cos(math.radians(0.5 * (lat_deg + self.lat_deg)))
        dlon = (lon_deg - self.lon_deg + 180.0) % 360.0 - 180.0
        return ((lat_deg - self.lat_deg) * 1e7 * LOCATION_SCALING_FACTOR,
                dlon * 1e7 * LOCATION_SCALING_FACTOR * scale)


@dataclass(frozen=True)
class PolylinePath:
    """A straight-segment line on the seabed, with the rope and bands of LinePath.

    The abscissa ``xi`` is the arc length from the first vertex; the line ends at both
    ends (``points`` clamps ``xi`` to [0, length]).
    """

    vertices: tuple[tuple[float, float], ...]  # NED (north, east), metres
    rope_width_m: float = 0.04
    band_period_m: float = 0.09
    band_length_m: float = 0.03

    @cached_property
    def _geometry(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        v = np.asarray(self.vertices, float)
        d = np.diff(v, axis=0)
        lengths = np.hypot(d[:, 0], d[:, 1])
        return v, d / lengths[:, None], lengths, np.concatenate(([0.0], np.cumsum(lengths)))

    @property
    def length_m(self) -> float:
        return float(self._geometry[3][-1])

    def tangent(self, xi: float) -> np.ndarray:
        """The unit direction (north, east) of the segment at ``xi``."""
        return self._segment(np.array([xi]))[1][0]

    def _segment(self, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v, t, _, s = self._geometry
        xi = np.clip(np.asarray(xi, float), 0.0, s[-1])
        k = np.clip(np.searchsorted(s, xi, side="right") - 1, 0, len(t) - 1)
        return v[k] + (xi - s[k])[..., None] * t[k], t[k]

    def points(self, xi: np.ndarray, lateral_m: float = 0.0) -> np.ndarray:
        """NED (north, east) at ``xi``, ``lateral_m`` to starboard of the direction."""
        p, t = self._segment(xi)
        right = np.stack((-t[..., 1], t[..., 0]), axis=-1)
        return p + lateral_m * right

    def _project(self, xy: np.ndarray) -> tuple[float, float, np.ndarray, np.ndarray]:
        """(xi, signed distance to starboard, nearest point, tangent) over all segments."""
        v, t, lengths, s = self._geometry
        rel = np.asarray(xy, float) - v[:-1]
        along = np.clip((rel * t).sum(1), 0.0, lengths)
        q = v[:-1] + along[:, None] * t
        k = int(np.argmin(np.hypot(*(np.asarray(xy, float) - q).T)))
        d = np.asarray(xy, float) - q[k]
        eta = float(-t[k, 1] * d[0] + t[k, 0] * d[1])
        # Beyond an end the abscissa runs on along the end segment (the view window).
        xi = float(s[k] + (rel[k] @ t[k] if k in (0, len(t) - 1) else along[k]))
        return xi, eta, q[k], t[k]

    def to_path(self, xy_ned: np.ndarray) -> np.ndarray:
        xi, eta, _, _ = self._project(xy_ned)
        return np.array([xi, eta])

    def nearest(self, xy_ned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        _, _, q, t = self._project(xy_ned)
        return q, t


@dataclass(frozen=True)
class Cloud:
    """A sediment cloud across the track: frames taken while the vehicle is between
    ``start_m`` and ``end_m`` along the anchor heading show only murk."""

    start_m: float
    end_m: float
    lasts_s: float = 0.0  # > 0: a passing cloud, murk this long from the vehicle's entry


@dataclass(frozen=True)
class Straight:
    length_m: float


@dataclass(frozen=True)
class Turn:
    """A change of direction by ``turn_deg`` (positive to starboard): a sharp corner
    (``radius_m`` 0) or an arc of that radius."""

    turn_deg: float
    radius_m: float = 0.0


@dataclass(frozen=True)
class Track:
    """A line laid from ``start_m`` (metres forward and to starboard of the anchor),
    heading ``heading_deg`` from the anchor's heading, piece after piece."""

    pieces: tuple[Straight | Turn, ...]
    start_m: tuple[float, float] = (-1.0, 0.0)
    heading_deg: float = 0.0

    def vertices(self, anchor: Anchor) -> tuple[tuple[float, float], ...]:
        """NED vertices: an arc is :func:`arc_chords` of its points."""
        h = anchor.heading_rad
        f, s = self.start_m
        p = np.array([f * math.cos(h) - s * math.sin(h), f * math.sin(h) + s * math.cos(h)])
        heading = h + math.radians(self.heading_deg)
        out = [p]
        for piece in self.pieces:
            if isinstance(piece, Straight):
                p = p + piece.length_m * np.array([math.cos(heading), math.sin(heading)])
                out.append(p)
            elif piece.radius_m <= 0.0:
                heading = heading + math.radians(piece.turn_deg)
            else:
                n, d, chord = arc_chords(piece)
                for _ in range(n):
                    mid = heading + d / 2
                    p = p + chord * np.array([math.cos(mid), math.sin(mid)])
                    out.append(p)
                    heading += d
        return tuple(tuple(map(float, q)) for q in out)

    def marks(self) -> tuple[tuple[Straight | Turn, float, float], ...]:
        """Each piece with where it begins and ends along the line (the path's abscissa:
        an arc's chords summed; a corner begins and ends at one point)."""
        xi, out = 0.0, []
        for piece in self.pieces:
            if isinstance(piece, Straight):
                length = piece.length_m
            elif piece.radius_m <= 0.0:
                length = 0.0
            else:
                n, _, chord = arc_chords(piece)
                length = n * chord
            out.append((piece, xi, xi + length))
            xi += length
        return tuple(out)


def arc_chords(arc: Turn) -> tuple[int, float, float]:
    """(n, δ, c): an arc of radius R turning by θ as n = ⌈|θ|/δ_max⌉ chords each turning
    δ = θ/n, of length c = 2 R sin(|δ|/2); δ_max = 2 acos(1 − ARC_SAGITTA_M / R) keeps each
    chord's sagitta R (1 − cos(δ/2)) under ARC_SAGITTA_M."""
    turn = math.radians(arc.turn_deg)
    step = 2.0 * math.acos(1.0 - ARC_SAGITTA_M / arc.radius_m)
    n = max(1, math.ceil(abs(turn) / step))
    d = turn / n
    return n, d, 2.0 * arc.radius_m * math.sin(abs(d) / 2)


@dataclass(frozen=True)
class Crossing:
    """A straight of ``length_m`` centred on our line at ``at_m`` along it, turned
    ``angle_deg`` (positive to starboard) from our line's direction there."""

    at_m: float
    angle_deg: float
    length_m: float


@dataclass(frozen=True)
class Parallel:
    """Our line moved ``offset_m`` to starboard (negative: port), from ``from_m`` to
    ``to_m`` along it."""

    offset_m: float
    from_m: float
    to_m: float


PARALLEL_STEP_M = 0.02  # a parallel's vertices along our line


def place(where: Track | Crossing | Parallel, line: PolylinePath, anchor: Anchor
          ) -> PolylinePath:
    """The path of an extra line or of clutter, placed by a track of its own or against
    our ``line``."""
    if isinstance(where, Track):
        return PolylinePath(where.vertices(anchor))
    if isinstance(where, Crossing):
        t = line.tangent(where.at_m)
        a = math.atan2(t[1], t[0]) + math.radians(where.angle_deg)
        d = 0.5 * where.length_m * np.array([math.cos(a), math.sin(a)])
        q = line.points(np.array([where.at_m]))[0]
        return PolylinePath((tuple(map(float, q - d)), tuple(map(float, q + d))))
    xi = np.append(np.arange(where.from_m, where.to_m, PARALLEL_STEP_M), where.to_m)
    return PolylinePath(tuple(map(tuple, line.points(xi, where.offset_m).tolist())))


@dataclass(frozen=True)
class ExtraLine:
    """Another line on the bed: patterned like ours, or a plain rope."""

    where: Track | Crossing | Parallel
    patterned: bool = True
    width_m: float = 0.04


@dataclass(frozen=True)
class Clutter:
    """Rope-like dark clutter (a crack, a pipe's shadow): :class:`features.Stripe`."""

    where: Track | Crossing | Parallel
    width_m: float = 0.03
    shade: float = 0.35
    soft_m: float = 0.0


# DESIGN.md's line: from 1 m behind the anchor along its heading for 11 m, then 30° to
# starboard for 10 m more.
DEFAULT_TRACK = Track((Straight(11.0), Turn(30.0), Straight(10.0)))


@dataclass(frozen=True)
class World:
    name: str
    description: str
    seabed_depth_m: float = SURFACE_DEPTH_M
    slope_deg: float = 0.0  # deepening along the anchor heading
    clouds: tuple[Cloud, ...] = ()
    track: Track = DEFAULT_TRACK
    buried: tuple[tuple[float, float], ...] = ()  # (from, to) metres along the line
    lines: tuple[ExtraLine, ...] = ()
    clutter: tuple[Clutter, ...] = ()
    texture: str = "sand"  # companion.sim.seabeds' kinds
    rope_width_m: float = 0.04

    def seabed(self, anchor: Anchor) -> Seabed:
        return Seabed(self.seabed_depth_m, math.radians(self.slope_deg), anchor.heading_rad)

    def line(self, anchor: Anchor) -> PolylinePath:
        """Our line, in NED from the anchor (its buried stretches included)."""
        return PolylinePath(self.track.vertices(anchor), self.rope_width_m)

    def features(self, anchor: Anchor) -> tuple[features.Feature, ...]:
        """What lies on the bed, in drawing order: the clutter, the extra lines, our line
        (with its buried stretches left out) last."""
        line = self.line(anchor)
        out: list[features.Feature] = [
            features.Stripe(place(c.where, line, anchor), c.width_m, c.shade, c.soft_m)
            for c in self.clutter]
        out += [features.Rope(place(x.where, line, anchor), x.width_m, x.patterned)
                for x in self.lines]
        out.append(features.Rope(line, line.rope_width_m, True, line.band_period_m,
                                 line.band_length_m, hidden=self.buried, ends=False))
        return tuple(out)

    def in_cloud(self, anchor: Anchor, north: float, east: float) -> bool:
        along = north * math.cos(anchor.heading_rad) + east * math.sin(anchor.heading_rad)
        return any(c.start_m <= along < c.end_m for c in self.clouds)

    def murky(self, anchor: Anchor, north: float, east: float, t: float,
              entered: dict[int, float]) -> bool:
        """In a cloud at time ``t``: a passing cloud (``lasts_s``) clears ``lasts_s`` after
        the vehicle first entered it (entry times kept in ``entered``, by cloud index)."""
        along = north * math.cos(anchor.heading_rad) + east * math.sin(anchor.heading_rad)
        for i, c in enumerate(self.clouds):
            if c.start_m <= along < c.end_m:
                if c.lasts_s <= 0.0 or t - entered.setdefault(i, t) < c.lasts_s:
                    return True
        return False


@dataclass(frozen=True)
class SimPose:
    """The vehicle in the world: pose (NED from the anchor, depth below the surface),
    body velocity, body rates and the altitude above the bed."""

    pose: Pose
    uvw: np.ndarray  # body FRD velocity, m/s
    pqr: np.ndarray  # body rates, rad/s

    @property
    def north(self) -> float:
        return float(self.pose.position[0])

    @property
    def east(self) -> float:
        return float(self.pose.position[1])

    @property
    def depth(self) -> float:
        return float(self.pose.position[2])


def sim_pose(state: SimState, anchor: Anchor, seabed: Seabed, t: float | None = None
             ) -> SimPose:
    """SIM_STATE → the camera's pose in the world, extrapolated to time ``t``.

    Parameters
    ----------
    state : the simulator's state (lat/lon/alt, attitude, NED velocity, body rates).
    anchor, seabed : the world's anchor and its seabed plane (depth below the surface).
    t : monotonic time of the frame; the position is moved by the NED velocity over
        ``t - state.t`` (a few ms of link latency). None: no extrapolation.

    Returns
    -------
    SimPose with depth = −alt, altitude = seabed depth below the camera − depth, and
    body velocity ``Rᵀ (vn, ve, vd)`` with R the ZYX body-to-NED rotation.
    """
    north, east = anchor.north_east(state.lat_deg, state.lon_deg)
    vel = np.array([state.vn, state.ve, state.vd])
    pos = np.array([north, east, -state.alt_m])
    if t is not None:
        pos = pos + vel * (t - state.t)
    altitude = float(seabed.z(pos[0], pos[1])) - pos[2]
    pose = Pose(state.t if t is None else t, pos, altitude, state.roll, state.pitch, state.yaw)
    R = rotation_rpy(state.roll, state.pitch, state.yaw)
    return SimPose(pose, R.T @ vel, np.array([state.p, state.q, state.r]))


def moved(p: SimPose, position: np.ndarray, seabed: Seabed) -> SimPose:
    """The same pose at another position (the altitude above the bed recomputed)."""
    altitude = float(seabed.z(position[0], position[1])) - position[2]
    pose = Pose(p.pose.t, np.asarray(position, float), altitude, p.pose.roll, p.pose.pitch,
                p.pose.yaw)
    return SimPose(pose, p.uvw, p.pqr)


class PositionSmoother:
    """SIM_STATE's latitude and longitude come in 1e-7° steps (1.1 cm), which at 15 frames/s
    would be ±16 cm/s of image motion that never happened. The horizontal position is
    therefore integrated from the (unquantised) NED velocity and pulled toward the
    reported one with time constant ``tau_s``."""

    def __init__(self, tau_s: float = 2.0) -> None:
        self.tau_s = tau_s
        self.t: float | None = None
        self.position = np.zeros(3)

    def update(self, t: float, measured: np.ndarray, vel_ned: np.ndarray) -> np.ndarray:
        measured = np.asarray(measured, float)
        if self.t is None or t < self.t or t - self.t > 1.0:
            self.position = measured.copy()
        else:
            dt = t - self.t
            pred = self.position + np.asarray(vel_ned, float) * dt
            k = min(1.0, dt / self.tau_s)
            self.position = pred + k * (measured - pred)
            self.position[2] = measured[2]  # depth (a float, not quantised)
        self.t = t
        return self.position.copy()
