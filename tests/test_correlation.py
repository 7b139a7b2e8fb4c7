"""The correlation climb finds OpenCV's TM_CCOEFF_NORMED peak near the prediction."""

import cv2
import numpy as np

from companion.vision import correlation
from companion.vision.interest_areas import parabolic_peaks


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


def _fourier_shift(img, d):
    """``img`` moved by ``d = (dx, dy)`` pixels, exactly for a periodic band-limited image."""
    ky = np.fft.fftfreq(img.shape[0])[:, None]
    kx = np.fft.fftfreq(img.shape[1])[None, :]
    phase = np.exp(-2j * np.pi * (kx * d[0] + ky * d[1]))
    return np.real(np.fft.ifft2(np.fft.fft2(img) * phase)).astype(np.float32)


T_SIDE, RADIUS = 32, 4  # template side and search radius of the refinement tests
_AT = [(x, y) for y in range(40, 200, 40) for x in range(40, 200, 40)]


def _bed_and_templates(rng, low, span):
    """A blurred-noise seabed of grey levels [low, low + span] and 16 templates cut from it."""
    bed = cv2.GaussianBlur(rng.normal(0, 1, (256, 256)).astype(np.float32), (0, 0), 1.5)
    bed = (bed - bed.min()) / (bed.max() - bed.min()) * span + low
    t = T_SIDE
    return bed, np.stack([bed[y:y + t, x:x + t] for x, y in _AT])


def _windows(bed, d):
    """The search windows around each template's place after the bed moved by ``d``."""
    moved, t, r = _fourier_shift(bed, d), T_SIDE, RADIUS
    return np.stack([moved[y - r:y + t + r, x - r:x + t + r] for x, y in _AT])


def test_gauss_newton_removes_the_parabola_s_shared_sub_pixel_bias():
    bed, templates = _bed_and_templates(np.random.default_rng(1), 20, 200)
    r, n = RADIUS, len(_AT)
    lo, hi = np.zeros((n, 2), int), np.full((n, 2), 2 * r)
    parabola_bias, refined_bias = [], []
    for f in (0.0, 0.25, 0.5, 0.75):
        d = np.array([f, 0.4 - f / 2])
        windows = _windows(bed, d)
        outcome, peak, hood, _ = correlation.track(windows, templates, lo, hi, 0.75, 1.0)
        assert np.all(outcome == correlation.FOUND)
        start = peak + parabolic_peaks(hood)
        refined = correlation.refine(windows, templates, start, 2)
        # The bias all tokens share, pixels: the parabola's does not average out.
        parabola_bias.append(np.abs((start - r - d).mean(axis=0)).max())
        refined_bias.append(np.abs((refined - r - d).mean(axis=0)).max())
        assert np.abs(refined - r - d).max() < 0.03
    assert max(parabola_bias) > 0.03
    assert max(refined_bias) < 0.015


def test_gauss_newton_drops_a_snow_particle_s_pixels():
    rng = np.random.default_rng(1)
    bed, templates = _bed_and_templates(rng, 80, 60)
    t, r, n = T_SIDE, RADIUS, len(_AT)
    lo, hi = np.zeros((n, 2), int), np.full((n, 2), 2 * r)
    d = np.array([0.3, -0.2])
    windows = _windows(bed, d)
    # One out-of-focus particle (peak 50 grey levels, sigma 3 px) in each window.
    yy, xx = np.mgrid[0:t + 2 * r, 0:t + 2 * r]
    c = rng.uniform(r + 6, t + r - 6, (n, 2))
    windows = windows + 50 * np.exp(-((xx - c[:, 0, None, None]) ** 2
                                      + (yy - c[:, 1, None, None]) ** 2) / 18.0)
    outcome, peak, hood, _ = correlation.track(windows, templates, lo, hi, 0.5, 1.0)
    found = outcome == correlation.FOUND
    assert found.sum() >= 12
    start = (peak + parabolic_peaks(hood))[found]
    refined = correlation.refine(windows[found], templates[found], start, 2)
    rms = [np.sqrt(np.mean((p - r - d) ** 2)) for p in (start, refined)]
    # Tukey's weights: 0.71 of the parabola's error (Huber's, bounding the pull: 0.79).
    assert rms[1] < 0.75 * rms[0]
