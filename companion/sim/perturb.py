"""Image-formation stages after the geometry: light, water, blur, spots, sensor, murk.

All stages work on float32 BGR images in digital numbers (0-255 scale, linear) except the
final :func:`sensor`, which adds noise, quantises and applies the camera gamma.
"""

from __future__ import annotations

import cv2
import numpy as np

# Seawater: per-channel (B, G, R) transmission at the reference round trip 2 x 0.8 m and
# attenuation per metre of extra path; red is strongly absorbed.
WATER_TINT_BGR = np.array([0.95, 1.0, 0.3], np.float32)
WATER_ATTENUATION_BGR = np.array([0.04, 0.07, 0.35], np.float32)
LASER_BGR = np.array([40.0, 60.0, 185.0], np.float32)  # spot peak added at 1 m, DN
LASER_DOT_M = 0.0025  # laser dot radius (Gaussian sigma) on the seabed


def water_tint(altitude_m: float) -> np.ndarray:
    """Per-channel transmission for the light path lamp -> seabed -> camera (2 h)."""
    return WATER_TINT_BGR * np.exp(-WATER_ATTENUATION_BGR * (2.0 * altitude_m - 1.6))


def illumination(
    shape: tuple[int, int], centre_px: tuple[float, float], strength: float, sigma_px: float,
    scale_bgr: np.ndarray,
) -> np.ndarray:
    """Fall-off of the vehicle's lights around ``centre_px`` times ``scale_bgr``, HxWx3.

    ``1 - strength * (1 - exp(-r^2 / 2 sigma^2))``; computed on a 1/8 grid and enlarged
    (the field is smooth).
    """
    h, w = shape
    s = 8
    ys = (np.arange(0, h + s, s, dtype=np.float32) - centre_px[1])[:, None]
    xs = (np.arange(0, w + s, s, dtype=np.float32) - centre_px[0])[None, :]
    small = 1.0 - strength * (1.0 - np.exp(-(xs * xs + ys * ys) / (2.0 * sigma_px**2)))
    small = small[..., None] * np.asarray(scale_bgr, np.float32)
    big = cv2.resize(small.astype(np.float32), (xs.shape[1] * s, ys.shape[0] * s),
                     interpolation=cv2.INTER_LINEAR)
    return big[s // 2 : s // 2 + h, s // 2 : s // 2 + w]


def hotspots(shape: tuple[int, int], centres_px: list[tuple[float, float]], gain: float,
             sigma_px: float, scale_bgr: np.ndarray) -> np.ndarray:
    """Light added by the lamps' hotspots, HxWx3: ``gain * exp(-r^2 / 2 sigma^2)`` around
    each centre times ``scale_bgr``; on a 1/8 grid and enlarged, like :func:`illumination`."""
    h, w = shape
    s = 8
    ys = np.arange(0, h + s, s, dtype=np.float32)[:, None]
    xs = np.arange(0, w + s, s, dtype=np.float32)[None, :]
    small = np.zeros((ys.shape[0], xs.shape[1]), np.float32)
    for cx, cy in centres_px:
        small += np.exp(-((xs - cx) ** 2 + (ys - cy) ** 2) / (2.0 * sigma_px**2))
    small = (gain * small)[..., None] * np.asarray(scale_bgr, np.float32)
    big = cv2.resize(small.astype(np.float32), (xs.shape[1] * s, ys.shape[0] * s),
                     interpolation=cv2.INTER_LINEAR)
    return big[s // 2 : s // 2 + h, s // 2 : s // 2 + w]


def add_spots(img: np.ndarray, centres_px: np.ndarray, sigmas_px: np.ndarray,
              amplitude_bgr: np.ndarray) -> None:
    """Add Gaussian laser spots (peak ``amplitude_bgr``) at sub-pixel centres, in place."""
    h, w = img.shape[:2]
    for (x, y), s in zip(centres_px, sigmas_px, strict=True):
        if not (np.isfinite(x) and np.isfinite(y)):
            continue
        rad = int(np.ceil(4 * s))
        x0, x1 = max(int(x) - rad, 0), min(int(x) + rad + 2, w)
        y0, y1 = max(int(y) - rad, 0), min(int(y) + rad + 2, h)
        if x0 >= x1 or y0 >= y1:
            continue
        gx = np.exp(-((np.arange(x0, x1) - x) ** 2) / (2 * s * s)).astype(np.float32)
        gy = np.exp(-((np.arange(y0, y1) - y) ** 2) / (2 * s * s)).astype(np.float32)
        img[y0:y1, x0:x1] += (gy[:, None] * gx[None, :])[..., None] * amplitude_bgr


def motion_blur(img: np.ndarray, displacement_px: np.ndarray) -> np.ndarray:
    """Blur along the image motion during the exposure (a line kernel).

    The line is points every quarter pixel, symmetric about the kernel's centre, each
    spread bilinearly over its four pixels: the kernel's centroid is its centre exactly,
    so the blur moves no content (an anti-aliased ``cv2.line`` kernel's centroid jumped
    by up to 0.43 px as the motion changed, against the ground truth).
    """
    d = np.asarray(displacement_px, float)
    length = float(np.hypot(*d))
    if length < 0.5:
        return img
    k = 2 * int(np.ceil(length / 2)) + 1
    c = (k - 1) / 2.0
    s = np.linspace(-0.5, 0.5, 2 * int(np.ceil(2 * length)) + 1)
    x, y = c + s * d[0], c + s * d[1]
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    kernel = np.zeros((k + 1, k + 1), np.float64)
    for dx, dy, w in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)),
                      (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        np.add.at(kernel, (y0 + dy, x0 + dx), w)
    kernel = kernel[:k, :k].astype(np.float32)
    kernel /= kernel.sum()
    return cv2.filter2D(img, -1, kernel, borderType=cv2.BORDER_REFLECT)


def sensor(img: np.ndarray, rng: np.random.Generator, sigma: float, gamma: float) -> np.ndarray:
    """Signal-dependent noise, quantisation, camera gamma; returns BGR uint8.

    Uniform noise (from random bytes: fast) with std ``sigma * (0.5 + I / 256)``, i.e.
    ``sigma`` at mid-grey, growing with the signal like shot noise.
    """
    if sigma > 0:
        b = np.frombuffer(rng.bytes(img.size), np.uint8).reshape(img.shape)
        k = sigma / 73.9  # std of uniform bytes
        shot = cv2.multiply(img, b, scale=k / 256, dtype=cv2.CV_32F)
        img = cv2.addWeighted(img, 1.0 - 127.5 * k / 256, shot, 1.0, -63.75 * k)
        img = cv2.addWeighted(img, 1.0, b, 0.5 * k, 0.0, dtype=cv2.CV_32F)
    out = cv2.convertScaleAbs(cv2.max(img, 0.0))
    if gamma != 1.0:
        lut = (255.0 * (np.arange(256) / 255.0) ** gamma).round().astype(np.uint8)
        out = cv2.LUT(out, lut)
    return out


class NoiseBank:
    """:func:`sensor`'s noise (``gamma`` 1) drawn once, each frame's taken from it at a
    random offset: two passes over the image and no random numbers per frame.

    ``sensor``'s ``img (1 - 127.5 k/256) + img b k/256 - 63.75 k + 0.5 k b`` (``b`` uniform
    bytes, ``k = sigma / 73.9``) is ``img (1 + n/256) + n/2`` with ``n = k (b - 127.5)``:
    the bank holds ``1 + n/256`` and ``n/2`` for twice a frame's values; a frame's noise
    is the ``size`` values from a random flat offset (another frame's shifted by a random
    number of rows, columns and channels: no pattern moving with the image).
    """

    def __init__(self, shape: tuple[int, ...], sigma: float, seed: int) -> None:
        self.shape = tuple(shape)
        self.size = int(np.prod(shape))
        b = np.random.default_rng([seed, 11]).integers(0, 256, 2 * self.size, np.uint8)
        n = (np.float32(sigma / 73.9) * (b.astype(np.float32) - np.float32(127.5)))
        self._gain = 1.0 + n / np.float32(256.0)
        self._offset = 0.5 * n

    def sensor(self, img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """``img`` (float32, overwritten) with noise, quantised to BGR uint8."""
        o = int(rng.integers(0, self.size + 1))
        gain = self._gain[o : o + self.size].reshape(self.shape)
        cv2.multiply(img, gain, dst=img)
        return cv2.add(img, self._offset[o : o + self.size].reshape(self.shape),
                       dtype=cv2.CV_8U)


def murk_image(kind: str, shape: tuple[int, int], rng: np.random.Generator,
               haze_bgr: tuple[float, float, float]) -> np.ndarray:
    """A frame with nothing usable: near-uniform haze, blackout or whiteout, BGR uint8."""
    h, w = shape
    blotch = cv2.resize(rng.random((6, 8), dtype=np.float32), (w, h),
                        interpolation=cv2.INTER_CUBIC)[..., None]
    if kind == "haze":
        img = np.asarray(haze_bgr, np.float32) * (0.9 + 0.2 * blotch)
        sigma = 2.0
    elif kind == "black":
        img = np.full((h, w, 3), 3.0, np.float32) + 2.0 * blotch
        sigma = 1.5
    elif kind == "white":
        img = np.full((h, w, 3), 248.0, np.float32) + 6.0 * blotch
        sigma = 1.5
    else:
        raise ValueError(f"unknown murk kind {kind!r}")
    return sensor(np.ascontiguousarray(img, np.float32), rng, sigma, 1.0)


def marine_snow(img: np.ndarray, index: int, seed: int, count: int,
                drift_px: tuple[float, float]) -> None:
    """Add ``count`` bright, out-of-focus particles, in place (float32 BGR).

    Each particle has a fixed random start, size (Gaussian sigma 1.5-6 px) and
    brightness (40-160 DN) and drifts by ``drift_px`` (times its own 0.5-1.5 speed factor)
    per frame, wrapping around the image: it moves unlike the seabed, as suspended matter
    near the camera does.
    """
    if count <= 0:
        return
    h, w = img.shape[:2]
    rng = np.random.default_rng([seed, 7])
    start = rng.random((count, 2)) * (w, h)
    speed = rng.uniform(0.5, 1.5, count)[:, None]
    sigma = rng.uniform(1.5, 6.0, count)
    peak = rng.uniform(40.0, 160.0, count).astype(np.float32)
    pos = (start + index * speed * np.asarray(drift_px)) % (w, h)
    for (x, y), s, a in zip(pos, sigma, peak, strict=True):
        add_spots(img, np.array([[x, y]]), np.array([s]), np.full(3, a, np.float32))


def jpeg(img: np.ndarray, quality: int) -> np.ndarray:
    """The uint8 BGR frame through a JPEG encoder and decoder at ``quality`` (1-100)."""
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR) if ok else img
