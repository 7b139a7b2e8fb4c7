"""The frame's area-averaged levels: the values of one area resize, computed once."""

import cv2
import numpy as np

from companion.vision.pyramid import downscale


def test_levels_match_one_area_resize_and_are_kept_for_the_frame():
    rng = np.random.default_rng(2)
    img = cv2.GaussianBlur(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), (0, 0), 1.5)
    direct = cv2.resize(img, (160, 120), interpolation=cv2.INTER_AREA).astype(int)
    quarter = downscale(img, 4)
    assert quarter.shape == (120, 160, 3) and np.abs(quarter - direct).max() <= 1
    half = downscale(img, 2)
    assert np.array_equal(half, cv2.resize(img, (320, 240), interpolation=cv2.INTER_AREA))
    assert downscale(img, 4) is quarter and downscale(img, 2) is half  # computed once
    other = img.copy()  # another frame, even with the same pixels, is computed afresh
    assert downscale(other, 4) is not quarter and np.array_equal(downscale(other, 4), quarter)
    assert downscale(img, 1) is img


def test_odd_factor_is_one_area_resize_of_the_cropped_image():
    img = np.arange(7 * 10, dtype=np.uint8).reshape(7, 10)
    out = downscale(img, 3)
    assert out.shape == (2, 3)
    assert out[0, 0] == round(img[:3, :3].mean())
