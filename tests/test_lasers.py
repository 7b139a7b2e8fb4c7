"""Laser altimeter (Caccia section 4) on drawn spots and on the synthetic scenes."""

import cv2
import numpy as np
import pytest

from companion.vision.camera import CameraModel, CameraParams, LaserParams
from companion.vision.laser_triangulation import (
    AltimeterParams,
    LaserAltimeter,
    area_law_depth,
    find_peaks,
    fit_plane,
    ray_depth,
    spot_centroid,
    spot_points,
    spot_score,
    window_peaks,
)

CAM = CameraModel(CameraParams())
LASERS = LaserParams()
ORIGINS = np.array(LASERS.origins_m)
SLOPES = np.array(LASERS.slopes)


def drawn_frame(depths, rng, skip=(), glint=None):
    """Sea-green texture with red attenuated and Gaussian laser spots at given depths."""
    yy, xx = np.mgrid[0:480, 0:640]
    tex = 110 + 25 * np.sin(xx / 7.0) * np.cos(yy / 11.0) + rng.normal(0, 6, (480, 640))
    img = np.stack([tex, tex * 1.1, tex * 0.3], axis=-1)
    px = CAM.project(spot_points(np.asarray(depths, float), ORIGINS, SLOPES))
    spots = [p for i, p in enumerate(px) if i not in skip]
    if glint is not None:
        spots.append(glint)
    for x, y in spots:
        g = np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * 2.5**2))
        img += g[..., None] * np.array([40.0, 60.0, 185.0])
    return np.clip(img + rng.normal(0, 1.5, img.shape), 0, 255).astype(np.uint8), px


def test_ray_depth_and_plane_are_exact_on_tilted_rays():
    origins = np.array([[-0.05, -0.06], [0.07, -0.05], [0.06, 0.08], [-0.07, 0.06]])
    slopes = np.array([[0.02, -0.01], [-0.03, 0.0], [0.01, 0.02], [0.0, -0.02]])
    plane = np.array([0.1, -0.05, 0.9])
    # Intersect each ray with the plane: Z = a(X0 + aX Z) + b(Y0 + aY Z) + c.
    z = (plane[0] * origins[:, 0] + plane[1] * origins[:, 1] + plane[2]) / (
        1 - plane[0] * slopes[:, 0] - plane[1] * slopes[:, 1])
    pts = spot_points(z, origins, slopes)
    xy = pts[:, :2] / pts[:, 2:]
    assert np.allclose(ray_depth(xy, origins, slopes), z, atol=1e-12)
    coef, rms = fit_plane(pts)
    assert np.allclose(coef, plane, atol=1e-12) and rms < 1e-12


def test_area_law_matches_depth_for_a_level_plane():
    for z in (0.5, 1.0, 1.7):
        xy = ORIGINS / z
        assert area_law_depth(xy, ORIGINS, SLOPES, 600.0, 600.0) == pytest.approx(z, rel=1e-12)


def test_distance_limits_from_geometry():
    lo, hi = LaserAltimeter(AltimeterParams(), CAM, LASERS).distance_limits()
    # Nearest depth keeps (0.07 m * 600 / Z) + 240 inside 480 - margin: Z ~ 0.18 m < bound.
    assert lo == pytest.approx(0.2) and hi == pytest.approx(3.0)
    narrow = CameraModel(CameraParams(fx=1500.0, fy=1500.0))
    lo2, _ = LaserAltimeter(AltimeterParams(), narrow, LASERS).distance_limits()
    assert lo2 == pytest.approx(1500 * 0.07 / (240 - 6 - 1), rel=0.02)


def test_drawn_spots_give_altitude_and_slope():
    rng = np.random.default_rng(0)
    alt = LaserAltimeter(AltimeterParams(), CAM, LASERS)
    for c in (0.5, 0.9, 1.4):
        img, px = drawn_frame(np.full(4, c), rng)
        fix = alt.update(img)
        assert fix.ok and fix.n_spots == 4 and fix.quality >= 90
        assert abs(fix.altitude_m - c) < 0.002
        assert abs(fix.area_altitude_m - c) < 0.004
        assert np.abs(np.array(fix.spots_px) - px).max() < 0.3
    a = np.tan(np.radians(10.0))
    img, _ = drawn_frame(1.0 + a * ORIGINS[:, 0], rng)
    fix = alt.update(img)
    assert abs(np.degrees(fix.slope_rad) - 10.0) < 1.0
    assert abs(fix.slope_dir_rad) < 0.1  # depth grows toward camera +x
    assert abs(fix.altitude_m - 1.0) < 0.003


