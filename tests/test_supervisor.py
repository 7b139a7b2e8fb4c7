"""The histogram supervisor (seed 000 section VI): image usability and pattern presence."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from companion.types import LineFix
from companion.vision.supervisor import (
    Supervisor,
    SupervisorParams,
    roi_stats,
    same_pixels,
    saturated,
)

LINE = LineFix(ok=True, alpha_rad=np.pi / 2, midpoint_px=(320.0, 240.0), n_centroids=5)


def seabed(seed: int = 0, mean: float = 100.0, texture: float = 14.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    grey = mean + texture * rng.standard_normal((120, 160))
    grey = np.kron(grey, np.ones((4, 4)))[:480, :640] + rng.normal(0, 2, (480, 640))
    return np.clip(np.dstack([grey, grey, 0.4 * grey]), 0, 255).astype(np.uint8)


def haze() -> np.ndarray:
    """A murk frame: a uniform veil, slow blotches and sensor noise only."""
    rng = np.random.default_rng(0)
    blotch = np.kron(rng.random((6, 8)), np.ones((80, 80)))
    grey = 120 * (0.95 + 0.1 * cv2.GaussianBlur(blotch, (0, 0), 40))
    grey = grey[..., None] + rng.normal(0, 2.0, (480, 640, 3))
    return np.clip(grey, 0, 255).astype(np.uint8)


def with_rope(img: np.ndarray) -> np.ndarray:
    out = img.copy()
    out[:, 300:340] = (25, 25, 10)
    for y in range(0, 480, 60):
        out[y:y + 25, 300:340] = (235, 235, 100)
    return out


def test_roi_stats_units():
    flat = np.full((20, 20), 100, np.uint8)
    s = roi_stats(flat, 8)
    assert (s.mode, s.rho, s.median, s.sigma) == (100, 1.0, 100.0, 0.0)
    half = np.zeros((20, 20), np.uint8)
    half[:, 10:] = 200
    s = roi_stats(half, 8)
    assert s.rho == 0.5 and s.sigma == pytest.approx(100.0)


def test_pattern_present_only_with_the_rope():
    sup = Supervisor(SupervisorParams())
    v = sup.update(with_rope(seabed(1)), LINE)
    assert v.image_usable and v.pattern_present
    v = sup.update(seabed(2), LINE)  # a false fix on bare seabed
    assert v.image_usable and not v.pattern_present
    v = sup.update(with_rope(seabed(3)), LineFix(ok=False))
    assert v.image_usable and not v.pattern_present


def test_reacquired_after_a_loss():
    sup = Supervisor(SupervisorParams())
    seen = []
    for k, present in enumerate([True, True, False, False, True, True]):
        img = with_rope(seabed(k)) if present else seabed(k)
        sup.update(img, LINE)
        seen.append(sup.reacquired)
    assert seen == [True, False, False, False, True, False]


@pytest.mark.parametrize(
    "image, reason",
    [
        (np.zeros((480, 640), np.uint8), "corrupt"),  # grey, wrong shape
        (np.zeros((480, 640, 3), np.float32), "corrupt"),
        (np.full((480, 640, 3), np.nan, np.float64), "corrupt"),
        (np.full((480, 640, 3), 77, np.uint8), "corrupt"),  # one value
        (None, "corrupt"),
        ((seabed(4) * 0.08).astype(np.uint8), "dark"),
        (np.clip(seabed(5).astype(int) + 200, 0, 255).astype(np.uint8), "bright"),
        (haze(), "murk"),
    ],
)
def test_unusable_images(image, reason):
    v = Supervisor(SupervisorParams()).update(image, LINE)
    assert not v.image_usable and not v.pattern_present
    assert v.reason == reason


def test_frozen_frame():
    sup = Supervisor(SupervisorParams())
    img = with_rope(seabed(7))
    assert sup.update(img, LINE).image_usable
    v = sup.update(img.copy(), LINE)
    assert not v.image_usable and v.reason == "frozen"
    assert sup.update(with_rope(seabed(8)), LINE).pattern_present


def test_stats_on_demand():
    sup = Supervisor(SupervisorParams())
    sup.update(with_rope(seabed(10)), LINE)
    stats = sup.stats
    assert set(stats) == {"centre", "top_left", "top_right", "bottom_left", "bottom_right",
                          "line"}
    # Bare seabed at the corners: one narrow peak; the rope's ROIs: spread (section VI.B).
    corners = [stats[k] for k in ("top_left", "top_right", "bottom_left", "bottom_right")]
    assert all(s.rho > 0.4 and s.sigma < 12.0 for s in corners)
    assert all(s.rho < 0.3 and s.sigma > 40.0 for s in (stats["centre"], stats["line"]))
    sup.update((seabed(11) * 0.08).astype(np.uint8), LINE)  # dark: no statistics
    assert sup.stats == {}


def test_constant_thumbnail_is_not_one_value():
    # 100/102 checkerboard: every 4x4 block averages to 101, yet the frame is not one value.
    img = np.full((480, 640, 3), 100, np.uint8)
    img[(np.indices((480, 640)).sum(axis=0) % 2) == 1] = 102
    assert Supervisor(SupervisorParams()).update(img, LINE).reason == "murk"


def test_same_array_twice_is_frozen():
    sup = Supervisor(SupervisorParams())
    img = with_rope(seabed(12))
    sup.update(img, LINE)
    assert sup.update(img, LINE).reason == "frozen"


def test_image_verdict_first_tests_the_frame_once():
    """The pipeline asks for the image half before the lasers and the line: the frame is
    tested once (not reported frozen by its own second look), the next frame afresh."""
    sup = Supervisor(SupervisorParams())
    img = with_rope(seabed(13))
    assert sup.image_verdict(img) is None
    v = sup.update(img, LINE)
    assert v.image_usable and v.pattern_present and sup.reacquired
    assert sup.image_verdict(img).reason == "frozen"  # the same array handed again
    assert sup.update(img, LINE).reason == "frozen" and not sup.reacquired
    murk = Supervisor(SupervisorParams())
    haze = np.full((480, 640, 3), 100, np.uint8)
    haze[(np.indices((480, 640)).sum(axis=0) % 2) == 1] = 102
    first = murk.image_verdict(haze)
    assert first.reason == "murk" and murk.update(haze, LINE) == first


def test_dim_image_with_texture_is_usable_noise_alone_is_not():
    """Brightness alone refuses nothing above ``dark_mean``: a seabed at mean grey ~20 keeps
    its texture above the noise and is usable; the same level with noise only is murk."""
    sup = Supervisor(SupervisorParams())
    dim = (seabed(14).astype(np.float32) * 0.22).astype(np.uint8)
    assert 15 <= cv2.cvtColor(dim, cv2.COLOR_BGR2GRAY).mean() <= 25
    assert sup.update(with_rope(seabed(15)) // 5, LINE).pattern_present
    assert sup.update(dim, LINE).image_usable
    rng = np.random.default_rng(16)
    flat = np.clip(22 + rng.normal(0, 1.5, (480, 640, 3)), 0, 255).astype(np.uint8)
    v = Supervisor(SupervisorParams()).update(flat, LINE)
    assert not v.image_usable and v.reason == "murk"


def test_lamp_dimmed_scene_keeps_speed_altitude_and_line():
    """The ``lamp_dimmed`` scene (the lamp at 0.27 then 0.16 of its light, mean grey ~25
    and ~16): speed, altitude and line stay on with their accuracy; the blackout is refused."""
    from companion.bench.run import scenario_config
    from companion.pipeline import Pipeline
    from companion.sim import SyntheticScene
    from companion.types import Frame

    scene = SyntheticScene("lamp_dimmed", seed=0)
    pipeline = Pipeline(scenario_config(scene))
    rows = []
    for i in range(0, 272):
        image, truth = scene.render(i)
        m, est = pipeline.process(Frame(i, i / scene.fps, image), scene.attitude(i / scene.fps))
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).mean()
        rows.append((i, grey, truth, m.verdict, est))
    dimmed = [r for r in rows if 65 <= r[0] < 210]  # after the first dimming settles
    assert max(r[1] for r in dimmed) < 30 and min(r[1] for r in dimmed) > 12
    for key in ("speed_ok", "altitude_ok", "line_ok"):
        assert np.mean([getattr(r[4], key) for r in dimmed]) >= 0.98, key
    err = [np.hypot(e.u - t.u, e.v - t.v) for _, _, t, _, e in dimmed if e.speed_ok]
    assert np.sqrt(np.mean(np.square(err))) < 0.004  # m/s; 1.4 mm/s measured
    alt = [e.altitude_m - t.altitude_m for _, _, t, _, e in dimmed if e.altitude_ok]
    assert np.sqrt(np.mean(np.square(alt))) < 0.002
    off = [e.line_offset_m - t.line_offset_m for _, _, t, _, e in dimmed if e.line_ok]
    assert np.sqrt(np.mean(np.square(off))) < 0.006
    black = [r for r in rows if 255 <= r[0] < 270]
    assert all(not r[3].image_usable and r[3].reason == "dark" for r in black)
    assert not any(r[4].speed_ok or r[4].altitude_ok or r[4].line_ok for r in black)


def test_frozen_and_saturation_shortcuts_decide_as_the_plain_tests():
    """One-pass equality is np.array_equal; the saturation count skipped on a mean that
    rules it out decides as the count."""
    rng = np.random.default_rng(3)
    a = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    b = a.copy()
    assert same_pixels(a, b)
    b[77, 5, 2] ^= 1
    assert not same_pixels(a, b) and not same_pixels(a, a[:, :80])
    for frac in (0.05, 0.3, 0.5, 0.9):
        for share in (0.0, 0.04, 0.06, 0.29, 0.31, 0.49, 0.51, 0.89, 0.91, 1.0):
            grey = rng.integers(0, 200, (120, 160), dtype=np.uint8)
            grey.ravel()[: int(share * grey.size)] = 255
            plain = np.count_nonzero(grey == 255) > frac * grey.size
            assert saturated(grey, cv2.mean(grey)[0], frac) == plain
