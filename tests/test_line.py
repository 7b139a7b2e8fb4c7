"""The line sensor (seed 000 sections IV-V) against ground truth.

Two sources: a small world drawn here (a straight rope with patches on a textured
seabed, seen through an exact affine camera at altitude Z), for unit tests of each step,
and the project's synthetic scene (companion.sim) for the acceptance numbers.
"""

from __future__ import annotations

import copy
import dataclasses
import functools

import cv2
import numpy as np
import pytest

from companion.vision.camera import CameraModel, CameraParams
from companion.vision.line_geometry import (
    LineDetector,
    LineParams,
    acquire_lines,
    affine_average,
    block_means,
    fit_line,
    grey_image,
    local_stats,
    morphological_filter,
    speckle_contours,
    threshold_speckles,
    upsampled,
)
from companion.vision.line_rate import LineRateEstimator, RateParams

CAM = CameraModel(CameraParams())
RES = 0.001  # world canvas: metres per pixel


class World:
    """A 2 m x 2 m seabed (NED x up the canvas, y to the right) with a straight line."""

    def __init__(self, angle: float, lateral: float = 0.0, seed: int = 0,
                 caustics: float = 0.0):
        rng = np.random.default_rng(seed)
        n = int(2.0 / RES)
        tex = cv2.resize(rng.normal(0, 1, (n // 8, n // 8)).astype(np.float32), (n, n),
                         interpolation=cv2.INTER_CUBIC)
        fine = cv2.GaussianBlur(rng.normal(0, 1, (n, n)).astype(np.float32), (0, 0), 2)
        grey = 100 + 18 * tex / tex.std() + 10 * fine / fine.std()
        if caustics:
            c = cv2.resize(rng.normal(0, 1, (n // 60, n // 60)).astype(np.float32), (n, n),
                           interpolation=cv2.INTER_CUBIC)
            grey *= 1 + caustics * np.exp(-((c / 0.12) ** 2))
        self.img = np.dstack([grey * 1.0, grey * 0.9, grey * 0.35]).astype(np.float32)
        self.d = np.array([np.cos(angle), np.sin(angle)])  # line direction, NED
        self.p0 = np.array([0.0, lateral])  # a point of the line, NED
        nrm = np.array([-self.d[1], self.d[0]])
        for a, b, w, col in [(-3, 3, 0.02, (30, 28, 12))] + [
            (t - 0.015, t + 0.015, 0.02, (235, 230, 110)) for t in np.arange(-3, 3, 0.09)
        ]:
            quad = [self.p0 + a * self.d + w * nrm, self.p0 + b * self.d + w * nrm,
                    self.p0 + b * self.d - w * nrm, self.p0 + a * self.d - w * nrm]
            px = np.array([self._canvas(q) for q in quad])
            cv2.fillPoly(self.img, [np.round(px * 16).astype(np.int32)], col, cv2.LINE_AA, 4)

    @staticmethod
    def _canvas(xy: np.ndarray) -> np.ndarray:
        return np.array([(xy[1] + 1.0) / RES, (1.0 - xy[0]) / RES])

    def render(self, pos: np.ndarray, z: float, seed: int = 0, gain: float = 1.0
               ) -> np.ndarray:
        """The camera (yaw 0, level, default mount) at NED ``pos`` and altitude ``z``."""
        p = CAM.params
        a = z / (p.fx * RES)
        col0, row0 = self._canvas(pos)
        m = np.array([[a, 0, col0 - a * p.cx], [0, a, row0 - a * p.cy]])
        out = cv2.warpAffine(self.img, m, (p.width, p.height),
                             flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        noise = np.random.default_rng(seed).normal(0, 2.5, out.shape)
        return np.clip(out * gain + noise, 0, 255).astype(np.uint8)

    def truth(self, pos: np.ndarray) -> tuple[float, float]:
        nrm = np.array([-self.d[1], self.d[0]])
        offset = float((self.p0 - pos) @ nrm)
        angle = float(np.arctan2(self.d[1], self.d[0]))
        return offset, angle


@pytest.fixture(scope="module")
def world() -> World:
    return World(angle=0.15, lateral=0.04)


# --- steps, one by one ------------------------------------------------------------------

def test_threshold_ignores_global_light_change(world):
    img = world.render(np.array([0.0, 0.0]), 0.8)
    masks = []
    for g in (img, (img * 0.45 + 30).astype(np.uint8)):  # darker, with a veil
        grey = grey_image(g, [0.5, 0.5, 0], 0.5)
        masks.append(morphological_filter(
            threshold_speckles(grey, local_stats(grey, 48), 1.0, 4.0), 3))
    a, b = (m > 0 for m in masks)
    assert a.sum() > 500
    assert (a ^ b).sum() < 0.15 * a.sum()


def test_block_means_and_box_upsampling_are_opencvs_pixel_for_pixel():
    """The cheaper forms of steps B's coarse grid give OpenCV's own results exactly: the
    4 x 4 area mean (by float halvings) and the bilinear threshold map (on the box)."""
    rng = np.random.default_rng(5)
    for _ in range(200):
        h, w = 4 * int(rng.integers(2, 70)), 4 * int(rng.integers(2, 90))
        grey = rng.integers(0, 256, (h, w), dtype=np.uint8)
        area = cv2.resize(grey, (w // 4, h // 4), interpolation=cv2.INTER_AREA)
        assert np.array_equal(block_means(grey), area.astype(np.float32))
        x0, x1 = sorted(rng.integers(0, w + 1, 2))
        y0, y1 = sorted(rng.integers(0, h + 1, 2))
        full = cv2.resize(area, (w, h), interpolation=cv2.INTER_LINEAR)
        assert np.array_equal(upsampled(area, (h, w), (x0, y0, x1, y1)), full[y0:y1, x0:x1])
    odd = rng.integers(0, 256, (61, 83), dtype=np.uint8)  # not a multiple of 4: resized
    assert np.array_equal(block_means(odd), cv2.resize(odd, (20, 15), interpolation=cv2.INTER_AREA))


def test_morphology_removes_small_speckles():
    mask = np.zeros((100, 100), np.uint8)
    mask[10:30, 10:24] = 255  # a patch
    mask[50:53, 50:53] = 255  # a caustic speckle
    out = morphological_filter(mask, 3)
    assert out[20, 17] and not out[51, 51]


def test_contours_reject_rings_and_filaments():
    mask = np.zeros((120, 120), np.uint8)
    mask[10:30, 10:24] = 255  # patch
    cv2.circle(mask, (80, 80), 15, 255, 4)  # ring with a black interior
    mask[60:63, 5:60] = 255  # filament
    cents, areas = speckle_contours(mask, (50, 2000), 0.35)
    assert len(cents) == 1
    assert np.allclose(cents[0], [16.5, 19.5], atol=0.6)


def test_total_least_squares_and_acquisition():
    t = np.linspace(-100, 100, 7)
    pts = np.column_stack((300 + 0 * t, 240 + t))  # vertical
    line = fit_line(pts)
    assert abs(abs(line.d[1]) - 1) < 1e-9
    outliers = np.array([[50.0, 60.0], [500.0, 400.0]])
    flags = acquire_lines(np.vstack((pts, outliers)), 3.0, 3)
    assert flags[0].tolist() == [True] * 7 + [False, False]


def test_affine_average_blends_parameters():
    a = fit_line(np.array([[0.0, 0.0], [10.0, 0.0]]))
    b = fit_line(np.array([[0.0, 2.0], [-10.0, 2.0]]))  # opposite sense, 2 px away
    m = affine_average(b, a, 0.5)
    assert abs(m.d[1]) < 1e-9
    assert abs(m.c[1] - 1.0) < 1e-9


# --- the detector on the drawn world ----------------------------------------------------

@pytest.mark.parametrize("z", [0.5, 0.8, 1.2])
def test_detector_geometry(world, z):
    det = LineDetector(LineParams(), CAM)
    errs = []
    for k in range(6):
        pos = np.array([0.03 * k, 0.003 * k])
        fix = det.update(world.render(pos, z, seed=k), z)
        assert fix.ok
        off, ang = world.truth(pos)
        errs.append((fix.offset_m - off, fix.angle_rad - ang))
    e = np.array(errs)
    assert np.abs(e[:, 0]).max() < 0.004
    assert np.degrees(np.abs(e[:, 1]).max()) < 0.6


def test_detector_signs():
    """Line to starboard and turned to starboard: both errors positive (DESIGN.md)."""
    w = World(angle=0.3, lateral=0.1, seed=1)
    det = LineDetector(LineParams(), CAM)
    for _ in range(2):
        fix = det.update(w.render(np.zeros(2), 0.8), 0.8)
    assert fix.offset_m > 0.08 and fix.angle_rad > 0.25
    # In the image the line lies right of the centre, and leans right toward the top.
    assert fix.midpoint_px[0] > CAM.params.cx
    assert fix.alpha_rad < 0


def test_detector_reports_nothing_without_line():
    w = World(angle=0.0, lateral=1.5, seed=2, caustics=0.8)  # line far out of view
    det = LineDetector(LineParams(), CAM)
    fixes = [det.update(w.render(np.array([0.05 * k, 0.0]), 0.8, seed=k), 0.8)
             for k in range(8)]
    assert not any(f.ok for f in fixes)


def test_detector_under_caustics_and_light_change():
    w = World(angle=-0.2, lateral=-0.05, seed=3, caustics=0.6)
    det = LineDetector(LineParams(), CAM)
    errs = []
    for k in range(10):
        pos = np.array([0.02 * k, 0.0])
        gain = 1.0 if k < 5 else 0.5  # sudden light drop
        fix = det.update(w.render(pos, 0.8, seed=k, gain=gain), 0.8)
        assert fix.ok
        off, ang = w.truth(pos)
        errs.append((fix.offset_m - off, fix.angle_rad - ang))
    e = np.array(errs)
    assert np.sqrt((e[:, 0] ** 2).mean()) < 0.01
    assert np.degrees(np.sqrt((e[:, 1] ** 2).mean())) < 1.0


def test_rate_along_the_line(world):
    """Forward at 0.3 m/s and sideways at 0.05 m/s, 30 fps, altitude 0.8 m."""
    rate = LineRateEstimator(RateParams(), CAM)
    det = LineDetector(LineParams(), CAM)
    dt = 1 / 30
    vel = np.array([0.3, 0.05])
    out = []
    for k in range(20):
        img = world.render(vel * dt * k, 0.8, seed=k)
        fix = det.update(img, 0.8)
        out.append(rate.update(img, fix, 0.8, dt))
    got = np.array([(r.u, r.v) for r in out[5:] if r.ok])
    assert len(got) == 15
    assert np.abs(got.mean(axis=0) - vel).max() < 0.01
    # Image content moves toward the bottom when the vehicle goes forward.
    assert out[-1].disp_px[1] > 0


def test_rate_while_descending(world):
    """Forward at 0.3 m/s while the altitude falls 0.9 -> 0.7 m: the image expands about
    the centre, and without the heave term the template beneath the middle line sees the
    seabed come 6 % faster (0.319 m/s); with it 0.295 m/s (the rate filter lags the
    growing pixel displacement by about a frame)."""
    rate = LineRateEstimator(RateParams(), CAM)
    det = LineDetector(LineParams(), CAM)
    dt = 1 / 30
    out = []
    for k in range(20):
        z = 0.9 - 0.3 * dt * k
        img = world.render(np.array([0.3 * dt * k, 0.0]), z, seed=k)
        out.append(rate.update(img, det.update(img, z), z, dt))
    got = np.array([r.u for r in out[5:] if r.ok])
    assert len(got) == 15
    assert abs(got.mean() - 0.3) < 0.008


def test_rate_matches_on_windows_as_on_the_whole_image(world, monkeypatch):
    """The matching image made on the search zone and the next template only (the
    tracking image's windows) gives the rate the whole image gives."""
    runs = []
    for whole in (False, True):
        rate = LineRateEstimator(RateParams(), CAM)
        det = LineDetector(LineParams(), CAM)
        if whole:
            monkeypatch.setattr(rate, "_region", lambda x0, y0, x1, y1, also=None, r=rate:
                                r._whole_image()[y0:y1, x0:x1])
        out = []
        for k in range(8):
            img = world.render(np.array([0.3, 0.05]) * k / 30, 0.8, seed=k)
            out.append(rate.update(img, det.update(img, 0.8), 0.8, 1 / 30).disp_px)
        runs.append(out)
    assert runs[0] == runs[1]


def test_detector_searches_the_zone_box_as_the_whole_image(world, monkeypatch):
    """Steps B-F on the box around the confidence zone find the zone's centroids the
    whole image would: the fixes agree."""
    fixes = []
    for whole in (False, True):
        det = LineDetector(LineParams(), CAM)
        if whole:
            monkeypatch.setattr(det, "_search_box", lambda shape, margin: (0, 0) + shape[::-1])
        fixes.append([det.update(world.render(np.array([0.01 * k, 0.0]), 0.8, seed=k), 0.8)
                      for k in range(6)])
    for a, b in zip(*fixes, strict=True):
        assert a.ok and b.ok
        assert abs(a.offset_m - b.offset_m) < 1e-9 and abs(a.angle_rad - b.angle_rad) < 1e-9


def test_search_box_sides_are_even():
    from companion.vision.line_geometry import _even
    assert _even(3, 8, 320) == (2, 8) and _even(0, 7, 320) == (0, 8)
    assert _even(0, 319, 319) == (0, 319) and _even(4, 10, 320) == (4, 10)


def test_rate_rejects_flat_template():
    flat = np.full((480, 640, 3), 90, np.uint8)
    rate = LineRateEstimator(RateParams(), CAM)
    fix = dataclasses.replace(
        LineDetector(LineParams(), CAM).update(flat, 0.8), ok=True, alpha_rad=np.pi / 2,
        midpoint_px=(320.0, 240.0),
    )
    assert not any(rate.update(flat, fix, 0.8, 1 / 30).ok for _ in range(3))


def _paint(w: World, p0: np.ndarray, a: float, b: float, colour: tuple) -> None:
    """Fill the stretch ``a``..``b`` m along the line's direction from ``p0``, the rope's
    width across, with ``colour`` on the world's canvas."""
    nrm = np.array([-w.d[1], w.d[0]])
    quad = [p0 + a * w.d + 0.02 * nrm, p0 + b * w.d + 0.02 * nrm,
            p0 + b * w.d - 0.02 * nrm, p0 + a * w.d - 0.02 * nrm]
    px = np.array([w._canvas(q) for q in quad])
    cv2.fillPoly(w.img, [np.round(px * 16).astype(np.int32)], colour, cv2.LINE_AA, 4)


def test_detector_follows_the_rope_along_the_last_fix():
    """Step G on the last fix: a frame whose zone keeps a single patch (caustics dim the
    others below the threshold or merge them with the lit seabed) is still reported, from
    the rope along the last fix; not without a last fix, nor where no rope runs along it,
    nor along a rope whose bands are gone (a second rope without the pattern: no band
    regularity). Elsewhere in the frame a rope stub with a patch (an on-rope speckle out
    of the zone)."""
    rope, band, dim = (30, 28, 12), (235, 230, 110), (65, 63, 28)
    w = World(angle=0.15, lateral=0.04, seed=4)
    nrm = np.array([-w.d[1], w.d[0]])
    det = LineDetector(LineParams(), CAM)
    for k in range(3):
        assert det.update(w.render(np.array([0.02 * k, 0.0]), 0.8, seed=k), 0.8).ok
    pos = np.array([0.06, 0.0])
    one = copy.copy(w)
    one.img = w.img.copy()
    _paint(one, w.p0, -3.0, 3.0, rope)  # the patches dimmed below the seabed's grey but one
    for t in np.arange(-3.0, 3.0, 0.09):
        _paint(one, w.p0, t - 0.015, t + 0.015, dim)
    _paint(one, w.p0, 0.045, 0.075, band)
    plain = copy.copy(w)  # the bands gone but one
    plain.img = w.img.copy()
    _paint(plain, w.p0, -3.0, 3.0, rope)
    _paint(plain, w.p0, 0.045, 0.075, band)
    gone = World(angle=0.15, lateral=1.5, seed=4)  # the line out of view
    for world_, lateral in ((one, 0.22), (gone, 0.22), (gone, -0.2)):
        _paint(world_, w.p0 + lateral * nrm, -0.1, 0.2, rope)
        _paint(world_, w.p0 + lateral * nrm, 0.035, 0.065, band)
    img = one.render(pos, 0.8, seed=5)
    fix = copy.deepcopy(det).update(img, 0.8)
    off, ang = w.truth(pos)
    assert fix.ok and fix.n_centroids == 1
    assert abs(fix.offset_m - off) < 0.004 and np.degrees(abs(fix.angle_rad - ang)) < 0.6
    assert not LineDetector(LineParams(), CAM).update(img, 0.8).ok  # no last fix
    assert not copy.deepcopy(det).update(gone.render(pos, 0.8, seed=5), 0.8).ok
    assert not copy.deepcopy(det).update(plain.render(pos, 0.8, seed=5), 0.8).ok


# --- acceptance on the synthetic scene ----------------------------------------------------

sim = pytest.importorskip("companion.sim")
N_FRAMES = 150


@functools.lru_cache(maxsize=1)
def rendered(name: str) -> tuple[list, list, float, CameraParams]:
    """The first frames of a scenario, their truth and the autopilot's attitude."""
    scene = sim.SyntheticScene(name, seed=0)
    frames = [scene.render(i) for i in range(N_FRAMES)]
    atts = [scene.attitude(truth.t) for _, truth in frames]
    return frames, atts, scene.fps, scene.camera


def run_scene(name: str, use_attitude: bool = True, rate_changes: dict | None = None,
              **line_changes) -> list[tuple]:
    """Line, supervisor and rate over the first frames of a scenario, truth altitude and
    (unless ``use_attitude`` is False) the autopilot's exact attitude and rates."""
    from companion.vision.supervisor import Supervisor, SupervisorParams

    frames, atts, fps, camera = rendered(name)
    cam = CameraModel(camera)
    det = LineDetector(dataclasses.replace(LineParams(), **line_changes), cam)
    rate = LineRateEstimator(dataclasses.replace(RateParams(), **(rate_changes or {})), cam)
    sup = Supervisor(SupervisorParams())
    rows = []
    for (img, truth), att in zip(frames, atts, strict=True):
        att = att if use_attitude else None
        fix = det.update(img, truth.altitude_m, attitude=att)
        verdict = sup.update(img, fix)
        if sup.reacquired:
            rate.reset()
        rates = (att.p, att.q, att.r) if att is not None else None
        r = rate.update(img, fix, truth.altitude_m, 1 / fps, rates=rates) \
            if verdict.pattern_present else None
        rows.append((truth, fix, verdict, r))
    return rows


def line_scores(rows) -> dict[str, float]:
    vis = np.array([t.line_visible for t, *_ in rows])
    ok = np.array([f.ok for _, f, _, _ in rows])
    hit = [(t, f) for t, f, _, _ in rows if t.line_visible and f.ok]
    e_off = np.array([f.offset_m - t.line_offset_m for t, f in hit])
    e_ang = np.array([(f.angle_rad - t.line_angle_rad + np.pi / 2) % np.pi - np.pi / 2
                      for t, f in hit])
    along = []
    for t, _, _, r in rows:
        if r is not None and r.ok and t.line_visible:
            d = np.array([np.cos(t.line_angle_rad), np.sin(t.line_angle_rad)])
            along.append((np.array([r.u, r.v]) @ d, np.array([t.u, t.v]) @ d))
    along = np.array(along).reshape(-1, 2)
    return {
        "reported_visible": float(ok[vis].mean()) if vis.any() else 1.0,
        "reported_hidden": float(ok[~vis].mean()) if (~vis).any() else 0.0,
        "offset_rmse_m": float(np.sqrt(np.mean(e_off**2))),
        "angle_rmse_deg": float(np.degrees(np.sqrt(np.mean(e_ang**2)))),
        "supervisor_agrees": float(np.mean([
            v.image_usable == t.image_usable and v.pattern_present == t.line_visible
            for t, _, v, _ in rows])),
        "rate_ratio": float(along[:, 0].mean() / along[:, 1].mean()),
        "rate_median_rel": float(np.median(np.abs(along[:, 0] / along[:, 1] - 1))),
        "rate_frames": len(along),
    }


@pytest.fixture(scope="module")
def clear_rows():
    return run_scene("clear")


def assert_rate(s: dict[str, float]) -> None:
    """The issue's acceptance: the rate along the line within 5 % of the true speed."""
    assert abs(s["rate_ratio"] - 1) <= 0.05 and s["rate_median_rel"] <= 0.05


def test_scene_clear(clear_rows):
    s = line_scores(clear_rows)
    assert s["reported_visible"] >= 0.98
    assert s["offset_rmse_m"] <= 0.010
    assert s["angle_rmse_deg"] <= 1.0
    assert s["supervisor_agrees"] >= 0.97
    assert s["rate_frames"] >= 0.95 * N_FRAMES
    assert_rate(s)
    assert abs(s["rate_ratio"] - 1) <= 0.02  # 1.010 measured


def test_corrections_compared(clear_rows):
    """Step I: both corrections work; the forgetting factor gives the steadier angle."""
    forgetting = line_scores(clear_rows)
    affine = line_scores(run_scene("clear", correction="affine"))
    raw = line_scores(run_scene("clear", forgetting_factor=0.0))  # no correction
    for s in (forgetting, affine):
        assert s["reported_visible"] >= 0.98
        assert s["offset_rmse_m"] <= 0.006
        assert s["angle_rmse_deg"] <= 0.4
    assert forgetting["angle_rmse_deg"] < raw["angle_rmse_deg"]
    assert affine["angle_rmse_deg"] < raw["angle_rmse_deg"]


@pytest.mark.parametrize("name", ["turbid", "light_change"])
def test_scene_perturbed(name):
    s = line_scores(run_scene(name))
    assert s["reported_visible"] >= 0.90
    assert s["offset_rmse_m"] <= 0.020
    assert s["angle_rmse_deg"] <= 2.0
    assert s["supervisor_agrees"] >= 0.97
    assert_rate(s)


def test_scene_line_loss_and_murk():
    s = line_scores(run_scene("line_loss"))
    # The rope check refuses lines leaving the view (no false reports) and, in exchange,
    # 3 of 80 visible frames where the line just enters it.
    assert s["reported_hidden"] <= 0.01 and s["reported_visible"] >= 0.95
    assert s["offset_rmse_m"] <= 0.010 and s["supervisor_agrees"] >= 0.97
    assert_rate(s)
    s = line_scores(run_scene("murk"))
    assert s["reported_hidden"] <= 0.01 and s["reported_visible"] >= 0.98
    assert s["offset_rmse_m"] <= 0.010 and s["supervisor_agrees"] >= 0.97
    # After the blackout the first match is predicted by phase correlation: without it
    # the periodic line once locked the rate a patch period off.
    assert_rate(s)


def test_scene_caustics():
    """The ridge opening keeps the patches and the rope under the caustic network; rope
    axes, rope support and rope centres keep caustic blobs out of the fit; the rate is
    matched on the illumination-invariant image."""
    s = line_scores(run_scene("caustics"))
    # The rope along the last fix carries the line over frames whose confidence zone
    # keeps fewer than two patches (0.98 without it).
    assert s["reported_visible"] >= 0.99 and s["reported_hidden"] <= 0.01  # 1.0 measured
    assert s["supervisor_agrees"] >= 0.99
    assert s["offset_rmse_m"] <= 0.020 and s["angle_rmse_deg"] <= 2.0
    assert s["rate_frames"] >= 0.8 * N_FRAMES
    assert_rate(s)
    assert abs(s["rate_ratio"] - 1) <= 0.02  # 1.002 measured
    grey = line_scores(run_scene("caustics", rate_changes={"matching_image": "grey"}))
    assert grey["rate_median_rel"] > 2 * s["rate_median_rel"]  # the caustics' drift


def test_scene_wobble_attitude_and_derotation():
    """Roll/pitch +-3 deg, yaw rate up to 16 deg/s: levelled rays, derotated rate."""
    s = line_scores(run_scene("wobble"))
    assert s["reported_visible"] >= 0.98
    assert s["offset_rmse_m"] <= 0.010 and s["angle_rmse_deg"] <= 1.0
    assert_rate(s)
    level = line_scores(run_scene("wobble", use_attitude=False))
    assert level["offset_rmse_m"] > 2 * s["offset_rmse_m"]
    assert level["rate_median_rel"] > 2 * s["rate_median_rel"]


def test_period_match_counts_whole_periods():
    from companion.vision.line_geometry import Line, period_match

    line = Line(np.array([0.0, 0.0]), np.array([0.0, 1.0]))
    on = np.column_stack((np.zeros(5), [0.0, 30.0, 60.0, 120.0, 151.0]))  # one patch missed
    assert period_match(on, line, 30.0, 0.3) == 1.0
    chance = np.column_stack((np.zeros(5), [0.0, 45.0, 63.0, 123.0, 173.0]))
    assert period_match(chance, line, 30.0, 0.3) == 0.25  # only 63 -> 123 (2 periods)


def test_gravel_drift_no_false_lines():
    """Drifting off the line over a gravel bed (dark and pale stones): a line is reported
    in at most 0.5 % of the frames without one in view, and found in >= 97 % where it is
    (97.6 % measured; the misses are frames with the rope at the image's edge)."""
    from companion.bench.run import scenario_config
    from companion.pipeline import Pipeline
    from companion.sim import SyntheticScene
    from companion.types import Frame

    scene = SyntheticScene("gravel_drift", seed=0)
    pipeline = Pipeline(scenario_config(scene))
    visible, reported, offset_err = [], [], []
    for i in range(scene.n_frames):
        image, truth = scene.render(i)
        _, est = pipeline.process(Frame(i, i / scene.fps, image), scene.attitude(i / scene.fps))
        visible.append(truth.line_visible)
        reported.append(est.line_ok)
        if truth.line_visible and est.line_ok:
            offset_err.append(est.line_offset_m - truth.line_offset_m)
    visible, reported = np.array(visible), np.array(reported)
    assert (~visible).sum() > 100 and visible.sum() > 200
    assert reported[~visible].mean() <= 0.005
    assert reported[visible].mean() >= 0.97
    assert np.sqrt(np.mean(np.square(offset_err))) < 0.012  # m; 6.9 mm measured
