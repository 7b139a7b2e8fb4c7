"""Named scenarios: trajectory, seabed, camera and the perturbations with their strengths.

Two families: the first (``family`` 1) is the scenes the pipeline was tuned on; the
second (``family`` 2, issue 15) is scenes it had not seen: scikit-image's photographs as
the seabed, marine snow, MJPEG and H.264 at camera bit rates, high-gain noise, strong
vignetting with lamp hotspots, low-texture sand, abrupt manoeuvres and turns, each with
its own line and trajectory. The second family needs the optional extra ``scenes``
(scikit-image for the photographs, PyAV for H.264): :func:`require_extra` says so in one
line. The third (``family`` 3, issue 32): seabeds with relief (``Scenario.relief``, ray
cast by companion.sim.relief_scene). ``Scenario.roll_pitch`` and ``Scenario.light_changes``
tell the bench which of its targets apply to a scene.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass, field

import numpy as np

from companion.sim.features import Feature
from companion.sim.relief import Relief
from companion.sim.trajectory import Trajectory
from companion.sim.world import LinePath, Seabed
from companion.vision.camera import CameraParams, LaserParams


@dataclass(frozen=True)
class Perturbations:
    noise_sigma: float = 1.5  # sensor noise, DN (std at mid-grey)
    # Light: gain steps (t_start, gain) held until the next step; gamma 1 + amp sin(2 pi t/T).
    gain_steps: tuple[tuple[float, float], ...] = ()
    # The lamp alone dimmed (t_start, factor): the seabed and the haze it lights, not
    # the lasers.
    lamp_steps: tuple[tuple[float, float], ...] = ()
    gamma_amp: float = 0.0
    gamma_period_s: float = 4.0
    # Vehicle lights: fall-off strength 0..1 around where the lights point; the centre sits
    # at f * offset / Z from the principal point (it moves with altitude) and can swing.
    vignetting: float = 0.15
    light_offset_m: tuple[float, float] = (0.0, -0.08)  # camera frame (x right, y down)
    light_swing_m: float = 0.0
    light_swing_period_s: float = 3.0
    caustics: float = 0.0  # strength of the moving bright network, 0..2
    caustic_speed_mps: float = 0.12
    turbidity_per_m: float = 0.0  # haze: veil fraction 1 - exp(-2 c h)
    blur_px: float = 0.0  # forward-scatter blur, Gaussian sigma at 1 m altitude
    haze_bgr: tuple[float, float, float] = (120.0, 125.0, 35.0)
    exposure_s: float = 0.0  # motion blur from the image motion during the exposure
    # Frames [start, end) with nothing usable: "haze", "black" or "white".
    murk: tuple[tuple[int, int, str], ...] = ()
    # Marine snow: this many bright out-of-focus particles between camera and bed,
    # drifting at snow_drift_px per frame (image plane), each blurred to 3-12 px.
    marine_snow: int = 0
    snow_drift_px: tuple[float, float] = (1.5, 4.0)
    jpeg_quality: int = 0  # the frame through a JPEG encoder (MJPEG cameras); 0 = off
    # Lamp hotspots: lamps at these camera-frame (x, y) offsets, m, beams along the optical
    # axis, each adding a blob of hotspot_gain times the lamps' light (Gaussian sigma
    # hotspot_sigma_px) at f * offset / Z from the principal point: it moves with altitude.
    hotspots_m: tuple[tuple[float, float], ...] = ()
    hotspot_gain: float = 0.0
    hotspot_sigma_px: float = 45.0
    # The stream through H.264 (companion.sim.codec) at this bit rate, kbit/s (0 = off),
    # a keyframe every h264_gop frames.
    h264_kbps: int = 0
    h264_gop: int = 30

    @property
    def light_changes(self) -> bool:
        """The light level changes during the scene: gain or lamp steps, a varying gamma,
        the lamps' swing (caustics and murk frames are not counted)."""
        return bool(self.gain_steps or self.lamp_steps or self.gamma_amp
                    or self.light_swing_m)


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    n_frames: int = 300
    fps: float = 30.0
    camera: CameraParams = field(default_factory=CameraParams)
    lasers: LaserParams = field(default_factory=LaserParams)
    trajectory: Trajectory = field(default_factory=Trajectory)
    path: LinePath = field(default_factory=LinePath)
    seabed: Seabed = field(default_factory=Seabed)
    perturbations: Perturbations = field(default_factory=Perturbations)
    # The seabed's albedo (companion.sim.seabeds): "sand", "gravel" (dense dark and pale
    # stones), "fine_sand" (low texture) or "photo:NAME" (a scikit-image photograph).
    texture: str = "sand"
    family: int = 1
    relief: Relief | None = None  # a height field over the seabed plane (family 3)
    # Other lines and line-like clutter on the bed (companion.sim.features), drawn over
    # the line; the truth is the line's (``path``) alone.
    features: tuple[Feature, ...] = ()

    @property
    def roll_pitch(self) -> bool:
        """The vehicle rolls or pitches during the scene."""
        return bool(self.trajectory.roll_amp_rad or self.trajectory.pitch_amp_rad)

    @property
    def light_changes(self) -> bool:
        return self.perturbations.light_changes


