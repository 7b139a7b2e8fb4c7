"""Seamless (periodic) world textures: the seabed albedo and the caustic network.

Both are tileable so that the renderer can map them with ``cv2.BORDER_WRAP``: every
octave of value noise is built from a periodic lattice, ripples have an integer number of
wavelengths per tile and pebbles near an edge are drawn again on the opposite side.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Callable
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

SEABED_TEXEL_M = 0.0015  # metres per texel of the seabed texture
SEABED_SIZE = 4096  # texels per side (period 6.1 m)
CAUSTIC_TEXEL_M = 0.002
CAUSTIC_SIZE = 512  # period 1.02 m


def upsample_periodic(img: np.ndarray, factor: int) -> np.ndarray:
    """Bicubic enlargement of a periodic image by an integer factor, keeping it periodic.

    The image is padded by wrapping before resizing, so the interpolation across the
    tile edges uses the opposite side and the result tiles exactly.
    """
    if factor == 1:
        return img
    pad = 2
    h, w = img.shape[:2]
    big = cv2.resize(
        np.pad(img, [(pad, pad), (pad, pad)] + [(0, 0)] * (img.ndim - 2), mode="wrap"),
        ((w + 2 * pad) * factor, (h + 2 * pad) * factor), interpolation=cv2.INTER_CUBIC,
    )
    o = pad * factor
    return big[o : o + h * factor, o : o + w * factor]


def periodic_noise(rng: np.random.Generator, size: int, cell: int) -> np.ndarray:
    """Zero-mean value noise of lattice spacing ``cell`` texels and period ``size``."""
    lattice = rng.random((size // cell,) * 2, dtype=np.float32) - np.float32(0.5)
    return upsample_periodic(lattice, cell)


def fractal_noise(
    rng: np.random.Generator, size: int, cells: list[int], exponent: float
) -> np.ndarray:
    """Sum of octaves with amplitude ``cell**exponent``, normalised to zero mean, unit std."""
    out = np.zeros((size, size), np.float32)
    for cell in cells:
        out += periodic_noise(rng, size, cell) * np.float32(cell**exponent)
    out -= out.mean()
    out /= out.std()
    return out


def _frozen(a: np.ndarray) -> np.ndarray:
    """Cached textures are shared between scenes: make them read-only."""
    a.setflags(write=False)
    return a


def _smoothstep(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    t = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _draw_pebbles(img: np.ndarray, rng: np.random.Generator, density: np.ndarray,
                  tones: tuple[float, float] = (0.55, 1.5), scale: float = 1.0,
                  per_texel: float = 1 / 400, aspects: tuple[float, float] = (0.5, 1.0)) -> None:
    """Scatter small stones (ellipses with a soft shadow), wrapped across the tile edges.

    Tones are uniform in ``tones`` (times the base albedo), radii a Pareto spread times
    ``scale`` (1-20 mm at 1), aspect ratios uniform in ``aspects``, ``per_texel`` tries
    per texel kept with ``density``.
    """
    size = img.shape[0]
    n_try = int(size * size * per_texel)
    pos = rng.random((n_try, 2)) * size
    keep = rng.random(n_try) < density[pos[:, 1].astype(int), pos[:, 0].astype(int)]
    pos = pos[keep]
    m = len(pos)
    # Radii 1-20 mm, many small and few large.
    radius = scale * np.minimum(1.0 + rng.pareto(2.2, m) * 2.0, 13.0)
    aspect = rng.uniform(*aspects, m)
    angle = rng.uniform(0, 180, m)
    tone = rng.uniform(*tones, m)
    hue = rng.normal(0.0, 0.08, (m, 3))
    base = np.array([105.0, 125.0, 135.0])
    for (x, y), r, a, ang, t, h in zip(pos, radius, aspect, angle, tone, hue, strict=True):
        axes = (max(1, int(round(r))), max(1, int(round(r * a))))
        colour = tuple(float(c) for c in base * t * (1.0 + h))
        shadow = tuple(float(c) for c in base * 0.45)
        for dx in (-size, 0, size):
            for dy in (-size, 0, size):
                cx, cy = x + dx, y + dy
                margin = 20 * scale
                if -margin < cx < size + margin and -margin < cy < size + margin:
                    c = (int(cx), int(cy))
                    cv2.ellipse(img, (c[0] + 1, c[1] + 1), axes, ang, 0, 360, shadow, -1,
                                cv2.LINE_AA)
                    cv2.ellipse(img, c, axes, ang, 0, 360, colour, -1, cv2.LINE_AA)


def cache_dir() -> Path:
    """Where built textures are kept: ``$COMPANION_CACHE_DIR``, systemd's
    ``$CACHE_DIRECTORY`` (the unit's CacheDirectory=), else ``$XDG_CACHE_HOME/companion``."""
    for var in ("COMPANION_CACHE_DIR", "CACHE_DIRECTORY"):
        if os.environ.get(var):
            return Path(os.environ[var].split(":")[0])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "companion"


def _cached(name: str, build: Callable[[], np.ndarray]) -> np.ndarray:
    """``build()``, kept on disk after the first time and read back afterwards (a read of
    60 MB instead of seconds of synthesis). The file name carries a hash of this module,
    so a change of the texture code builds anew; an unwritable cache only costs the build.
    Read whole, not memory-mapped: renders from a mapping ran ~30 % slower."""
    tag = hashlib.sha256(Path(__file__).read_bytes()).hexdigest()[:12]
    path = cache_dir() / f"{name}-{tag}.npy"
    try:
        return np.load(path)
    except (OSError, ValueError):
        pass
    img = build()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".tmp", delete=False) as f:
            np.save(f, img)
        os.replace(f.name, path)
        for old in path.parent.glob(f"{name}-*.npy"):  # built by an older texture code
            if old != path:
                old.unlink()
    except OSError:
        pass
    return img


