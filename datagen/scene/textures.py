"""Procedural textures generated in code (no downloads): noise, checker, wood, marble, plain.

``make_texture(spec)`` returns a (size, size, 3) uint8 sRGB image, deterministic in the spec
(same spec, same bytes). Patterns tile seamlessly, so renderers can repeat them over large planes.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from datagen.scene import TextureSpec


def _value_noise(size: int, cells: int, rng: np.random.Generator) -> np.ndarray:
    """Tileable smooth value noise in [0, 1]: random values on a cells x cells lattice,
    interpolated with a smoothstep; (size, size) float64."""
    cells = max(1, int(cells))
    lattice = rng.random((cells, cells))
    x = np.arange(size) * cells / size
    i0 = np.floor(x).astype(int)
    f = x - i0
    f = f * f * (3 - 2 * f)
    i0 %= cells
    i1 = (i0 + 1) % cells
    a = lattice[i0][:, i0] * (1 - f)[None, :] + lattice[i0][:, i1] * f[None, :]
    b = lattice[i1][:, i0] * (1 - f)[None, :] + lattice[i1][:, i1] * f[None, :]
    return a * (1 - f)[:, None] + b * f[:, None]


def fractal_noise(size: int, scale: float, rng: np.random.Generator, octaves: int = 5) -> np.ndarray:
    """Sum of value-noise octaves (each twice as fine, half as strong), normalised to [0, 1]."""
    out = np.zeros((size, size))
    amp, total = 1.0, 0.0
    for o in range(octaves):
        out += amp * _value_noise(size, int(round(scale * 2 ** o)), rng)
        total += amp
        amp *= 0.5
    out /= total
    lo, hi = out.min(), out.max()
    return (out - lo) / (hi - lo) if hi > lo else out


def pattern(spec: TextureSpec) -> np.ndarray:
    """The spec's blend weights in [0, 1], (size, size) float64."""
    rng = np.random.default_rng(spec.seed)
    n, s = spec.size, spec.scale
    u = np.arange(n) / n
    X, Y = np.meshgrid(u, u)
    if spec.kind == "plain":
        return np.zeros((n, n))
    if spec.kind == "noise":
        return fractal_noise(n, s, rng)
    if spec.kind == "checker":
        k = max(1, int(round(s)))
        base = ((np.floor(X * 2 * k) + np.floor(Y * 2 * k)) % 2).astype(np.float64)
        return np.clip(0.85 * base + 0.15 * fractal_noise(n, 4 * s, rng), 0, 1)
    if spec.kind == "wood":
        # Rings around a centre outside the tile, disturbed by noise; periodic in the tile via
        # sines of integer frequency so that it tiles.
        turb = fractal_noise(n, 3, rng)
        k = max(1, int(round(s)))
        phase = 2 * np.pi * (k * X + 0.35 * np.sin(2 * np.pi * Y) + 0.6 * turb)
        rings = 0.5 + 0.5 * np.sin(phase)
        return np.clip(rings ** 3 * 0.8 + 0.2 * fractal_noise(n, 8 * s, rng), 0, 1)
    if spec.kind == "marble":
        turb = fractal_noise(n, 2, rng, octaves=6)
        k = max(1, int(round(s)))
        veins = np.abs(np.sin(2 * np.pi * (k * (X + Y) / 2 + 1.5 * turb)))
        return veins ** 0.35
    raise ValueError(f"unknown texture kind {spec.kind!r} (noise, checker, wood, marble, plain)")


@lru_cache(maxsize=8)   # a scene uses 2-3 textures; larger caches only hold memory across scenes
def make_texture(spec: TextureSpec) -> np.ndarray:
    """(size, size, 3) uint8 sRGB texture: ``colors[0]`` where the pattern is 0, ``colors[1]`` at 1."""
    w = pattern(spec)[..., None]
    c0, c1 = np.asarray(spec.colors[0]), np.asarray(spec.colors[1])
    img = (1 - w) * c0 + w * c1
    out = np.clip(np.rint(img * 255), 0, 255).astype(np.uint8)
    out.setflags(write=False)
    return out
