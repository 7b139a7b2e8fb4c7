"""The tokens on a computer that keeps up with a fraction of the frames (issue 34), and the
windows' tails read from level counts equal to the sort's, their green gathered from the
image's plane equal to the edge-replicated image's."""

import numpy as np
import pytest

from companion.bench.run import scenario_config
from companion.pipeline import Pipeline
from companion.sim import SyntheticScene
from companion.types import Frame
from companion.vision.tracking_image import (
    bright_intruder,
    channel_windows,
    clip_bright_tail,
    log_levels,
    window_tails,
)


@pytest.mark.parametrize("low, high", [(0, 256), (90, 110), (200, 256)])
def test_tails_and_clipping_from_level_counts_equal_the_sorts(low, high):
    rng = np.random.default_rng(low)
    levels = rng.integers(low, high, (12, 40, 40)).astype(np.uint8)
    levels[3, :6] = 255  # a bright intruder
    levels[5, 10:14, 10:30] = 255
    windows = log_levels(levels)
    tails = window_tails(windows)
    np.testing.assert_array_equal(window_tails(windows, levels), tails)
    for asymmetry in (1.0, 1.5):
        np.testing.assert_array_equal(
            clip_bright_tail(windows, 2.0, asymmetry, None, levels),
            clip_bright_tail(windows, 2.0, asymmetry))
    if (low, high) == (90, 110):  # a narrow texture: the intruders are told and clipped
        assert bright_intruder(tails, 1.5)[[3, 5]].all()


def test_windows_gathered_from_the_green_plane_equal_the_edge_replicated_image():
    rng = np.random.default_rng(2)
    image = rng.integers(0, 256, (48, 64, 3)).astype(np.uint8)
    corners = np.array([[5, 7], [0, 0], [-6, 3], [50, 40], [-30, -30], [24, 8]])
    pad = 40
    green = np.pad(image[:, :, 1], pad, mode="edge")
    for channel in ("green", "grey"):
        got = channel_windows(image, corners, (20, 16), channel)
        if channel == "green":
            want = [green[y + pad:y + pad + 16, x + pad:x + pad + 20] for x, y in corners]
            want[4] = np.zeros((16, 20), np.uint8)  # wholly outside
            np.testing.assert_array_equal(got, np.stack(want))
        else:
            assert got.shape == (6, 16, 20)


def _fused(step: int, frames: int = 150) -> tuple[float, float]:
    """Availability and RMSE (mm/s) of the fused velocity on `clear`, every step-th frame
    processed (a busy computer: a 30 frames/s camera, 30 / step processed) with the
    budget mode's 16 tokens and the line template's velocity shed."""
    scene = SyntheticScene("clear", seed=0)
    config = scenario_config(scene)
    config = config.replace("tokens", max_tokens=16,
                            spawn_interval=2 * config.tokens.spawn_interval)
    pipeline = Pipeline(config)
    pipeline.sensor.shed_rate = True
    ok, err = [], []
    for i in range(0, frames, step):
        image, truth = scene.render(i)
        _, est = pipeline.process(Frame(i, i / scene.fps, image), scene.attitude(i / scene.fps))
        ok.append(est.speed_ok)
        if est.speed_ok and i > 15:
            err.append(np.hypot(est.u - truth.u, est.v - truth.v))
    return float(np.mean(ok)), 1e3 * float(np.sqrt(np.mean(np.square(err))))


def test_a_fifth_of_the_frames_keeps_the_velocity():
    """6 frames/s of a 30 frames/s camera: ~70 px between processed frames. The search
    around each token's prediction grows with the interval; with the fixed 4 px it lost
    most tokens every frame (availability 0.57, 8.9 mm/s; at 4.3 frames/s 0.36 and 75
    mm/s)."""
    avail, rmse = _fused(5)
    assert avail >= 0.9, avail
    assert rmse <= 3.0, rmse
    avail, rmse = _fused(7)
    # 22 frames processed, two restarts (the start, one lost track): each sends from its
    # third pair ([fusion] restart_frames; 0.86 when the first pair went out unchecked)
    assert avail >= 0.6, avail
    assert rmse <= 6.0, rmse
