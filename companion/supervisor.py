"""Histogram supervisor of image quality and pattern presence (seed 000, section VI).

Section VI.B on each region of interest (ROI): the grey-level histogram, its maximum
(the mode), the density rho around the maximum, the median and the standard deviation
sigma; the pattern is visible in the ROI when ``sigma > sigma_min`` and ``rho < rho_max``.
Units chosen here (the paper's "95 % and 30 units" are not defined): sigma in grey levels
(0-255) and rho the fraction of the ROI's pixels within ``mode_halfwidth`` grey levels of
the mode. A seabed alone has a narrow, one-peaked histogram (high rho, low sigma); the
black rope with white patches spreads it (low rho, high sigma).

Two verdicts:

- ``image_usable``: False for a corrupt frame (not an H x W x 3 uint8 array, NaN, all one
  value), a frozen frame (identical to the previous one), a dark or bright one (mean grey
  outside limits or mostly saturated), or murk: the image has no detail left (the RMS of
  its high-pass is at the noise level; a turbid but usable seabed keeps its fine texture,
  a haze frame only has slow blotches). The corner and centre ROIs' statistics are kept
  in :attr:`Supervisor.stats` for the status line;
- ``pattern_present``: the image is usable, the line detector has a fix and the ROI
  around the estimated line passes the sigma/rho rule.

After a loss, the first verdict with the pattern present sets :attr:`Supervisor.reacquired`;
the caller then resets the line and rate estimators (section VI: "once the pattern is
located again after a sensor failure, estimation modules are reset").
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from companion.params import param
from companion.types import LineFix, SupervisorVerdict

SCALE = 0.25  # the statistics run on a quarter-resolution grey image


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
        "counted, grey levels", lo=1, hi=64,
    )
    sigma_min: float = param(
        12.0, "pattern rule: smallest grey-level standard deviation in the line ROI",
        lo=0.0, hi=128.0,
    )
    rho_max: float = param(
        0.8, "pattern rule: largest fraction of line-ROI pixels near the histogram maximum",
        lo=0.0, hi=1.0,
    )
    murk_detail: float = param(
        1.5, "an image is murk when the RMS of its detail (quarter-resolution grey minus "
        "its 5x5 box mean) is at most this many grey levels", lo=0.0, hi=128.0,
    )
    dark_mean: float = param(
        20.0, "an image whose mean grey level is below this is dark", lo=0.0, hi=255.0
    )
    bright_mean: float = param(
        235.0, "an image whose mean grey level is above this is bright", lo=0.0, hi=255.0
    )
    saturated_fraction: float = param(
        0.5, "an image with more than this fraction of pixels at 255 is bright",
        lo=0.0, hi=1.0,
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
    n = float(hist.sum())
    mode = int(np.argmax(hist))
    rho = float(hist[max(0, mode - halfwidth):mode + halfwidth + 1].sum()) / n
    cum = np.cumsum(hist)
    median = float(np.searchsorted(cum, 0.5 * n))
    levels = np.arange(256.0)
    mean = float(levels @ hist) / n
    sigma = float(np.sqrt(max(float((levels - mean) ** 2 @ hist) / n, 0.0)))
    return RoiStats(mode, rho, median, sigma)


def square(grey: np.ndarray, centre: tuple[float, float], side: int) -> np.ndarray:
    """A square ROI of the given side around a centre, shifted to lie inside the image."""
    h, w = grey.shape
    side = max(2, min(side, h, w))
    x0 = int(np.clip(round(centre[0] - side / 2), 0, w - side))
    y0 = int(np.clip(round(centre[1] - side / 2), 0, h - side))
    return grey[y0:y0 + side, x0:x0 + side]


def corrupt_reason(image: object) -> str | None:
    """Why an image is corrupt (shape, dtype, NaN, all one value), or None."""
    if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3 \
            or image.shape[0] < 8 or image.shape[1] < 8:
        return "corrupt"
    if image.dtype != np.uint8:
        return "corrupt"
    lo, hi, _, _ = cv2.minMaxLoc(image.reshape(image.shape[0], -1))
    if lo == hi:
        return "corrupt"
    return None


class Supervisor:
    """Seed 000 section VI: the flag that stops position and rate estimation."""

    def __init__(self, params: SupervisorParams):
        self.params = params
        self.reset()

    def reset(self) -> None:
        self._previous: np.ndarray | None = None
        self._small_previous: np.ndarray | None = None
        self._present = False
        self.reacquired = False
        self.stats: dict[str, RoiStats] = {}
        self.detail = float("nan")

    def update(self, image_bgr: np.ndarray, line: LineFix | None) -> SupervisorVerdict:
        verdict = self._verdict(image_bgr, line)
        self.reacquired = verdict.pattern_present and not self._present
        self._present = verdict.pattern_present
        return verdict

    def _verdict(self, image: np.ndarray, line: LineFix | None) -> SupervisorVerdict:
        p = self.params
        self.stats = {}
        reason = corrupt_reason(image)
        if reason is not None:
            self._previous = self._small_previous = None
            return SupervisorVerdict(False, False, reason)
        h, w = image.shape[:2]
        small = cv2.resize(image, (max(8, int(w * SCALE)), max(8, int(h * SCALE))),
                           interpolation=cv2.INTER_AREA)
        frozen = (self._small_previous is not None
                  and np.array_equal(small, self._small_previous)
                  and np.array_equal(image, self._previous))
        self._small_previous, self._previous = small, image.copy()
        if frozen:
            return SupervisorVerdict(False, False, "frozen")
        grey = cv2.cvtColor(small, cv2.COLOR_BGR2GRAY)
        mean = float(grey.mean())
        if mean < p.dark_mean:
            return SupervisorVerdict(False, False, "dark")
        if mean > p.bright_mean or np.count_nonzero(grey == 255) > p.saturated_fraction * grey.size:
            return SupervisorVerdict(False, False, "bright")

        side = max(4, int(p.roi_px * SCALE))
        gh, gw = grey.shape
        centres = {"centre": (gw / 2, gh / 2), "top_left": (0, 0), "top_right": (gw, 0),
                   "bottom_left": (0, gh), "bottom_right": (gw, gh)}
        self.stats = {k: roi_stats(square(grey, c, side), p.mode_halfwidth)
                      for k, c in centres.items()}
        g = grey.astype(np.float32)
        self.detail = float(np.sqrt(cv2.mean(cv2.pow(g - cv2.blur(g, (5, 5)), 2.0))[0]))
        if self.detail <= p.murk_detail:
            return SupervisorVerdict(False, False, "murk")

        if line is None or not line.ok:
            return SupervisorVerdict(True, False, "no line")
        mid = (line.midpoint_px[0] * SCALE, line.midpoint_px[1] * SCALE)
        stats = roi_stats(square(grey, mid, max(4, int(p.line_roi_px * SCALE))),
                          p.mode_halfwidth)
        self.stats["line"] = stats
        if stats.sigma > p.sigma_min and stats.rho < p.rho_max:
            return SupervisorVerdict(True, True)
        return SupervisorVerdict(True, False, "no pattern")