@lru_cache(maxsize=2)
def seabed_texture(seed: int, size: int = SEABED_SIZE, kind: str = "sand") -> np.ndarray:
    """Natural-looking seabed albedo under white light, BGR uint8, periodic.

    Sand with multi-scale grain and ripples (~10 cm), darker silt/weed patches, gravel
    fields. The scales above 16 texels are built on a 1/4 grid and enlarged; the grain
    (1-8 texels, 1.5-12 mm) is added at full resolution with a 9 % std, so that every
    scale carries texture for correlation templates at 0.4-1.5 m altitude.
    """
    return _frozen(_cached(f"seabed-{kind}-{seed}-{size}",
                           lambda: _build_seabed(seed, size, kind)))


def _build_seabed(seed: int, size: int, kind: str) -> np.ndarray:
    rng = np.random.default_rng([seed, 1])
    n = size // 4
    coarse = fractal_noise(rng, n, [4, 8, 16, 32, 64, 128], 0.4)
    patches = _smoothstep(fractal_noise(rng, n, [64, 128, 256], 0.8), 0.3, 1.1)
    gravel = _smoothstep(fractal_noise(rng, n, [32, 64, 128], 0.8), -0.2, 1.2)
    warp = fractal_noise(rng, n, [64, 128], 1.0)
    ii = np.arange(n, dtype=np.float32)
    phase = (2 * np.pi / n) * (61.0 * ii[None, :] + 17.0 * ii[:, None])
    ripples = np.sin(phase + 1.5 * warp).astype(np.float32)

    sand = np.array([110.0, 135.0, 150.0], np.float32)
    silt = np.array([66.0, 84.0, 80.0], np.float32)
    colour = sand + patches[..., None] * (silt - sand)
    colour *= (1.0 + 0.14 * coarse + 0.08 * ripples * (1.0 - patches))[..., None]
    img = upsample_periodic(colour, 4)
    grain = fractal_noise(rng, size, [1, 2, 4, 8], 0.3)
    img *= (1.0 + 0.09 * grain)[..., None]
    density = upsample_periodic(0.9 * gravel * (1.0 - 0.7 * patches), 4)
    _draw_pebbles(img, rng, density)
    if kind == "gravel":
        # A gravel bed: dense stones twice as large, many elongated, from near-black (the
        # rope's albedo) to pale (the white bands'), everywhere.
        _draw_pebbles(img, rng, np.full((size, size), 0.8, np.float32), tones=(0.15, 1.9),
                      scale=2.0, per_texel=1 / 500, aspects=(0.25, 1.0))
    elif kind != "sand":
        raise ValueError(f"unknown seabed texture {kind!r}")
    return np.clip(img, 0, 255).astype(np.uint8)


@lru_cache(maxsize=2)
def seabed_texture_half(seed: int, size: int = SEABED_SIZE, kind: str = "sand") -> np.ndarray:
    """The seabed texture averaged over 2 x 2 texels (3 mm), for renders from high up.

    Its texel ``a`` covers level-0 texels ``2a, 2a + 1``: centred half a level-0 texel
    beyond ``2a``.
    """
    return _frozen(_cached(f"seabed-half-{kind}-{seed}-{size}", lambda: cv2.resize(
        seabed_texture(seed, size, kind), (size // 2, size // 2),
        interpolation=cv2.INTER_AREA)))


@lru_cache(maxsize=4)
def caustic_texture(seed: int, size: int = CAUSTIC_SIZE) -> np.ndarray:
    """Two periodic caustic layers (2, S, S), float32, mean 1.

    Light refracted by a wavy surface ``h`` lands with density ``1 / |det(I + k Hess h)|``:
    bright folds where the determinant vanishes form the familiar network. The surface is
    band-limited noise synthesised in the Fourier domain (wavelengths around
    ``size / 8`` and ``size / 5`` texels, i.e. 13 and 20 cm), so it tiles and its Hessian
    is exact and smooth.
    """
    rng = np.random.default_rng([seed, 2])
    k = np.fft.fftfreq(size) * size  # cycles per tile
    kx, ky = np.meshgrid(k, k)
    kr = np.hypot(kx, ky)
    layers = []
    for k0 in (8.0, 5.0):
        spectrum = np.exp(-0.5 * ((kr - k0) / (0.35 * k0)) ** 2)
        coef = spectrum * (rng.standard_normal((size, size))
                           + 1j * rng.standard_normal((size, size)))
        w = 2 * np.pi / size
        hxx = np.fft.ifft2(-(w * kx) ** 2 * coef).real
        hyy = np.fft.ifft2(-(w * ky) ** 2 * coef).real
        hxy = np.fft.ifft2(-(w * w) * kx * ky * coef).real
        gain = 1.6 / np.std(hxx + hyy)
        det = (1 + gain * hxx) * (1 + gain * hyy) - (gain * hxy) ** 2
        density = np.minimum(1.0 / np.maximum(np.abs(det), 0.02), 10.0)
        layers.append(density / density.mean())
    return _frozen(np.stack(layers).astype(np.float32))
