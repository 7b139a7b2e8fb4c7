"""Lines and line-like clutter drawn on the lit seabed image (render.py's step 2).

A :class:`Rope` is a rope lying on the bed along a path (anything with ``points(xi,
lateral)`` and ``to_path``: LinePath, PolylinePath): dark, with white bands when patterned,
left out where it is buried (``hidden`` abscissae). A :class:`Stripe` is rope-like clutter
(a crack, a pipe's shadow): the bed's own albedo darkened by ``shade`` over ``width_m``,
its edges softened over ``soft_m``. Both are projected outlines, filled anti-aliased, over
the stretch of path within a camera's :class:`View` (the path abscissae 1 cm apart within
``reach_m`` of the point below the camera). The bench's scene and the closed loop's both
draw through :func:`draw`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

ROPE_BGR = np.array([32.0, 36.0, 40.0], np.float32)  # albedo of the dark rope
BAND_BGR = np.array([235.0, 240.0, 240.0], np.float32)  # white tape bands
BAND_WIDTH_FACTOR = 1.15  # bands wrap around the rope, a little wider than it
COMPOSITE_ROWS = 32  # the rope is composited in strips of this many rows


class BedPath(Protocol):
    """A path on the bed: LinePath, PolylinePath (``length_m`` too, for ``ends``)."""

    def points(self, xi: np.ndarray, lateral_m: float = 0.0) -> np.ndarray: ...

    def to_path(self, xy_ned: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class View:
    """What a frame sees of the bed: ``project`` takes NED (north, east) points on the bed
    to canvas pixels; ``xy`` is the point below the camera; ``px_per_m`` the image scale."""

    project: Callable[[np.ndarray], np.ndarray]
    xy: np.ndarray
    reach_m: float
    px_per_m: float


@dataclass(frozen=True)
class Rope:
    """A rope along ``path``; ``hidden``: its buried stretches, (from, to) in path metres.
    ``ends``: drawn only over [0, length] (an extra line); False for a path drawn as the
    bench's LinePath is, over the whole view."""

    path: BedPath
    width_m: float = 0.04
    patterned: bool = True
    band_period_m: float = 0.09
    band_length_m: float = 0.03
    hidden: tuple[tuple[float, float], ...] = ()
    ends: bool = True


@dataclass(frozen=True)
class Stripe:
    """Rope-like clutter along ``path``: the albedo times ``shade`` over ``width_m``, the
    edges blurred with a Gaussian of ``soft_m`` (0: as sharp as the rope's); ``hidden``
    and ``ends`` as a rope's."""

    path: BedPath
    width_m: float = 0.03
    shade: float = 0.35
    soft_m: float = 0.0
    hidden: tuple[tuple[float, float], ...] = ()
    ends: bool = True


Feature = Rope | Stripe


def window(path: BedPath, view: View) -> np.ndarray:
    """Path abscissae (1 cm apart) covering the field of view with margin."""
    xi_c = path.to_path(view.xy)[0]
    return np.arange(np.floor((xi_c - view.reach_m) * 100),
                     np.ceil((xi_c + view.reach_m) * 100)) / 100


def shown(xi: np.ndarray, hidden: Sequence[tuple[float, float]]) -> np.ndarray:
    """True where the abscissa ``xi`` lies outside every hidden (from, to) stretch."""
    out = np.ones(np.shape(xi), bool)
    for a, b in hidden:
        out &= (xi < a) | (xi > b)
    return out


def _pieces(xi: np.ndarray, keep: np.ndarray) -> list[np.ndarray]:
    """The runs of ``xi`` where ``keep`` holds (at least two samples each)."""
    edges = np.flatnonzero(np.diff(np.concatenate(([0], keep.astype(np.int8), [0]))))
    return [xi[a:b] for a, b in zip(edges[::2], edges[1::2], strict=True) if b - a >= 2]


def _visible_runs(feature: Feature, view: View) -> list[np.ndarray]:
    """The stretches of the feature's window to draw (the ends and hidden parts cut)."""
    xi = window(feature.path, view)
    if not feature.ends and not feature.hidden:
        return [xi]  # the bench's line: the whole window, as it always was drawn
    keep = shown(xi, feature.hidden)
    if feature.ends:
        keep &= (xi >= 0.0) & (xi <= feature.path.length_m)
    return _pieces(xi, keep)


def _strips(mask: np.ndarray, x: int, y: int
            ) -> Iterator[tuple[tuple[slice, slice], np.ndarray]]:
    """The mask (its top-left corner at image pixel (x, y)) strip by strip, each cut to
    its own bounding box (a slanting rope's box is most of the image): the image slices
    and the strip's mask there."""
    for r in range(0, mask.shape[0], COMPOSITE_ROWS):
        strip = mask[r : r + COMPOSITE_ROWS]
        sx, sy, w, h = cv2.boundingRect(strip)
        if w == 0 or h == 0:
            continue
        x0, y0 = x + sx, y + r + sy
        yield (slice(y0, y0 + h), slice(x0, x0 + w)), strip[sy : sy + h, sx : sx + w]