def test_degraded_spots_and_glint():
    rng = np.random.default_rng(1)
    alt = LaserAltimeter(AltimeterParams(), CAM, LASERS)
    full = alt.update(drawn_frame(np.full(4, 0.8), rng)[0])
    three = alt.update(drawn_frame(np.full(4, 0.8), rng, skip=(1,))[0])
    assert three.ok and three.n_spots == 3 and np.isfinite(three.slope_rad)
    assert abs(three.altitude_m - 0.8) < 0.003 and 90 <= three.quality < full.quality
    assert np.isnan(three.spots_px[1][0])
    two = alt.update(drawn_frame(np.full(4, 0.8), rng, skip=(1, 2))[0])
    assert two.ok and two.n_spots == 2 and np.isnan(two.slope_rad)
    assert abs(two.altitude_m - 0.8) < 0.005 and two.quality < 90
    none = alt.update(drawn_frame(np.full(4, 0.8), rng, skip=(0, 1, 2, 3))[0])
    assert not none.ok and none.quality == 0
    # A brighter glint on laser 0's trajectory, nearer the centre (a far false depth).
    _, px = drawn_frame(np.full(4, 0.8), rng)
    glint = 0.5 * (px[0] + np.array([320.0, 240.0]))
    alt.reset()
    fix = alt.update(drawn_frame(np.full(4, 0.8), rng, skip=(0,), glint=glint)[0])
    assert fix.ok and fix.n_spots == 3 and abs(fix.altitude_m - 0.8) < 0.003
    # A glint off every trajectory is ignored even when the spots are searched globally.
    alt.reset()
    fix = alt.update(drawn_frame(np.full(4, 0.8), rng, glint=(500.0, 100.0))[0])
    assert fix.n_spots == 4 and abs(fix.altitude_m - 0.8) < 0.002


def _run_scene(name, n, step=1):
    sim = pytest.importorskip("companion.sim")
    scene = sim.SyntheticScene(name, seed=0)
    cam = CameraModel(scene.camera)
    alt = LaserAltimeter(AltimeterParams(), cam, scene.lasers)
    out = []
    for i in range(0, n, step):
        img, truth = scene.render(i)
        if truth.image_usable:
            out.append((alt.update(img, scene.attitude(truth.t)), truth))
    return out


@pytest.mark.parametrize("name, n, step, bound_mm", [
    ("altitude_sweep", 150, 1, 3.0),  # 0.5 -> 1.5 m in clear water: <= 3 mm
    ("turbid", 60, 2, 7.0),  # ~0.7 m: 1 % of range
])
def test_scene_altitude_rmse(name, n, step, bound_mm):
    res = _run_scene(name, n, step)
    ok = [f for f, _ in res if f.ok]
    assert len(ok) >= 0.95 * len(res)
    err = np.array([f.altitude_m - t.altitude_m for f, t in res if f.ok])
    assert np.sqrt(np.mean(err**2)) * 1e3 <= bound_mm
    if name == "altitude_sweep":
        alts = [t.altitude_m for _, t in res]
        assert min(alts) < 0.6 and max(alts) > 1.4


def test_compressed_spots_wander_less_with_the_half_maximum_centroid():
    # H.264 at a camera's bitrate rings around the spots and moves them by fractions of a
    # pixel for many frames; the laser altitude's slow error (its 15-frame running mean)
    # is what the fusion cannot average away. The quarter-contrast centroid gave 4.4 mm.
    res = _run_scene("h264_fast", 150)
    err = np.array([f.altitude_m - t.altitude_m if f.ok else np.nan for f, t in res])
    assert np.isfinite(err).mean() >= 0.95
    slow = np.convolve(np.where(np.isfinite(err), err, 0.0), np.ones(15), "valid") / \
        np.convolve(np.isfinite(err).astype(float), np.ones(15), "valid")
    assert np.sqrt(np.mean(slow**2)) * 1e3 < 2.5


