"""The frames a keyframe of a constant-bit-rate H.264 stream starves, told from the image.

Added to the seeds: a camera's low-latency encoder spends much of its bit budget on each
keyframe, which comes out sharper than the frames around it; the P frames after it get few
bits and are mostly its blocks moved by the encoder's motion vectors, the laser spots
dragged along with the seabed. Their motion is the encoder's, not the vehicle's.
"""

from __future__ import annotations

import cv2
import numpy as np

MEAN_STEADY = 0.03  # a keyframe keeps the mean grey; a lamp or the murk changes it


def sharpness(image_bgr: np.ndarray) -> float:
    """Variance of the full-resolution Laplacian of the green channel (grey levels^2), on
    the middle half of the rows: an encoder's bit budget sharpens or blurs the whole frame
    alike, and half the pixels cost half as much (the measure is on every frame)."""
    h = image_bgr.shape[0]
    lap = cv2.Laplacian(cv2.extractChannel(image_bgr[h // 4:h - h // 4], 1), cv2.CV_16S)
    return float(cv2.meanStdDev(lap)[1][0, 0]) ** 2


class RefreshDetector:
    """Flags the ``settle_frames`` frames after an H.264 keyframe.

    Parameters
    ----------
    jump : float
        A frame is a keyframe when its sharpness rose by this factor over the frame before
        and the next frame's fell back by half as much, the mean grey steady; 0 is off.
    settle_frames : int
        Frames flagged from the first after the keyframe on. The frame after them is
        ``after_settling``: its pair with the last starved frame is the encoder's too.

    Notes
    -----
    The fall is what a keyframe has and a scene does not: a stone or the rope coming into
    view raises the sharpness for good. The keyframe is known one frame late, on the first
    starved frame, which is the first one flagged. A stream begins with a keyframe, and so
    does one resumed after a lost camera: the first frame since :meth:`reset` has no rise
    to show, so it is a keyframe when the next one's sharpness fell by the whole ``jump``.
    """

    def __init__(self, jump: float, settle_frames: int) -> None:
        self.jump = jump
        self.fall = 1.0 + (jump - 1.0) / 2.0
        self.settle_frames = settle_frames
        self.reset()

    def reset(self) -> None:
        self._history: list[tuple[float, float]] = []  # (sharpness, mean grey), last three
        self._left = 0
        self._was_settling = False
        self.after_settling = False  # the last frame was the first after the flagged ones

    def update(self, image_bgr: np.ndarray, mean_grey: float) -> bool:
        """Whether this frame is one a keyframe starved."""
        if self.jump <= 0 or self.settle_frames == 0:
            return False
        s = sharpness(image_bgr)
        self._history = (self._history + [(s, mean_grey)])[-3:]
        if self._keyframe_before():
            self._left = self.settle_frames
        settling = self._left > 0
        self.after_settling = self._left == 0 and self._was_settling
        self._was_settling = settling
        self._left = max(self._left - 1, 0)
        return settling

    def _keyframe_before(self) -> bool:
        """Whether the frame before this one was a keyframe."""
        if len(self._history) == 2:  # the first frame since a reset: its rise is unknown
            (s1, m1), (s2, m2) = self._history
            return s1 > self.jump * s2 and _steady(m1, m2)
        if len(self._history) == 3:
            (s0, m0), (s1, m1), (s2, _) = self._history
            return s1 > self.jump * s0 and s1 > self.fall * s2 and _steady(m0, m1)
        return False


def _steady(mean_before: float, mean_after: float) -> bool:
    return mean_before > 0 and abs(mean_after / mean_before - 1.0) < MEAN_STEADY
