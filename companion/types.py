"""Typed records passed between the stages (DESIGN.md data flow).

All values SI: metres, seconds, radians, m/s; pixels only where the name says so.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Frame:
    """One image from a FrameSource."""

    index: int  # 0-based index in the stream
    t: float  # capture time, seconds on the monotonic clock (or video time in replay)
    image: np.ndarray  # H x W x 3 uint8, BGR as OpenCV delivers it
    # the same on the camera's own clock, whose differences are the frame intervals
    # (companion.runtime.frame_time); None: t's
    t_camera: float | None = None


@dataclass(frozen=True)
class Attitude:
    """Vehicle attitude and body rates at time t (from the autopilot's ATTITUDE)."""

    t: float  # seconds, same clock as Frame.t
    roll: float
    pitch: float
    yaw: float
    p: float  # body rates, rad/s
    q: float
    r: float


@dataclass(frozen=True)
class SupervisorVerdict:
    """Seed 000 section VI, split into the two verdicts the gate needs."""

    image_usable: bool  # not murk, blackout, whiteout, frozen or corrupt
    pattern_present: bool  # the patterned line is visible (sigma/rho rule)
    reason: str = ""  # short word when a verdict is False, for the status line
    # usable, but one of the frames an H.264 keyframe starved (keyframe_refresh): its
    # motion and laser spots are the encoder's, so the fusion leaves them out
    settling: bool = False
    # the first frame after the settling ones: what it measures paired with the frame
    # before (tokens, the line's rate) is left out, its own laser spots are kept
    after_settling: bool = False


@dataclass(frozen=True)
class LineFix:
    """Geometric feature abstraction of the line (seed 000 section IV)."""

    ok: bool
    alpha_rad: float = float("nan")  # image-plane slant of the line from the image x axis
    midpoint_px: tuple[float, float] = (float("nan"), float("nan"))
    offset_m: float = float("nan")  # line_offset_m, DESIGN.md signs
    angle_rad: float = float("nan")  # line_angle_rad, DESIGN.md signs
    n_centroids: int = 0
    # Where the line ends inside the view: how far ahead of the point below the camera
    # (body x, level seabed, m) its last pattern patch lies; inf while it runs on out of
    # the frame (a bend's corner or the line's end not yet in view).
    end_ahead_m: float = float("inf")
    # the middle of the patches in view (body x, y, level seabed, m): which way from a
    # corner its new leg runs, the line's angle alone being ambiguous across the bow
    middle_m: tuple[float, float] = (float("nan"), float("nan"))


@dataclass(frozen=True)
class LineRate:
    """Template-matching rate along the line (seed 000 section V)."""

    ok: bool
    disp_px: tuple[float, float] = (0.0, 0.0)  # image displacement per frame (x right, y down)
    u: float = float("nan")  # body-frame velocity, m/s
    v: float = float("nan")
    correlation: float = 0.0


@dataclass(frozen=True)
class AltimeterFix:
    """Laser triangulation (seed 001 section 4)."""

    ok: bool
    altitude_m: float = float("nan")  # camera to seabed along the vertical
    quality: int = 0  # 0..100
    n_spots: int = 0
    plane: tuple[float, float, float] = (0.0, 0.0, float("nan"))  # Z = aX + bY + c, eq. 7
    tilt_known: bool = False  # the plane's tilt is measured (3+ spots, or filtered)
    # variance of the tilt's a, and of its b: the filter's, or unfiltered one frame's plane's
    # noise (seabed_tilt.ConsecutiveNoise); inf: one plane yet, 0: tilt not known
    tilt_var: float = 0.0
    slope_rad: float = float("nan")  # seabed maximum slope
    slope_dir_rad: float = float("nan")  # its orientation in the camera frame
    area_altitude_m: float = float("nan")  # eq. 8 cross-check
    spots_px: tuple[tuple[float, float], ...] = ()  # per laser, NaN where not found
    # altitude_m less the spots' plane's (the plane's own depth, the tokens' scale): the
    # footprint's swept mean bed (companion.vision.swept_footprint; issue 32)
    footprint_shift_m: float = 0.0

    @property
    def plane_altitude_m(self) -> float:
        """The spots' plane's altitude: the depth scale of the line's, the template's and
        the tokens' pixels (``altitude_m`` unshifted to the footprint's swept mean bed)."""
        return self.altitude_m - self.footprint_shift_m


@dataclass(frozen=True)
class TokenVelocity:
    """Motion from token displacements (seed 001 sections 5-6), body frame."""

    ok: bool
    u: float = float("nan")
    v: float = float("nan")
    w: float = float("nan")
    cov: np.ndarray = field(default_factory=lambda: np.full((2, 2), np.nan))  # of (u, v)
    n_tokens: int = 0
    n_inliers: int = 0
    rates: tuple[float, float, float] = (float("nan"),) * 3  # body (p, q, r) used, rad/s
    rates_from_image: bool = False  # the rotation was solved from the image
    # the plane's depth rate a u_c + b v_c - w_c (camera frame) the heave gives: the
    # altitude's rate, m/s, up positive
    altitude_rate: float = float("nan")
    altitude_rate_var: float = 0.0  # its variance: the divergence's and the tilt's, (m/s)^2


@dataclass(frozen=True)
class Measurement:
    """Everything the vision sensor measured on one frame."""

    index: int
    t: float
    dt: float  # seconds since the previous processed frame (0 on the first)
    verdict: SupervisorVerdict
    line: LineFix
    rate: LineRate
    altimeter: AltimeterFix
    tokens: TokenVelocity
    t_camera: float | None = None  # Frame.t_camera: the filter predicts over its intervals


@dataclass(frozen=True)
class Estimate:
    """The fused, gated output for one frame, consumed by the bridge and by replay."""

    index: int
    t: float
    dt: float
    u: float  # body velocity, m/s (FRD)
    v: float
    altitude_m: float
    cov_uv: np.ndarray  # 2 x 2, (m/s)^2
    var_altitude: float  # m^2
    speed_ok: bool  # gate open for VISION_SPEED_ESTIMATE / VISION_POSITION_DELTA
    altitude_ok: bool  # gate open for DISTANCE_SENSOR
    altitude_quality: int  # 1..100 when altitude_ok
    line_ok: bool  # line errors valid (pattern present and line fixed)
    line_offset_m: float
    line_angle_rad: float
    supervisor_ok: bool  # pattern present in a usable image
    reset_counter: int  # increases when the speed estimate restarts after a gap
    confidence: int  # 0..100


@dataclass(frozen=True)
class FollowInput:
    """What the line-following controller reads on one frame (companion.follow)."""

    t: float  # frame time, s
    line_ok: bool
    line_offset_m: float  # DESIGN.md signs: positive when the line lies to starboard
    line_angle_rad: float  # positive when the line turns toward starboard
    speed_ok: bool
    u: float  # fused body velocity, m/s (FRD)
    v: float
    altitude_ok: bool
    altitude_m: float
    image_usable: bool  # the supervisor's verdict on the image itself
    heading_rad: float = float("nan")  # autopilot yaw (ATTITUDE), NaN if unknown
    yaw_rate_rps: float = float("nan")  # autopilot body yaw rate r, NaN if unknown
    line_end_ahead_m: float = float("inf")  # LineFix.end_ahead_m
    line_middle_m: tuple[float, float] = (float("nan"), float("nan"))  # LineFix.middle_m


@dataclass(frozen=True)
class FollowCommand:
    """Body-frame targets for ArduSub's GUIDED mode, SI (the bridge converts)."""

    t: float  # time of the frame it was computed from, s
    state: str  # "following", "hold" (stopped, holding) or "idle" (nothing to send)
    reason: str  # why the state is what it is, for the pilot's STATUSTEXT
    u: float = 0.0  # surge target, m/s
    v: float = 0.0  # sway target, m/s
    w: float = 0.0  # heave target, m/s, positive down
    yaw_rate_rps: float = 0.0  # positive clockwise from above
    heading_rad: float = float("nan")  # heading to hold (in "hold"), NaN if unknown
    # what the pilot is told while following ("gap ahead, going on along the line"): the
    # bridge sends "follow: <notice>" once each time it changes; "" = nothing to tell
    notice: str = ""


@dataclass(frozen=True)
class SimState:
    """The simulator's own vehicle state (MAVLink SIM_STATE, sent only by a simulator)."""

    t: float  # arrival, seconds on the monotonic clock
    lat_deg: float
    lon_deg: float
    alt_m: float  # above mean sea level (the water surface when SIM_OPOS_ALT is 0)
    roll: float  # rad
    pitch: float
    yaw: float
    vn: float  # NED velocity, m/s
    ve: float
    vd: float
    p: float  # body rates, rad/s
    q: float
    r: float


@dataclass(frozen=True)
class LocalPosition:
    """The autopilot's own position estimate (MAVLink LOCAL_POSITION_NED), SI units."""

    t: float  # arrival, seconds on the monotonic clock
    time_boot_ms: int
    x: float  # north, m, from the EKF origin
    y: float
    z: float  # down
    vx: float
    vy: float
    vz: float
