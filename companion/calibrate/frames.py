"""Calibration input: images from a folder or a video, their sharpness, a progress bar.

A folder is read in name order; a video frame by frame. Sharpness is the variance of the
Laplacian (Pech-Pacheco et al., ICPR 2000), the usual focus measure.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm"}


class CalibrationError(ValueError):
    """Input that cannot give a calibration; the message says why (exit 2)."""


class Progress:
    """``label [#####.....] i/n`` on stderr, redrawn at most 10 times a second."""

    def __init__(self, label: str, total: int, stream=sys.stderr) -> None:
        self.label, self.total, self.stream = label, max(total, 0), stream
        self._last = 0.0
        self.done = 0

    def step(self, n: int = 1) -> None:
        self.done += n
        now = time.monotonic()
        if now - self._last >= 0.1 or self.done == self.total:
            self._last = now
            self._draw()

    def _draw(self) -> None:
        if self.total > 0:
            filled = int(30 * min(self.done, self.total) / self.total)
            bar = "#" * filled + "." * (30 - filled)
            self.stream.write(f"\r{self.label} [{bar}] {self.done}/{self.total}")
        else:
            self.stream.write(f"\r{self.label} {self.done}")
        self.stream.flush()

    def close(self) -> None:
        self._draw()
        self.stream.write("\n")
        self.stream.flush()


def list_images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def read_image(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise CalibrationError(f"{path}: not an image OpenCV can read")
    return img


def open_video(path: Path) -> tuple[cv2.VideoCapture, int]:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        cap.release()
        raise CalibrationError(f"{path}: not a folder of images nor a video OpenCV can read")
    return cap, int(cap.get(cv2.CAP_PROP_FRAME_COUNT))


def frames(path: Path, label: str) -> Iterator[tuple[str, np.ndarray]]:
    """``(name, BGR image)`` of every image of a folder, or every frame of a video, with a
    progress bar."""
    if not path.exists():
        raise CalibrationError(f"{path}: no such file or folder")
    if path.is_dir():
        files = list_images(path)
        if not files:
            raise CalibrationError(f"{path}: no images in this folder")
        bar = Progress(label, len(files))
        for f in files:
            yield f.name, read_image(f)
            bar.step()
        bar.close()
        return
    cap, total = open_video(path)
    bar = Progress(label, total)
    i = 0
    try:
        while True:
            ok, img = cap.read()
            if not ok:
                break
            yield f"frame {i}", img
            i += 1
            bar.step()
    finally:
        cap.release()
        bar.close()
    if i == 0:
        raise CalibrationError(f"{path}: the video has no frames")


def sharpness(gray: np.ndarray) -> float:
    """Variance of the Laplacian of the grey image."""
    return float(cv2.Laplacian(gray, cv2.CV_32F).var())


def frame_groups(path: Path, n_groups: int) -> list[list[tuple[str, np.ndarray]]] | None:
    """The frames of each target distance when ``path`` holds one sub-folder of images per
    distance (in name order); None when it is a plain folder of images or a video."""
    if path.is_dir():
        subs = sorted(p for p in path.iterdir() if p.is_dir() and list_images(p))
        if subs:
            if len(subs) != n_groups:
                raise CalibrationError(
                    f"{path}: {len(subs)} sub-folders of images for {n_groups} distances")
            return [[(f"{s.name}/{f.name}", read_image(f)) for f in list_images(s)]
                    for s in subs]
    return None


def grid_coverage(points: np.ndarray, size: tuple[int, int], cells: tuple[int, int] = (8, 6)
                  ) -> float:
    """Fraction of the image's ``cells`` grid holding at least one of ``points`` (N, 2)."""
    w, h = size
    cx = np.clip((points[:, 0] / w * cells[0]).astype(int), 0, cells[0] - 1)
    cy = np.clip((points[:, 1] / h * cells[1]).astype(int), 0, cells[1] - 1)
    return len(set(zip(cx.tolist(), cy.tolist(), strict=True))) / math.prod(cells)
