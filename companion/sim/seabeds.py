"""The seabed albedo of a scenario: procedural, photographic or faint, as one periodic tile.

``seabed(kind, seed)`` gives a :class:`SeabedTexture` (a periodic BGR tile, its 2 x 2
average, metres per texel) that the renderer warps with ``BORDER_WRAP``. Kinds: "sand" and
"gravel" (:mod:`companion.sim.texture`); "fine_sand", that sand with its albedo contrast
around the mean scaled by ``FINE_SAND_CONTRAST`` (a low-texture bed); "photo:NAME", a
512 x 512 grey photograph that scikit-image ships in its data folder (``PHOTO_TEXEL_M``
names them), read from the installed package with OpenCV (nothing is downloaded). A
photograph does not tile, so it is mirror-tiled to 1024 x 1024: every edge meets its own
mirror image, so the tile is periodic and continuous across each seam, without the
contrast loss of a cross-fade. It is tinted with the sand's colour (mean kept) and mapped
at a texel size that makes its grain a seabed's seen from 0.6-1.2 m.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from companion.sim.texture import (
    SEABED_SIZE,
    SEABED_TEXEL_M,
    seabed_texture,
    seabed_texture_half,
)

FINE_SAND_CONTRAST = 0.2
SAND_BGR = np.array([110.0, 135.0, 150.0], np.float32)  # the tint of a photograph
# scikit-image's photographs and the seabed size of one of their texels: gravel (stones
# 3-5 cm), grass (a weed bed), brick (a paved bottom, bricks ~10 cm wide), moon (a
# pitted, mostly smooth silt).
PHOTO_TEXEL_M = {"gravel": 0.002, "grass": 0.002, "brick": 0.003, "moon": 0.0025}


@dataclass(frozen=True)
class SeabedTexture:
    full: np.ndarray  # BGR uint8, square, periodic
    half: np.ndarray  # the 2 x 2 average, for renders from high up
    texel_m: float  # metres per texel of ``full``

    @property
    def size(self) -> int:
        return int(self.full.shape[0])


def photo_path(name: str) -> Path:
    """Where the installed scikit-image keeps its photograph ``name``.png."""
    spec = importlib.util.find_spec("skimage")
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError("scikit-image is not installed")
    return Path(list(spec.submodule_search_locations)[0]) / "data" / f"{name}.png"


def mirror_tile(img: np.ndarray) -> np.ndarray:
    """The image and its mirror images, 2 x 2: periodic and continuous at every seam."""
    top = np.concatenate((img, img[:, ::-1]), axis=1)
    return np.ascontiguousarray(np.concatenate((top, top[::-1]), axis=0))


def photo_albedo(name: str) -> np.ndarray:
    """scikit-image's grey photograph ``name``, mirror-tiled and tinted, BGR uint8."""
    if name not in PHOTO_TEXEL_M:
        raise ValueError(f"unknown photographic texture {name!r}; known: "
                         f"{', '.join(PHOTO_TEXEL_M)}")
    path = photo_path(name)
    grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if grey is None:
        raise FileNotFoundError(f"cannot read {path}")
    g = grey.astype(np.float32) / np.float32(grey.mean())
    return np.clip(mirror_tile(g)[..., None] * SAND_BGR, 0, 255).astype(np.uint8)


def faint(img: np.ndarray, contrast: float) -> np.ndarray:
    """``img`` with each channel's deviation from its mean scaled by ``contrast``."""
    mean = cv2.mean(img)[:3]
    scaled = cv2.addWeighted(img, contrast, img, 0.0, 0.0)
    return cv2.add(scaled, tuple(m * (1.0 - contrast) for m in mean) + (0.0,))


def _shared(full: np.ndarray, half: np.ndarray, texel_m: float) -> SeabedTexture:
    """Cached textures are shared between scenes: read-only."""
    full.setflags(write=False)
    half.setflags(write=False)
    return SeabedTexture(full, half, texel_m)


@lru_cache(maxsize=2)
def seabed(kind: str, seed: int) -> SeabedTexture:
    """The texture of ``kind`` (see the module's docstring) for ``seed``."""
    if kind.startswith("photo:"):
        name = kind.removeprefix("photo:")
        full = photo_albedo(name)
        half = cv2.resize(full, (full.shape[1] // 2, full.shape[0] // 2),
                          interpolation=cv2.INTER_AREA)
        return _shared(full, half, PHOTO_TEXEL_M[name])
    if kind == "fine_sand":
        return _shared(faint(seabed_texture(seed, kind="sand"), FINE_SAND_CONTRAST),
                       faint(seabed_texture_half(seed, kind="sand"), FINE_SAND_CONTRAST),
                       SEABED_TEXEL_M)
    return SeabedTexture(seabed_texture(seed, SEABED_SIZE, kind),
                         seabed_texture_half(seed, SEABED_SIZE, kind), SEABED_TEXEL_M)