EXTRA = "scenes"


class MissingExtra(RuntimeError):
    """A second-family scene asked for without scikit-image and PyAV installed."""


def require_extra(scenario: Scenario) -> None:
    """Raise :class:`MissingExtra`, one line naming the extra, if ``scenario`` needs it."""
    if scenario.family not in (2, 4):
        return
    missing = [pkg for mod, pkg in (("skimage", "scikit-image"), ("av", "av"))
               if importlib.util.find_spec(mod) is None]
    if missing:
        raise MissingExtra(
            f"scene {scenario.name!r} (family {scenario.family}) needs {' and '.join(missing)}: "
            f"pip install 'rov-vision-companion[{EXTRA}]'")


_deg = np.radians

_FAMILY_1 = [
        Scenario(
            "clear",
            "altitude 0.6-1.0 m, surge 0.2-0.4 m/s along the line, offset +-10 cm, "
            "angle +-15 deg, mild sensor noise only",
        ),
        Scenario(
            "turbid",
            "blur, haze and contrast loss at ~0.7 m",
            trajectory=Trajectory(altitude_m=0.7, altitude_amp_m=0.1),
            perturbations=Perturbations(turbidity_per_m=0.5, blur_px=2.0, noise_sigma=2.5),
        ),
        Scenario(
            "caustics",
            "strong moving caustics",
            perturbations=Perturbations(caustics=1.5),
        ),
        Scenario(
            "light_change",
            "sudden gain steps x0.5 / x1.6, gamma changes, moving vignetting",
            perturbations=Perturbations(
                gain_steps=((2.0, 0.5), (4.0, 1.0), (6.0, 1.6), (8.0, 1.0)),
                gamma_amp=0.3, vignetting=0.6, light_swing_m=0.08,
            ),
        ),
        Scenario(
            "line_loss",
            "the vehicle sways off the line for stretches (~30 % of frames out of view)",
            n_frames=450,
            trajectory=Trajectory(excursions=((1.5, 6.0, 0.9), (8.5, 13.0, -0.9))),
        ),
        Scenario(
            "slope",
            "10 deg seabed slope across the track, mild barrel distortion",
            camera=CameraParams(distortion=[-0.08, 0.02, 0.0, 0.0, 0.0]),
            seabed=Seabed(slope_rad=float(_deg(10.0)), downhill_rad=0.3 + np.pi / 2),
        ),
        Scenario(
            "fast",
            "surge ~1.0 m/s with motion blur",
            trajectory=Trajectory(surge_mps=1.0, surge_amp_mps=0.15, yaw_amp_rad=float(_deg(6))),
            perturbations=Perturbations(exposure_s=0.006),
        ),
        Scenario(
            "altitude_sweep",
            "altitude 0.5 -> 1.5 -> 0.5 m",
            trajectory=Trajectory(altitude_m=1.0, altitude_amp_m=0.5, altitude_period_s=10.0),
        ),
        Scenario(
            "wobble",
            "yaw oscillation +-15 deg at 6 s (peak rate 16 deg/s), roll/pitch +-3 deg",
            trajectory=Trajectory(
                yaw_amp_rad=float(_deg(15.0)), yaw_period_s=6.0, roll_amp_rad=float(_deg(3.0)),
                pitch_amp_rad=float(_deg(3.0)),
            ),
        ),
        Scenario(
            "murk",
            "stretches of murk frames (haze, blackout, whiteout) between good frames",
            perturbations=Perturbations(
                murk=((45, 75, "haze"), (120, 135, "black"), (190, 205, "white"),
                      (250, 270, "haze")),
            ),
        ),
        Scenario(
            "lamp_dimmed",
            "the lamp dimmed to a quarter (mean grey ~25) and a sixth (~16) of its light, "
            "line and texture still visible, then a blackout (noise only)",
            perturbations=Perturbations(
                lamp_steps=((2.0, 0.27), (5.0, 0.16), (7.0, 1.0)),
                murk=((255, 270, "black"),),
            ),
        ),
        Scenario(
            "gravel_drift",
            "the vehicle drifts off the line over a gravel bed of dark and pale stones "
            "(the line out of view for stretches)",
            n_frames=450,
            trajectory=Trajectory(excursions=((1.5, 6.0, 0.9), (8.5, 13.0, -0.9))),
            texture="gravel",
        ),
        Scenario(
            "yaw_turns",
            "yaw turns +-25 deg at 7.85 s (peak rate 20 deg/s), no roll or pitch",
            trajectory=Trajectory(yaw_amp_rad=float(_deg(25.0)), yaw_period_s=7.85),
        ),
        Scenario(
            "sway_steps",
            "sideways manoeuvres: the sway acceleration steps from 0 to +-0.6 m/s^2 at "
            "once (12 cm excursions, raised-cosine ramps of 1 s out and back) at 1.5, "
            "4.5 and 7.5 s, and back to 0 at once 2 s later",
            trajectory=Trajectory(excursions=((1.5, 3.5, 0.12), (4.5, 6.5, -0.12),
                                              (7.5, 9.5, 0.12)),
                                  excursion_ramp_s=1.0, sway_amp_m=0.0),
        ),
        Scenario(
            "snow_mjpeg",
            "marine snow (150 bright out-of-focus particles drifting across the view) and "
            "MJPEG compression at quality 60, high-gain noise",
            perturbations=Perturbations(marine_snow=150, jpeg_quality=60, noise_sigma=4.0),
        ),
]

