"""The frame area-averaged to a half and a quarter of its size, once per frame.

Step A of the line sensor (seed 000, section IV, at scale 0.5), the supervisor's image
detail (at a quarter) and the tokens' detection band-pass (seed 001, eq. 9 with S = 4)
all average the frame over 2x2 or 4x4 blocks. The levels of the last frame are kept
(with the frame they came from, so that identity means the same frame) and handed out
again; frames are read-only from capture on, so a level is never stale. Each level is a
2x area halving of the one above: OpenCV's vectorized path, cheaper than one 4x area
resize for grey levels within 1 of it.
"""

from __future__ import annotations

import cv2
import numpy as np

_last: tuple[np.ndarray | None, dict[int, np.ndarray]] = (None, {})


def _halve(image: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    return cv2.resize(image, (max(1, w // 2), max(1, h // 2)), interpolation=cv2.INTER_AREA)


def downscale(image: np.ndarray, factor: int) -> np.ndarray:
    """``image`` averaged over ``factor`` x ``factor`` blocks (area resize), uint8.

    Powers of two are successive halvings, kept for the frame; other factors one area
    resize of the image cropped to a multiple of ``factor``.
    """
    global _last
    if factor == 1:
        return image
    if factor & (factor - 1):
        h, w = image.shape[:2]
        return cv2.resize(image[: h - h % factor, : w - w % factor],
                          (w // factor, h // factor), interpolation=cv2.INTER_AREA)
    frame, levels = _last
    if frame is not image:
        levels = {}
        _last = (image, levels)
    if factor not in levels:
        levels[factor] = _halve(downscale(image, factor // 2))
    return levels[factor]
