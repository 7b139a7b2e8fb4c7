"""The correlation climb finds OpenCV's TM_CCOEFF_NORMED peak near the prediction."""

import cv2
import numpy as np

from companion.vision import correlation


def _textures(rng, n, side):
    noise = rng.normal(0, 20, (side, n * side)).astype(np.float32)
    return cv2.GaussianBlur(noise, (0, 0), 1.5).reshape(side, n, side).transpose(1, 0, 2)


def test_climb_matches_exhaustive_matchtemplate_near_the_prediction():
    rng = np.random.default_rng(0)
    n, t, side = 30, 32, 40  # 9 x 9 placements, the prediction at (4, 4)
    windows = np.ascontiguousarray(_textures(rng, n, side))
    true = rng.integers(1, 8, (n, 2))  # the patch the template was cut from, (x, y)
    templates = np.stack([w[y:y + t, x:x + t] for w, (x, y) in zip(windows, true, strict=True)])
    templates = templates * 1.7 + 30 + rng.normal(0, 2, templates.shape).astype(np.float32)
    lo, hi = np.zeros((n, 2), int), np.full((n, 2), side - t)
    outcome, peak, hood, cut = correlation.track(windows, templates, lo, hi, 0.75, 1.0)
    assert np.all(outcome == correlation.FOUND)
    for k in range(n):
        ref = cv2.matchTemplate(windows[k], templates[k], cv2.TM_CCOEFF_NORMED)
        my, mx = np.unravel_index(ref.argmax(), ref.shape)
        assert (peak[k] == (mx, my)).all() and (peak[k] == true[k]).all()
        assert np.allclose(hood[k], ref[my - 1:my + 2, mx - 1:mx + 2], atol=1e-5)
        assert np.array_equal(cut[k], windows[k, my:my + t, mx:mx + t])


def test_climb_outcomes_border_weak_flat_and_image_bounds():
    rng = np.random.default_rng(1)
    t, side = 32, 40
    windows = np.ascontiguousarray(_textures(rng, 4, side))
    templates = np.stack([windows[0, 0:t, 8:8 + t],  # peak on the search border
                          rng.normal(0, 20, (t, t)).astype(np.float32),  # nothing matches
                          windows[2, 4:4 + t, 4:4 + t],
                          windows[3, 4:4 + t, 4:4 + t]])
    windows[2, 4:4 + t, 4:4 + t] = templates[2] * 0.02 + 7  # matches, but nearly flat
    lo, hi = np.zeros((4, 2), int), np.full((4, 2), side - t)
    hi[3] = (4, 8)  # the image ends at x placement 4: the peak is on its border
    outcome, *_ = correlation.track(windows, templates, lo, hi, 0.75, 1.0)
    assert list(outcome) == [correlation.BORDER, correlation.WEAK, correlation.FLAT,
                             correlation.BORDER]