_F2 = {"family": 2}
_FAMILY_2 = [
    Scenario(
        "photo_gravel",
        "scikit-image's gravel photograph (stones 3-5 cm), clear water, a slow survey at "
        "0.6-0.9 m",
        path=LinePath(heading_rad=-0.8, amplitudes_m=(0.18, 0.05), wavelengths_m=(5.0, 2.2),
                      phases_rad=(0.5, 2.0)),
        trajectory=Trajectory(surge_mps=0.22, surge_amp_mps=0.06, surge_period_s=6.0,
                              sway_amp_m=0.06, sway_period_s=4.3, yaw_amp_rad=float(_deg(8)),
                              yaw_period_s=6.5, altitude_m=0.75, altitude_amp_m=0.15,
                              altitude_period_s=9.0),
        texture="photo:gravel", **_F2,
    ),
    Scenario(
        "grass_h264",
        "a weed bed (scikit-image's grass) streamed as H.264 at 1.5 Mbit/s, keyframe every "
        "second",
        path=LinePath(heading_rad=1.2, amplitudes_m=(0.3,), wavelengths_m=(9.0,),
                      phases_rad=(1.0,)),
        trajectory=Trajectory(surge_mps=0.35, surge_amp_mps=0.08, surge_period_s=8.0,
                              sway_amp_m=0.08, sway_period_s=3.7, yaw_amp_rad=float(_deg(10)),
                              yaw_period_s=5.5, altitude_m=0.9, altitude_amp_m=0.15,
                              altitude_period_s=12.0),
        perturbations=Perturbations(h264_kbps=1500, h264_gop=30, noise_sigma=2.0),
        texture="photo:grass", **_F2,
    ),
    Scenario(
        "moon_snow",
        "a pitted, mostly smooth silt (scikit-image's moon) under heavy marine snow (250 "
        "particles) in slightly turbid water",
        path=LinePath(heading_rad=2.5, amplitudes_m=(0.12, 0.04), wavelengths_m=(6.0, 2.8),
                      phases_rad=(2.0, 0.3)),
        trajectory=Trajectory(surge_mps=0.25, surge_amp_mps=0.05, surge_period_s=5.0,
                              sway_amp_m=0.05, sway_period_s=6.0, yaw_amp_rad=float(_deg(6)),
                              yaw_period_s=9.0, altitude_m=0.7, altitude_amp_m=0.1,
                              altitude_period_s=8.0),
        perturbations=Perturbations(marine_snow=250, snow_drift_px=(-2.5, 3.0),
                                    turbidity_per_m=0.2, noise_sigma=2.0),
        texture="photo:moon", **_F2,
    ),
    Scenario(
        "brick_mjpeg",
        "a paved bottom (scikit-image's brick) through MJPEG at quality 30, noise 3 DN",
        path=LinePath(heading_rad=-2.0, amplitudes_m=(0.1,), wavelengths_m=(6.0,),
                      phases_rad=(0.0,)),
        trajectory=Trajectory(surge_mps=0.3, surge_amp_mps=0.1, surge_period_s=9.0,
                              sway_amp_m=0.07, sway_period_s=5.5, yaw_amp_rad=float(_deg(12)),
                              yaw_period_s=7.0, altitude_m=0.85, altitude_amp_m=0.2,
                              altitude_period_s=11.0),
        perturbations=Perturbations(jpeg_quality=30, noise_sigma=3.0),
        texture="photo:brick", **_F2,
    ),
    Scenario(
        "h264_fast",
        "gravel photograph at surge ~0.7 m/s, motion blur, H.264 at 1 Mbit/s with a "
        "keyframe every 2 s",
        path=LinePath(heading_rad=0.6, amplitudes_m=(0.2,), wavelengths_m=(12.0,),
                      phases_rad=(0.4,)),
        trajectory=Trajectory(surge_mps=0.7, surge_amp_mps=0.15, surge_period_s=6.0,
                              sway_amp_m=0.05, sway_period_s=4.0, yaw_amp_rad=float(_deg(5)),
                              yaw_period_s=5.0, altitude_m=1.0, altitude_amp_m=0.15,
                              altitude_period_s=10.0),
        perturbations=Perturbations(h264_kbps=1000, h264_gop=60, exposure_s=0.004),
        texture="photo:gravel", **_F2,
    ),
    Scenario(
        "high_gain",
        "the camera's gain turned up: sensor noise 10 DN at mid-grey over the weed bed",
        path=LinePath(heading_rad=-0.2, amplitudes_m=(0.22, 0.06), wavelengths_m=(8.0, 3.0),
                      phases_rad=(1.5, 0.0)),
        trajectory=Trajectory(surge_mps=0.28, surge_amp_mps=0.07, surge_period_s=7.5,
                              sway_amp_m=0.09, sway_period_s=4.8, yaw_amp_rad=float(_deg(9)),
                              yaw_period_s=6.0, altitude_m=0.8, altitude_amp_m=0.12,
                              altitude_period_s=7.0),
        perturbations=Perturbations(noise_sigma=10.0),
        texture="photo:grass", **_F2,
    ),
    Scenario(
        "lamp_hotspots",
        "strong vignetting (0.85) and two lamp hotspots that saturate, moving with the "
        "altitude (0.5-1.1 m)",
        path=LinePath(heading_rad=1.9, amplitudes_m=(0.15,), wavelengths_m=(5.5,),
                      phases_rad=(2.5,)),
        trajectory=Trajectory(surge_mps=0.3, surge_amp_mps=0.05, surge_period_s=6.0,
                              sway_amp_m=0.06, sway_period_s=5.0, yaw_amp_rad=float(_deg(7)),
                              yaw_period_s=8.0, altitude_m=0.8, altitude_amp_m=0.3,
                              altitude_period_s=10.0),
        perturbations=Perturbations(vignetting=0.85, hotspots_m=((-0.15, -0.05), (0.15, -0.05)),
                                    hotspot_gain=1.6, hotspot_sigma_px=45.0),
        **_F2,
    ),
    Scenario(
        "fine_sand",
        "low-texture sand: the sand's albedo contrast scaled to a fifth",
        path=LinePath(heading_rad=-1.3, amplitudes_m=(0.2, 0.03), wavelengths_m=(7.5, 2.5),
                      phases_rad=(0.8, 1.7)),
        trajectory=Trajectory(surge_mps=0.3, surge_amp_mps=0.08, surge_period_s=6.5,
                              sway_amp_m=0.07, sway_period_s=4.5, yaw_amp_rad=float(_deg(10)),
                              yaw_period_s=7.0, altitude_m=0.8, altitude_amp_m=0.2,
                              altitude_period_s=9.5),
        texture="fine_sand", **_F2,
    ),
    Scenario(
        "abrupt",
        "abrupt manoeuvres over the gravel photograph: surge steps of 0.3 m/s at 0.6 m/s^2, "
        "sideways steps (0.6 m/s^2 at once), turns at 20 deg/s",
        path=LinePath(heading_rad=0.1, amplitudes_m=(0.1,), wavelengths_m=(10.0,),
                      phases_rad=(0.0,)),
        trajectory=Trajectory(
            surge_mps=0.2, surge_amp_mps=0.0, sway_amp_m=0.0, yaw_amp_rad=0.0,
            surge_steps=((1.0, 0.5, 0.3), (3.5, 0.5, -0.3), (6.0, 0.5, 0.3), (8.5, 0.5, -0.3)),
            excursions=((2.0, 4.0, 0.12), (5.0, 7.0, -0.12)), excursion_ramp_s=1.0,
            yaw_turns=((1.5, 3.25, float(_deg(20))), (6.5, 8.25, float(_deg(-20)))),
            altitude_m=0.8, altitude_amp_m=0.1, altitude_period_s=8.0),
        texture="photo:gravel", **_F2,
    ),
    Scenario(
        "lamp_flicker",
        "light changes over a gravel bed: gain steps x0.45-x1.3, the lamp dimmed to 0.4, "
        "gamma changes, the lamps swinging",
        path=LinePath(heading_rad=-0.5, amplitudes_m=(0.16,), wavelengths_m=(6.5,),
                      phases_rad=(1.2,)),
        trajectory=Trajectory(surge_mps=0.27, surge_amp_mps=0.06, surge_period_s=5.5,
                              sway_amp_m=0.08, sway_period_s=6.5, yaw_amp_rad=float(_deg(11)),
                              yaw_period_s=6.0, altitude_m=0.75, altitude_amp_m=0.15,
                              altitude_period_s=8.5),
        perturbations=Perturbations(
            gain_steps=((1.0, 0.6), (2.5, 1.3), (4.0, 0.45), (6.0, 1.0)),
            lamp_steps=((7.0, 0.4), (8.5, 1.0)), gamma_amp=0.25, gamma_period_s=3.0,
            light_swing_m=0.06, light_swing_period_s=2.2),
        texture="gravel", **_F2,
    ),
    Scenario(
        "swell",
        "roll +-5 deg and pitch +-4 deg in a swell, heave 0.6-1.0 m, over the moon's silt",
        path=LinePath(heading_rad=2.9, amplitudes_m=(0.14,), wavelengths_m=(8.5,),
                      phases_rad=(0.2,)),
        trajectory=Trajectory(surge_mps=0.25, surge_amp_mps=0.05, surge_period_s=7.0,
                              sway_amp_m=0.05, sway_period_s=5.0, yaw_amp_rad=float(_deg(6)),
                              yaw_period_s=7.5, altitude_m=0.8, altitude_amp_m=0.2,
                              altitude_period_s=6.0, roll_amp_rad=float(_deg(5)),
                              roll_period_s=3.1, pitch_amp_rad=float(_deg(4)),
                              pitch_period_s=4.2),
        texture="photo:moon", **_F2,
    ),
    Scenario(
        "brick_offline",
        "off the line over the paved bottom (dark straight joints) for two stretches, "
        "~40 % of the frames without the line",
        path=LinePath(heading_rad=-2.6, amplitudes_m=(0.12,), wavelengths_m=(7.0,),
                      phases_rad=(0.9,)),
        trajectory=Trajectory(surge_mps=0.3, surge_amp_mps=0.06, surge_period_s=6.0,
                              sway_amp_m=0.05, sway_period_s=5.0, yaw_amp_rad=float(_deg(8)),
                              yaw_period_s=7.0, altitude_m=0.8, altitude_amp_m=0.1,
                              excursions=((0.5, 4.8, 0.75), (5.2, 9.5, -0.75)),
                              excursion_ramp_s=2.0),
        texture="photo:brick", **_F2,
    ),
]

