"""The tracking image: illumination-invariant seabed texture (added to seed 001, section 5).

The paper tracks raw intensity; underwater the light multiplies the albedo and the caustic
folds drift with the surface waves, not with the seabed. The tokens and the line rate
therefore match on (1) one channel (the tokens take the green: the red is dark and carries
the laser spots), (2) log intensity, which turns the light into an additive layer, (3) a
grey opening by a ``ridge_px`` square, which strips bright structures thinner than it —
the folds — and keeps the dark marks, and (4) a box high-pass (``highpass_px``) against
the remaining glow and slow light changes. :func:`tracking_windows` gives exactly the whole
image's values on a set of windows (what the tokens need), gathered with a
:func:`filter_margin` into one mosaic row so that the filters run once (OpenCV's filters
cost per row); :func:`clip_bright_tail` then bounds marine snow within each window.
"""

from __future__ import annotations

import cv2
import numpy as np

# Grey level to 255 log(1 + I) / log(256): light gain becomes an offset (the LUT: rounded to
# 8 bits, for the caustics' detail ratio only).
_LOG_SCALE = 255.0 / float(np.log(256.0))
_LOG_TABLE = (_LOG_SCALE * np.log1p(np.arange(256))).astype(np.float32)
_LOG_LUT = np.round(_LOG_TABLE).astype(np.uint8)


def _odd(n: float) -> int:
    return max(1, int(round(n)) | 1)


