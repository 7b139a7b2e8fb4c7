"""Histogram supervisor of image quality and pattern presence (seed 000, section VI).

Section VI.B per region of interest: the grey-level histogram's mode, the density rho
around it, the median and sigma; the pattern is visible when ``sigma > sigma_min`` and
``rho < rho_max`` (a bare seabed has a narrow one-peaked histogram, the black rope with
white patches spreads it). The paper's "95 % and 30 units" are not defined, so sigma is in
grey levels and rho the fraction of pixels within ``mode_halfwidth`` of the mode. Verdicts:
``image_usable`` (not corrupt, frozen, bright, below a hard dark floor, or murk: fine
detail at most ``detail_snr`` times what the frame's own noise gives — Immerkær's estimate —
so a dim lamp that still shows texture keeps the sensor on) and ``pattern_present`` (usable,
a line fix, the ROI passes the rule, whose limits scale with a mean grey below 50). The
first verdict with the pattern after a loss sets :attr:`Supervisor.reacquired` and the
caller resets the line and rate estimators (§VI).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from companion.params import param
from companion.types import LineFix, SupervisorVerdict
from companion.vision.keyframe_refresh import RefreshDetector
from companion.vision.pyramid import downscale

SCALE = 0.25  # the statistics run on a quarter-resolution grey image
MEAN_REFERENCE = 50.0  # mean grey level below which sigma_min is scaled
CORNERS = ("centre", "top_left", "top_right", "bottom_left", "bottom_right")


@dataclass(frozen=True)
class SupervisorParams:
    roi_px: int = param(
        96, "side of the square ROIs at the image corners and centre, full-resolution "
        "pixels", lo=16, hi=2048,
    )
    line_roi_px: int = param(
        128, "side of the square ROI centred on the estimated line's midpoint, "
        "full-resolution pixels", lo=16, hi=2048,
    )
    mode_halfwidth: int = param(
        8, "half-width of the band around the histogram maximum over which rho is "
        "counted, grey levels (scaled like sigma_min in a darker image)", lo=1, hi=64,
    )
    sigma_min: float = param(
        12.0, "pattern rule: smallest grey-level standard deviation in the line ROI of an "
        "image of mean grey level 50 or more; a darker image's limit is scaled by its "
        "mean / 50 (a dimmed lamp scales every contrast), never below the detail's "
        "noise limit", lo=0.0, hi=128.0,
    )
    rho_max: float = param(
        0.8, "pattern rule: largest fraction of line-ROI pixels near the histogram maximum",
        lo=0.0, hi=1.0,
    )
    detail_snr: float = param(
        3.0, "an image is murk (or dark) when the RMS of its detail (quarter-resolution "
        "grey minus its 5x5 box mean) is at most this many times the noise expected in "
        "it (the frame's own sensor noise averaged 4x4, and quantisation)",
        lo=0.0, hi=100.0,
    )
    dark_mean: float = param(
        12.0, "an image whose mean grey level is below this is dark whatever it holds (the "
        "scene spans a few quantisation steps); above it only the detail decides",
        lo=0.0, hi=255.0,
    )
    bright_mean: float = param(
        235.0, "an image whose mean grey level is above this is bright", lo=0.0, hi=255.0
    )
    saturated_fraction: float = param(
        0.5, "an image with more than this fraction of pixels at 255 is bright",
        lo=0.0, hi=1.0,
    )
    refresh_jump: float = param(
        1.15, "an H.264 keyframe is a frame whose sharpness rose by this factor over the "
        "frame before and fell back by half as much in the next, the brightness steady; "
        "the frames it starves are not fused (0 = off)", lo=0.0, hi=10.0,
    )
    refresh_settle_frames: int = param(
        2, "frames after such a keyframe whose motion and laser spots are not fused",
        lo=0, hi=100,
    )


@dataclass(frozen=True)
class RoiStats:
    """Section VI.B steps 2-5 on one ROI (grey levels; rho a fraction)."""

    mode: int
    rho: float
    median: float
    sigma: float


def roi_stats(grey: np.ndarray, halfwidth: int) -> RoiStats:
    """Histogram, its maximum, the density rho around it, the median and sigma."""
    hist = cv2.calcHist([grey], [0], None, [256], [0, 256]).ravel()
    cum = np.cumsum(hist)
    n = float(cum[-1])
    mode = int(np.argmax(hist))
    below = float(cum[mode - halfwidth - 1]) if mode > halfwidth else 0.0
    rho = (float(cum[min(255, mode + halfwidth)]) - below) / n
    median = float(np.searchsorted(cum, 0.5 * n))
    sigma = float(cv2.meanStdDev(grey)[1][0, 0])
    return RoiStats(mode, rho, median, sigma)


def detail_rms(grey: np.ndarray) -> float:
    """RMS of the grey image minus its 5x5 box mean (the murk test's detail), grey levels."""
    g = grey.astype(np.float32)
    return float(cv2.norm(g, cv2.blur(g, (5, 5)), cv2.NORM_L2)) / np.sqrt(g.size)


_NOISE_KERNEL = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
NOISE_GAIN = float(np.sqrt(np.pi / 2) / 6)  # Immerkaer's mean |response| to sigma
QUANTISATION = float(np.sqrt(1.0 / 12.0))  # RMS of a uniform rounding error, levels
NOISE_CROP = (120, 160)  # full-resolution rows x columns at the centre for the noise


def noise_sigma(grey: np.ndarray) -> float:
    """Standard deviation of the sensor noise of a full-resolution grey image.

    Notes
    -----
    Immerkaer's estimate: the mean absolute response to the difference of two Laplacians
    (which cancels smooth image structure) times sqrt(pi/2) / 6. Texture at the pixel
    scale adds to it, which errs toward calling the noise higher.

    References
    ----------
    J. Immerkaer, "Fast noise variance estimation", Computer Vision and Image
    Understanding 64(2), 1996.
    """
    # uint8 in, float32 out: the kernel's integer sums are exact whatever the order
    r = cv2.filter2D(grey, cv2.CV_32F, _NOISE_KERNEL)[1:-1, 1:-1]
    return float(NOISE_GAIN * cv2.mean(np.abs(r))[0])


def detail_floor(image: np.ndarray) -> float:
    """The detail RMS (as :func:`detail_rms` measures it) that noise alone gives, grey levels.

    The frame's noise (:func:`noise_sigma` on its centre crop) averaged over the 4x4
    blocks of the quarter-resolution image (divided by 4), with the quantisation of that
    uint8 image (1/sqrt(12)) added in quadrature.
    """
    h, w = image.shape[:2]
    ch, cw = min(NOISE_CROP[0], h), min(NOISE_CROP[1], w)
    y0, x0 = (h - ch) // 2, (w - cw) // 2
    crop = cv2.cvtColor(image[y0:y0 + ch, x0:x0 + cw], cv2.COLOR_BGR2GRAY)
    return float(np.hypot(noise_sigma(crop) / 4.0, QUANTISATION))


def square(grey: np.ndarray, centre: tuple[float, float], side: int) -> np.ndarray:
    """A square ROI of the given side around a centre, shifted to lie inside the image."""
    h, w = grey.shape
    side = max(2, min(side, h, w))
    x0 = min(max(round(centre[0] - side / 2), 0), w - side)
    y0 = min(max(round(centre[1] - side / 2), 0), h - side)
    return grey[y0:y0 + side, x0:x0 + side]


def corrupt_reason(image: object) -> str | None:
    """Why an image is corrupt (shape, dtype: NaN needs a float), or None."""
    if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3 \
            or image.shape[0] < 8 or image.shape[1] < 8:
        return "corrupt"
    if image.dtype != np.uint8:
        return "corrupt"
    return None


def same_pixels(a: np.ndarray, b: np.ndarray) -> bool:
    """``np.array_equal`` of two uint8 images in one pass without a temporary (the
    largest absolute difference is 0)."""
    return a.shape == b.shape and cv2.norm(a, b, cv2.NORM_INF) == 0


def all_one_value(image: np.ndarray, small: np.ndarray) -> bool:
    """Whether every pixel of ``image`` has one value, tested on its thumbnail ``small``
    first: only a constant thumbnail needs the full-resolution pass."""
    lo, hi, _, _ = cv2.minMaxLoc(small.reshape(small.shape[0], -1))
    if lo != hi:
        return False
    lo, hi, _, _ = cv2.minMaxLoc(image.reshape(image.shape[0], -1))
    return lo == hi


def saturated(grey: np.ndarray, mean: float, fraction: float) -> bool:
    """Whether more than ``fraction`` of a uint8 image's pixels are at 255. None is
    counted when its ``mean`` grey level rules it out: each such pixel adds 255 to the
    sum, so a fraction f of them needs a mean of at least 255 f."""
    if mean < 255.0 * fraction * (1.0 - 1e-9):
        return False
    return bool(np.count_nonzero(grey == 255) > fraction * grey.size)


class Supervisor:
    """Seed 000 section VI: the flag that stops position and rate estimation."""

    def __init__(self, params: SupervisorParams):
        self.params = params
        self.refresh = RefreshDetector(params.refresh_jump, params.refresh_settle_frames)
        self.reset()

    def reset(self) -> None:
        self._previous: np.ndarray | None = None
        self._small_previous: np.ndarray | None = None
        self._present = False
        self.reacquired = False
        self._grey: np.ndarray | None = None
        self._line_stats: RoiStats | None = None
        self._checked: tuple[np.ndarray, SupervisorVerdict | None] | None = None
        self.detail = float("nan")
        self.noise = float("nan")
        self._mean = float("nan")
        self._settling = False
        self.refresh.reset()

    @property
    def last_grey(self) -> np.ndarray | None:
        """The last usable image's quarter-resolution grey thumbnail (not a copy)."""
        return self._grey

    @property
    def stats(self) -> dict[str, RoiStats]:
        """Corner, centre and (when tested) line ROI statistics of the last usable image.

        Computed on demand (for the status line), not on every frame: only the line ROI
        enters the verdict.
        """
        if self._grey is None:
            return {}
        gh, gw = self._grey.shape
        side = max(4, int(self.params.roi_px * SCALE))
        centres = dict(zip(CORNERS, [(gw / 2, gh / 2), (0, 0), (gw, 0), (0, gh), (gw, gh)],
                           strict=True))
        out = {k: roi_stats(square(self._grey, c, side), self.params.mode_halfwidth)
               for k, c in centres.items()}
        if self._line_stats is not None:
            out["line"] = self._line_stats
        return out

    def image_verdict(self, image_bgr: np.ndarray) -> SupervisorVerdict | None:
        """The verdict's image-usability half (corrupt, frozen, dark, bright, murk), which
        needs no line: the unusable verdict, or None for a usable image.

        Called before :meth:`update` on the same frame, it lets the caller skip the work
        an unusable frame would waste (the lasers, the line); :meth:`update` then takes
        this result instead of testing the frame again.
        """
        if self._checked is None or self._checked[0] is not image_bgr:
            self._checked = (image_bgr, self._image_verdict(image_bgr))
        return self._checked[1]

    def update(self, image_bgr: np.ndarray, line: LineFix | None) -> SupervisorVerdict:
        """One frame's verdict."""
        verdict = self.image_verdict(image_bgr) or self._line_verdict(line)
        self._checked = None  # the next frame is tested afresh, even the same array
        if not verdict.image_usable:
            self.refresh.reset()  # the keyframe test needs consecutive frames
        elif self._settling:
            verdict = replace(verdict, settling=True)
        elif self.refresh.after_settling:
            verdict = replace(verdict, after_settling=True)
        self.reacquired = verdict.pattern_present and not self._present
        self._present = verdict.pattern_present
        return verdict

    def _image_verdict(self, image: np.ndarray) -> SupervisorVerdict | None:
        p = self.params
        self._grey, self._line_stats = None, None
        reason = corrupt_reason(image)
        if reason is not None:
            self._previous = self._small_previous = None
            return SupervisorVerdict(False, False, reason)
        small = downscale(image, round(1 / SCALE))
        if all_one_value(image, small):
            self._previous = self._small_previous = None
            return SupervisorVerdict(False, False, "corrupt")
        # The thumbnails differ on almost every live frame, so the full test rarely runs.
        # The previous frame is kept by reference, not copied: sources hand a new array
        # each frame (cv2.VideoCapture.read does); were a buffer rewritten in place, its
        # stale thumbnail would still tell a new content apart.
        frozen = (self._small_previous is not None
                  and same_pixels(small, self._small_previous)
                  and same_pixels(image, self._previous))
        self._small_previous, self._previous = small, image
        if frozen:
            return SupervisorVerdict(False, False, "frozen")
        grey = cv2.cvtColor(small, cv2.COLOR_BGR2GRAY)
        mean = cv2.mean(grey)[0]
        self._mean = mean
        if mean < p.dark_mean:
            return SupervisorVerdict(False, False, "dark")
        if mean > p.bright_mean or saturated(grey, mean, p.saturated_fraction):
            return SupervisorVerdict(False, False, "bright")

        self._grey = grey
        self.detail = detail_rms(grey)
        self.noise = detail_floor(image)
        if self.detail <= p.detail_snr * self.noise:
            return SupervisorVerdict(False, False, "murk")
        self._settling = self.refresh.update(image, mean)
        return None

    def _line_verdict(self, line: LineFix | None) -> SupervisorVerdict:
        """Section VI on a usable image: the pattern is present when the ROI around the
        line's midpoint is contrasted enough (sigma) and not one grey level (rho).

        Notes
        -----
        Section VI's sigma_min is a contrast in grey levels; under a dimmed lamp every
        grey level, and so every contrast, shrinks by the same factor, so the limit is
        scaled by the frame's mean grey / 50 below 50 (unchanged above), and kept above
        ``detail_snr`` times the noise the detail test expects; rho's band around the
        mode (``mode_halfwidth``) is scaled alike.
        """
        p = self.params
        if line is None or not line.ok:
            return SupervisorVerdict(True, False, "no line")
        mid = (line.midpoint_px[0] * SCALE, line.midpoint_px[1] * SCALE)
        dim = min(1.0, self._mean / MEAN_REFERENCE)
        stats = roi_stats(square(self._grey, mid, max(4, int(p.line_roi_px * SCALE))),
                          max(1, round(p.mode_halfwidth * dim)))
        self._line_stats = stats
        sigma_min = max(p.sigma_min * dim, p.detail_snr * self.noise)
        if stats.sigma > sigma_min and stats.rho < p.rho_max:
            return SupervisorVerdict(True, True)
        return SupervisorVerdict(True, False, "no pattern")