def _composite(img: np.ndarray, factor: np.ndarray, mask: np.ndarray, x: int, y: int,
               colour: np.ndarray) -> None:
    """``img += (factor colour - img) alpha`` with ``alpha = mask / 255``, the mask's
    top-left corner at image pixel (x, y), over :func:`_strips`."""
    for at, m in _strips(mask, x, y):
        roi = img[at]
        roi += (factor[at] * colour - roi) * (m[..., None].astype(np.float32) * np.float32(1 / 255))


def _mask(polys: np.ndarray | list[np.ndarray], shape: tuple[int, ...], pad: int = 0
          ) -> tuple[np.ndarray, int, int] | None:
    """Anti-aliased fill of the polygons (canvas pixels) over their bounding box in the
    image (+1 px for the anti-aliased edge, + ``pad``): (mask, x, y) or None if outside."""
    height, width = shape[:2]
    fixed = [np.round(np.asarray(p) * 16) for p in polys]
    lo_all = np.min([f.reshape(-1, 2).min(0) for f in fixed], axis=0)
    hi_all = np.max([f.reshape(-1, 2).max(0) for f in fixed], axis=0)
    lo = np.maximum(np.floor(lo_all / 16) - 1 - pad, 0).astype(int)
    hi = np.minimum(np.ceil(hi_all / 16) + 2 + pad, (width, height)).astype(int)
    if np.any(hi <= lo):
        return None
    mask = np.zeros((hi[1] - lo[1], hi[0] - lo[0]), np.uint8)
    cv2.fillPoly(mask, [(f - 16 * lo).astype(np.int32, order="C") for f in fixed], 255,
                 cv2.LINE_AA, shift=4)
    return mask, int(lo[0]), int(lo[1])


def draw_rope(img: np.ndarray, factor: np.ndarray, view: View, rope: Rope) -> None:
    """Composite the dark rope and (patterned) its white bands, anti-aliased, onto the lit
    image (``factor`` is the light reaching each pixel per unit albedo)."""
    path = rope.path
    half = rope.width_m / 2
    hb = half * BAND_WIDTH_FACTOR
    for xi in _visible_runs(rope, view):
        outline = [path.points(xi, -half), path.points(xi[::-1], half)]
        if rope.patterned:
            k = np.arange(np.ceil(xi[0] / rope.band_period_m),
                          np.floor(xi[-1] / rope.band_period_m))
            a = k * rope.band_period_m - rope.band_length_m / 2
            b = a + rope.band_length_m
            if rope.hidden or rope.ends:  # a band cut where the rope is
                a, b = np.maximum(a, xi[0]), np.minimum(b, xi[-1])
        else:
            a = b = np.zeros(0)
        corners = [path.points(a, -hb), path.points(b, -hb), path.points(b, hb),
                   path.points(a, hb)]
        px = view.project(np.concatenate(outline + corners))
        n = 2 * len(xi)
        bands = px[n:].reshape(4, len(a), 2).transpose(1, 0, 2)
        for polys, colour in ((px[None, :n], ROPE_BGR), (bands, BAND_BGR)):
            if polys.size == 0:
                continue
            got = _mask(polys, img.shape)
            if got is not None:
                _composite(img, factor, *got, colour)


def _darken(img: np.ndarray, mask: np.ndarray, x: int, y: int, loss: float) -> None:
    """``img *= 1 - loss alpha`` with ``alpha = mask / 255`` (the mask's corner at image
    pixel (x, y)), over :func:`_strips`."""
    k = np.float32(loss / 255)
    for at, m in _strips(mask, x, y):
        img[at] *= (1.0 - k * m.astype(np.float32))[..., None]


def draw_stripe(img: np.ndarray, view: View, stripe: Stripe) -> None:
    """Darken the image by ``shade`` under the stripe: ``img *= 1 - alpha (1 - shade)``,
    ``alpha`` the anti-aliased outline blurred by a Gaussian of ``soft_m`` at the view's
    scale."""
    half = stripe.width_m / 2
    sigma = stripe.soft_m * view.px_per_m
    pad = int(np.ceil(3 * sigma))
    for xi in _visible_runs(stripe, view):
        p = stripe.path.points(xi)
        right = stripe.path.points(xi, 1.0) - p  # points(xi, lateral) is affine in lateral
        outline = np.concatenate([p - half * right, (p + half * right)[::-1]])
        got = _mask([view.project(outline)], img.shape, pad)
        if got is None:
            continue
        mask, x, y = got
        if sigma > 0:
            mask = cv2.GaussianBlur(mask, (0, 0), sigma)
        _darken(img, mask, x, y, 1.0 - stripe.shade)


def draw(img: np.ndarray, factor: np.ndarray, view: View, features: Sequence[Feature]
         ) -> None:
    """Draw ``features`` in order (later ones over earlier ones); those further than
    ``reach_m`` from the point below the camera are skipped."""
    for f in features:
        if f.ends and abs(f.path.to_path(view.xy)[1]) > view.reach_m + f.width_m:
            continue
        if isinstance(f, Rope):
            draw_rope(img, factor, view, f)
        else:
            draw_stripe(img, view, f)
