"""The tracking image evaluated on windows equals the whole image's, edges included."""

import cv2
import numpy as np
import pytest

from companion.vision.tracking_image import (
    bright_ridge_ratio,
    filter_margin,
    tracking_image,
    tracking_windows,
)


@pytest.mark.parametrize("ridge_px, highpass_px", [(7, 9), (0, 9), (7, 0), (0, 0), (13, 13)])
def test_windows_equal_the_whole_image_also_across_the_edges(ridge_px, highpass_px):
    rng = np.random.default_rng(3)
    image = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    whole = tracking_image(np.ascontiguousarray(image[:, :, 1]), ridge_px, highpass_px)
    side = 30
    corners = np.array([[5, 7], [0, 0], [-12, 40], [140, 100], [150, -20], [60, 90]])
    windows = tracking_windows(image, corners, (side, side), ridge_px, highpass_px)
    assert windows.shape == (len(corners), side, side)
    for (x, y), win in zip(corners, windows, strict=True):
        xa, ya = max(x, 0), max(y, 0)
        xb, yb = min(x + side, 160), min(y + side, 120)
        assert np.array_equal(win[ya - y:yb - y, xa - x:xb - x], whole[ya:yb, xa:xb])
    # A grey source gives the same values as that channel of a colour one, and the grey
    # level taken on the windows equals the frame's.
    grey = tracking_windows(np.ascontiguousarray(image[:, :, 1]), corners, (side, side),
                            ridge_px, highpass_px)
    assert np.array_equal(grey, windows)
    assert np.array_equal(
        tracking_windows(image, corners, (side, side), ridge_px, highpass_px, channel="grey"),
        tracking_windows(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), corners, (side, side),
                         ridge_px, highpass_px))


def test_a_window_reads_only_its_margin():
    assert filter_margin(7, 9) == 3 + 3 + 4
    assert filter_margin(0, 0) == 0
    rng = np.random.default_rng(5)
    image = rng.integers(0, 256, (100, 100), dtype=np.uint8)
    m = filter_margin(7, 9)
    corner = np.array([[40, 30]])
    before = tracking_windows(image, corner, (10, 12), 7, 9)
    other = rng.integers(0, 256, image.shape, dtype=np.uint8)
    other[30 - m:42 + m, 40 - m:50 + m] = image[30 - m:42 + m, 40 - m:50 + m]
    assert np.array_equal(tracking_windows(other, corner, (10, 12), 7, 9), before)


def test_bright_ridge_ratio_tells_caustics_from_texture():
    """Texture has as much fine dark as bright detail; thin bright ridges (caustics) tip it."""
    rng = np.random.default_rng(8)
    tex = cv2.GaussianBlur(rng.normal(110, 25, (120, 160)), (0, 0), 1.0)
    assert 0.85 < bright_ridge_ratio(np.clip(tex, 0, 255).astype(np.uint8)) < 1.15
    yy, xx = np.mgrid[:120, :160]
    folds = 1.0 + 1.5 * np.exp(-((np.sin(2 * np.pi * (xx / 23.0 + 0.2 * np.sin(yy / 9.0)))
                                  / 0.08) ** 2))
    lit = np.clip(tex * folds, 0, 255).astype(np.uint8)
    assert bright_ridge_ratio(lit) > 1.3


def test_a_bright_particle_is_clipped_and_a_plain_texture_kept():
    """A marine-snow particle (Gaussian, sigma 4 px, 60 levels) on a texture of std 4
    is cut to about the texture's median + 2 robust deviations (the particle widens them
    a little); the texture alone, and the same
    texture with a dark mark of the same size (the rope), pass unchanged."""
    from companion.vision.tracking_image import bright_intruder, clip_bright_tail, window_tails

    rng = np.random.default_rng(3)
    texture = (100.0 + 4.0 * rng.standard_normal((3, 40, 40))).astype(np.float32)
    yy, xx = np.mgrid[:40, :40]
    blob = (60.0 * np.exp(-((xx - 20) ** 2 + (yy - 18) ** 2) / 32.0)).astype(np.float32)
    windows = texture.copy()
    windows[1] += blob
    windows[2] -= blob
    assert bright_intruder(window_tails(windows), 1.5).tolist() == [False, True, False]
    out = clip_bright_tail(windows, 2.0, 1.5)
    np.testing.assert_array_equal(out[0], windows[0])
    np.testing.assert_array_equal(out[2], windows[2])
    assert windows[1].max() > 150.0
    assert 100.0 + 4.0 < out[1].max() < 100.0 + 4.0 * 4.0
    assert np.mean(out[1] != windows[1]) < 0.25  # the texture around it is kept
    np.testing.assert_array_equal(clip_bright_tail(windows, 0.0, 1.5), windows)
