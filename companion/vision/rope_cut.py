"""The rope's cross-section where the frame's border cuts it (added to seed 000, steps G-H).

A rope running along the frame's edge shows only its inner part: the centres of its dark
band (:func:`companion.vision.line_geometry.rope_points`) and of its cut patches lie off
its axis, towards the inside, and the stretch they cover is longer than the stretch of
the axis in view. Across the rope, at stations along a candidate line, the dark run about
the rope's known width is measured: where it ends at the border, the axis lies half that
width beyond its inner edge; where it ends inside the frame on both sides, at its middle.
Working-scale pixels throughout.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

SCAN_WIDTHS = 1.5  # a station is scanned this many rope widths to either side
MIN_CUT_FRAC = 0.25  # a cut section shows at least this fraction of the rope's width
MIN_WIDTH_FRAC = 0.6  # a whole section is at least this fraction of the rope's width wide
MAX_WIDTH_FRAC = 1.4  # ... and a section at most this many widths
# An axis point is in view this far inside the frame (full-resolution pixels): its noise
# (~0.5 px across) moves a rope's exit from the frame by 1/tan of the angle it meets the
# border at, 7-15 px where it runs along the edge.
IN_VIEW_MARGIN_PX = 1.0
MIN_CUT_SECTIONS = 3  # a rope along the border is cut at station after station (6 px)
# An end of the axis in view without a point out of view beyond it is carried to the border
# only where the axis crosses it at least this steeply (sine of the angle): the exit of a
# line grazing the border is not known from the line.
CARRY_MIN_SINE = 0.5


@dataclass(frozen=True)
class CrossSections:
    """The rope's axis at the stations where a section was found (working-scale pixels)."""

    centre: np.ndarray  # (K, 2): the axis, from the inner edge where cut, else the middle
    cut: np.ndarray  # (K,) bool: the section ends at the frame's border
    station: np.ndarray  # (K,) int: the station it was found at


def near_border(points: np.ndarray, normal: np.ndarray, reach: float,
                shape: tuple[int, int], along: bool = False) -> np.ndarray:
    """Flags (N,): ``points`` ± ``reach`` along ``normal`` leave the image of ``shape``;
    ``along``: across a border the line meets at a sine below :data:`CARRY_MIN_SINE` (it
    runs along it; near a steep exit the section's cut is the exit, not a cut width)."""
    h, w = shape
    sides = abs(float(normal[1])) < CARRY_MIN_SINE or not along  # |d_x| = |n_y|
    ends = abs(float(normal[0])) < CARRY_MIN_SINE or not along
    out = np.zeros(len(points), bool)
    for sign in (-1.0, 1.0):
        q = points + sign * reach * normal
        if sides:
            out |= (q[:, 0] < 0) | (q[:, 0] > w - 1)
        if ends:
            out |= (q[:, 1] < 0) | (q[:, 1] > h - 1)
    return out