_F3 = {"family": 3}
_ALONG = 0.3  # the default line's heading: the relief's features lie across the track
_FAMILY_3 = [
    Scenario(
        "relief_boulders",
        "boulders of 5-20 cm (12 per m^2, heights 1.8-7 cm) on sand, altitude 0.6-1.0 m",
        relief=Relief(boulders_per_m2=12.0, seed=1), **_F3,
    ),
    Scenario(
        "relief_ripples_step",
        "sand ripples 3 cm high, 20 cm apart, across the track, and a 10 cm step down "
        "(a 15 cm riser) 1.5 m along it",
        trajectory=Trajectory(altitude_m=0.8, altitude_amp_m=0.1),
        relief=Relief(ripple_height_m=0.03, ripple_wavelength_m=0.2, ripple_azimuth_rad=_ALONG,
                      step_height_m=0.10, step_at_m=1.5, step_azimuth_rad=_ALONG), **_F3,
    ),
    Scenario(
        "relief_fast_rocks",
        "surge ~1.0 m/s with motion blur over gravel strewn with boulders (20 per m^2)",
        trajectory=Trajectory(surge_mps=1.0, surge_amp_mps=0.15, yaw_amp_rad=float(_deg(6))),
        perturbations=Perturbations(exposure_s=0.006),
        texture="gravel", relief=Relief(boulders_per_m2=20.0, seed=2), **_F3,
    ),
    Scenario(
        "relief_slope_change",
        "the slope along the track grows from 0 to 12 deg over 1 m (the vehicle's altitude "
        "hold follows it), low ripples and a few boulders, roll/pitch +-3 deg",
        trajectory=Trajectory(roll_amp_rad=float(_deg(3.0)), pitch_amp_rad=float(_deg(3.0))),
        relief=Relief(boulders_per_m2=4.0, ripple_height_m=0.015, ripple_wavelength_m=0.3,
                      ripple_azimuth_rad=_ALONG + 0.5, slope_change_rad=float(_deg(12.0)),
                      slope_change_at_m=0.8, slope_change_length_m=1.0,
                      slope_azimuth_rad=_ALONG, seed=3), **_F3,
    ),
]