def filter_margin(ridge_px: int, highpass_px: int) -> int:
    """How far from a pixel the opening (twice its half-size) and the high-pass read."""
    opening = 2 * (_odd(ridge_px) // 2) if ridge_px > 1 else 0
    return opening + (_odd(highpass_px) // 2 if highpass_px > 1 else 0)


def _filter(channel: np.ndarray, ridge_px: int, highpass_px: int) -> np.ndarray:
    """Steps 2-4 on a uint8 image whose borders are margin (their values are not used).

    The opening (a min then a max filter) commutes with the log, which is increasing: it
    runs on the 8-bit channel, before the log (a table).
    """
    if ridge_px > 1:
        k = _odd(ridge_px)
        channel = cv2.morphologyEx(channel, cv2.MORPH_OPEN, np.ones((k, k), np.uint8))
    img = cv2.LUT(channel, _LOG_TABLE)
    if highpass_px > 1:
        k = _odd(highpass_px)
        return cv2.subtract(img, cv2.blur(img, (k, k)))
    return img


def tracked_channel(image_bgr: np.ndarray, channel: str) -> np.ndarray:
    """Step 1: the ``"green"`` channel of a BGR image, or its ``"grey"`` level."""
    if channel == "grey":
        return cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY)
    return cv2.extractChannel(image_bgr, 1)


def bright_ridge_ratio(channel: np.ndarray) -> float:
    """Bright over dark fine detail of the log image: the mean white top-hat (the log minus
    its 3 x 3 opening) over the mean black top-hat (its 3 x 3 closing minus the log).

    A seabed's texture has about as much fine dark detail as bright, a caustic network
    adds bright ridges only, so the ratio tells when steps 3 and 4 are needed.
    """
    img = cv2.LUT(channel, _LOG_LUT)
    k = np.ones((3, 3), np.uint8)
    white = cv2.mean(cv2.subtract(img, cv2.morphologyEx(img, cv2.MORPH_OPEN, k)))[0]
    black = cv2.mean(cv2.subtract(cv2.morphologyEx(img, cv2.MORPH_CLOSE, k), img))[0]
    return white / max(black, 1e-6)


def tracking_image(channel: np.ndarray, ridge_px: int, highpass_px: int) -> np.ndarray:
    """Log, opened and high-passed ``channel`` (uint8), float32 of the same shape.

    ``ridge_px`` and ``highpass_px`` are box sides in pixels; 0 turns a step off.
    """
    m = filter_margin(ridge_px, highpass_px)
    if m == 0:
        return _filter(channel, ridge_px, highpass_px)
    padded = cv2.copyMakeBorder(channel, m, m, m, m, cv2.BORDER_REPLICATE)
    return _filter(padded, ridge_px, highpass_px)[m:-m, m:-m]


def tracking_windows(image: np.ndarray, corners: np.ndarray, size: tuple[int, int],
                     ridge_px: int, highpass_px: int, channel: str = "green") -> np.ndarray:
    """:func:`tracking_image` of ``image`` on N windows: (N, h, w) float32.

    ``image`` is grey (H, W) or BGR (H, W, 3), then reduced to ``channel`` (see
    :func:`tracked_channel`) on the windows only; ``corners`` (N, 2)
    are the windows' integer top-left pixels ``(x, y)`` and ``size`` is ``(w, h)``. A
    window may reach beyond the image, where the image is edge-replicated.
    """
    w, h = size
    m = filter_margin(ridge_px, highpass_px)
    if m == 0:  # the log alone: pixel by pixel, the blocks as they are
        return log_levels(channel_windows(image, corners, size, channel))
    bw, bh = w + 2 * m, h + 2 * m
    blocks = channel_windows(image, np.asarray(corners, dtype=int).reshape(-1, 2) - m,
                             (bw, bh), channel)
    n = len(blocks)
    mosaic = blocks.transpose(1, 0, 2).reshape(bh, n * bw)
    out = _filter(mosaic, ridge_px, highpass_px).reshape(bh, n, bw).transpose(1, 0, 2)
    return out[:, m:m + h, m:m + w]


def channel_windows(image: np.ndarray, corners: np.ndarray, size: tuple[int, int],
                    channel: str = "green") -> np.ndarray:
    """Step 1 alone on N windows (as :func:`tracking_windows`): (N, h, w) uint8. The green
    is gathered straight from the BGR image's plane (a third of the bytes, no pass)."""
    w, h = size
    corners = np.asarray(corners, dtype=int).reshape(-1, 2)
    green = image.ndim == 3 and channel == "green"
    blocks = _blocks(image, corners, w, h, plane=1 if green else None)
    if blocks.ndim == 4:  # the channel taken once, on all the blocks
        n = len(blocks)
        blocks = tracked_channel(blocks.reshape(n * h, w, 3), channel).reshape(n, h, w)
    return blocks


def log_levels(levels: np.ndarray) -> np.ndarray:
    """Step 2 of uint8 ``levels`` (any shape): float32 (the tracking image with both
    filters off)."""
    shape = levels.shape
    if not levels.size:
        return levels.astype(np.float32)
    return cv2.LUT(levels.reshape(-1, shape[-1]), _LOG_TABLE).reshape(shape)


def _blocks(image: np.ndarray, corners: np.ndarray, bw: int, bh: int,
            plane: int | None = None) -> np.ndarray:
    """The image's ``bh`` x ``bw`` blocks at ``corners`` (N, 2) (top-left ``(x, y)``),
    (N, bh, bw[, 3]) uint8, or of its channel ``plane`` alone (N, bh, bw): those inside the
    image in one gather, the others edge-replicated (zero when wholly outside: never
    matched, the caller clips)."""
    H, W = image.shape[:2]
    x0, y0 = corners[:, 0], corners[:, 1]
    inside = (x0 >= 0) & (y0 >= 0) & (x0 + bw <= W) & (y0 + bh <= H)
    pixel = image.shape[2:] if plane is None else ()
    blocks = np.empty((len(corners), bh, bw) + pixel, np.uint8)
    image = np.ascontiguousarray(image)
    if inside.any():
        s = image.strides
        # a strided view: numpy's as_strided without its per-call cost
        views = np.ndarray((H - bh + 1, W - bw + 1, bh, bw) + pixel, np.uint8, image,
                           plane or 0, s[:2] + (s[:2] if plane is not None else s))
        blocks[inside] = views[y0[inside], x0[inside]]
    if plane is not None:
        image = image[:, :, plane]
    for i in np.flatnonzero(~inside).tolist():
        x, y = int(x0[i]), int(y0[i])
        xa, ya, xb, yb = max(x, 0), max(y, 0), min(x + bw, W), min(y + bh, H)
        if xa < xb and ya < yb:
            blocks[i] = cv2.copyMakeBorder(image[ya:yb, xa:xb], ya - y, y + bh - yb,
                                           xa - x, x + bw - xb, cv2.BORDER_REPLICATE
                                           ).reshape(blocks.shape[1:])
        else:
            blocks[i] = 0
    return blocks


def _level_counts(levels: np.ndarray) -> np.ndarray:
    """Per window (N, h, w) of uint8 levels: how many pixels hold each level, (N, 256)
    (one count of the levels keyed by window: 16 bits while the keys fit)."""
    n = len(levels)
    key = np.uint16 if n <= 256 else np.intp
    flat = levels.reshape(n, -1).astype(key)
    flat += (256 * np.arange(n, dtype=key))[:, None]
    return np.bincount(flat.ravel(), minlength=256 * n).reshape(n, 256)


def _order_statistics(counts: np.ndarray, ranks: np.ndarray) -> np.ndarray:
    """The ``ranks`` (0-based, (R,)) of N windows' values from their level ``counts``
    (N, L) over values increasing with the level: (N, R) level indices (one search over
    the windows' cumulative counts laid end to end)."""
    n, levels = counts.shape
    total = int(counts[0].sum())
    cum = counts.cumsum(axis=1)
    cum += ((total + 1) * np.arange(n))[:, None]
    queries = ranks[None, :] + ((total + 1) * np.arange(n))[:, None]
    found = np.searchsorted(cum.ravel(), queries.ravel(), side="right").reshape(n, -1)
    return found - (levels * np.arange(n))[:, None]


def window_tails(windows: np.ndarray, levels: np.ndarray | None = None) -> np.ndarray:
    """Per window (N, h, w): its bright tail (the 99th percentile less the median), its dark
    tail (the median less the 1st percentile) and its median, (N, 3). ``levels``: the
    uint8 windows the ``windows`` are :func:`log_levels` of, if so (their order statistics
    are then read from level counts instead of a sort: the same values)."""
    if not len(windows):
        return np.zeros((0, 3))
    size = windows[0].size
    # The percentiles interpolated linearly between order statistics (numpy's default).
    at = np.array([0.01, 0.5, 0.99]) * (size - 1)
    below = np.floor(at).astype(int)
    above = np.minimum(below + 1, size - 1)
    if levels is not None:
        idx = _order_statistics(_level_counts(levels), np.concatenate((below, above)))
        stats = _LOG_TABLE[idx]
        lower, upper = stats[:, :3], stats[:, 3:]
    else:
        flat = np.array(windows, np.float32).reshape(len(windows), -1)
        flat.sort(axis=1)
        lower, upper = flat[:, below], flat[:, above]
    lo, med, hi = (lower + (at - below) * (upper - lower)).T
    return np.stack((hi - med, med - lo, med), axis=1)


def bright_intruder(tails: np.ndarray, asymmetry: float) -> np.ndarray:
    """Which windows' bright tail is ``asymmetry`` times longer than their dark one, from
    their :func:`window_tails`: see :func:`clip_bright_tail`."""
    return tails[:, 0] > asymmetry * tails[:, 1]


def clip_bright_tail(windows: np.ndarray, k: float, asymmetry: float,
                     tails: np.ndarray | None = None, levels: np.ndarray | None = None,
                     in_place: bool = False) -> np.ndarray:
    """Windows (N, h, w) whose bright tail outweighs their dark one, clipped at
    ``median + k * 1.4826 MAD``; the others unchanged (a new array, or with ``in_place``
    the float32 ``windows`` themselves). ``tails``: the windows' :func:`window_tails`, if
    already known; ``levels`` as there.

    Notes
    -----
    Marine snow is bright, out of focus and drifts unlike the seabed: a particle inside a
    token's window pulls its correlation peak with it while the token still agrees well
    enough with the others to stay an inlier. A seabed's texture (and the line's white
    patches on the dark rope) spreads about as far below the window's median as above;
    a window whose 99th percentile lies more than ``asymmetry`` times as far above the
    median as its 1st lies below holds a bright intruder, and clipping it keeps the
    texture while flattening the particle. ``k`` = 0 turns this off.
    """
    out = windows if in_place else np.array(windows, dtype=np.float32, copy=True)
    if k <= 0 or len(out) == 0:
        return out
    flat = out.reshape(len(out), -1)
    tails = window_tails(out, levels) if tails is None else tails
    bright = bright_intruder(tails, asymmetry)
    if bright.any():  # the deviation only where it is used
        med = tails[bright, 2]
        mad = 1.4826 * (_median_deviation(levels[bright], med) if levels is not None
                        else np.median(np.abs(flat[bright] - med[:, None]), axis=1))
        top = med + k * np.maximum(mad, 0.5)
        out[bright] = np.minimum(out[bright], top[:, None, None])
    return out


def _median_deviation(levels: np.ndarray, med: np.ndarray) -> np.ndarray:
    """``median(|log_levels(levels) - med|)`` per window (N, h, w), from level counts:
    the 256 levels' deviations sorted per window (numpy's median of an even count: the
    mean of the two middle values)."""
    size = levels[0].size
    dev = np.abs(_LOG_TABLE.astype(np.float64) - med[:, None])  # (N, 256)
    order = np.argsort(dev, axis=1, kind="stable")
    counts = np.take_along_axis(_level_counts(levels), order, axis=1)
    middle = np.array([(size - 1) // 2, size // 2])
    sorted_dev = np.take_along_axis(dev, order, axis=1)
    pair = np.take_along_axis(sorted_dev, _order_statistics(counts, middle), axis=1)
    return pair.mean(axis=1)