def cross_sections(grey: np.ndarray, stations: np.ndarray, normal: np.ndarray,
                   width: float, ratio: float, floor: float, black: float) -> CrossSections:
    """The rope's sections across a line at ``stations`` (M, 2), unit ``normal``.

    Each station is sampled (bilinear) at whole-pixel offsets up to :data:`SCAN_WIDTHS`
    rope ``width`` to either side. The rope's level is the darkest sample in the frame,
    the bed's their median (the rope covers a third of the scan), grey levels above
    ``black``; a station whose rope is not darker than ``ratio`` times, and by ``floor``
    than, the bed has none. The section is the run below half-way between the two levels
    nearest the station (within a width of it), its edges interpolated where they cross
    that level. Cut by the border on one side (the run reaches the frame's last sample)
    it gives the axis half a ``width`` beyond its inner edge; inside on both sides, its
    middle. None when cut on both sides or reaching the scan's end inside the frame,
    when wider than :data:`MAX_WIDTH_FRAC` widths, or narrower than :data:`MIN_CUT_FRAC`
    (cut) or :data:`MIN_WIDTH_FRAC` (whole) of one.
    """
    h, w = grey.shape
    reach = int(np.ceil(SCAN_WIDTHS * width))
    off = np.arange(-reach, reach + 1, dtype=np.float32)
    n_off = len(off)
    none = CrossSections(np.empty((0, 2)), np.zeros(0, bool), np.zeros(0, int))
    x = (stations[:, 0, None] + off * normal[0]).astype(np.float32)
    y = (stations[:, 1, None] + off * normal[1]).astype(np.float32)
    inside = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    kept = np.flatnonzero(inside[:, reach])  # the station itself in the frame
    if len(kept) == 0:
        return none
    stations, x, y, inside = stations[kept], x[kept], y[kept], inside[kept]
    g = cv2.remap(grey, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    g = g.astype(np.float32) - np.float32(black)
    rope_level = np.where(inside, g, np.inf).min(axis=1)
    # The median of each station's samples in the frame (np.nanmedian's, without its cost).
    ordered = np.sort(np.where(inside, g, np.inf), axis=1)
    count = np.count_nonzero(inside, axis=1)
    rows = np.arange(len(g))
    bed = 0.5 * (ordered[rows, (count - 1) // 2] + ordered[rows, count // 2])
    level = 0.5 * (rope_level + bed)
    dark = inside & (g < level[:, None])
    near = dark & (np.abs(off) <= width)
    k = np.flatnonzero(near.any(axis=1) & (rope_level < ratio * bed)
                       & (rope_level < bed - floor))
    if len(k) == 0:
        return none
    start = np.argmin(np.where(near[k], np.abs(off), np.inf), axis=1)
    lo, hi = _run_ends(dark[k], start)
    before, after = np.maximum(lo - 1, 0), np.minimum(hi + 1, n_off - 1)
    cut_lo = (lo > 0) & ~inside[k, before]
    cut_hi = (hi < n_off - 1) & ~inside[k, after]
    closed_lo = (lo > 0) & inside[k, before]
    closed_hi = (hi < n_off - 1) & inside[k, after]
    gk, lk = g[k], level[k]
    e_lo = off[lo] - _crossing(gk[np.arange(len(k)), lo], gk[np.arange(len(k)), before], lk)
    e_hi = off[hi] + _crossing(gk[np.arange(len(k)), hi], gk[np.arange(len(k)), after], lk)
    shown = e_hi - e_lo
    cut = cut_lo | cut_hi
    good = (cut_lo | closed_lo) & (cut_hi | closed_hi) & ~(cut_lo & cut_hi) \
        & (shown <= MAX_WIDTH_FRAC * width) \
        & (shown >= np.where(cut, MIN_CUT_FRAC, MIN_WIDTH_FRAC) * width)
    o = np.where(cut_lo, e_hi - 0.5 * width, np.where(cut_hi, e_lo + 0.5 * width,
                                                       0.5 * (e_lo + e_hi)))
    k, o = k[good], o[good]
    return CrossSections(stations[k] + o[:, None] * normal, cut[good], kept[k])


def _crossing(inner: np.ndarray, outer: np.ndarray, level: np.ndarray) -> np.ndarray:
    """Where, from 0 at the run's last sample ``inner`` to 1 at the next ``outer``, the
    grey crosses ``level`` (linear; 0.5 without a step between them, or the next sample
    outside the frame)."""
    step = outer - inner
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (level - inner) / step
    return np.where(np.isfinite(t) & (step > 0), np.clip(t, 0.0, 1.0), 0.5)


def _run_ends(rope: np.ndarray, start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First and last index of the run of True in each row of ``rope`` through ``start``."""
    n = rope.shape[1]
    idx = np.arange(n)
    gap = ~rope
    # The last gap before the start and the first after it bound the run.
    before = np.where(gap & (idx < start[:, None]), idx, -1).max(axis=1)
    after = np.where(gap & (idx > start[:, None]), idx, n).min(axis=1)
    return before + 1, after - 1


def axis_in_view(t_in: np.ndarray, t_out: np.ndarray, t_frame: list[float],
                 reach: list[float]) -> tuple[float, float]:
    """Extent along the axis of its stretch in view, from the abscissae of its points in
    view ``t_in`` and out of view ``t_out``: that of ``t_in``, each end carried on to
    where the line leaves the frame (``t_frame``, its two ends, in order), but not past
    the next point out of view, and without one only if the frame is within that end's
    ``reach`` (a patch and its neighbouring stations leave gaps of up to about half a
    pattern period). The axis leaves the frame where its sections are not measured
    (across a patch), and where it meets the border at a grazing angle a point's noise
    moves its exit by 1/tan of that angle; the line through all points does not.
    """
    lo, hi = float(t_in.min()), float(t_in.max())
    a, b = t_frame
    beyond = t_out[t_out > hi]
    if beyond.size:
        hi = max(hi, min(b, float(beyond.min())))
    elif b - hi <= reach[1]:
        hi = max(hi, b)
    before = t_out[t_out < lo]
    if before.size:
        lo = min(lo, max(a, float(before.max())))
    elif lo - a <= reach[0]:
        lo = min(lo, a)
    return lo, hi


def crossing_sine(end: np.ndarray, direction: np.ndarray, width: float, height: float
                  ) -> float:
    """Sine of the angle a line of unit ``direction`` meets the frame's border at, at its
    ``end`` on that border (a frame ``width`` x ``height``, pixels from 0)."""
    dx = min(abs(float(end[0])), abs(float(end[0]) - width))
    dy = min(abs(float(end[1])), abs(float(end[1]) - height))
    return abs(float(direction[0])) if dx <= dy else abs(float(direction[1]))