def test_small_spots_are_centred_on_enough_pixels():
    # Far away a spot is a pixel or two across: its half maximum keeps a handful of pixels,
    # whose centre locks to the grid (0.052 px here with the half maximum alone). Drawn
    # spots of a far laser, sub-pixel positions all over.
    rng = np.random.default_rng(5)
    yy, xx = np.mgrid[0:21, 0:21]
    errs = []
    for _ in range(200):
        x, y = 10 + rng.uniform(-0.5, 0.5, 2)
        g = np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * 0.9**2))
        red = np.clip(40 + 180 * g + rng.normal(0, 1.0, g.shape), 0, 255).astype(np.uint8)
        cx, cy, _ = spot_centroid(red, (10, 10), 5)
        errs.append(np.hypot(cx - x, cy - y))
    assert np.sqrt(np.mean(np.square(errs))) < 0.035


def test_scene_slope():
    res = _run_scene("slope", 40, 2)
    err = np.degrees([f.slope_rad - t.slope_rad for f, t in res if f.ok])
    assert len(err) >= 0.95 * len(res)
    assert np.sqrt(np.mean(err**2)) < 1.0


@pytest.mark.parametrize("green, blue", [(0.5, 0.0), (0.37, 0.0), (1.3, 0.0), (0.5, 0.25)])
def test_spot_score_is_the_saturated_weighted_difference(green, blue):
    # Every (red, green) pair once, blue random: the two-channel fast path gives the bytes
    # of the three-channel transform, rounded and saturated to 0..255.
    img = np.empty((256, 256, 3), np.uint8)
    img[..., 0] = np.random.default_rng(2).integers(0, 256, (256, 256))
    img[..., 1] = np.arange(256)[:, None]
    img[..., 2] = np.arange(256)[None, :]
    ref = cv2.transform(img, np.array([[-blue, -green, 1.0]]))
    assert np.array_equal(spot_score(img, green, blue), ref)
    exact = img[..., 2] - green * img[..., 1].astype(float) - blue * img[..., 0]
    assert np.abs(ref - np.clip(exact, 0, 255)).max() <= 0.5 + 1e-9


def test_masked_score_is_the_score_inside_the_trajectories():
    alt = LaserAltimeter(AltimeterParams(), CAM, LASERS)
    img = np.random.default_rng(3).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    full = cv2.bitwise_and(spot_score(img, 0.5, 0.0), alt._mask)
    assert np.array_equal(alt._masked_score(img), full)
    assert np.count_nonzero(alt._mask) > 0.05 * alt._mask.size  # not a vacuous test


def test_window_peaks_equal_find_peaks():
    # The batched tracking search gives find_peaks' spots bit for bit: coarse levels make
    # ties (first maximum in row order), spots sit anywhere, near the edge too.
    rng = np.random.default_rng(4)
    n, size, rc = 80, 41, 5
    yy, xx = np.mgrid[0:size, 0:size]
    score = (rng.integers(0, 6, (n, size, size)) * 8).astype(np.uint8)
    red = rng.integers(20, 60, (n, size, size)).astype(np.uint8)
    for k in range(n):
        x, y = rng.uniform(-2, size + 2, 2) if k % 3 == 0 else rng.uniform(6, size - 6, 2)
        g = np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * 2.0**2))
        score[k] = np.clip(score[k] + rng.choice([0, 20, 60, 200]) * g, 0, 255)
        red[k] = np.clip(red[k] + 180 * g, 0, 255)
    score[0] = 0  # no peak at all
    faint = 25 * np.exp(-((xx - 20) ** 2 + (yy - 21) ** 2) / 8.0)
    score[1:6] = faint.astype(np.uint8)  # a peak below min_contrast
    out = window_peaks(score, red, rc, 30.0)
    kinds = {"spot": 0, "none": 0, "cut": 0}
    for k, got in enumerate(out):
        ref = find_peaks(score[k], red[k], 1, rc, 30.0)
        if got is False:
            kinds["cut"] += 1
            _, _, _, (x, y) = cv2.minMaxLoc(score[k])
            assert min(x, y) < rc or max(x, y) >= size - rc
        elif got is None:
            kinds["none"] += 1
            assert ref == []
        else:
            kinds["spot"] += 1
            assert ref == [got]
    assert min(kinds.values()) >= 3, kinds
