"""Natural interest areas: detection and tracking of tokens (Caccia, seed 001, section 5).

Detection, after Misu et al. as summarized by the paper: a 2-D band-pass filter made of
averaging with sub-sampling (eq. 9, low-pass) and the 8-neighbour Laplacian (eq. 10,
high-pass), the local variance of the filtered image over template-size windows as the
contrast measure, and templates taken in order of variance above a threshold with
inhibition near tokens already chosen. As in the paper's experiments the image is split
into a grid of sub-images and a new token is sought only in a sub-image holding no token
and no laser spot — which also covers the sub-images that just entered the view.

Tracking: normalized correlation (``TM_CCOEFF_NORMED``, insensitive to the light's gain
and offset) of the token's template around the position predicted by linear motion in
the image plane, with a parabolic sub-pixel peak. A token is dropped when the correlation
falls below the threshold, when it leaves the image or when it meets a laser spot (the
spots stay still in the image while the seabed moves). Tracking uses the green channel by
default: underwater the red channel is dark and carries the laser spots.

The template is cut again from every frame at the token's new place, so each pair is the
displacement between two consecutive frames only.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from companion.camera import CameraModel
from companion.params import param

# 8-neighbour Laplacian (eq. 10): the sum over the 3x3 neighbourhood minus 9 times the centre.
_LAPLACIAN_8 = np.ones((3, 3), np.float32)
_LAPLACIAN_8[1, 1] = -8.0


# Grey level to 32 log(1 + I): light gain becomes an offset the high-pass removes.
_LOG_LUT = (32.0 * np.log1p(np.arange(256))).astype(np.float32).reshape(1, 256)


@dataclass(frozen=True)
class TokenParams:
    channel: str = param("green", "image channel tracked", choices=("green", "grey"))
    highpass_px: int = param(
        0, "box size of the high-pass on log intensity that tracking runs on (removes "
        "caustics and light changes broader than it); 0 tracks the raw channel", lo=0, hi=99,
    )
    grid_cols: int = param(5, "sub-images across the image", lo=1, hi=32)
    grid_rows: int = param(4, "sub-images down the image", lo=1, hi=32)
    template_px: int = param(
        32, "token (template) side, pixels; a multiple of subsample", lo=8, hi=128
    )
    subsample: int = param(4, "averaging and sub-sampling interval S (eq. 9)", lo=1, hi=16)
    min_variance: float = param(
        4.5, "local variance of the band-pass image a new token must exceed", lo=0.0, hi=1e6
    )
    min_template_std: float = param(
        4.0, "templates flatter than this standard deviation (grey levels) are refused",
        lo=0.0, hi=128.0,
    )
    min_correlation: float = param(
        0.75, "tracking fails below this normalized correlation", lo=0.0, hi=1.0
    )
    search_radius_px: int = param(
        8, "half-size of the search around the predicted position, pixels", lo=1, hi=200
    )
    initial_search_radius_px: int = param(
        16, "search half-size around the phase-correlation guess while no token motion is "
        "known yet, pixels", lo=1, hi=300,
    )
    max_tokens: int = param(20, "most tokens tracked at once", lo=1, hi=1000)
    spawn_interval: int = param(
        3, "frames between searches for new tokens (every frame below min_tokens)",
        lo=1, hi=100,
    )
    min_tokens: int = param(8, "below this many tokens new ones are sought at once", lo=0, hi=1000)
    inhibit_px: float = param(
        32.0, "a new token is refused this close to another token, pixels", lo=0.0, hi=1000.0
    )
    exclude_radius_px: float = param(
        10.0, "radius of a laser spot's neighbourhood no template may overlap, pixels",
        lo=0.0, hi=200.0,
    )


def band_pass(grey: np.ndarray, subsample: int) -> np.ndarray:
    """Averaging with sub-sampling (eq. 9) then the 8-neighbour Laplacian (eq. 10), float32."""
    h, w = grey.shape
    s = subsample
    avg = cv2.resize(grey[: h - h % s, : w - w % s], ((w // s), (h // s)),
                     interpolation=cv2.INTER_AREA).astype(np.float32)
    return cv2.filter2D(avg, cv2.CV_32F, _LAPLACIAN_8, borderType=cv2.BORDER_REPLICATE)


def local_variance(img: np.ndarray, window: int) -> np.ndarray:
    """Variance of ``img`` in a sliding ``window`` x ``window`` box (E[I^2] - E[I]^2)."""
    mean = cv2.boxFilter(img, cv2.CV_32F, (window, window), borderType=cv2.BORDER_REFLECT)
    sq = cv2.boxFilter(img * img, cv2.CV_32F, (window, window), borderType=cv2.BORDER_REFLECT)
    return np.maximum(sq - mean * mean, 0.0)


def parabolic_peak(c: np.ndarray, x: int, y: int) -> tuple[float, float]:
    """Sub-pixel offset of the correlation peak at (x, y) by 1-D parabolas in x and y."""
    def vertex(cm: float, c0: float, cp: float) -> float:
        den = cm - 2.0 * c0 + cp
        return 0.5 * (cm - cp) / den if den < 0 else 0.0

    return (vertex(c[y, x - 1], c[y, x], c[y, x + 1]),
            vertex(c[y - 1, x], c[y, x], c[y + 1, x]))


class TokenTracker:
    """Keeps up to one token per sub-image and tracks them from frame to frame."""

    def __init__(self, params: TokenParams, camera: CameraModel):
        self.params = params
        self.width, self.height = camera.params.width, camera.params.height
        self.reset()

    def reset(self) -> None:
        self._pos = np.zeros((0, 2))  # template centres (pixels) in the last frame
        self._vel = np.zeros((0, 2))  # last displacement, pixels/frame (NaN: not known)
        self._templates: list[np.ndarray] = []
        self._motion: np.ndarray | None = None  # median displacement of the last frame
        self._frame = 0
        self._prev_small: np.ndarray | None = None  # sub-sampled last image (phase guess)

    @property
    def positions(self) -> np.ndarray:
        """Current token centres (pixels), (N, 2)."""
        return self._pos.copy()

    def _channel(self, image_bgr: np.ndarray) -> np.ndarray:
        if self.params.channel == "grey":
            img = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY)
        else:
            img = cv2.extractChannel(image_bgr, 1)
        k = self.params.highpass_px
        if k <= 1:
            return img
        log = cv2.LUT(img, _LOG_LUT)
        return cv2.subtract(log, cv2.blur(log, (k, k)), dtype=cv2.CV_32F)

    def _cut(self, img: np.ndarray, center: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Template of side T around an integer centre, or None if outside or flat."""
        t = self.params.template_px
        x0 = int(np.floor(center[0] - (t - 1) / 2 + 0.5))
        y0 = int(np.floor(center[1] - (t - 1) / 2 + 0.5))
        if x0 < 0 or y0 < 0 or x0 + t > img.shape[1] or y0 + t > img.shape[0]:
            return None
        tpl = img[y0:y0 + t, x0:x0 + t]
        if float(cv2.meanStdDev(tpl)[1][0, 0]) < self.params.min_template_std:
            return None
        return tpl.copy(), np.array([x0 + (t - 1) / 2, y0 + (t - 1) / 2])

    def _near_spot(self, pos: np.ndarray, spots: np.ndarray) -> np.ndarray:
        """Which positions (N, 2) have a template overlapping a spot's neighbourhood."""
        if len(spots) == 0 or len(pos) == 0:
            return np.zeros(len(pos), dtype=bool)
        reach = self.params.template_px / 2 + self.params.exclude_radius_px
        d = np.abs(pos[:, None, :] - spots[None, :, :])
        return np.any((d[..., 0] < reach) & (d[..., 1] < reach), axis=1)

    def _track(self, img: np.ndarray, guess: np.ndarray) -> tuple[list[int], list[np.ndarray]]:
        """Match every token near its prediction; indices kept and their new centres.

        The prediction is linear motion (the token's last displacement), else the median
        displacement of the last frame's tokens, else ``guess``.
        """
        p = self.params
        t = p.template_px
        h, w = img.shape
        kept, new_pos = [], []
        for i, (pos, vel) in enumerate(zip(self._pos, self._vel, strict=True)):
            if np.isfinite(vel[0]):
                pred, r = pos + vel, p.search_radius_px
            elif self._motion is not None:
                pred, r = pos + self._motion, p.search_radius_px
            else:
                pred, r = pos + guess, p.initial_search_radius_px
            x0 = int(round(pred[0] - (t - 1) / 2)) - r
            y0 = int(round(pred[1] - (t - 1) / 2)) - r
            xa, ya = max(0, x0), max(0, y0)
            xb, yb = min(w, x0 + t + 2 * r), min(h, y0 + t + 2 * r)
            if xb - xa < t + 2 or yb - ya < t + 2:
                continue  # left the image
            corr = cv2.matchTemplate(img[ya:yb, xa:xb], self._templates[i], cv2.TM_CCOEFF_NORMED)
            _, peak, _, (mx, my) = cv2.minMaxLoc(corr)
            if peak < p.min_correlation:
                continue
            if mx == 0 or my == 0 or mx == corr.shape[1] - 1 or my == corr.shape[0] - 1:
                continue  # peak on the search border: the true one may lie outside
            dx, dy = parabolic_peak(corr, mx, my)
            kept.append(i)
            new_pos.append(np.array([xa + mx + dx + (t - 1) / 2, ya + my + dy + (t - 1) / 2]))
        return kept, new_pos

    def _spawn(self, img: np.ndarray, spots: np.ndarray) -> None:
        """Seek a new token in every sub-image holding no token and no laser spot.

        In each such sub-image the sub-sampled pixel of highest local variance above the
        threshold wins, skipping places too near another token (inhibition) or a spot.
        """
        p = self.params
        h, w = img.shape
        cw, ch = w / p.grid_cols, h / p.grid_rows
        busy = {(int(x // cw), int(y // ch)) for x, y in np.vstack((self._pos, spots))}
        if len(busy) >= p.grid_cols * p.grid_rows or len(self._pos) >= p.max_tokens:
            return
        s = p.subsample
        var = local_variance(band_pass(img, s), max(1, p.template_px // s))
        half = (p.template_px - 1) / 2 + 1
        for row in range(p.grid_rows):
            for col in range(p.grid_cols):
                if (col, row) in busy or len(self._pos) >= p.max_tokens:
                    continue
                # Sub-sampled pixels whose window centre (full resolution) is in the cell.
                c0, c1 = int(np.ceil(col * cw / s - 0.5)), int(np.ceil((col + 1) * cw / s - 0.5))
                r0, r1 = int(np.ceil(row * ch / s - 0.5)), int(np.ceil((row + 1) * ch / s - 0.5))
                sub = var[r0:r1, c0:c1]
                for k in np.argsort(sub, axis=None)[::-1][:8]:
                    if sub.flat[k] <= p.min_variance:
                        break
                    i, j = divmod(int(k), sub.shape[1])
                    c = np.array([(c0 + j) * s + s / 2 - 0.5, (r0 + i) * s + s / 2 - 0.5])
                    if not (half <= c[0] <= w - 1 - half and half <= c[1] <= h - 1 - half):
                        continue
                    if len(self._pos) and np.min(np.hypot(*(self._pos - c).T)) < p.inhibit_px:
                        continue
                    if self._near_spot(c[None, :], spots)[0]:
                        continue
                    got = self._cut(img, c)
                    if got is not None:
                        self._add(*got)
                        break

    def _add(self, tpl: np.ndarray, center: np.ndarray) -> None:
        self._templates.append(tpl)
        self._pos = np.vstack((self._pos, center))
        self._vel = np.vstack((self._vel, [np.nan, np.nan]))

    def update(self, image_bgr: np.ndarray, exclude_px: np.ndarray | None = None) -> np.ndarray:
        """Track the tokens into this frame and replenish empty sub-images.

        ``exclude_px`` are the laser spots' pixels (rows with NaN ignored). Returns the
        matched pairs, shape (N, 2, 2): ``pairs[:, 0]`` the previous pixel, ``pairs[:, 1]``
        the current one (sub-pixel).
        """
        img = self._channel(image_bgr)
        spots = np.zeros((0, 2))
        if exclude_px is not None:
            spots = np.asarray(exclude_px, dtype=float).reshape(-1, 2)
            spots = spots[np.all(np.isfinite(spots), axis=1)]
        s = self.params.subsample
        small = cv2.resize(img, (img.shape[1] // s, img.shape[0] // s),
                           interpolation=cv2.INTER_AREA).astype(np.float32)
        guess = np.zeros(2)
        if self._motion is None and len(self._pos) and self._prev_small is not None:
            # Whole-image phase correlation bootstraps the prediction after a loss.
            (gx, gy), _ = cv2.phaseCorrelate(self._prev_small, small)
            guess = np.array([gx, gy]) * s
        self._prev_small = small
        kept, new_pos = self._track(img, guess)
        pairs = np.zeros((0, 2, 2))
        if kept:
            prev = self._pos[kept]
            cur = np.array(new_pos)
            pairs = np.stack((prev, cur), axis=1)
            pairs = pairs[~self._near_spot(cur, spots)]
            self._motion = np.median(pairs[:, 1] - pairs[:, 0], axis=0) if len(pairs) else None
        else:
            self._motion = None
        templates, pos, vel = [], [], []
        for prev_c, cur_c in pairs:
            got = self._cut(img, cur_c)
            if got is not None:
                templates.append(got[0])
                pos.append(got[1])
                vel.append(cur_c - prev_c)
        self._templates = templates
        self._pos = np.array(pos).reshape(-1, 2)
        self._vel = np.array(vel).reshape(-1, 2)
        self._frame += 1
        if len(self._pos) < self.params.min_tokens or self._frame % self.params.spawn_interval == 0:
            self._spawn(img, spots)
        return pairs
