"""Named scenarios: trajectory, seabed, camera and the perturbations with their strengths."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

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
    texture: str = "sand"  # the seabed's albedo: "sand" or "gravel" (dense dark and pale stones)


_deg = np.radians

SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in [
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
}
