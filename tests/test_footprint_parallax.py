"""The footprint's mean bed from the image's parallax (issue 32): a plateau inside the
lasers' square that no spot touches, seen by its flow alone; the fast run over rocks."""

from __future__ import annotations

import cv2
import numpy as np

from companion.vision.camera import CameraModel, CameraParams
from companion.vision.footprint_parallax import SPOT_MASK_PX, FootprintParallax

DEPTH = 0.8  # m, the laser plane (level)
STEP = 0.032  # m, the camera's translation along x between the frames


def frames(plateau_m: float, box: tuple[int, int, int, int]) -> tuple[np.ndarray, ...]:
    """A textured level bed at ``DEPTH`` seen before and after the camera moved ``STEP``
    along x (the image moves by ``f STEP / Z``: 24 px), with a plateau ``plateau_m`` high
    over the pixel box ``(x0, y0, x1, y1)`` of the second frame (it moves by more)."""
    rng = np.random.default_rng(5)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (480, 640)).astype(np.float32), (0, 0), 2)
    texture = cv2.normalize(texture, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    cur = cv2.cvtColor(texture, cv2.COLOR_GRAY2BGR)
    prev = np.roll(cur, round(600 * STEP / DEPTH), axis=1)  # prev[u + D] = cur[u]
    x0, y0, x1, y1 = box
    near = round(600 * STEP / (DEPTH - plateau_m))
    prev[y0:y1, x0 + near:x1 + near] = cur[y0:y1, x0:x1]
    return prev, cur


def parallax_shift(plateau_m: float, box, step: float = STEP):
    camera = CameraModel(CameraParams())
    half = 600 * 0.07 / DEPTH
    spots = tuple((320 + sx * half, 240 + sy * half) for sx, sy in
                  ((-1, -1), (1, -1), (1, 1), (-1, 1)))
    motion = (np.eye(3), np.array((step, 0.0, 0.0)))
    fp = FootprintParallax(camera, min_flow_px=15.0)
    prev, cur = frames(plateau_m, box)
    at = (0.0, 0.0, DEPTH), np.eye(3), np.full(4, DEPTH)  # the plane, level, the spots' depths
    assert fp.update(prev, spots, motion, *at) is None  # no pair yet
    return fp.update(cur, spots, motion, *at), spots


def test_a_plateau_inside_the_footprint_raises_its_mean():
    """A 3.2 cm plateau over a 50 px square in the middle of the ~105 px footprint, where
    no spot is: the footprint's mean bed is raised by the plateau's height times its share
    of the footprint's (unmasked) area, 7 mm; a flat bed is not shifted."""
    box = (295, 215, 345, 265)
    got, spots = parallax_shift(0.032, box)
    mask = np.zeros((480, 640), np.uint8)
    cv2.fillConvexPoly(mask, np.round(np.array(spots)).astype(np.int32), 1)
    for p in np.round(spots).astype(int).tolist():
        cv2.circle(mask, p, SPOT_MASK_PX, 0, -1)
    share = mask[215:265, 295:345].sum() / mask.sum()
    expected = -0.032 * share
    assert got is not None and got.flow_px == 24.0
    assert abs(got.shift_m - expected) < 0.15 * abs(expected)  # -8.2 mm: the edges smear
    flat, _ = parallax_shift(0.0, box)
    assert abs(flat.shift_m) < 0.0005


def test_too_little_flow_gives_none():
    """Below ``min_flow_px`` of translation the relief's share of the flow is the flow's
    own error: nothing is measured (0.3 m/s at 30 frames/s from 0.8 m: 7.5 px)."""
    got, _ = parallax_shift(0.032, (295, 215, 345, 265), step=0.01)
    assert got is None


def test_the_fast_run_over_rocks_holds_the_footprints_mean():
    """relief_fast_rocks' first 120 frames through the pipeline (1 m/s over boulders, ~27
    px of flow a frame): the fused altitude within 4 mm RMS of the footprint's mean (3.0 mm;
    5.1 with the swept edges alone, ``footprint_parallax_weight`` 0), no frame-to-frame
    jump of its error above 2 cm."""
    from companion.bench.report import metrics
    from companion.bench.run import run_scenario

    run = run_scenario("relief_fast_rocks", 120)
    assert metrics(run).altitude_rmse <= 0.004
    err = run.array("ours", "altitude_m") - run.array("truth", "altitude_m")
    ok = run.array("ours", "altitude_ok").astype(bool)
    assert np.abs(np.diff(err[ok])).max() <= 0.02
