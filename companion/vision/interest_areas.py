"""Natural interest areas: detection and tracking of tokens (Caccia, seed 001, section 5).

Detection (Misu et al., as the paper summarizes it): a band-pass of averaging with
sub-sampling (eq. 9) and the 8-neighbour Laplacian (eq. 10), its local variance as contrast,
templates by variance above a threshold with inhibition near chosen ones, sought only in
grid sub-images free of tokens and spots; added: with texture in two directions (Shi-Tomasi).
Tracking: normalized correlation climbed from the linear-motion prediction
(:mod:`companion.vision.correlation`), a parabolic sub-pixel peak refined by Gauss-Newton
outside caustics (added); a token is dropped on a weak peak, one on the search border, on
leaving the image or meeting a laser spot (they stay still while the seabed moves); a
template is kept for ``template_life`` frames, then cut again at its match: the pairs it
spans share its own error (a codec's blocks), which cancels in their sum. Both run on
:mod:`companion.vision.tracking_image` (added), whose caustic filters are on only while the
frame shows caustics; windows with a bright intruder (marine snow) are clipped, and left
out of the motion where snow is common.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from companion.params import param
from companion.vision import correlation
from companion.vision.camera import CameraModel
from companion.vision.pyramid import downscale
from companion.vision.tracking_image import (
    bright_intruder,
    bright_ridge_ratio,
    channel_windows,
    clip_bright_tail,
    filter_margin,
    log_levels,
    tracked_channel,
    tracking_image,
    tracking_windows,
    window_tails,
)

# 8-neighbour Laplacian (eq. 10): the sum over the 3x3 neighbourhood minus 9 times the centre.
_LAPLACIAN_8 = np.ones((3, 3), np.float32)
_LAPLACIAN_8[1, 1] = -8.0

_TRIES = 32  # best-variance pixels tried per sub-image
_HEAD = 4  # of which first tested against the tokens' inhibition, the others if needed
_CROPS = 6  # up to this many sub-images searched at once, the structure test on crops
# The structure tensor is summed on the frame halved: a joint is a structure of the
# template's size, and a quarter of the pixels cost a quarter.
_STRUCTURE_SCALE = 2


@dataclass(frozen=True)
class TokenParams:
    channel: str = param("green", "image channel tracked", choices=("green", "grey"))
    ridge_px: int = param(
        7, "grey opening of the log image: bright ridges (caustic folds) thinner than this "
        "are removed, pixels; 0 = off", lo=0, hi=99,
    )
    highpass_px: int = param(
        9, "box size of the high-pass on the opened log image (removes the caustics' glow "
        "and slow light changes), pixels; 0 = off", lo=0, hi=99,
    )
    caustics_ratio: float = param(
        1.25, "the opening and high-pass are used while the frame's bright/dark fine-detail "
        "ratio exceeds this (caustics add bright ridges only; switching on above +0.05, "
        "off below -0.05); 0 = always", lo=0.0, hi=100.0,
    )
    snow_clip_k: float = param(
        2.0, "a window whose bright tail outweighs its dark one (marine snow) is clipped at "
        "its median + this many robust deviations; 0 = off", lo=0.0, hi=100.0,
    )
    snow_asymmetry: float = param(
        1.5, "... outweighs: its 99th percentile lies this many times as far above the "
        "median as its 1st lies below", lo=1.0, hi=100.0,
    )
    snow_refuse_asymmetry: float = param(
        2.0, "a new token's template whose bright tail outweighs its dark one this many "
        "times is refused (marine snow; pale stones and the line's patches reach ~1.5)",
        lo=1.0, hi=100.0,
    )
    snow_exclude_asymmetry: float = param(
        1.2, "a token whose window or template has a bright tail this many times its dark "
        "one is tracked but left out of the motion; 0 = never", lo=0.0, hi=100.0,
    )
    snow_min_clean: int = param(
        5, "... while at least this many other tokens are left", lo=1, hi=1000,
    )
    snow_fraction: float = param(
        0.45, "... on frames where at least this fraction of the tokens has one (marine "
        "snow; a seabed's pale stones and pits and the line's patches give fewer)",
        lo=0.0, hi=1.0,
    )
    grid_cols: int = param(8, "sub-images across the image", lo=1, hi=32)
    grid_rows: int = param(5, "sub-images down the image", lo=1, hi=32)
    template_px: int = param(32, "token (template) side, pixels", lo=8, hi=128)
    subsample: int = param(
        4, "averaging and sub-sampling interval S of the detection band-pass (eq. 9), "
        "pixels", lo=1, hi=16,
    )
    min_variance: float = param(
        4.5, "local variance of the band-pass image a new token must exceed", lo=0.0, hi=1e6
    )
    min_structure_ratio: float = param(
        0.3, "a new token's window must hold structure in two directions: the smaller "
        "eigenvalue of its structure tensor at least this fraction of the larger (on a "
        "straight edge or a joint a match slides along it); 0 = off", lo=0.0, hi=1.0,
    )
    min_template_std: float = param(
        1.0, "templates flatter than this standard deviation (tracking-image levels) are "
        "refused", lo=0.0, hi=128.0,
    )
    min_correlation: float = param(
        0.75, "tracking fails below this normalized correlation", lo=0.0, hi=1.0
    )
    subpixel_iterations: int = param(
        2, "Gauss-Newton steps refining each match's parabolic sub-pixel peak while the "
        "caustic filters are off (0: the parabola alone)", lo=0, hi=20,
    )
    search_radius_px: int = param(
        4, "half-size of the search around the predicted position, pixels", lo=1, hi=200,
    )
    initial_search_radius_px: int = param(
        16, "search half-size around the phase-correlation guess while no token motion is "
        "known yet, pixels", lo=1, hi=300,
    )
    template_life: int = param(
        2, "frames a token's template is kept before it is cut again at the match (1: "
        "every frame)", lo=1, hi=1000,
    )
    max_tokens: int = param(40, "most tokens tracked at once", lo=1, hi=1000)
    spawn_interval: int = param(
        3, "frames between searches for new tokens (every frame below min_tokens)",
        lo=1, hi=100,
    )
    min_tokens: int = param(8, "below this many tokens new ones are sought at once", lo=0, hi=1000)
    inhibit_px: float = param(
        24.0, "a new token is refused this close to another token, pixels", lo=0.0, hi=1000.0,
    )
    exclude_radius_px: float = param(
        10.0, "radius of a laser spot's neighbourhood no template may overlap, pixels",
        lo=0.0, hi=200.0,
    )


def laplacian_8(img: np.ndarray) -> np.ndarray:
    """The 8-neighbour Laplacian (eq. 10, the band-pass's high-pass), float32."""
    return cv2.filter2D(img.astype(np.float32), cv2.CV_32F, _LAPLACIAN_8,
                        borderType=cv2.BORDER_REPLICATE)


def local_variance(img: np.ndarray, window: int) -> np.ndarray:
    """Variance of ``img`` in a sliding ``window`` x ``window`` box (E[I^2] - E[I]^2)."""
    mean = cv2.boxFilter(img, cv2.CV_32F, (window, window), borderType=cv2.BORDER_REFLECT)
    sq = cv2.sqrBoxFilter(img, cv2.CV_32F, (window, window), borderType=cv2.BORDER_REFLECT)
    return np.maximum(sq - mean * mean, 0.0)


def structure_ratio(img: np.ndarray, blocks: int, at: np.ndarray) -> np.ndarray:
    """Smaller over larger eigenvalue of the structure tensor summed over a box (Shi and
    Tomasi's test for a window that can be tracked in both directions), float32 in [0, 1],
    at the 2 x 2 pixel blocks of the uint8 ``img`` of flat indices ``at`` (any shape, on
    the grid of its blocks), each box ``blocks`` x ``blocks`` of them.

    The gradient products are summed over the blocks (an exact area halving of integer
    products) and boxed on that grid, a quarter of the pixels; the eigenvalues only ``at``.
    """
    gx = cv2.Sobel(img, cv2.CV_16S, 1, 0, ksize=3, borderType=cv2.BORDER_REFLECT)
    gy = cv2.Sobel(img, cv2.CV_16S, 0, 1, ksize=3, borderType=cv2.BORDER_REFLECT)
    h, w = img.shape[0] // 2, img.shape[1] // 2
    box = {"ksize": (blocks, blocks), "normalize": False, "borderType": cv2.BORDER_REFLECT}
    a, b, c = (4 * cv2.boxFilter(cv2.resize(cv2.multiply(g, f, dtype=cv2.CV_32F)[:2 * h, :2 * w],
                                            (w, h), interpolation=cv2.INTER_AREA),
                                 cv2.CV_32F, **box).ravel()[at]
               for g, f in ((gx, gx), (gx, gy), (gy, gy)))
    half_trace = 0.5 * (a + c)
    root = np.sqrt(0.25 * (a - c) ** 2 + b * b)
    return (half_trace - root) / np.maximum(half_trace + root, 1e-12)


def parabolic_peaks(patches: np.ndarray) -> np.ndarray:
    """Sub-pixel offsets (N, 2) of correlation peaks from their 3x3 neighbourhoods (N, 3, 3),
    by 1-D parabolas through the peak and its neighbours in x and in y."""
    c0 = patches[:, 1, 1]
    cm = np.stack((patches[:, 1, 0], patches[:, 0, 1]), axis=1)
    cp = np.stack((patches[:, 1, 2], patches[:, 2, 1]), axis=1)
    den = cm - 2.0 * c0[:, None] + cp
    safe = np.where(den < 0, den, -1.0)
    return np.where(den < 0, 0.5 * (cm - cp) / safe, 0.0)


def _rows(idx: np.ndarray, *arrays: np.ndarray) -> list[np.ndarray]:
    """``a[idx]`` of each array, the array itself when ``idx`` takes every row in order."""
    every = len(idx) == len(arrays[0]) and (len(idx) == 0 or idx[-1] == len(idx) - 1)
    return [a if every else a[idx] for a in arrays]


class TokenTracker:
    """Keeps up to one token per sub-image and tracks them from frame to frame.

    Positions are template centres in pixels: a template of side T whose top-left pixel
    is ``(x0, y0)`` is centred on ``(x0 + (T - 1) / 2, y0 + (T - 1) / 2)``.
    """

    def __init__(self, params: TokenParams, camera: CameraModel):
        self.params = params
        self.width, self.height = camera.params.width, camera.params.height
        self._frame_interval = 1.0 / camera.params.fps  # the camera's, seconds
        self._t = params.template_px
        self.caustics: bool | None = None  # whether the caustic filters are on
        self._cells, self._cell_members, self._centres = self._cell_layout()
        cw, ch = self.width / params.grid_cols, self.height / params.grid_rows
        self._cell_centres = (np.array(self._cells) + 0.5) * (cw, ch)
        # Each sub-sampled pixel's nearest 2 x 2 block of the frame halved (the structure
        # test; the block's top-left pixel is the nearest even one).
        f = _STRUCTURE_SCALE
        hw = (self.height // f // 2, self.width // f // 2)
        cx, cy = (np.rint(((self._centres + 0.5) / f - 1.0) / 2).astype(int)).T
        self._structure_index = (np.clip(cy, 0, hw[0] - 1) * hw[1]
                                 + np.clip(cx, 0, hw[1] - 1))
        # Each sub-image's members' blocks: first and last row, first and last column.
        by, bx = np.divmod(self._structure_index[self._cell_members], hw[1])
        real = self._cell_members < len(self._centres) - 1
        big = np.iinfo(np.int64).max
        self._cell_blocks = np.stack((np.where(real, by, big).min(axis=1),
                                      np.where(real, by, -1).max(axis=1),
                                      np.where(real, bx, big).min(axis=1),
                                      np.where(real, bx, -1).max(axis=1)), axis=1)
        self.reset()

    def _cell_layout(self) -> tuple[list[tuple[int, int]], np.ndarray, np.ndarray]:
        """The sub-images (column, row), row by row; for each, the flat indices of the
        sub-sampled pixels whose window centre lies in it and whose template lies inside
        the image (padded with the index one past the last pixel); every pixel's centre."""
        p, t, s = self.params, self._t, self.params.subsample
        gh, gw = self.height // s, self.width // s
        cy = np.arange(gh) * s + s / 2 - 0.5
        cx = np.arange(gw) * s + s / 2 - 0.5
        half = (t - 1) / 2 + 1
        inside = (((cy >= half) & (cy <= self.height - 1 - half))[:, None]
                  & ((cx >= half) & (cx <= self.width - 1 - half))[None, :]).ravel()
        cw, ch = self.width / p.grid_cols, self.height / p.grid_rows
        cells, lists = [], []
        for row in range(p.grid_rows):
            for col in range(p.grid_cols):
                c0, c1 = int(np.ceil(col * cw / s - 0.5)), int(np.ceil((col + 1) * cw / s - 0.5))
                r0, r1 = int(np.ceil(row * ch / s - 0.5)), int(np.ceil((row + 1) * ch / s - 0.5))
                idx = (np.arange(r0, r1)[:, None] * gw + np.arange(c0, c1)[None, :]).ravel()
                cells.append((col, row))
                lists.append(idx[inside[idx]])
        members = np.full((len(lists), max(1, max(map(len, lists)))), gh * gw)
        for k, idx in enumerate(lists):
            members[k, :len(idx)] = idx
        yy, xx = np.divmod(np.arange(gh * gw + 1), gw)
        centres = np.column_stack((cx[np.minimum(xx, gw - 1)], cy[np.minimum(yy, gh - 1)]))
        return cells, members, centres

    def reset(self) -> None:
        self._pos = np.zeros((0, 2))  # template centres in the last frame
        self._vel = np.zeros((0, 2))  # last displacement, pixels per interval (NaN: not known)
        self._snowy = np.zeros(0, bool)  # whether the template holds a bright intruder
        self._age = np.zeros(0, int)  # frames since each template was cut
        self._dt = 0.0  # that interval, seconds (0: unknown)
        self._templates = np.zeros((0, self._t, self._t), np.float32)
        self._motion: np.ndarray | None = None  # median displacement of the last frame
        self._frame = 0
        self._small: tuple[int, np.ndarray] | None = None  # (frame, detection image)

    @property
    def positions(self) -> np.ndarray:
        """Current token centres (pixels), (N, 2)."""
        return self._pos.copy()

    def keep_at_most(self, n: int) -> None:
        """Drop all but the ``n`` longest-tracked tokens (load shedding)."""
        self._pos, self._vel, self._snowy = self._pos[:n], self._vel[:n], self._snowy[:n]
        self._age, self._templates = self._age[:n], self._templates[:n]

    def _filters(self) -> tuple[int, int]:
        """Opening and high-pass sizes now in use: off in water without caustics."""
        p = self.params
        return (p.ridge_px, p.highpass_px) if self.caustics else (0, 0)

    def _windows_of(self, image_bgr: np.ndarray, corners: np.ndarray, side: int
                    ) -> tuple[np.ndarray, np.ndarray]:
        """The tracking image on square windows of ``side`` at ``corners`` (N, 2), the
        ones with a bright intruder clipped (:func:`clip_bright_tail`), and which hold one
        (``snow_exclude_asymmetry``)."""
        p = self.params
        windows, levels = self._tracking_windows(image_bgr, corners, side)
        tails = window_tails(windows, levels)
        return (clip_bright_tail(windows, p.snow_clip_k, p.snow_asymmetry, tails, levels,
                                 in_place=True), self._intruded(tails))

    def _tracking_windows(self, image_bgr: np.ndarray, corners: np.ndarray, side: int
                          ) -> tuple[np.ndarray, np.ndarray | None]:
        """:func:`tracking_windows` at ``corners``, and with the filters off the 8-bit
        levels they are the log of (their tails then come from level counts)."""
        filters = self._filters()
        if filter_margin(*filters) == 0:
            levels = channel_windows(image_bgr, corners, (side, side), self.params.channel)
            return log_levels(levels), levels
        return tracking_windows(image_bgr, corners, (side, side), *filters,
                                channel=self.params.channel), None

    def _intruded(self, tails: np.ndarray) -> np.ndarray:
        a = self.params.snow_exclude_asymmetry
        return bright_intruder(tails, a) if a > 0 else np.zeros(len(tails), bool)

    def _small_channel(self, image_bgr: np.ndarray) -> np.ndarray:
        """The tracked channel averaged and sub-sampled by S (eq. 9)."""
        return tracked_channel(downscale(image_bgr, self.params.subsample), self.params.channel)

    def _detection_image(self, image_bgr: np.ndarray) -> np.ndarray:
        """The frame averaged and sub-sampled (eq. 9), then made a tracking image at that
        scale; computed once per frame and kept for the next frame's phase guess."""
        if self._small is not None and self._small[0] == self._frame:
            return self._small[1]
        s = self.params.subsample
        ridge, highpass = self._filters()
        img = tracking_image(self._small_channel(image_bgr), round(ridge / s),
                             round(highpass / s))
        self._small = (self._frame, img)
        return img

    def _choose_filters(self, image_bgr: np.ndarray) -> None:
        """Caustic filters on or off from this frame's bright/dark detail ratio; a switch
        restarts the tokens (their templates belong to the other image)."""
        p = self.params
        if p.caustics_ratio == 0.0:
            self.caustics = True
            return
        ratio = bright_ridge_ratio(self._small_channel(image_bgr))
        margin = 0.0 if self.caustics is None else (-0.05 if self.caustics else 0.05)
        caustics = ratio > p.caustics_ratio + margin
        if self.caustics is not None and caustics != self.caustics:
            self.reset()
        self.caustics = caustics

    def _near_spot(self, pos: np.ndarray, spots: np.ndarray) -> np.ndarray:
        """Which positions (N, 2) have a template overlapping a spot's neighbourhood."""
        if len(spots) == 0 or len(pos) == 0:
            return np.zeros(len(pos), dtype=bool)
        reach = self._t / 2 + self.params.exclude_radius_px
        d = np.abs(pos[:, None, :] - spots[None, :, :])
        return np.any((d[..., 0] < reach) & (d[..., 1] < reach), axis=1)

    def _windows(self, image_bgr: np.ndarray, dt: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Search windows (N, S, S) of the tracking image and their top-left pixels (N, 2).

        Each is centred on the token's prediction: linear motion (its last displacement
        scaled to this interval ``dt``, as a frame dropped by a busy computer doubles the
        interval), else the median displacement of the last frame's tokens with the same
        search; while no displacement is known at all (new tokens only), the phase
        correlation of the last two detection images with the wider search. The search
        grows with the interval in camera frames up to the initial search (a change of
        speed moves the token off its prediction in proportion: a computer that keeps
        up with a fifth of the frames needs four times the search, or it loses every
        token each frame; beyond, a window's cost would grow with the stall).
        """
        p, t = self.params, self._t
        if self._motion is not None:
            frames = dt / self._frame_interval if dt > 0 else 1.0
            r = min(max(round(p.search_radius_px * frames), p.search_radius_px),
                    max(p.search_radius_px, p.initial_search_radius_px))
            known = np.isfinite(self._vel[:, 0])
            scale = dt / self._dt if dt > 0 and self._dt > 0 else 1.0
            step = np.where(known[:, None], self._vel, self._motion) * scale
            corners = np.rint(self._pos + step - (t - 1) / 2).astype(int) - r
            return *self._windows_of(image_bgr, corners, t + 2 * r), corners
        r = p.initial_search_radius_px
        prev = self._small
        img = self._detection_image(image_bgr)
        guess = np.zeros(2)
        if prev is not None and prev[0] == self._frame - 1:
            guess = np.array(cv2.phaseCorrelate(prev[1], img)[0]) * p.subsample
        corners = np.rint(self._pos + guess - (t - 1) / 2).astype(int) - r
        return *self._windows_of(image_bgr, corners, t + 2 * r), corners

    def _track(self, image_bgr: np.ndarray, dt: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Find every token near its prediction (normalized correlation climbed from it,
        :mod:`companion.vision.correlation`; sub-pixel peak refined by
        :func:`companion.vision.correlation.refine`).

        Returns the indices kept, their new centres (sub-pixel), the matched placements
        (integer centres) with their templates (K, T, T): the tokens' next templates, and
        whether each one's window holds a bright intruder.
        """
        t = self._t
        windows, snowy, corners = self._windows(image_bgr, dt)
        n_place = windows.shape[1] - t + 1
        # Placements whose template lies inside the image, per axis: [lo, hi]; a token
        # left with fewer than three per axis has left the image.
        lo = np.clip(-corners, 0, n_place - 1)
        hi = np.clip((self.width - t, self.height - t) - corners, -1, n_place - 1)
        idx = np.flatnonzero(np.all(hi - lo >= 2, axis=1))
        outcome, peak, hood, cut = correlation.track(
            *_rows(idx, windows, self._templates, lo, hi),
            self.params.min_correlation, self.params.min_template_std)
        found = outcome == correlation.FOUND
        k = idx[found]
        start = peak[found] + parabolic_peaks(hood[found])
        # The opening is not shift-invariant below a pixel: with the caustic filters on
        # the image is locked to the pixel grid, and resampling it would chase that.
        steps = 0 if self.caustics else self.params.subpixel_iterations
        sub = correlation.refine(windows, self._templates, start, steps, rows=k)
        centre = corners[k] + (t - 1) / 2
        return k, centre + sub, centre + peak[found], cut[found], snowy[k]

    def _spawn(self, image_bgr: np.ndarray, spots: np.ndarray, busy: set[tuple[int, int]]
               ) -> None:
        """Seek a new token in every sub-image holding no token and no laser spot (``busy``
        holds the others), up to ``max_tokens``.

        The band-pass (eqs. 9-10) and its local variance are computed on the spawning
        frames only, on the detection image; in each free sub-image the sub-sampled pixel
        of highest variance above the threshold wins, skipping places too near another
        token (inhibition) or a spot, and places whose window has texture in one direction
        only (:func:`structure_ratio`, on the frame halved). The sub-images are searched in
        order, as many at a time as tokens may still be added when that is a few (with ~40
        tokens kept, 2 of ~16 free ones, their structure on crops), else all at once. The
        templates are then cut from the tracking image; a flat
        one, or one holding a bright intruder (marine snow), is refused and its sub-image
        waits for the next search.
        """
        p = self.params
        s, t = p.subsample, self._t
        small = self._detection_image(image_bgr)
        var = local_variance(laplacian_8(small), max(1, t // s))
        values = np.append(var.ravel(), -np.inf)  # the last: padding of the cells' lists
        free = [k for k, cell in enumerate(self._cells) if cell not in busy]
        room = p.max_tokens - len(self._pos)
        if p.max_tokens < len(self._cells) and room < len(free):
            free = self._farthest_first(free)  # a shed limit (load_shed.TOKEN_LIMITS)
        half = tracked_channel(downscale(image_bgr, _STRUCTURE_SCALE), p.channel) \
            if p.min_structure_ratio > 0 else None
        chosen: list[list[float]] = []
        while free and len(chosen) < room:  # many at once: all of them, as one pass
            n = len(free) if room - len(chosen) > _CROPS else room - len(chosen)
            chunk, free = free[:n], free[n:]
            chosen += self._choose(chunk, values, half, spots, chosen, room - len(chosen))
        if not chosen:
            return
        new = np.array(chosen)
        corners = np.floor(new - (t - 1) / 2 + 0.5).astype(int)
        raw, levels = self._tracking_windows(image_bgr, corners, t)
        tails = window_tails(raw, levels)
        templates = clip_bright_tail(raw, p.snow_clip_k, p.snow_asymmetry, tails, levels,
                                     in_place=True)
        flat = templates.reshape(len(new), -1).std(axis=1) < p.min_template_std
        if p.snow_clip_k > 0:  # a particle is no token: it drifts unlike the seabed
            flat |= bright_intruder(tails, p.snow_refuse_asymmetry)
        self._templates = np.concatenate((self._templates, templates[~flat]))
        self._pos = np.vstack((self._pos, corners[~flat] + (t - 1) / 2))
        self._vel = np.vstack((self._vel, np.full((int((~flat).sum()), 2), np.nan)))
        self._snowy = np.concatenate((self._snowy, self._intruded(tails[~flat])))
        self._age = np.concatenate((self._age, np.zeros(int((~flat).sum()), int)))

    def _choose(self, free: list[int], values: np.ndarray, half: np.ndarray | None,
                spots: np.ndarray, chosen: list[list[float]], room: int
                ) -> list[list[float]]:
        """The new tokens' places in the sub-images ``free``, in order (see :meth:`_spawn`):
        sub-sampled pixels' band-pass ``values``, the frame ``half``-ed (None: no structure
        test), the places ``chosen`` already this frame, at most ``room`` more."""
        p, t = self.params, self._t
        members = self._cell_members[free]
        vals = values[members]
        blocks = max(1, t // (2 * _STRUCTURE_SCALE))
        if half is not None and len(free) > _CROPS:  # on the free cells' pixels only
            ratio = structure_ratio(half, blocks, self._structure_index[members])
            vals[ratio < p.min_structure_ratio] = -np.inf
        elif half is not None:  # a few cells: each on its crop
            for row, k in enumerate(free):
                if self._cell_blocks[k, 0] > self._cell_blocks[k, 1]:
                    continue  # no member: nothing to test
                crop, at = self._structure_crop(half, k)
                vals[row, structure_ratio(crop, blocks, at) < p.min_structure_ratio] = -np.inf
        # Each free cell's best-variance pixels, best first.
        if vals.shape[1] > _TRIES:
            top = np.argpartition(vals, -_TRIES, axis=1)[:, -_TRIES:]
            members = np.take_along_axis(members, top, axis=1)
            vals = np.take_along_axis(vals, top, axis=1)
        order = np.argsort(-vals, axis=1, kind="stable")
        members = np.take_along_axis(members, order, axis=1)
        cand = self._centres[members]  # (cells, tries, 2)
        ok = np.take_along_axis(vals, order, axis=1) > p.min_variance
        ok &= ~self._near_spot(cand.reshape(-1, 2), spots).reshape(ok.shape)
        inhibit2 = p.inhibit_px ** 2
        # Inhibition by the tokens on each cell's first candidates (mostly the winner is
        # among them), on the others of a cell only if it gets that far; among the new
        # tokens, cell by cell: in Python, as each cell's first candidate left mostly wins.
        head = min(_HEAD, ok.shape[1])
        ok[:, :head] &= self._far_from_tokens(cand[:, :head], inhibit2)
        new: list[list[float]] = []
        for cell, (cell_cand, cell_ok) in enumerate(zip(cand.tolist(), ok.tolist(),
                                                        strict=True)):
            if len(new) >= room:
                break
            for j, ((x, y), good) in enumerate(zip(cell_cand, cell_ok, strict=True)):
                if j == head:
                    cell_ok[head:] = (ok[cell, head:] & self._far_from_tokens(
                        cand[cell, head:], inhibit2)).tolist()
                    good = cell_ok[j]
                if good and all((x - a) ** 2 + (y - b) ** 2 >= inhibit2
                                for a, b in chosen + new):
                    new.append([x, y])
                    break
        return new

    def _structure_crop(self, half: np.ndarray, cell: int) -> tuple[np.ndarray, np.ndarray]:
        """The frame halved cropped around a sub-image's structure boxes, even-aligned, with
        the margin the gradient reads (the crop's values there equal the whole frame's), and
        its members' block indices in the crop (the padding's: its first block)."""
        y0, y1, x0, x1 = self._cell_blocks[cell]
        r = max(1, self._t // (2 * _STRUCTURE_SCALE)) // 2 + 1  # the box's reach, blocks
        ya, xa = max(0, y0 - r), max(0, x0 - r)
        yb = min(half.shape[0] // 2, y1 + r + 1)
        xb = min(half.shape[1] // 2, x1 + r + 1)
        crop = half[2 * ya:2 * yb + 1, 2 * xa:2 * xb + 1]
        blocks = self._structure_index[self._cell_members[cell]]
        by, bx = np.divmod(blocks, half.shape[1] // 2)
        at = (by - ya) * (crop.shape[1] // 2) + (bx - xa)
        at[self._cell_members[cell] == len(self._centres) - 1] = 0
        return crop, at

    def _far_from_tokens(self, cand: np.ndarray, inhibit2: float) -> np.ndarray:
        """Which candidate places (..., 2) lie at least sqrt(``inhibit2``) from every token."""
        if not len(self._pos):
            return np.ones(cand.shape[:-1], bool)
        dx, dy = (cand[..., None, i] - self._pos[:, i] for i in (0, 1))
        return (dx * dx + dy * dy).min(axis=-1) >= inhibit2

    def _farthest_first(self, free: list[int]) -> list[int]:
        """The free sub-images ordered farthest first from the tokens and from those
        before them in the order (greedy farthest point). With fewer tokens allowed than
        sub-images (a load-shedding limit) the new ones so spread over the image; row by
        row they would fill its top, where a static overlay (a camera's OSD text) can hold
        most of them and its zero motion win the median that predicts new tokens."""
        centres = self._cell_centres[free]
        d2 = np.full(len(free), np.inf)
        if len(self._pos):
            d2 = (((centres[:, None] - self._pos[None]) ** 2).sum(axis=2)).min(axis=1)
        order = []
        for _ in range(len(free)):
            j = int(np.argmax(d2))
            order.append(free[j])
            d2 = np.minimum(d2, ((centres - centres[j]) ** 2).sum(axis=1))
            d2[j] = -1.0
        return order

    def _busy_cells(self, spots: np.ndarray) -> set[tuple[int, int]]:
        """Sub-images (column, row) holding a token or a laser spot."""
        p = self.params
        cw, ch = self.width / p.grid_cols, self.height / p.grid_rows
        at = np.vstack((self._pos, spots)) // (cw, ch)
        return set(zip(at[:, 0].astype(int).tolist(), at[:, 1].astype(int).tolist(), strict=True))

    def update(self, image_bgr: np.ndarray, exclude_px: np.ndarray | None = None,
               dt: float = 0.0) -> np.ndarray:
        """Track the tokens into this frame and replenish empty sub-images.

        ``exclude_px`` are the laser spots' pixels (rows with NaN ignored); ``dt`` the
        interval since the last frame, seconds (0: as long as the last one). Returns the
        matched pairs, shape (N, 2, 2), pixels: ``pairs[:, 0]`` the previous place,
        ``pairs[:, 1]`` the current one (sub-pixel).

        Notes
        -----
        Out-of-focus marine snow drifts through most templates of a snowy frame, and a
        particle the clipping leaves as a bright plateau still drags the match. A seabed's
        pale stones and the line's white patches make a few windows' bright tails long; a
        particle makes many. On a frame where at least ``snow_fraction`` of the tokens have
        one in their template or window, those are still tracked but not paired.
        """
        p = self.params
        self._choose_filters(image_bgr)
        self._frame += 1
        spots = np.zeros((0, 2))
        if exclude_px is not None:
            spots = np.asarray(exclude_px, dtype=float).reshape(-1, 2)
            spots = spots[np.all(np.isfinite(spots), axis=1)]
        idx, cur, placed, templates, snowy = self._track(image_bgr, dt) if len(self._pos) \
            else (np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 2)), self._templates,
                  np.zeros(0, bool))
        before = self._pos[idx]
        keep = ~self._near_spot(cur, spots)
        intruded = (snowy | self._snowy[idx]) & keep
        clean = keep & ~intruded
        snowing = np.count_nonzero(intruded) >= p.snow_fraction * max(np.count_nonzero(keep), 1)
        use = clean if snowing and np.count_nonzero(clean) >= p.snow_min_clean else keep
        pairs = np.stack((before[use], cur[use]), axis=1)
        # Median displacement (the upper one for an even count): the fallback prediction.
        d = np.sort(pairs[:, 1] - pairs[:, 0], axis=0)
        self._motion = d[len(d) // 2] if len(d) else None
        age = self._age[idx] + 1
        recut = age >= p.template_life
        kept = self._templates[idx[keep]]
        kept[recut[keep]] = templates[recut & keep]
        self._templates = kept
        self._pos = np.where(recut[:, None], placed, cur)[keep]
        self._age = np.where(recut, 0, age)[keep]
        self._vel = (cur - before)[keep]
        self._snowy = np.where(recut, snowy, self._snowy[idx])[keep]
        self._dt = dt if dt > 0 else self._dt
        spawn = len(self._pos) < p.min_tokens or self._frame % p.spawn_interval == 0
        busy = self._busy_cells(spots) if spawn and len(self._pos) < p.max_tokens else None
        if busy is not None and len(busy) < p.grid_cols * p.grid_rows:
            self._spawn(image_bgr, spots, busy)
        return pairs
