"""Geometric feature abstraction of the patterned line (seed 000, section IV, steps A-K).

The cycle: A grey image (then a grey opening against caustic folds, added), B adaptive
threshold, C two erosions and a dilation, D contours, E size filter and count, F
centroids, G confidence zone (or the rope along the last fix, added), H least-squares
line, I statistical correction, J zone adaptation, K next frame.

Coordinates. Steps A-F run on a downscaled image (``LineParams.scale``); the centroids
are mapped back to full-resolution pixels and undistorted (``CameraModel.normalize``),
and steps G-J work in *undistorted full-resolution pixels* ``u = fx x_n + cx``,
``v = fy y_n + cy`` so that a straight seabed line is a straight image line whatever the
lens distortion. ``LineFix.alpha_rad`` is the slant of the line in that plane from the
image x axis (image y down, so positive is clockwise on screen), in (-pi/2, pi/2];
``LineFix.midpoint_px`` is the midpoint of the visible stretch (the fitted line clipped
by the frame) in real, distorted image pixels.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from companion.params import param
from companion.types import Attitude, LineFix
from companion.vision.camera import CameraModel, line_errors, rotation_rpy
from companion.vision.pyramid import downscale
from companion.vision.rope_cut import (
    CARRY_MIN_SINE,
    IN_VIEW_MARGIN_PX,
    MIN_CUT_SECTIONS,
    SCAN_WIDTHS,
    axis_in_view,
    cross_sections,
    crossing_sine,
    near_border,
)

CORRECTIONS = ("forgetting", "affine")
CORNER_BUDGET = 6  # a corner's lenient search lasts at most this many corner_frames
PLANE_MIN_COS = 0.2  # a laser plane this near the rays' grazing: the level bed instead


@dataclass(frozen=True)
class LineParams:
    scale: float = param(
        0.5, "image scale steps A-F work at (1 = full resolution)", choices=(1.0, 0.5, 0.25)
    )
    grey_weights: list[float] = param(
        [0.5, 0.5, 0.0],
        "weights of the B, G, R channels in the grey image (step A); red is left out: the "
        "water absorbs it and the laser spots are red",
        lo=0.0, hi=1.0, shape=(3,),
    )
    threshold_window_m: float = param(
        0.16, "side of the local-background window of the threshold (step B), metres on "
        "the seabed", lo=0.01, hi=2.0,
    )
    threshold_k: float = param(
        1.0, "a pixel is a speckle when brighter than its local mean by this many local "
        "standard deviations (step B)", lo=0.0, hi=10.0,
    )
    threshold_floor: float = param(
        8.0, "... and by at least this many grey levels (step B)", lo=0.0, hi=255.0
    )
    threshold_floor_frac: float = param(
        0.09, "... or by this fraction of the frame's median local mean if that is less "
        "(a dimmed lamp or a lower gain scales the patches' contrast down with it)",
        lo=0.0, hi=1.0,
    )
    kernel_px: int = param(
        3, "side of the square structuring element of step C, working-scale pixels",
        lo=3, hi=9,
    )
    patch_length_m: float = param(
        0.03, "expected length of a white patch along the line, metres", lo=0.002, hi=1.0
    )
    patch_width_m: float = param(
        0.04, "expected width of a white patch across the line (the rope's), metres",
        lo=0.002, hi=1.0,
    )
    patch_period_m: float = param(
        0.09, "spacing of the white patches along the line, metres", lo=0.005, hi=5.0
    )
    rope_k: float = param(
        0.5, "the rope half a period from a patch is darker than the local mean by this "
        "many local standard deviations (or threshold_floor grey levels)", lo=0.0, hi=10.0,
    )
    area_min_frac: float = param(
        0.4, "smallest contour area kept, as a fraction of the expected patch area "
        "(step E)", lo=0.0, hi=1.0,
    )
    area_max_frac: float = param(
        3.0, "largest contour area kept, as a multiple of the expected patch area (step E)",
        lo=1.0, hi=100.0,
    )
    compactness_min: float = param(
        0.35, "smallest 4 pi area / perimeter^2 of a kept contour (thin caustic filaments "
        "score low; step E)", lo=0.0, hi=1.0,
    )
    min_contours: int = param(
        2, "fewest contours for a fix (step E); the fit needs one pair (step H)", lo=2, hi=50
    )
    min_span: float = param(
        0.333, "shortest stretch of line between the outermost centroids and rope centres "
        "used (where the frame's border cuts the rope, of its axis in view), as a fraction "
        "of the image height: a line just cutting a corner or running along the edge is not "
        "reported", lo=0.0, hi=1.0,
    )
    acquire_inliers: int = param(
        3, "fewest collinear centroids to acquire the line on a whole-image search "
        "(first frame or after a reset)", lo=2, hi=50,
    )
    acquire_tol_px: float = param(
        6.0, "collinearity tolerance of the whole-image search, full-resolution pixels",
        lo=0.5, hi=100.0,
    )
    zone_gain: float = param(
        1.5, "confidence-zone half-width as a multiple of the square root of the mean "
        "speckle area (step J)", lo=0.1, hi=20.0,
    )
    zone_min_px: float = param(
        8.0, "smallest confidence-zone half-width, full-resolution pixels", lo=1.0, hi=1000.0
    )
    zone_max_px: float = param(
        60.0, "largest confidence-zone half-width, full-resolution pixels", lo=1.0, hi=2000.0
    )
    zone_growth: float = param(
        1.5, "factor the zone widens by after a frame without a fix", lo=1.0, hi=10.0
    )
    max_misses: int = param(
        5, "frames without a fix before the zone is the whole image again", lo=1, hi=1000
    )
    correction: str = param(
        "forgetting", "statistical correction of step I: exponentially weighted least "
        "squares over past centroids, or affine averaging of the line parameters",
        choices=CORRECTIONS,
    )
    forgetting_factor: float = param(
        0.4, "forgetting factor lambda of step I b: weight of the past cycles' centroids",
        lo=0.0, hi=0.99,
    )
    affine_lambda: float = param(
        0.7, "affine parameter lambda of step I a: weight of the present cycle's line",
        lo=0.01, hi=1.0,
    )
    rope_ratio: float = param(
        0.6, "a rope sample is darker than this fraction of the patch's centre (step E) "
        "or of the seabed beside it (line check)", lo=0.05, hi=1.0,
    )
    rope_support_min: float = param(
        0.35, "smallest fraction of a line's visible stretch that must run along a dark "
        "band of the rope's width (the rope covers ~2/3 of it)", lo=0.0, hi=1.0,
    )
    period_tol: float = param(
        0.3, "a gap between neighbouring centroids along a candidate line matches the "
        "pattern when within this fraction of a period of a whole number of periods",
        lo=0.0, hi=0.5,
    )
    period_match_min: float = param(
        0.5, "smallest fraction of a candidate line's centroid gaps that match the "
        "pattern's period (0 = no check)", lo=0.0, hi=1.0,
    )
    regularity_min: float = param(
        0.3, "smallest fraction of the grey profile's variance along a candidate line "
        "in the confidence zone that lies at the pattern's period (a square wave of "
        "patches a third of the period long: 0.68; 0 = no check)", lo=0.0, hi=1.0,
    )
    acquire_regularity_min: float = param(
        0.6, "... on a whole-image search (first frame or after a reset), where the "
        "continuity of the last fix does not help", lo=0.0, hi=1.0,
    )
    zone_turn_max_deg: float = param(
        40.0, "largest angle between a candidate line in the confidence zone and the last "
        "fix (step G): a line crossing ours, or clutter beside it, is not taken for it "
        "(but see corner_frames)",
        lo=0.0, hi=90.0,
    )
    corner_frames: int = param(
        30, "frames after a fix that saw the line stop in view (a corner, an end) during "
        "which a candidate at any angle, with half the rope_support_min (and the zone's "
        "regularity_min while there is a zone), is taken: a corner's new leg, from "
        "mid-image on (SITL: 0.56 of regularity, 0.3 of support)",
        lo=0, hi=1000,
    )
    acquire_candidates: int = param(
        5, "candidate lines of step G checked for rope support, best first", lo=1, hi=50,
    )
    ridge_px: float = param(
        13.0, "steps B-J work on the grey image opened by a square of this side (at most "
        "0.8 patch lengths), full-resolution pixels: bright ridges thinner than it (the "
        "caustic folds on seabed, rope and patches) are removed; 0 = off", lo=0.0, hi=99.0,
    )
    nominal_altitude_m: float = param(
        0.8, "altitude assumed for the size bounds while none is measured, metres",
        lo=0.05, hi=20.0,
    )

    def __post_init__(self) -> None:
        if self.zone_min_px > self.zone_max_px:
            raise ValueError("zone_min_px must not exceed zone_max_px")


@dataclass(frozen=True)
class Line:
    """A line in undistorted full-resolution pixels: point ``c`` and unit direction ``d``."""

    c: np.ndarray
    d: np.ndarray

    @functools.cached_property
    def normal(self) -> np.ndarray:
        """Unit normal (kept: a line's normal is asked for several times a cycle)."""
        return np.array([-self.d[1], self.d[0]])

    def distance(self, points: np.ndarray) -> np.ndarray:
        return np.abs((points - self.c) @ self.normal)


# --- steps A-F: plain functions on arrays -------------------------------------------------

_last_grey: tuple[np.ndarray, tuple, np.ndarray] | None = None


def grey_image(image_bgr: np.ndarray, weights: list[float], scale: float) -> np.ndarray:
    """Step A: downscale (area average, which also averages the noise) and weigh channels.

    The geometry (section IV) and the rate (section V) both start from this image of the
    same frame: the last result is kept (with the frame it came from, so that identity
    means the same frame) and handed out again rather than computed twice. Treat it as
    read-only.
    """
    global _last_grey
    key = (tuple(weights), scale)
    if _last_grey is not None and _last_grey[0] is image_bgr and _last_grey[1] == key:
        return _last_grey[2]
    out = _grey_image(image_bgr, weights, scale)
    _last_grey = (image_bgr, key, out)
    return out


def _grey_image(image_bgr: np.ndarray, weights: list[float], scale: float) -> np.ndarray:
    img = downscale(image_bgr, round(1 / scale))  # scale is 1, 0.5 or 0.25
    if img.ndim == 2:
        return img
    total = sum(weights) or 1.0
    w = [x / total for x in weights]
    used = [i for i in range(3) if w[i] > 0]
    if len(used) == 1:
        return cv2.extractChannel(img, used[0])
    if len(used) == 2:  # the default: cheaper than cv2.transform
        i, j = used
        return cv2.addWeighted(cv2.extractChannel(img, i), w[i], cv2.extractChannel(img, j),
                               w[j], 0.0)
    return cv2.transform(img, np.array([w], dtype=np.float32))


@dataclass(frozen=True)
class LocalStats:
    """Local mean and standard deviation of the grey image on a coarse grid (step B)."""

    mean: np.ndarray  # float32, grey levels, (h / STATS_DECIMATION, w / STATS_DECIMATION)
    std: np.ndarray
    black: float  # black level: the darkest coarse cell (the rope, or the veil over it)

    def at(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std at working-scale points ``x``, ``y``, nearest coarse cell (points
        outside the image get some cell)."""
        h, w = self.mean.shape
        i = np.minimum((y * (1.0 / STATS_DECIMATION)).astype(np.intp), h - 1)
        j = np.minimum((x * (1.0 / STATS_DECIMATION)).astype(np.intp), w - 1)
        flat = i * w + j
        return (np.take(self.mean, flat, mode="clip"), np.take(self.std, flat, mode="clip"))


_CIRCLE = np.array([np.cos(np.arange(16) * (np.pi / 8)), np.sin(np.arange(16) * (np.pi / 8))])
_PREV_AXIS = np.roll(np.arange(8), 1)
_NEXT_AXIS = np.roll(np.arange(8), -1)
RIDGE_PATCH_FRAC = 0.8  # the ridge opening stays narrower than a patch, which it keeps
ROPE_STEP_PX = 6.0  # spacing of the rope-support samples, full-resolution pixels
STATS_DECIMATION = 4  # the statistics vary over a window of a few patch periods
REGULARITY_STATIONS = 12  # grey samples per pattern period along a candidate line
BAND_WIDTH_FACTOR = 1.15  # the patches' bands are this much wider than the rope


def local_stats(grey: np.ndarray, window_px: int) -> LocalStats:
    """Box-filter mean and standard deviation over ``window_px``, on a 4x coarser grid."""
    small = block_means(grey)
    win = (max(3, (window_px // STATS_DECIMATION) | 1),) * 2
    mean = cv2.blur(small, win)
    var = cv2.blur(small * small, win) - mean * mean
    return LocalStats(mean, np.sqrt(np.maximum(var, 0.0)), float(small.min()))


def block_means(grey: np.ndarray) -> np.ndarray:
    """The uint8 image averaged over 4 x 4 blocks (an area resize), float32 grey levels.

    OpenCV's area resize of uint8 by 4 rounds each block's mean half to even, and is
    several times slower than by 2; the mean is taken instead by two halvings in float32,
    which are exact (sums of 4 multiples of 1/4), and rounded the same way.
    """
    h, w = grey.shape
    d = STATS_DECIMATION
    if h % d or w % d:
        return cv2.resize(grey, (w // d, h // d), interpolation=cv2.INTER_AREA).astype(np.float32)
    half = cv2.resize(grey.astype(np.float32), (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    return np.rint(cv2.resize(half, (w // d, h // d), interpolation=cv2.INTER_AREA))


def threshold_speckles(grey: np.ndarray, stats: LocalStats, k: float, floor: float,
                       box: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """Step B: white where ``grey > local_mean + max(k * local_std, floor)``.

    Mean and standard deviation are taken over a window of about two patch periods, so
    the threshold follows light gradients and is unchanged by a change of gain (both
    scale) and by a backscatter veil (an offset): the white patches stand out of their
    surroundings (dark rope, seabed) by more than the seabed's own texture. ``floor``
    (grey levels) keeps flat, noisy areas from passing. The threshold map is computed on
    the coarse grid and interpolated. Only the ``box`` (x0, y0, x1, y1) is compared, when
    given.
    """
    thr = stats.mean + np.maximum(k * stats.std, floor)
    thr = np.minimum(np.maximum(thr, 0, out=thr), 255, out=thr).astype(np.uint8)  # np.clip
    h, w = grey.shape
    if box is None:
        box = (0, 0, w, h)
    x0, y0, x1, y1 = box
    return cv2.compare(grey[y0:y1, x0:x1], upsampled(thr, (h, w), box), cv2.CMP_GT)


def upsampled(coarse: np.ndarray, shape: tuple[int, int], box: tuple[int, int, int, int]
              ) -> np.ndarray:
    """The bilinear resize of the coarse grid to ``shape`` (h, w), on the ``box`` (x0, y0,
    x1, y1) only: when the grid divides the shape by STATS_DECIMATION, the grid's cells
    around the box (one more on each side, which the interpolation reaches) are resized
    instead of the whole grid, which gives the same pixels."""
    h, w = shape
    x0, y0, x1, y1 = box
    d = STATS_DECIMATION
    ch, cw = coarse.shape
    if (ch * d, cw * d) != (h, w):
        return cv2.resize(coarse, (w, h), interpolation=cv2.INTER_LINEAR)[y0:y1, x0:x1]
    a0, b0 = max(x0 // d - 1, 0), max(y0 // d - 1, 0)
    a1, b1 = min(-(-x1 // d) + 1, cw), min(-(-y1 // d) + 1, ch)
    up = cv2.resize(coarse[b0:b1, a0:a1], ((a1 - a0) * d, (b1 - b0) * d),
                    interpolation=cv2.INTER_LINEAR)
    return up[y0 - d * b0:y1 - d * b0, x0 - d * a0:x1 - d * a0]


def rope_axes(grey: np.ndarray, stats: LocalStats, cents: np.ndarray, radius: float,
              k: float, floor: float, ratio: float) -> np.ndarray:
    """Along which axes each speckle is a white patch *on the dark rope* (added to step E).

    Half a patch period from a patch's centre along the rope lies dark rope, on both
    sides. Sampled on a circle of that radius at 16 angles, a patch shows a pair of
    opposite dark samples: darker than the local mean by ``max(k std, floor)`` and than
    ``ratio`` times the speckle's own centre (the rope and the patch share the light, so
    a patch on a caustic-lit stretch still has a dark rope beside it while a caustic
    blob on the seabed is flanked by seabed about as bright as the dark cells); a sample
    outside the image counts as dark if its opposite is. Returns flags (N, 8): axis
    ``a`` (direction ``a pi / 8`` in image pixels) has such a pair. Caustic blobs and
    pebbles on the bare seabed mostly have none, and a pair of speckles is only taken
    for a stretch of line when its direction is one of both speckles' axes.
    """
    if len(cents) == 0:
        return np.zeros((0, 8), bool)
    xy = cents[:, :, None] + radius * _CIRCLE  # x and y at once (N, 2, 16)
    h, w = grey.shape
    inside = ((xy >= 0) & (xy <= _frame_limits(w, h)[:, 0])).all(axis=1)
    # Samples outside are not used: their flat indices only need to be valid.
    r = np.rint(xy)
    g = np.take(grey, (r[:, 1] * w + r[:, 0]).astype(np.intp), mode="clip")
    mean, std = stats.at(xy[:, 0], xy[:, 1])
    ci = np.rint(cents).astype(np.intp)
    centre = np.take(grey, ci[:, 1] * w + ci[:, 0]).astype(float)[:, None]
    dark = inside & (g < mean - np.maximum(k * std, floor)) & (g < ratio * centre)
    a, b = dark[:, :8], dark[:, 8:]
    ia, ib = inside[:, :8], inside[:, 8:]
    return (a & b) | (a & ~ib) | (b & ~ia)


def axis_of(d: np.ndarray) -> np.ndarray:
    """Nearest of the 8 sampling axes of :func:`rope_axes` to image directions (..., 2)."""
    return np.rint(np.arctan2(d[..., 1], d[..., 0]) / (np.pi / 8)).astype(int) % 8


def near_axes(axes: np.ndarray) -> np.ndarray:
    """Flags (N, 8): speckle has a rope pair on that axis or a neighbouring one."""
    return axes | axes[:, _PREV_AXIS] | axes[:, _NEXT_AXIS]


@functools.cache
def pair_indices(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs ``i < j`` of ``n`` points (cached; read only)."""
    return np.triu_indices(n, 1)


def rope_points(grey: np.ndarray, centre_ws: np.ndarray, normal_ws: np.ndarray,
                side_px: float, ratio: float, floor: float, black: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """Centres of the dark rope across a candidate line (added to steps G-H).

    ``centre_ws`` (M, 2) are points along the candidate line and ``normal_ws`` its unit
    normal, working-scale pixels. At offset ``o`` across the line (whole pixels up to
    ``side_px / 2``) a point is *rope* when it is darker than ``ratio`` times (and by
    ``floor`` grey levels than) both points ``side_px`` to either side, grey levels
    counted above the image's ``black`` level (which removes a backscatter veil): it lies
    on a dark band about the rope's width. The rope's centre at that station is the mean
    of its rope offsets. On the patterned line the rope covers (period - patch length) /
    period of the stretch (two thirds); a chain of caustic blobs, or bright speckles on
    the bare seabed, has no dark band running along it. Where one side lies beyond the
    frame's edge (the line running along it) the other side alone is compared. Returns the
    rope centres (K, 2) and the number of stations inside the image.
    """
    h, w = grey.shape
    reach = max(1, int(side_px / 2))
    off = np.arange(-reach, reach + 1, dtype=float)
    n_off = len(off)
    # Offsets of the three sample sets across the line: the band, and beside it either way.
    off3 = np.concatenate((off, off + side_px, off - side_px))
    # A set is inside the frame when both its ends are (M, 3).
    ends = np.array([[-reach, reach], [side_px - reach, side_px + reach],
                     [-side_px - reach, -side_px + reach]])
    # x and y at once: the sets' ends (M, 2, 3, 2), the samples (M', 2, 3 O).
    e = centre_ws[:, :, None, None] + normal_ws[:, None, None] * ends
    within = ((e >= 0) & (e <= _frame_limits(w, h))).all(axis=(1, 3))
    inside = within[:, 0] & (within[:, 1] | within[:, 2])
    n_in = int(np.count_nonzero(inside))
    if n_in < 4:
        return np.empty((0, 2)), 0
    c = centre_ws[inside]
    xy = np.rint(c[:, :, None] + normal_ws[:, None] * off3)
    g = np.subtract(np.take(grey, (xy[:, 1] * w + xy[:, 0]).astype(np.intp), mode="clip"),
                    np.float32(black), dtype=np.float32)
    within = within[inside]
    for k in (1, 2):  # a set beyond the frame: the other
        if not within[:, k].all():
            g[~within[:, k], k * n_off:(k + 1) * n_off] = np.inf
    side = np.minimum(g[:, n_off:2 * n_off], g[:, 2 * n_off:])
    band = g[:, :n_off]
    rope = (band < ratio * side) & (band < side - floor)  # (M', O)
    count = rope.sum(axis=1)
    found = count > 0
    o = (rope[found] @ off) / count[found]
    return c[found] + o[:, None] * normal_ws, n_in


@functools.cache
def _frame_limits(w: int, h: int) -> np.ndarray:
    """The largest x and y of a w x h image, shaped (2, 1, 1) for :func:`rope_points`
    (cached; read only)."""
    return np.array([w - 1.0, h - 1.0])[:, None, None]


def strip_ridges(grey: np.ndarray, ridge_px: float) -> np.ndarray:
    """Grey opening by a ``ridge_px`` square (working-scale pixels), as in the tokens'
    tracking image (``companion.vision.tracking_image``), added after step A: the caustic
    network's folds thinner than it vanish, so they neither raise the local deviation of
    the threshold (step B) above the patches nor light the dark rope; patches wider than
    the square keep their size. An opening commutes with the log, so the grey levels stay
    linear for the ratio tests."""
    k = max(1, int(round(ridge_px)) | 1)
    if k < 3:
        return grey
    return cv2.morphologyEx(grey, cv2.MORPH_OPEN, square_kernel(k))


@functools.cache
def square_kernel(side: int) -> np.ndarray:
    """Square structuring element (cached; read only)."""
    return np.ones((side, side), np.uint8)


def morphological_filter(mask: np.ndarray, kernel_px: int) -> np.ndarray:
    """Step C: two successive erosions, then one dilation (small caustic speckles vanish)."""
    kernel = square_kernel(kernel_px)
    return cv2.dilate(cv2.erode(mask, kernel, iterations=2), kernel)


def speckle_contours(mask: np.ndarray, area_range: tuple[float, float], compactness_min: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Steps D-F: contours, removal of small/large/holed/thin ones, centroids.

    E first: the connected components' pixel counts remove the small and large speckles.
    D: one ``cv2.findContours`` over the mask (the boundary it traces is the morphological
    gradient, dilation minus erosion, kept as a point sequence) with the two-level
    hierarchy, so that a speckle with a black interior (a caustic ring) is recognised:
    the patches are totally white; then the compactness ``4 pi A / P^2`` rejects thin
    filaments. Each outer contour is the boundary of one 8-connected component, found
    by the label under its first point. F: centroids of the components. Returns
    centroids (N, 2) and areas (N,) in the mask's pixels.
    """
    n, labels, stats, cents = cv2.connectedComponentsWithStatsWithAlgorithm(
        mask, 8, cv2.CV_32S, cv2.CCL_GRANA  # several times faster than the default here
    )
    area = stats[:, cv2.CC_STAT_AREA].astype(float)
    lo, hi = area_range
    sized = (area >= lo) & (area <= hi)
    sized[0] = False  # the background
    if not sized.any():
        return np.empty((0, 2)), np.empty(0)
    contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    # Outer contours (no parent) without a hole (no child), then those of the right size.
    outer = ((hierarchy[0, :, 3] < 0) & (hierarchy[0, :, 2] < 0)).nonzero()[0].tolist()
    if not outer:
        return np.empty((0, 2)), np.empty(0)
    first = np.array([contours[i][0, 0] for i in outer])
    k = labels[first[:, 1], first[:, 0]]
    ok = sized[k]
    by_area = area.tolist()
    keep = [j for i, j, good in zip(outer, k.tolist(), ok.tolist(), strict=True) if good
            and 4.0 * np.pi * by_area[j] >= compactness_min * cv2.arcLength(contours[i], True) ** 2]
    keep.sort()
    return cents[keep].reshape(-1, 2), area[keep]


# --- steps G-J ----------------------------------------------------------------------------

def fit_line_moments(s: np.ndarray) -> Line | None:
    """Step H: total least squares line from weighted moments (n, Sx, Sy, Sxx, Sxy, Syy).

    The direction is the principal eigenvector of the scatter matrix, so vertical lines
    are as well conditioned as horizontal ones.
    """
    n, sx, sy, sxx, sxy, syy = s.tolist()  # Python floats: the same double arithmetic
    if n <= 0:
        return None
    cx, cy = sx / n, sy / n
    cxx = sxx / n - cx ** 2
    cxy = sxy / n - cx * cy
    cyy = syy / n - cy ** 2
    theta = 0.5 * math.atan2(2.0 * cxy, cxx - cyy)
    if cxx + cyy <= 1e-9:
        return None
    return Line(np.array([cx, cy]), np.array([math.cos(theta), math.sin(theta)]))


def moments(points: np.ndarray) -> np.ndarray:
    x, y = points[:, 0], points[:, 1]
    return np.array([len(x), x.sum(), y.sum(), (x * x).sum(), (x * y).sum(), (y * y).sum()])


def fit_line(points: np.ndarray) -> Line | None:
    """Step H on one set of points: :func:`fit_line_moments` from their centred scatter."""
    if len(points) < 2:
        return None
    c = points.sum(axis=0) / len(points)
    q = points - c
    (cxx, cxy), (_, cyy) = (q.T @ q).tolist()
    if cxx + cyy <= 1e-9 * len(points):
        return None
    theta = 0.5 * math.atan2(2.0 * cxy, cxx - cyy)
    return Line(c, np.array([math.cos(theta), math.sin(theta)]))


def acquire_lines(points: np.ndarray, tol: float, min_inliers: int,
                  axes: np.ndarray | None = None, n_best: int = 3) -> list[np.ndarray]:
    """Step G on the first frame: the pairs of centroids whose lines gather most inliers.

    Exhaustive over pairs (a handful of centroids); ties go to the smaller residual. With
    the speckles' rope ``axes`` (:func:`rope_axes`) a pair, and an inlier, counts only when
    the line runs along one of the speckle's rope axes. Returns the inlier flags of up to
    ``n_best`` lines with ``min_inliers``, best first, each from a different pair.
    """
    n = len(points)
    if n < max(2, min_inliers):
        return []
    i, j = pair_indices(n)
    d = points[j] - points[i]
    norm = np.hypot(d[:, 0], d[:, 1])
    good = norm > 1e-6
    ax = axis_of(d)
    if axes is not None:
        near = near_axes(axes)
        good &= near[i, ax] & near[j, ax]
    i, d, norm, ax = i[good], d[good], norm[good], ax[good]
    if len(i) == 0:
        return []
    nrm = np.column_stack((-d[:, 1], d[:, 0])) / norm[:, None]
    dist = np.abs(nrm @ points.T - (nrm * points[i]).sum(axis=1)[:, None])
    inl = dist <= tol
    if axes is not None:
        inl &= near[:, ax].T
    count = inl.sum(axis=1)
    resid = np.where(inl, dist, 0.0).sum(axis=1)
    order = np.lexsort((resid, -count))
    out: list[np.ndarray] = []
    seen: set[bytes] = set()
    for k in order[count[order] >= min_inliers].tolist():
        key = inl[k].tobytes()
        if key not in seen:
            seen.add(key)
            out.append(inl[k])
            if len(out) >= n_best:
                break
    return out


def reject_outliers(points: np.ndarray, line: Line, tol: float) -> np.ndarray:
    """Flags of the points within ``tol`` of a line or 3 median residuals, whichever is more."""
    r = line.distance(points)
    return r <= max(tol, 3.0 * _median(r))


def _median(x: np.ndarray) -> float:
    """np.median of a 1-D array, without its overhead."""
    n = len(x)
    if n % 2:
        return float(np.partition(x, n // 2)[n // 2])
    x = np.partition(x, (n // 2 - 1, n // 2))
    return float((x[n // 2 - 1] + x[n // 2]) / 2)  # in the array's precision, as np.median


def span(points: np.ndarray, line: Line) -> float:
    """Extent of the points along the line, pixels (0 without two points)."""
    if len(points) < 2:
        return 0.0
    t = (points - line.c) @ line.d
    return float(t.max() - t.min())


def period_match(points: np.ndarray, line: Line, period_px: float, tol: float) -> float:
    """Fraction of the gaps between neighbouring points along ``line`` that lie within
    ``tol`` periods of a whole number (at least one) of ``period_px``; 1 with no gap.

    Notes
    -----
    The white patches repeat every ``patch_period_m`` along the rope (seed 000 section IV:
    the pattern's geometry is known); a missed patch doubles a gap, so whole multiples
    count. Blobs of the seabed that line up by chance have gaps of any length.
    """
    t = np.sort((points - line.c) @ line.d)
    gaps = (t[1:] - t[:-1]) / period_px
    if gaps.size == 0:
        return 1.0
    k = np.maximum(np.rint(gaps), 1.0)
    return np.count_nonzero(np.abs(gaps - k) <= tol) / gaps.size


def band_regularity(profile: np.ndarray, t_px: np.ndarray, period_px: float) -> float:
    """Fraction of a grey profile's variance at the pattern's period (added to step G).

    ``profile`` (k S,) is the grey level sampled along a candidate line at abscissae
    ``t_px``, ``S`` = :data:`REGULARITY_STATIONS` evenly spaced samples per period
    ``period_px`` over ``k`` whole periods. Each period's mean is removed (the light's
    changes along the line, caustics' broad cells); what is left is projected on the
    fundamental ``exp(2 pi i t / period_px)``: ``2 |sum g e^(-i phi)|^2 / (k S sum g^2)``.
    White patches of a third of the period on the dark rope make a square wave whose
    fundamental holds 68 % of its variance (blur moves the rest of it there); stones,
    pebbles or cracks that line up by chance spread theirs over all frequencies. 0
    without variance.
    """
    k = len(profile) // REGULARITY_STATIONS
    if k < 1:
        return 0.0
    m = k * REGULARITY_STATIONS
    g = profile[:m].reshape(k, REGULARITY_STATIONS)
    g = (g - _row_means(g, keepdims=True)).ravel()
    power = float(g @ g)
    if power <= 1e-9:
        return 0.0
    phi = (2.0 * np.pi / period_px) * t_px[:m]
    c, s_ = float(g @ np.cos(phi)), float(g @ np.sin(phi))
    return 2.0 * (c * c + s_ * s_) / (m * power)


def _row_means(a: np.ndarray, keepdims: bool = False) -> np.ndarray:
    """``a.mean(axis=1)`` of a 2-D array, the same sum and division without its wrapper."""
    s = np.add.reduce(a, axis=1, keepdims=keepdims)
    return np.true_divide(s, np.intp(a.shape[1]), out=s, casting="unsafe")


def clip_to_frame(line: Line, width: float, height: float) -> tuple[np.ndarray, np.ndarray] | None:
    """End points of the visible stretch: the line clipped by the frame rectangle."""
    c = line.c.tolist()
    d = line.d.tolist()
    ts = []
    for axis, hi in ((0, width - 1.0), (1, height - 1.0)):
        if abs(d[axis]) > 1e-12:
            for bound in (0.0, hi):
                t = (bound - c[axis]) / d[axis]
                x, y = c[0] + t * d[0], c[1] + t * d[1]
                if -1e-6 <= x <= width - 1 + 1e-6 and -1e-6 <= y <= height - 1 + 1e-6:
                    ts.append(t)
    if len(ts) < 2:
        return None
    t0, t1 = min(ts), max(ts)
    if t1 - t0 < 1.0:
        return None
    return line.c + t0 * line.d, line.c + t1 * line.d


@functools.cache
def _unit_steps(n: int) -> np.ndarray:
    """``n`` evenly spaced fractions from 0 to 1 as a column (n, 1) (cached; read only)."""
    return np.linspace(0.0, 1.0, n)[:, None]


@functools.cache
def _centred_steps(m: int) -> np.ndarray:
    """Station offsets ``k + 1/2 - m/2``, k < m, of :meth:`LineDetector._regularity`
    (cached; read only)."""
    return np.arange(m) + 0.5 - 0.5 * m


def _even(lo: int, hi: int, size: int) -> tuple[int, int]:
    """An interval of ``[0, size)`` widened by one pixel to an even length if it can be:
    OpenCV's labelling (step D) takes twice as long on an odd width or height."""
    if (hi - lo) % 2:
        if lo > 0:
            lo -= 1
        elif hi < size:
            hi += 1
    return lo, hi


def slant(d: np.ndarray) -> float:
    """Image-plane slant of a direction from the image x axis, in (-pi/2, pi/2]."""
    a = float(np.arctan2(d[1], d[0]))
    if a > np.pi / 2:
        a -= np.pi
    elif a <= -np.pi / 2:
        a += np.pi
    return a


class LineDetector:
    """Seed 000 section IV as a per-frame estimator of the line (steps A-K).

    ``update(image_bgr, altitude_m)`` runs one cycle and returns a LineFix; ``reset()``
    forgets the confidence zone and the statistical correction (the supervisor asks for
    it when the pattern is found again after a loss). After ``max_misses`` frames without
    a fix the zone becomes the whole image by itself. While there is a zone, steps B-F
    search only a box around it (:meth:`_search_box`): ``centroids`` are that box's.
    """

    def __init__(self, params: LineParams, camera: CameraModel):
        self.params = params
        self.camera = camera
        self.reset()

    def reset(self) -> None:
        self.zone: Line | None = None  # centre line of the confidence zone (step G)
        self.zone_half_width = self.params.zone_max_px
        self.misses = 0
        self.corner_frames = 0  # frames left in which a corner's new leg is looked for
        self.corner_budget = 0  # ... and the most lenient frames left since the end seen
        self._moments: np.ndarray | None = None  # step I b accumulator
        self._line: Line | None = None  # corrected line (step I)
        self.floor = self.params.threshold_floor  # this frame's contrast floor, grey levels
        self.centroids = np.empty((0, 2))  # last frame's centroids, undistorted pixels
        self.flags = np.zeros(0, bool)  # ... and which were in the zone
        self._end_ahead = math.inf  # where the last fix's line stopped ahead, m
        self._end_px: np.ndarray | None = None  # ... its last patch, undistorted px

    # -- one cycle ---------------------------------------------------------------------
    def update(self, image_bgr: np.ndarray, altitude_m: float,
               attitude: Attitude | None = None,
               plane: tuple[float, float, float] | None = None) -> LineFix:
        """One cycle A-J. With the vehicle's ``attitude`` (roll, pitch) the rays are
        levelled before they meet the seabed, so the line errors are those of the level
        frame (DESIGN.md); without it the camera is taken as level. The rays meet the
        laser ``plane`` (camera frame) when given, else a level bed ``altitude_m`` below."""
        p = self.params
        cam = self.camera.params
        alt_ok = bool(math.isfinite(altitude_m) and altitude_m > 0)
        self.corner_frames = max(0, self.corner_frames - 1)
        alt = float(altitude_m) if alt_ok else p.nominal_altitude_m
        s = p.scale
        px_per_m = 0.5 * (cam.fx + cam.fy) * s / alt  # working-scale pixels per seabed metre

        grey = grey_image(image_bgr, p.grey_weights, s)  # A
        ridge = min(p.ridge_px * s, RIDGE_PATCH_FRAC * p.patch_length_m * px_per_m)
        grey = strip_ridges(grey, ridge)
        stats = local_stats(grey, int(round(p.threshold_window_m * px_per_m)))
        self.floor = floor = min(p.threshold_floor,
                                 p.threshold_floor_frac * _median(stats.mean.ravel()))
        expected = p.patch_length_m * p.patch_width_m * px_per_m**2
        # Just after a fix saw the line stop in view (its end, or a corner), the new leg
        # may turn any way, and is taken as the zone's continuation, not a fresh search;
        # once that end is under the camera, beyond the zone too.
        corner = self.corner_frames > 0 and self.corner_budget > 0
        self.corner_budget -= corner
        at_end = corner and self._end_ahead <= p.patch_period_m
        x0, y0, x1, y1 = (0, 0) + grey.shape[::-1] if at_end else \
            self._search_box(grey.shape, np.sqrt(p.area_max_frac * expected))
        mask = threshold_speckles(grey, stats, p.threshold_k, floor, (x0, y0, x1, y1))  # B
        mask = morphological_filter(mask, p.kernel_px)  # C
        cents, areas = speckle_contours(  # D, E, F
            mask, (p.area_min_frac * expected, p.area_max_frac * expected), p.compactness_min
        )
        cents += (x0, y0)
        axes = rope_axes(grey, stats, cents, 0.5 * p.patch_period_m * px_per_m,
                         p.rope_k, floor, p.rope_ratio)
        on_rope = axes.any(axis=1)
        cents, areas, axes = cents[on_rope], areas[on_rope], axes[on_rope]
        if len(cents) < p.min_contours:
            return self._miss()
        pts = self._undistorted((cents + 0.5) / s - 0.5)
        self.centroids = pts

        side_px = p.patch_width_m * px_per_m
        period_px = p.patch_period_m * px_per_m / s  # full-resolution pixels
        # A corner's leniency on the regularity lasts while the zone does: after a reset a
        # whole-image search over gravel finds chance lines (issue 32, gravel_offline).
        regularity_min = p.regularity_min if self.zone is not None else \
            p.acquire_regularity_min
        turn_cos = -1.0 if corner else math.cos(math.radians(p.zone_turn_max_deg))
        # A leg that stops in view (a corner's, from mid-image) covers half its line.
        support_min = p.rope_support_min * (0.5 if corner else 1.0)
        candidates = self._confidence_zone(pts, axes)  # G
        new_legs = self._new_legs(pts, axes) if at_end else []
        for k, flags in enumerate(new_legs + candidates):
            inliers = pts[flags]
            raw = fit_line(inliers)  # H
            if raw is None or self.zone is not None and abs(float(raw.d @ self.zone.d)) \
                    < turn_cos:
                continue
            keep = reject_outliers(inliers, raw, p.acquire_tol_px)
            flags[flags.nonzero()[0][~keep]] = False
            inliers = inliers[keep]
            if len(inliers) < 2:
                continue
            if period_match(inliers, raw, period_px, p.period_tol) < p.period_match_min:
                continue
            rope, support = self._rope_points(grey, stats, raw, side_px, support_min)
            used, seen = self._border_cut(grey, stats, raw, pts[flags], rope, side_px,
                                          period_px)
            if support >= support_min and span(seen, raw) >= p.min_span * cam.height \
                    and self._regularity(grey, raw, np.vstack((pts[flags], rope)), period_px,
                                         side_px / s) >= regularity_min:
                new_leg = k < len(new_legs)
                break
        else:
            found = self._follow_rope(grey, stats, pts, side_px, period_px)
            if found is None:
                return self._miss()
            flags, used = found
            new_leg = False
        if new_leg:  # a corner's new leg: the old leg's past centroids go
            self._moments = None
        self.flags = flags
        line = self._correct(used)  # I
        if line is None:
            return self._miss()
        full_area = areas[flags] / (s * s)
        self._adapt_zone(line, full_area)  # J
        if corner:  # the new leg, half in view until the vehicle is on it: keep looking
            self.corner_frames = p.corner_frames
        return self._fix(line, pts[flags], alt if alt_ok else float("nan"), attitude,
                         plane if alt_ok else None)

    def _search_box(self, shape: tuple[int, int], margin_ws: float
                    ) -> tuple[int, int, int, int]:
        """Working-scale rectangle (x0, y0, x1, y1) steps B-F search: the whole image, or
        around the confidence zone (step G), which only its centroids can enter, widened
        by ``margin_ws`` (the largest speckle kept) so that they are whole."""
        h, w = shape
        ends = None if self.zone is None else self._visible(self.zone)
        if ends is None:
            return 0, 0, w, h
        e0, e1 = ends
        und = np.array((e0, e1)) if not self.camera.has_distortion else \
            e0 + _unit_steps(9) * (e1 - e0)
        s = self.params.scale
        ws = (self._distorted(und) + 0.5) * s - 0.5
        r = self.zone_half_width * s + margin_ws
        (x0, y0), (x1, y1) = (ws.min(axis=0) - r).tolist(), (ws.max(axis=0) + r).tolist()
        x0, y0 = max(math.floor(x0), 0), max(math.floor(y0), 0)
        x1, y1 = min(math.ceil(x1) + 1, w), min(math.ceil(y1) + 1, h)
        (x0, x1), (y0, y1) = _even(x0, x1, w), _even(y0, y1, h)
        return x0, y0, x1, y1

    def _visible(self, line: Line) -> tuple[np.ndarray, np.ndarray] | None:
        """:func:`clip_to_frame` by this camera's frame, kept on the line: a candidate is
        clipped for its rope and its regularity, the fix for its output and again as
        the next cycle's zone (step K) for the search box."""
        memo = line.__dict__  # as the cached normal: one camera per detector, so one frame
        if "visible" not in memo:
            cam = self.camera.params
            memo["visible"] = clip_to_frame(line, cam.width, cam.height)
        return memo["visible"]

    # -- step G ------------------------------------------------------------------------
    def _confidence_zone(self, pts: np.ndarray, axes: np.ndarray) -> list[np.ndarray]:
        """Candidate inlier sets, best first: the best few lines through pairs of the
        zone's centroids, or of all centroids on a whole-image search (first frame or
        after a reset), which then need ``acquire_inliers``."""
        p = self.params
        if self.zone is None:
            return acquire_lines(pts, p.acquire_tol_px, p.acquire_inliers, axes,
                                 p.acquire_candidates)
        idx = (self.zone.distance(pts) <= self.zone_half_width).nonzero()[0]
        found = acquire_lines(pts[idx], p.acquire_tol_px, 2, axes[idx], p.acquire_candidates)
        out = []
        for inl in found:
            flags = np.zeros(len(pts), bool)
            flags[idx[inl]] = True
            out.append(flags)
        return out

    def _new_legs(self, pts: np.ndarray, axes: np.ndarray) -> list[np.ndarray]:
        """Step G at a corner, once the last fix's line stops within ``patch_period_m``
        ahead (steps B-F then search the whole image): candidates among the centroids
        outside the confidence zone (the old leg's) whose line passes within the zone's
        half-width of the old leg's last patch.

        Without them the old leg, still half in view while the vehicle is over the
        corner, stays the zone's first candidate until the vehicle has overrun it.
        Added to seed 000, which follows one straight line.
        """
        if self.zone is None or self._end_px is None:
            return []
        idx = np.flatnonzero(self.zone.distance(pts) > self.zone_half_width)
        if len(idx) < 2:
            return []
        out = []
        for inl in acquire_lines(pts[idx], self.params.acquire_tol_px, 2, axes[idx],
                                 self.params.acquire_candidates):
            line = fit_line(pts[idx[inl]])
            if line is None or float(line.distance(self._end_px[None])[0]) > \
                    self.zone_half_width:
                continue
            flags = np.zeros(len(pts), bool)
            flags[idx[inl]] = True
            out.append(flags)
        return out

    def _follow_rope(self, grey: np.ndarray, stats: LocalStats, pts: np.ndarray,
                     side_px: float, period_px: float
                     ) -> tuple[np.ndarray, np.ndarray] | None:
        """Step G when no pair of the zone's centroids gives a line: the last fix (the
        zone's centre line, step K) is the candidate, and the rope along it decides.

        Caustics dim some patches below the threshold of step B and merge others with
        the lit seabed beside them, so a frame can leave the zone with fewer than two
        patches while the dark rope runs on under the light. The rope centres found
        across the last fix (:meth:`_rope_points`) must cover ``rope_support_min`` of the
        visible stretch; the zone's centroids within ``acquire_tol_px`` of the line
        through them join them and must match the pattern's period; the stretch they
        cover must reach ``min_span``. Returns the inlier flags and the points to fit
        (step H), or None.
        """
        p = self.params
        if self.zone is None:
            return None
        rope, support = self._rope_points(grey, stats, self.zone, side_px,
                                          p.rope_support_min)
        raw = fit_line(rope)
        if raw is None or support < p.rope_support_min:
            return None
        flags = raw.distance(pts) <= p.acquire_tol_px
        if period_match(pts[flags], raw, period_px, p.period_tol) < p.period_match_min:
            return None
        used, seen = self._border_cut(grey, stats, raw, pts[flags], rope, side_px,
                                      period_px)
        if span(seen, raw) < p.min_span * self.camera.params.height:
            return None
        if self._regularity(grey, raw, np.vstack((pts[flags], rope)), period_px,
                            side_px / p.scale) < p.regularity_min:
            return None
        return flags, used

    def _rope_points(self, grey: np.ndarray, stats: LocalStats, line: Line, side_px: float,
                     support_min: float = 0.0) -> tuple[np.ndarray, float]:
        """:func:`rope_points` along a line in undistorted full-resolution pixels: the
        rope centres within ``acquire_tol_px`` of the line fitted through them, in the
        same coordinates, and their fraction of the stations (the rope support). A
        dark band under a caustic-lit patch chain gives scattered centres. When the
        centres found cannot reach ``support_min`` (the fit only removes some), none
        are fitted: no centre and no support are returned."""
        p = self.params
        ends = self._visible(line)
        if ends is None:
            return np.empty((0, 2)), 0.0
        e0, e1 = ends
        n = max(2, int(np.hypot(*(e1 - e0)) / ROPE_STEP_PX))
        und = e0 + _unit_steps(n) * (e1 - e0)
        ws = (self._distorted(und) + 0.5) * p.scale - 0.5
        rope, stations = rope_points(grey, ws, line.normal, side_px, p.rope_ratio,
                                     self.floor, stats.black)
        if len(rope) < 2 or len(rope) / stations < support_min:
            return np.empty((0, 2)), 0.0
        rope = self._undistorted((rope + 0.5) / p.scale - 0.5)
        fit = fit_line(rope)
        if fit is None:
            return np.empty((0, 2)), 0.0
        rope = rope[fit.distance(rope) <= p.acquire_tol_px]
        return rope, len(rope) / stations

    def _border_cut(self, grey: np.ndarray, stats: LocalStats, line: Line,
                    patches: np.ndarray, rope: np.ndarray, side_px: float, period_px: float
                    ) -> tuple[np.ndarray, np.ndarray]:
        """The points to fit (step H) and those of the axis in view (``min_span``), where
        the frame's border cuts the rope along ``line`` (:mod:`companion.vision.rope_cut`).

        ``patches`` and ``rope`` (undistorted full-resolution pixels) are the candidate's
        centroids and rope centres: both sets are these points unless at least
        :data:`MIN_CUT_SECTIONS` sections across the line at its rope stations end at the
        border. Then the rope centres within a scan of the border give way to the
        sections' axis points, the patches whose band the border cuts are left out, the
        points beyond ``acquire_tol_px`` of the line through the rest are dropped, and of
        the axis points only those :data:`IN_VIEW_MARGIN_PX` inside the frame count
        towards the span, with where the line through the points leaves that frame
        (:func:`~companion.vision.rope_cut.axis_in_view`; ``period_px`` full-resolution
        pixels): a rope along the edge with less than ``min_span`` of its axis in view is
        not reported, and one reported lies on its axis.
        """
        p = self.params
        used = np.vstack((patches, rope))
        cam = self.camera.params
        ends = clip_to_frame(line, cam.width, cam.height)
        if ends is None:
            return used, used
        e0, e1 = ends
        n = max(2, int(np.hypot(*(e1 - e0)) / ROPE_STEP_PX))
        stations = self._working(e0 + np.linspace(0.0, 1.0, n)[:, None] * (e1 - e0))
        scan = SCAN_WIDTHS * side_px
        near = near_border(stations, line.normal, scan, grey.shape, along=True)
        if np.count_nonzero(near) < MIN_CUT_SECTIONS:
            return used, used
        sec = cross_sections(grey, stations[near], line.normal, side_px, p.rope_ratio,
                             self.floor, stats.black)
        if np.count_nonzero(sec.cut) < MIN_CUT_SECTIONS:
            return used, used
        band = 0.5 * BAND_WIDTH_FACTOR * side_px + 1.0
        patches = patches[~near_border(self._working(patches), line.normal, band, grey.shape)]
        rope = rope[~near_border(self._working(rope), line.normal, scan, grey.shape)]
        real = (sec.centre + 0.5) / p.scale - 0.5  # distorted full-resolution pixels
        axis = self._undistorted(real)
        x, y = real[:, 0], real[:, 1]
        m = IN_VIEW_MARGIN_PX
        in_view = (x >= m) & (x <= cam.width - 1 - m) & (y >= m) & (y <= cam.height - 1 - m)
        used = np.vstack((patches, rope, axis))
        fit = fit_line(used)  # the line through them, then through those near it
        close = np.zeros(len(used), bool) if fit is None else \
            reject_outliers(used, fit, p.acquire_tol_px)
        fit = fit_line(used[close])
        close = np.zeros(len(used), bool) if fit is None else \
            fit.distance(used) <= p.acquire_tol_px
        seen = close & np.concatenate((np.ones(len(patches) + len(rope), bool), in_view))
        if fit is None or not seen.any():
            return used[close], used[seen]
        inner = clip_to_frame(Line(fit.c - m, fit.d), cam.width - 2 * m, cam.height - 2 * m)
        if inner is None:
            return used[close], used[seen]
        t = (used - fit.c) @ fit.d
        exits = sorted(((float((e + m - fit.c) @ fit.d), e + m) for e in inner),
                       key=lambda x: x[0])
        reach = [0.5 * period_px if crossing_sine(e, fit.d, cam.width - 1, cam.height - 1)
                 >= CARRY_MIN_SINE else 0.0 for _, e in exits]
        lo, hi = axis_in_view(t[seen], t[close & ~seen], [x for x, _ in exits], reach)
        ends = fit.c + np.array([[lo], [hi]]) * fit.d
        return used[close], np.vstack((used[seen], ends))

    def _working(self, und: np.ndarray) -> np.ndarray:
        """Undistorted full-resolution pixels to (distorted) working-scale pixels."""
        return (self._distorted(und) + 0.5) * self.params.scale - 0.5

    def _regularity(self, grey: np.ndarray, line: Line, used: np.ndarray,
                    period_px: float, width_px: float) -> float:
        """:func:`band_regularity` of the grey image along ``line`` (undistorted
        full-resolution pixels) over the whole periods the points ``used`` cover, each
        station the mean of three samples across the rope (its centre and a quarter of
        ``width_px`` to either side)."""
        ends = self._visible(line)
        if ends is None or len(used) < 2:
            return 0.0
        t = (used - line.c) @ line.d
        lo, hi = (ends[0] - line.c) @ line.d, (ends[1] - line.c) @ line.d
        lo, hi = max(float(t.min()) - 0.5 * period_px, min(lo, hi)), \
            min(float(t.max()) + 0.5 * period_px, max(lo, hi))
        k = math.floor((hi - lo) / period_px)
        if k < 1:
            return 0.0
        m = REGULARITY_STATIONS * k
        ts = 0.5 * (lo + hi) + period_px * _centred_steps(m) / REGULARITY_STATIONS
        q = 0.25 * width_px
        across = np.array((-q, 0.0, q))
        und = (line.c + ts[:, None] * line.d)[:, None, :] + across[None, :, None] * line.normal
        ws = (self._distorted(und.reshape(-1, 2)) + 0.5) * self.params.scale - 0.5
        h, w = grey.shape
        xy = np.minimum(np.maximum(np.rint(ws), 0), _frame_limits(w, h)[:, 0, 0]).astype(np.intp)
        g = _row_means(grey[xy[:, 1], xy[:, 0]].astype(np.float32).reshape(m, 3))
        return band_regularity(g, ts, period_px)

    def _undistorted(self, px: np.ndarray) -> np.ndarray:
        """Real (distorted) full-resolution pixels to undistorted pixels."""
        if not self.camera.has_distortion:
            return px
        cam = self.camera.params
        xn = self.camera.normalize(px)
        return np.column_stack((xn[:, 0] * cam.fx + cam.cx, xn[:, 1] * cam.fy + cam.cy))

    def _distorted(self, und: np.ndarray) -> np.ndarray:
        """Undistorted full-resolution pixels to real (distorted) pixels."""
        if not self.camera.has_distortion:
            return und
        cam = self.camera.params
        rays = np.column_stack(((und[:, 0] - cam.cx) / cam.fx, (und[:, 1] - cam.cy) / cam.fy,
                                np.ones(len(und))))
        return self.camera.project(rays)

    # -- step I ------------------------------------------------------------------------
    def _correct(self, pts: np.ndarray) -> Line | None:
        p = self.params
        if p.correction == "forgetting":
            # Exponentially weighted total least squares over the past cycles' centroids:
            # a cycle's centroids weigh lambda^k after k cycles.
            m = moments(pts)
            if self._moments is not None:
                m = m + p.forgetting_factor * self._moments
            line = fit_line_moments(m)
            if line is not None:
                self._moments = m
        else:
            raw = fit_line(pts)
            line = raw if self._line is None or raw is None else affine_average(
                raw, self._line, p.affine_lambda
            )
        self._line = line
        return line

    # -- step J ------------------------------------------------------------------------
    def _adapt_zone(self, line: Line, areas_full_px: np.ndarray) -> None:
        p = self.params
        if len(areas_full_px):  # else (the rope alone, :meth:`_follow_rope`) unchanged
            half = p.zone_gain * math.sqrt(float(areas_full_px.sum()) / len(areas_full_px))
            self.zone_half_width = float(min(max(half, p.zone_min_px), p.zone_max_px))
        self.zone = line
        self.misses = 0

    def _miss(self) -> LineFix:
        """Step K without a fix: widen the zone; after ``max_misses`` forget it."""
        p = self.params
        self.misses += 1
        self.flags = np.zeros(len(self.centroids), bool)
        self.zone_half_width = min(self.zone_half_width * p.zone_growth, p.zone_max_px)
        if self.misses >= p.max_misses:
            corner = self.corner_frames, self.corner_budget
            self.reset()
            self.misses = p.max_misses
            self.corner_frames, self.corner_budget = corner
        return LineFix(ok=False)

    # -- output ------------------------------------------------------------------------
    def _fix(self, line: Line, patches: np.ndarray, altitude_m: float,
             attitude: Attitude | None, plane: tuple[float, float, float] | None
             ) -> LineFix:
        """The output of the cycle: errors of the line through the frame, and where it
        ends if it ends in view (:func:`end_ahead`); ``patches`` are the zone's centroids
        (undistorted full-resolution pixels)."""
        ends = self._visible(line)
        if ends is None:
            return self._miss()
        e0, e1 = ends
        mid = self._distorted(0.5 * (e0 + e1)[None])[0]
        offset = angle = float("nan")
        ahead = float("inf")
        middle = (float("nan"), float("nan"))
        if math.isfinite(altitude_m):
            und = np.empty((len(patches) + 2, 2))
            und[0], und[1], und[2:] = e0, e1, patches
            level = level_seabed_points(und, self.camera, altitude_m, attitude, plane)
            offset, angle = line_errors(level[0], level[1])
            ahead = end_ahead(level[:2, 0], level[2:, 0], self.params.patch_period_m)
            if len(patches):  # the means as np.mean makes them
                middle = (float(np.add.reduce(level[2:, 0])) / len(patches),
                          float(np.add.reduce(level[2:, 1])) / len(patches))
                self._end_px = patches[int(level[2:, 0].argmax())]
        self._end_ahead = ahead
        if math.isfinite(ahead):
            self.corner_frames = self.params.corner_frames
            self.corner_budget = CORNER_BUDGET * self.params.corner_frames
        return LineFix(
            ok=True, alpha_rad=slant(line.d), midpoint_px=(float(mid[0]), float(mid[1])),
            offset_m=offset, angle_rad=angle, n_centroids=len(patches), end_ahead_m=ahead,
            middle_m=middle,
        )


def end_ahead(ends_x: np.ndarray, patches_x: np.ndarray, period_m: float) -> float:
    """How far ahead the line ends in view, or inf when it runs on out of the frame.

    ``ends_x`` are the body-x (forward, m) of the fitted line's two ends where the frame
    clips it, ``patches_x`` those of the pattern's patches on it. A line that leaves the
    frame ahead has patches up to about one period from the frame's edge; a gap of more
    than 1.5 periods there means the line stops in the view (its end, or a bend's corner,
    whose new leg lies outside the confidence zone): its last patch is returned.

    Added to seed 000, whose sensor gives the errors only: the follower slows before a
    bend or the end instead of after it.
    """
    if len(patches_x) == 0:
        return float("inf")
    last = float(patches_x.max())
    return last if float(ends_x.max()) - last > 1.5 * period_m else float("inf")


def level_seabed_points(und_px: np.ndarray, camera: CameraModel, altitude_m: float,
                        attitude: Attitude | None,
                        plane: tuple[float, float, float] | None = None) -> np.ndarray:
    """Seabed points (N, 3) seen at undistorted pixels, in the vehicle's level frame.

    The camera rays are rotated to the body frame (``R_body_cam``), then to the level
    (yaw-only) frame with ``R_level_body = rotation_rpy(roll, pitch, 0)``, and met with
    the seabed: the laser ``plane`` ``Z = aX + bY + c`` (camera frame, seed 001 eq. 6)
    when given, so that a sloping bed's points lie where the bed is (issue 32), else the
    horizontal plane ``altitude_m`` below the camera. Level attitude when None.
    """
    cam = camera.params
    rays = np.empty((len(und_px), 3))
    rays[:, 0] = (und_px[:, 0] - cam.cx) / cam.fx
    rays[:, 1] = (und_px[:, 1] - cam.cy) / cam.fy
    rays[:, 2] = 1.0
    R = camera.R_body_cam
    if attitude is not None:
        R = rotation_rpy(attitude.roll, attitude.pitch, 0.0) @ R
    level = rays @ R.T
    if plane is not None:
        a, b, c = plane
        den = 1.0 - a * rays[:, 0] - b * rays[:, 1]
        if c > 0 and bool((den > PLANE_MIN_COS).all()):
            return level * (c / den)[:, None]
    return level * (altitude_m / level[:, 2:3])


def affine_average(raw: Line, prev: Line, lam: float) -> Line:
    """Step I a: ``x_hat = lam x + (1 - lam) x_hat_prev`` on the line's normal parameters.

    The parameters are the normal angle and the signed distance from the previous line's
    point; the raw direction is first flipped to the same sense as the previous one.
    """
    d = raw.d if raw.d @ prev.d >= 0 else -raw.d
    phi_raw = np.arctan2(d[1], d[0])
    phi_prev = np.arctan2(prev.d[1], prev.d[0])
    dphi = (phi_raw - phi_prev + np.pi) % (2 * np.pi) - np.pi
    phi = phi_prev + lam * dphi
    n_new = np.array([-np.sin(phi), np.cos(phi)])
    # Offsets of both lines measured at the raw centroid, along the blended normal.
    rho_raw = raw.c @ n_new
    rho_prev = prev.c @ n_new
    rho = lam * rho_raw + (1.0 - lam) * rho_prev
    c = raw.c + (rho - rho_raw) * n_new
    return Line(c, np.array([np.cos(phi), np.sin(phi)]))