SCENARIOS: dict[str, Scenario] = {s.name: s for s in _FAMILY_1 + _FAMILY_2 + _FAMILY_3}

# --- Clutter (issues 32 and 33): no line where there is none ------------------------------
# A family of their own (4; unseen scenes). A rope without the pattern, a crack and a pipe's
# shadow beside the line, the vehicle drifting over each with the line out of view (gravel_drift's
# excursions, one of them onto the clutter); a dense gravel bed with the line out of view;
# a second patterned line crossing ours at 45 and 90 degrees while the vehicle keeps to
# ours (the truth is always our line's).

from companion.sim.clutter import ParallelPath, crossing  # noqa: E402
from companion.sim.features import Rope, Stripe  # noqa: E402

_LINE = LinePath()
_F4 = {"family": 4}
_CLUTTER = [
    Scenario(
        "plain_rope",
        "a second rope, as dark as ours but without the bands, 0.5 m to starboard; the "
        "vehicle drifts over it (the line out of view) and away to port",
        n_frames=450,
        trajectory=Trajectory(excursions=((1.5, 6.0, 0.65), (8.5, 13.0, -0.9))),
        features=(Rope(ParallelPath(_LINE, 0.5), patterned=False, ends=False),),
        **_F4,
    ),
    Scenario(
        "crack",
        "a crack meandering 0.4 m to port (2.5 cm wide, the bed darkened to 0.3, soft "
        "edges); the vehicle drifts over it and away to starboard",
        n_frames=450,
        trajectory=Trajectory(excursions=((1.5, 6.0, -0.55), (8.5, 13.0, 0.9))),
        features=(Stripe(ParallelPath(LinePath(amplitudes_m=(0.25, 0.06),
                                               wavelengths_m=(7.0, 1.6),
                                               phases_rad=(0.0, 2.0)), -0.4),
                         width_m=0.025, shade=0.3, soft_m=0.004, ends=False),),
        **_F4,
    ),
    Scenario(
        "pipe_shadow",
        "the soft shadow of a pipe (12 cm wide, the light halved) 0.45 m to starboard; the "
        "vehicle drifts over it and away to port",
        n_frames=450,
        trajectory=Trajectory(excursions=((1.5, 6.0, 0.6), (8.5, 13.0, -0.9))),
        features=(Stripe(ParallelPath(_LINE, 0.45), width_m=0.12, shade=0.5, soft_m=0.02,
                         ends=False),),
        **_F4,
    ),
    Scenario(
        "gravel_offline",
        "off the line over dense gravel (scikit-image's photograph: pale stones packed "
        "with dark gaps) for two stretches, a third of the frames without the line",
        n_frames=450,
        trajectory=Trajectory(excursions=((1.5, 6.0, 0.9), (8.5, 13.0, -0.9))),
        texture="photo:gravel", **_F4,
    ),
    Scenario(
        "crossing_45",
        "a second patterned line crossing ours at 45 deg, 1.1 m along it, and another "
        "from the other side 2.45 m along; the vehicle keeps to ours",
        features=(Rope(crossing(_LINE, 1.1, 45.0)), Rope(crossing(_LINE, 2.45, -45.0))),
        **_F4,
    ),
    Scenario(
        "crossing_90",
        "second patterned lines crossing ours at right angles, 1.1 and 2.45 m along it; "
        "the vehicle keeps to ours",
        features=(Rope(crossing(_LINE, 1.1, 90.0)), Rope(crossing(_LINE, 2.45, 90.0))),
        **_F4,
    ),
]
SCENARIOS.update({s.name: s for s in _CLUTTER})
