"""sRGB <-> linear, the one pair every renderer uses (IEC 61966-2-1, the exact piecewise curve).

Inputs are clipped to [0, 1] first: both are defined on that range only, and the scene
description keeps its sRGB colours (``Material.base_color``, ``emission``, PLY colours / 255)
within it. The GLSL copies in :mod:`datagen.renderers.pyrender.shaders` are the same curves,
evaluated on the GPU.
"""
from __future__ import annotations

import numpy as np


def srgb_to_linear(c) -> np.ndarray:
    """sRGB-encoded values in [0, 1] -> linear (IEC 61966-2-1); float64, the shape of ``c``."""
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c) -> np.ndarray:
    """Linear values -> sRGB encoding in [0, 1] (inverse of :func:`srgb_to_linear`); float64."""
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)
