"""Rate of the image along the line by template matching (seed 000, section V).

Each cycle (§V.D): the previous template is searched in the new frame (step D,
TM_CCOEFF_NORMED), refined to sub-pixel by a parabola (E), bounded by the maximum-difference
filter (F), averaged when the line position is bad and smoothed by the forgetting factor
``v = lam v_prev + (1 - lam) v`` (G); a new template is cut where the confidence zone
attracts it, per the time-scale correction of §V.B (H). The search is centred on the
previous displacement, its radius below half a patch period since the line is self-similar
along its length; after a reset the guess is the whole image's phase correlation, which the
seabed keeps from being periodic. Added to the paper: matching on the illumination-invariant
:mod:`companion.vision.tracking_image`, since on plain grey the template's seabed margins
follow the drifting caustics; and derotation and heave (seed 001 eq. 11), subtracted from
each raw displacement, so ``LineRate.disp_px`` (full-res px/frame) is the translation's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from companion.params import param
from companion.types import LineFix, LineRate
from companion.vision.camera import CameraModel
from companion.vision.line_geometry import grey_image
from companion.vision.token_motion import derotate
from companion.vision.tracking_image import tracking_image, tracking_windows

MATCHING_IMAGES = ("invariant", "grey")
_ONE = np.ones(1)  # the unit depth :func:`derotate` is given (read only)


@dataclass(frozen=True)
class RateParams:
    scale: float = param(
        0.5, "image scale the matching works at (1 = full resolution)", choices=(1.0, 0.5, 0.25)
    )
    grey_weights: list[float] = param(
        [0.5, 0.5, 0.0], "weights of the B, G, R channels in the grey image", lo=0.0, hi=1.0,
        shape=(3,),
    )
    matching_image: str = param(
        "invariant", "image the templates are matched on: the tokens' illumination-invariant "
        "image (log, opening, high-pass; caustics-proof) or the plain grey image",
        choices=MATCHING_IMAGES,
    )
    ridge_px: float = param(
        13.0, "invariant image: bright ridges (caustic folds) thinner than this are opened "
        "away, full-resolution pixels", lo=0.0, hi=99.0,
    )
    highpass_px: float = param(
        13.0, "invariant image: box high-pass size, full-resolution pixels", lo=0.0, hi=99.0,
    )
    template_px: int = param(
        96, "side of the square template (moving window), full-resolution pixels; wider "
        "than the rope, so that the seabed beside it breaks the line's periodicity",
        lo=8, hi=512,
    )
    search_px: float = param(
        40.0, "largest search radius around the predicted position, full-resolution pixels",
        lo=1.0, hi=512.0,
    )
    initial_search_px: float = param(
        64.0, "search radius of the first match after a reset, around the whole-image "
        "phase-correlation guess, full-resolution pixels", lo=1.0, hi=512.0,
    )
    patch_period_m: float = param(
        0.08, "shortest spacing of the line's patches, metres: the search radius stays "
        "below half of it", lo=0.005, hi=5.0,
    )
    below_middle: float = param(
        0.1, "height of the template beneath the horizontal middle line, as a fraction of "
        "the image height (time-scale correction)", lo=0.0, hi=0.45,
    )
    min_template_std: float = param(
        1.0, "smallest standard deviation of a template, matching-image levels (a flat one "
        "correlates everywhere)", lo=0.0, hi=128.0,
    )
    min_correlation: float = param(
        0.5, "smallest correlation maximum accepted as a match", lo=-1.0, hi=1.0
    )
    max_difference_px: float = param(
        8.0, "largest change of the displacement from the previous value, full-resolution "
        "pixels per frame (maximum-difference filter)", lo=0.1, hi=1000.0,
    )
    forgetting_factor: float = param(
        0.5, "forgetting factor lambda of the rate filter: weight of the previous value",
        lo=0.0, hi=0.99,
    )


def parabolic_peak(res: np.ndarray, loc: tuple[int, int]) -> tuple[float, float]:
    """Sub-pixel position of a correlation maximum (the tokens' parabola per axis on the
    3x3), kept within half a pixel of the integer maximum."""
    x, y = loc
    c, le, ri, up, dn = (float(res[y, x]), float(res[y, x - 1]), float(res[y, x + 1]),
                         float(res[y - 1, x]), float(res[y + 1, x]))
    return x + _vertex(le, c, ri), y + _vertex(up, c, dn)


def _vertex(before: float, at: float, after: float) -> float:
    """Offset of a parabola's vertex through three samples, within half a pixel (0 when
    not a maximum)."""
    den = before - 2.0 * at + after
    return min(max(0.5 * (before - after) / den, -0.5), 0.5) if den < 0 else 0.0


def match(window, template: np.ndarray, centre: np.ndarray, radius: int,
          shape: tuple[int, int]) -> tuple[np.ndarray, float] | None:
    """Steps D-E: where the template's centre went, searched within ``radius`` of ``centre``.

    ``window(x0, y0, x1, y1)`` gives the matching image on that rectangle of an image of
    ``shape`` (only the search zone is made). Returns the sub-pixel centre and the
    correlation maximum, or None when the search zone leaves the image or the maximum lies
    on its border (the true one may be outside).
    """
    th, tw = template.shape
    x0 = int(round(centre[0] - tw / 2)) - radius
    y0 = int(round(centre[1] - th / 2)) - radius
    x1, y1 = x0 + tw + 2 * radius, y0 + th + 2 * radius
    h, w = shape
    x0c, y0c, x1c, y1c = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if x1c - x0c < tw + 2 or y1c - y0c < th + 2:
        return None
    res = cv2.matchTemplate(window(x0c, y0c, x1c, y1c), template, cv2.TM_CCOEFF_NORMED)
    _, peak, _, loc = cv2.minMaxLoc(res)
    if not (0 < loc[0] < res.shape[1] - 1 and 0 < loc[1] < res.shape[0] - 1):
        return None
    sx, sy = parabolic_peak(res, loc)
    return np.array([x0c + sx + tw / 2, y0c + sy + th / 2]), float(peak)


class LineRateEstimator:
    """Seed 000 section V: the template-matching rate estimator, one ``update`` per frame."""

    def __init__(self, params: RateParams, camera: CameraModel):
        self.params = params
        self.camera = camera
        self._window: np.ndarray | None = None  # Hanning window of the phase correlation
        cam = camera.params
        self._focal = np.array([cam.fx, cam.fy])
        self._principal = np.array([cam.cx, cam.cy])
        self.reset()

    def reset(self) -> None:
        self.template: np.ndarray | None = None
        self.centre: np.ndarray | None = None  # template centre, working-scale pixels
        self.disp: np.ndarray | None = None  # filtered displacement, full-res px/frame
        self._dt = 0.0  # the interval it spans, seconds (0: unknown)
        # The whole matching image the template came from, kept only while the next frame
        # needs it: for the phase correlation of the first match after a reset.
        self._image: np.ndarray | None = None
        self._grey: np.ndarray | None = None  # this frame's grey image (step A)
        self._whole: np.ndarray | None = None  # ... and its whole matching image, if made
        self._made: tuple[tuple[int, int, int, int], np.ndarray] | None = None  # a window
        self._altitude = float("nan")  # ... and its altitude
        self._search: tuple[np.ndarray, float] | None = None  # last zone, working scale

    @property
    def search(self) -> tuple[np.ndarray, float] | None:
        """The last search zone, full-resolution pixels: centre and radius (for the
        commissioning view: made when asked for, not on every frame)."""
        if self._search is None:
            return None
        at, radius = self._search
        s = self.params.scale
        return (at + 0.5) / s - 0.5, radius

    def _normalized(self, px: np.ndarray) -> np.ndarray:
        """``CameraModel.normalize`` of pixels (N, 2), without distortion as one
        subtraction and division (the same arithmetic)."""
        if self.camera.has_distortion:
            return self.camera.normalize(px)
        return (px - self._principal) / self._focal

    def update(self, image_bgr: np.ndarray, line: LineFix, altitude_m: float, dt: float,
               rates: tuple[float, float, float] | None = None) -> LineRate:
        """One cycle D-H; ``rates`` are the body rates (p, q, r), rad/s, for derotation."""
        p = self.params
        s = p.scale
        if self.disp is not None and dt > 0 and self._dt > 0:
            # The paper's fixed frame rate generalized: a frame dropped by a busy computer
            # doubles the interval, and the displacement to predict and filter with it.
            self.disp = self.disp * (dt / self._dt)
        self._dt = dt if dt > 0 else self._dt
        self._grey = grey_image(image_bgr, p.grey_weights, s)
        self._whole = self._made = None
        flow = np.zeros(2)
        if self.centre is not None:
            flow = self._flow((self.centre + 0.5) / s - 0.5, rates, dt, altitude_m)
        planned = self._template_box(line, None)  # on the line, if there is one
        measured = self._measure(altitude_m, flow, planned)
        result = LineRate(ok=False)
        found = None
        if measured is not None:
            raw, corr, found = measured
            disp = self._filter(raw - flow, line.ok)
            result = LineRate(
                ok=True, disp_px=(float(disp[0]), float(disp[1])), correlation=corr,
                **self._velocity((found + 0.5) / s - 0.5, disp, altitude_m, dt),
            )
        self._select_template(planned if planned is not None or found is None
                              else self._template_box(line, found))
        self._image = self._whole_image() if self.template is not None and self.disp is None \
            else None
        self._altitude = altitude_m
        return result

    def _whole_image(self) -> np.ndarray:
        """This frame's matching image: the grey image (step A of section IV) at the
        working scale, by default made illumination-invariant as the tokens'
        (``companion.vision.tracking_image``)."""
        if self._whole is None:
            p = self.params
            s = p.scale
            self._whole = self._grey if p.matching_image == "grey" else tracking_image(
                self._grey, round(p.ridge_px * s), round(p.highpass_px * s))
        return self._whole

    def _region(self, x0: int, y0: int, x1: int, y1: int,
                also: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """The matching image on a rectangle inside the frame: made there only (the
        tracking image's windows are exactly the whole image's), unless it is whole.

        The window made is kept for the frame and also covers the rectangle ``also``
        (the search zone and the next template are made at once)."""
        p = self.params
        if self._whole is not None or p.matching_image == "grey":
            return self._whole_image()[y0:y1, x0:x1]
        if self._made is not None:
            (a0, b0, a1, b1), win = self._made
            if a0 <= x0 and b0 <= y0 and x1 <= a1 and y1 <= b1:
                return win[y0 - b0:y1 - b0, x0 - a0:x1 - a0]
        box = (x0, y0, x1, y1)
        if also is not None:
            box = (min(x0, also[0]), min(y0, also[1]), max(x1, also[2]), max(y1, also[3]))
        s = p.scale
        win = tracking_windows(self._grey, np.array([box[:2]]), (box[2] - box[0],
                               box[3] - box[1]), round(p.ridge_px * s),
                               round(p.highpass_px * s))[0]
        self._made = box, win
        return win[y0 - box[1]:y1 - box[1], x0 - box[0]:x1 - box[0]]

    # -- steps D, E --------------------------------------------------------------------
    def _flow(self, at_px: np.ndarray, rates: tuple[float, float, float] | None, dt: float,
              altitude_m: float) -> np.ndarray:
        """Image displacement (full-res px) of the seabed point seen at ``at_px`` in the
        previous frame that is not due to the horizontal translation: the camera's
        rotation over ``dt`` and the change of altitude since the previous frame."""
        xn = self._normalized(at_px[None])
        now = xn
        if rates is not None and dt > 0:
            omega = self.camera.R_body_cam.T @ np.asarray(rates, float)
            # derotate maps current rays to the previous orientation; the inverse rotation
            # maps a previous ray to where it appears now.
            now, _ = derotate(xn, _ONE, -omega, dt)
        z0, z1 = self._altitude, altitude_m
        if math.isfinite(z0) and math.isfinite(z1) and z0 > 0 and z1 > 0:
            now = now * (z0 / z1)  # eq. 11 of seed 001 with dx = dy = 0: x' = x Z / Z'
        if self.camera.has_distortion:
            ends = self.camera.project(np.column_stack((np.vstack((xn, now)), np.ones(2))))
            return ends[1] - ends[0]
        return (now[0] - xn[0]) * self._focal

    def _measure(self, altitude_m: float, flow: np.ndarray,
                 planned: tuple[int, int, int, int] | None
                 ) -> tuple[np.ndarray, float, np.ndarray] | None:
        """Steps D-E around the prediction: the previous displacement plus ``flow``, or
        on the first match after a reset the whole-image phase correlation with the
        template's image. The radius stays below half a patch period. The matching
        image is made on the search zone and the ``planned`` box of the next template."""
        p = self.params
        self._search = None
        if self.template is None or self.centre is None:
            return None
        s = p.scale
        cam = self.camera.params
        if self.disp is None:
            radius, predicted = p.initial_search_px, self._phase_shift()
        else:
            radius, predicted = p.search_px, self.disp + flow
        if math.isfinite(altitude_m) and altitude_m > 0:
            period_px = p.patch_period_m * 0.5 * (cam.fx + cam.fy) / altitude_m
            radius = min(radius, 0.45 * period_px)
        at = self.centre + predicted * s
        self._search = (at, radius)
        hit = match(lambda *box: self._region(*box, also=planned), self.template, at,
                    max(2, int(radius * s)), self._grey.shape)
        if hit is None or hit[1] < p.min_correlation:
            return None
        found, corr = hit
        return (found - self.centre) / s, corr, found

    def _phase_shift(self) -> np.ndarray:
        """Shift of the whole image since the template's frame, full-res px (phase
        correlation at half the working scale): the seabed dominates the view, so the
        guess does not suffer from the line's periodicity."""
        img = self._whole_image()
        h, w = img.shape
        a, b = (cv2.resize(np.float32(x), (w // 2, h // 2), interpolation=cv2.INTER_AREA)
                for x in (self._image, img))
        if self._window is None or self._window.shape != a.shape:
            self._window = cv2.createHanningWindow(a.shape[::-1], cv2.CV_32F)
        (dx, dy), _ = cv2.phaseCorrelate(a, b, self._window)
        return np.array([dx, dy]) * 2.0 / self.params.scale

    # -- steps F, G --------------------------------------------------------------------
    def _filter(self, raw: np.ndarray, line_ok: bool) -> np.ndarray:
        p = self.params
        prev = self.disp
        if prev is None:
            self.disp = raw
            return raw
        jump = raw - prev
        size = float(np.hypot(*jump))
        if size > p.max_difference_px:  # maximum-difference filter
            raw = prev + jump * (p.max_difference_px / size)
        if not line_ok:  # a bad position estimate: average with the previous value
            raw = 0.5 * (raw + prev)
        self.disp = p.forgetting_factor * prev + (1.0 - p.forgetting_factor) * raw
        return self.disp

    def _velocity(self, at_px: np.ndarray, disp: np.ndarray, altitude_m: float, dt: float
                  ) -> dict[str, float]:
        if not (dt > 0 and math.isfinite(altitude_m) and altitude_m > 0):
            return {}
        half = disp / 2
        xn = self._normalized(np.array([at_px - half, at_px + half]))
        v_cam = -(xn[1] - xn[0]) * altitude_m / dt
        v_body = self.camera.R_body_cam @ np.array([v_cam[0], v_cam[1], 0.0])
        return {"u": float(v_body[0]), "v": float(v_body[1])}

    # -- step H ------------------------------------------------------------------------
    def _template_box(self, line: LineFix, found: np.ndarray | None
                      ) -> tuple[int, int, int, int] | None:
        """Where the next template is cut (x0, y0, x1, y1), working-scale pixels: on the
        line per the time-scale correction, or without a line on the matched content."""
        p = self.params
        s = p.scale
        h, w = self._grey.shape
        centre = self._attracted_centre(line, h / s, w / s)
        if centre is not None:
            centre = centre * s
        elif found is not None:
            centre = found  # no line: keep following the matched content
        half = max(4, int(p.template_px * s) // 2)
        if centre is None or 2 * half > min(h, w):
            return None
        cx = min(max(round(float(centre[0])), half), w - half)
        cy = min(max(round(float(centre[1])), half), h - half)
        return cx - half, cy - half, cx + half, cy + half

    def _select_template(self, box: tuple[int, int, int, int] | None) -> None:
        self.template = None
        if box is None:
            return
        tpl = self._region(*box)
        if float(cv2.meanStdDev(tpl)[1][0, 0]) < self.params.min_template_std:
            return
        self.template = tpl.copy()
        self.centre = np.array([0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3])])

    def _attracted_centre(self, line: LineFix, height: float, width: float
                          ) -> np.ndarray | None:
        """Template centre on the line (full-res pixels), per the time-scale correction."""
        if not line.ok:
            return None
        mx, my = float(line.midpoint_px[0]), float(line.midpoint_px[1])
        dx, dy = math.cos(line.alpha_rad), math.sin(line.alpha_rad)
        y = height / 2 + self.params.below_middle * height
        if abs(dy) > 1e-6:
            x = mx + (y - my) * dx / dy
            # The line cuts top and bottom when it crosses y = 0 and y = H inside the frame.
            x_top = mx + (0 - my) * dx / dy
            x_bot = mx + (height - 1 - my) * dx / dy
            if 0 <= x_top <= width - 1 and 0 <= x_bot <= width - 1:
                return np.array([x, y])
        # a side border is cut: glide with the centre of the visible stretch
        return np.array([mx, my])
