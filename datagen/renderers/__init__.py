"""The renderer interface: (scene, view) -> the images of one frame.

Every renderer returns :class:`FrameImages`. The geometry (depth, which object each pixel sees,
each target's unoccluded silhouette) must be exact at pixel centres (OpenCV convention: pixel
(u, v) = (column, row) has its centre at integer coordinates), never anti-aliased or blended;
the RGB may be anti-aliased. A new renderer is one new module registered in ``RENDERERS``.

Beside the interface: :mod:`~datagen.renderers.color` (sRGB <-> linear) and
:mod:`~datagen.renderers.gl_platform` (the offscreen OpenGL choice, made before OpenGL is
imported), shared by the back-ends :mod:`~datagen.renderers.pyrender` and
:mod:`~datagen.renderers.blender`.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from datagen.scene import CameraView, Scene
from dltpose.bop.camera import CameraIntrinsics


@dataclass
class FrameImages:
    """One rendered frame.

    ``rgb`` (H, W, 3) uint8 sRGB. ``depth_mm`` (H, W) float32: planar camera z of the first
    surface at each pixel centre (statics, distractors and targets alike), 0 where none.
    ``object_index`` (H, W) int32: index into ``scene.objects`` + 1 of that surface, 0 where none.
    ``full_masks``: one (H, W) bool per target (``scene.targets`` order), its silhouette as if
    no other object were present. ``timings``: seconds per stage, for the summary."""
    rgb: np.ndarray
    depth_mm: np.ndarray
    object_index: np.ndarray
    full_masks: list[np.ndarray]
    timings: dict[str, float]


class Renderer(Protocol):
    name: str

    def render(self, scene: Scene, view: CameraView) -> FrameImages: ...

    def close(self) -> None: ...


# name -> "module:Class"; the class takes (camera: CameraIntrinsics, **options).
RENDERERS = {
    "pyrender": "datagen.renderers.pyrender:PyrenderRenderer",
    "blender": "datagen.renderers.blender:BlenderRenderer",
}


def make_renderer(name: str, camera: CameraIntrinsics, **options) -> Renderer:
    """Instantiate a registered renderer for one camera."""
    if name not in RENDERERS:
        raise ValueError(f"unknown renderer {name!r}; choose from {', '.join(RENDERERS)}")
    module, cls = RENDERERS[name].split(":")
    return getattr(importlib.import_module(module), cls)(camera, **options)
