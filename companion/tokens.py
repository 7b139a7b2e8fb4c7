"""Natural interest areas: detection and tracking of tokens (Caccia, seed 001, section 5).

Detection, after Misu et al. as summarized by the paper: a 2-D band-pass filter made of
averaging with sub-sampling (eq. 9, low-pass) and the 8-neighbour Laplacian (eq. 10,
high-pass), the local variance of the filtered image over template-size windows as the
contrast measure, and templates taken in order of variance above a threshold with
inhibition near tokens already chosen. As in the paper's experiments the image is split
into a grid of sub-images and a new token is sought only in a sub-image holding no token
and no laser spot — which also covers the sub-images that just entered the view. The
band-pass and variance are computed only on the frames that seek new tokens.

Tracking: normalized correlation (``TM_CCOEFF_NORMED``, insensitive to gain and offset)
of the token's template around the position predicted by linear motion in the image plane
("searched in the proximity of its predicted position"), with a parabolic sub-pixel peak.
A token is dropped when the correlation falls below the threshold, when it leaves the
image or when it meets a laser spot (the spots stay still while the seabed moves). The
template is cut again from every frame at the token's new place, so each pair is the
displacement between two consecutive frames only.

The tracking image (added to the paper, which tracks raw intensity):

1. the green channel (underwater the red is dark and carries the laser spots), optionally
   averaged and sub-sampled by ``track_subsample`` (eq. 9): the default 1 keeps full
   resolution, a per-token precision of ~0.09 px; 2 is ~1.3x faster at ~0.14 px, which
   made the velocity 2.5x less accurate in clear water — precision was chosen;
2. log intensity: the light (lamps' fall-off, gain steps, caustics) multiplies the
   seabed's albedo, the log makes it an additive layer;
3. grey opening (erosion then dilation) of the log image by a ``ridge_px`` square: it
   removes bright structures thinner than that — the caustic network's folds, which
   drift with the surface waves, not with the seabed — and keeps the seabed's texture
   of dark marks and broad shading;
4. a box high-pass (``highpass_px``) that removes the broad glow left around the folds
   and any slow illumination change, so the correlation sees the albedo only.

Without 3 and 4 the templates of highest contrast under caustics are the folds, and the
tokens follow the folds at the surface's speed. The sizes (7 and 9 px) were chosen on the
synthetic scenes (200 frames, velocity against the interval-mean truth): with 13 and 13 the
square opening leaves plateaus at the folds' junctions and the high-pass keeps the glow
around them; both drift with the caustic layer (~3 px/frame) and pulled the seabed tokens'
peaks toward it — a bias of (-10, -6) mm/s, RMSE 18 mm/s under strong caustics, growing
with the altitude as the seabed's texture weakens against the network. 7 and 9 give
(-3, -2) and 8 mm/s, 2.1 mm/s in clear water (2.3 before) and 3.9 in turbid water (3.6).
A tighter high-pass (7) removes the bias (6 mm/s) but costs clear and turbid water a
third more error.

Detection (eqs. 9-10) runs on the same tracking image, so the tokens chosen are those of
highest seabed contrast. Tokens that still follow a caustic layer move coherently but not
with the seabed: the motion estimator's RANSAC start (companion.motion) leaves them out.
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

_TRIES = 32  # best-variance pixels tried per sub-image

# Grey level to 255 log(1 + I) / log(256): light gain becomes an offset, in 8 bits.
_LOG_LUT = np.round(255.0 * np.log1p(np.arange(256)) / np.log(256.0)).astype(np.uint8)


@dataclass(frozen=True)
class TokenParams:
    channel: str = param("green", "image channel tracked", choices=("green", "grey"))
    track_subsample: int = param(
        1, "averaging and sub-sampling of the tracking image (eq. 9), 1 = full resolution",
        lo=1, hi=4,
    )
    ridge_px: int = param(
        7, "grey opening of the log image: bright ridges (caustic folds) thinner than this "
        "are removed, full-resolution pixels; 0 = off", lo=0, hi=99,
    )
    highpass_px: int = param(
        9, "box size of the high-pass on the opened log image (removes the caustics' glow "
        "and slow light changes), full-resolution pixels; 0 = off", lo=0, hi=99,
    )
    grid_cols: int = param(5, "sub-images across the image", lo=1, hi=32)
    grid_rows: int = param(4, "sub-images down the image", lo=1, hi=32)
    template_px: int = param(
        32, "token (template) side, full-resolution pixels; a multiple of subsample", lo=8,
        hi=128,
    )
    subsample: int = param(
        4, "averaging and sub-sampling interval S of the detection band-pass (eq. 9), "
        "full-resolution pixels", lo=1, hi=16,
    )
    min_variance: float = param(
        4.5, "local variance of the band-pass image a new token must exceed", lo=0.0, hi=1e6
    )
    min_template_std: float = param(
        1.0, "templates flatter than this standard deviation (tracking-image levels) are "
        "refused", lo=0.0, hi=128.0,
    )
    min_correlation: float = param(
        0.75, "tracking fails below this normalized correlation", lo=0.0, hi=1.0
    )
    search_radius_px: int = param(
        8, "half-size of the search around the predicted position, full-resolution pixels",
        lo=1, hi=200,
    )
    initial_search_radius_px: int = param(
        16, "search half-size around the phase-correlation guess while no token motion is "
        "known yet, full-resolution pixels", lo=1, hi=300,
    )
    max_tokens: int = param(20, "most tokens tracked at once", lo=1, hi=1000)
    spawn_interval: int = param(
        3, "frames between searches for new tokens (every frame below min_tokens)",
        lo=1, hi=100,
    )
    min_tokens: int = param(8, "below this many tokens new ones are sought at once", lo=0, hi=1000)
    inhibit_px: float = param(
        32.0, "a new token is refused this close to another token, full-resolution pixels",
        lo=0.0, hi=1000.0,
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


def _odd(n: float) -> int:
    return max(1, int(round(n)) | 1)


def tracking_image(channel: np.ndarray, subsample: int, ridge_px: int, highpass_px: int
                   ) -> np.ndarray:
    """Sub-sampled (eq. 9), log, opened and high-passed channel, float32 (module docstring).

    ``ridge_px`` and ``highpass_px`` are full-resolution sizes; 0 turns a step off.
    """
    h, w = channel.shape
    s = subsample
    img = channel
    if s > 1:
        img = cv2.resize(channel, (w // s, h // s), interpolation=cv2.INTER_AREA)
    img = cv2.LUT(img, _LOG_LUT)
    if ridge_px > 1:
        k = _odd(ridge_px / s)
        img = cv2.morphologyEx(img, cv2.MORPH_OPEN, np.ones((k, k), np.uint8))
    if highpass_px > 1:
        k = _odd(highpass_px / s)
        return cv2.subtract(img, cv2.blur(img, (k, k)), dtype=cv2.CV_32F)
    return img.astype(np.float32)


def parabolic_peaks(patches: np.ndarray) -> np.ndarray:
    """Sub-pixel offsets (N, 2) of correlation peaks from their 3x3 neighbourhoods (N, 3, 3),
    by 1-D parabolas through the peak and its neighbours in x and in y."""
    c0 = patches[:, 1, 1]
    cm = np.stack((patches[:, 1, 0], patches[:, 0, 1]), axis=1)
    cp = np.stack((patches[:, 1, 2], patches[:, 2, 1]), axis=1)
    den = cm - 2.0 * c0[:, None] + cp
    safe = np.where(den < 0, den, -1.0)
    return np.where(den < 0, 0.5 * (cm - cp) / safe, 0.0)


class TokenTracker:
    """Keeps up to one token per sub-image and tracks them from frame to frame.

    Internally every position is in tracking-image pixels (full resolution / S, with
    tracking pixel i centred on full-resolution ``S i + (S - 1) / 2``); the interface is
    in full-resolution pixels.
    """

    def __init__(self, params: TokenParams, camera: CameraModel):
        self.params = params
        self.width, self.height = camera.params.width, camera.params.height
        s = params.track_subsample
        self._s = s
        self._t = max(4, int(round(params.template_px / s)))  # template side
        self._r = max(1, int(round(params.search_radius_px / s)))
        self._r0 = max(1, int(round(params.initial_search_radius_px / s)))
        self._sub = max(1, int(round(params.subsample / s)))  # detection S in this image
        self.reset()

    def reset(self) -> None:
        self._pos = np.zeros((0, 2))  # template centres (tracking pixels) in the last frame
        self._vel = np.zeros((0, 2))  # last displacement, pixels/frame (NaN: not known)
        self._templates: list[np.ndarray] = []
        self._motion: np.ndarray | None = None  # median displacement of the last frame
        self._frame = 0
        self._prev_img: np.ndarray | None = None  # last tracking image (phase guess)

    def _to_full(self, p: np.ndarray) -> np.ndarray:
        return p * self._s + (self._s - 1) / 2

    def _from_full(self, p: np.ndarray) -> np.ndarray:
        return (p - (self._s - 1) / 2) / self._s

    @property
    def positions(self) -> np.ndarray:
        """Current token centres (full-resolution pixels), (N, 2)."""
        return self._to_full(self._pos)

    def _channel(self, image_bgr: np.ndarray) -> np.ndarray:
        p = self.params
        if p.channel == "grey":
            img = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY)
        else:
            img = cv2.extractChannel(image_bgr, 1)
        return tracking_image(img, self._s, p.ridge_px, p.highpass_px)

    def _cut(self, img: np.ndarray, center: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Template of side T around an integer centre, or None if outside or flat."""
        t = self._t
        x0 = int(np.floor(center[0] - (t - 1) / 2 + 0.5))
        y0 = int(np.floor(center[1] - (t - 1) / 2 + 0.5))
        if x0 < 0 or y0 < 0 or x0 + t > img.shape[1] or y0 + t > img.shape[0]:
            return None
        tpl = img[y0:y0 + t, x0:x0 + t]
        if float(cv2.meanStdDev(tpl)[1][0, 0]) < self.params.min_template_std:
            return None
        return tpl, np.array([x0 + (t - 1) / 2, y0 + (t - 1) / 2])  # a view: img is not reused

    def _near_spot(self, pos: np.ndarray, spots: np.ndarray) -> np.ndarray:
        """Which positions (N, 2) have a template overlapping a spot's neighbourhood."""
        if len(spots) == 0 or len(pos) == 0:
            return np.zeros(len(pos), dtype=bool)
        reach = self._t / 2 + self.params.exclude_radius_px / self._s
        d = np.abs(pos[:, None, :] - spots[None, :, :])
        return np.any((d[..., 0] < reach) & (d[..., 1] < reach), axis=1)

    def _track(self, img: np.ndarray, guess: np.ndarray | None
               ) -> tuple[list[int], np.ndarray]:
        """Match every token near its prediction; indices kept and their new centres.

        The prediction is linear motion (the token's last displacement), else the median
        displacement of the last frame's tokens, else ``guess`` with the wider search.
        """
        t = self._t
        h, w = img.shape
        known = np.isfinite(self._vel[:, 0])
        fallback = self._motion if self._motion is not None else guess
        radius = np.where(known, self._r, self._r if self._motion is not None else self._r0)
        step = np.where(known[:, None], self._vel, fallback if fallback is not None else 0.0)
        corner = np.rint(self._pos + step - (t - 1) / 2).astype(int) - radius[:, None]
        kept, corners, patches = [], [], []
        thr = self.params.min_correlation
        for i, ((x0, y0), r) in enumerate(zip(corner.tolist(), radius.tolist(), strict=True)):
            xa, ya = max(0, x0), max(0, y0)
            xb, yb = min(w, x0 + t + 2 * r), min(h, y0 + t + 2 * r)
            if xb - xa < t + 2 or yb - ya < t + 2:
                continue  # left the image
            corr = cv2.matchTemplate(img[ya:yb, xa:xb], self._templates[i], cv2.TM_CCOEFF_NORMED)
            _, peak, _, (mx, my) = cv2.minMaxLoc(corr)
            if peak < thr:
                continue
            if mx == 0 or my == 0 or mx == corr.shape[1] - 1 or my == corr.shape[0] - 1:
                continue  # peak on the search border: the true one may lie outside
            kept.append(i)
            corners.append((xa + mx, ya + my))
            patches.append(corr[my - 1:my + 2, mx - 1:mx + 2])
        if not kept:
            return [], np.zeros((0, 2))
        return kept, np.array(corners) + parabolic_peaks(np.array(patches)) + (t - 1) / 2

    def _spawn(self, img: np.ndarray, spots: np.ndarray) -> None:
        """Seek a new token in every sub-image holding no token and no laser spot.

        The band-pass (eqs. 9-10) and its local variance are computed on the spawning
        frames only; in each free sub-image the sub-sampled pixel of highest variance above
        the threshold wins, skipping places too near another token (inhibition) or a spot.
        """
        p = self.params
        h, w = img.shape
        cw, ch = w / p.grid_cols, h / p.grid_rows
        busy = {(int(x // cw), int(y // ch)) for x, y in np.vstack((self._pos, spots))}
        if len(busy) >= p.grid_cols * p.grid_rows or len(self._pos) >= p.max_tokens:
            return
        s, t = self._sub, self._t
        var = local_variance(band_pass(img, s), max(1, t // s))
        half = (t - 1) / 2 + 1
        # Only centres whose template lies inside the image compete (the filters' borders
        # are artificial).
        cy = np.arange(var.shape[0]) * s + s / 2 - 0.5
        cx = np.arange(var.shape[1]) * s + s / 2 - 0.5
        inside = ((cy >= half) & (cy <= h - 1 - half))[:, None] \
            & ((cx >= half) & (cx <= w - 1 - half))[None, :]
        var = np.where(inside, var, -1.0)
        inhibit2 = (p.inhibit_px / self._s) ** 2
        for row in range(p.grid_rows):
            for col in range(p.grid_cols):
                if (col, row) in busy or len(self._pos) >= p.max_tokens:
                    continue
                # Sub-sampled pixels whose window centre (tracking image) is in the cell.
                c0, c1 = int(np.ceil(col * cw / s - 0.5)), int(np.ceil((col + 1) * cw / s - 0.5))
                r0, r1 = int(np.ceil(row * ch / s - 0.5)), int(np.ceil((row + 1) * ch / s - 0.5))
                block = var[r0:r1, c0:c1]
                sub = block.ravel()
                best = np.argpartition(sub, -_TRIES)[-_TRIES:] if sub.size > _TRIES \
                    else np.arange(sub.size)
                best = best[np.argsort(sub[best])[::-1]]
                best = best[sub[best] > p.min_variance]
                i, j = np.divmod(best, block.shape[1])
                cand = np.column_stack(((c0 + j) * s + s / 2 - 0.5, (r0 + i) * s + s / 2 - 0.5))
                cand = cand[~self._near_spot(cand, spots)]
                if len(self._pos) and len(cand):
                    d2 = ((cand[:, None, :] - self._pos[None, :, :]) ** 2).sum(axis=2)
                    cand = cand[d2.min(axis=1) >= inhibit2]
                for c in cand:
                    got = self._cut(img, c)
                    if got is not None:
                        self._add(*got)
                        break

    def _add(self, tpl: np.ndarray, center: np.ndarray) -> None:
        self._templates.append(tpl)
        self._pos = np.vstack((self._pos, center))
        self._vel = np.vstack((self._vel, [np.nan, np.nan]))

    def _phase_guess(self, img: np.ndarray) -> np.ndarray | None:
        """Whole-image phase correlation (at 1/4 size) bootstraps the prediction."""
        if self._motion is not None or not len(self._pos) or self._prev_img is None:
            return None
        if not np.all(np.isfinite(self._vel[:, 0])):
            h, w = img.shape
            a = cv2.resize(self._prev_img, (w // 4, h // 4), interpolation=cv2.INTER_AREA)
            b = cv2.resize(img, (w // 4, h // 4), interpolation=cv2.INTER_AREA)
            (gx, gy), _ = cv2.phaseCorrelate(a, b)
            return np.array([gx, gy]) * 4
        return None

    def update(self, image_bgr: np.ndarray, exclude_px: np.ndarray | None = None) -> np.ndarray:
        """Track the tokens into this frame and replenish empty sub-images.

        ``exclude_px`` are the laser spots' pixels (rows with NaN ignored). Returns the
        matched pairs, shape (N, 2, 2), full-resolution pixels: ``pairs[:, 0]`` the
        previous place, ``pairs[:, 1]`` the current one (sub-pixel).
        """
        img = self._channel(image_bgr)
        spots = np.zeros((0, 2))
        if exclude_px is not None:
            spots = np.asarray(exclude_px, dtype=float).reshape(-1, 2)
            spots = self._from_full(spots[np.all(np.isfinite(spots), axis=1)])
        guess = self._phase_guess(img)
        self._prev_img = img
        kept, new_pos = self._track(img, guess) if len(self._pos) else ([], [])
        idx, cur = np.array(kept, dtype=int), np.array(new_pos).reshape(-1, 2)
        keep = ~self._near_spot(cur, spots)
        idx, cur = idx[keep], cur[keep]
        pairs = np.stack((self._pos[idx].reshape(-1, 2), cur), axis=1)
        # Median displacement (the upper one for an even count): the fallback prediction.
        d = np.sort(pairs[:, 1] - pairs[:, 0], axis=0)
        self._motion = d[len(d) // 2] if len(d) else None
        templates, pos, vel = [], [], []
        for prev_c, cur_c in pairs:
            got = self._cut(img, cur_c)  # the template is cut again at the new place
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
        return self._to_full(pairs)
