"""The scene description: everything physics, the renderers and the writer need, and nothing else.

One :class:`Scene` is sampled from a dataset preset and a seed (:mod:`datagen.scene.sample`, with
procedural textures from :mod:`datagen.scene.textures`, or photographed ones found by
:mod:`datagen.scene.pbr_textures`); physics
(:mod:`datagen.physics`) replaces the objects' drop poses by settled ones; each renderer turns
(scene, view) into images; the writer turns images + scene into BOP files. Everything after the
sampling is deterministic given the scene.

Frames and units: the **world frame** has z up, its origin at the centre of the floor (or of the
bin's floor), lengths in **mm**. An object's ``pose`` is the 4x4 model -> world transform (mm).
A view is an OpenCV camera (x right, y down, z forward) given by its world -> camera transform:
``x_cam = R_w2c @ x_world + t_w2c_mm``; so the BOP pose of an object in that view is
``T_m2c = T_w2c @ pose``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from dltpose.bop.camera import CameraIntrinsics
from dltpose.bop.ply import Mesh
from dltpose.bop.scene_gt import rigid

TextureKind = Literal["noise", "checker", "wood", "marble", "plain"]


@dataclass(frozen=True)
class TextureSpec:
    """A procedural texture, generated in code by :func:`datagen.scene.textures.make_texture`.

    ``colors``: two sRGB colours in [0, 1] blended by the pattern; ``scale``: pattern features
    per texture (higher = finer); ``seed``: the pattern's randomness; ``size`` px (square)."""
    kind: TextureKind
    colors: tuple[tuple[float, float, float], tuple[float, float, float]]
    scale: float = 4.0
    seed: int = 0
    size: int = 512


@dataclass(frozen=True)
class PbrTextureSet:
    """A photographed PBR texture set on disk (ambientCG / cc_textures layout; found by
    :func:`datagen.scene.pbr_textures.scan_texture_sets`, which owns the layout): absolute paths
    of its maps. ``color``: the base colour (sRGB); ``roughness``: roughness in [0, 1] (linear
    data, optional); ``normal``: a tangent-space normal map (linear data, optional) in
    ``normal_convention`` "gl" (OpenGL: green points up the image, +v) or "dx" (DirectX: green
    flipped); ``displacement``: a height map, recorded but not rendered (docs/datagen.md)."""
    name: str
    color: str
    roughness: str | None = None
    normal: str | None = None
    normal_convention: Literal["gl", "dx"] = "gl"
    displacement: str | None = None


@dataclass(frozen=True)
class Material:
    """A principled (PBR) material. ``base_color`` sRGB in [0, 1]; ``use_vertex_colors`` takes the
    model's PLY colours instead (textured models); ``texture`` replaces the base colour with a
    procedural pattern, ``pbr`` with a photographed texture set (its roughness map multiplies
    ``roughness``, its normal map perturbs the normal; ``pbr`` wins over ``texture``). Both are
    box-mapped: each surface point takes the texture plane of its normal's dominant axis, at world
    coordinates / ``texture_mm`` (one texture repeat is ``texture_mm`` mm on the surface; see
    :func:`datagen.scene.pbr_textures.box_projection`)."""
    base_color: tuple[float, float, float] = (0.5, 0.5, 0.5)
    roughness: float = 0.5
    specular: float = 0.5
    metallic: float = 0.0
    use_vertex_colors: bool = False
    texture: TextureSpec | None = None
    texture_mm: float = 500.0
    pbr: PbrTextureSet | None = None
    emission: tuple[float, float, float] | None = None   # emissive colour (area-light planes)
    emission_strength: float = 0.0
    unlit: bool = False     # the surface shows its colour (base, vertex or texture) as it is: no shading


@dataclass
class SceneObject:
    """One body in the scene.

    ``role``: ``"target"`` (a dataset object, annotated in scene_gt), ``"distractor"`` (dynamic
    clutter, never annotated) or ``"static"`` (bin, floor, walls: fixed, passive in physics).
    ``obj_id``: the dataset object id for targets (0 otherwise). The mesh comes from
    ``mesh_path`` (a BOP PLY, mm) or ``mesh`` (procedural, mm). ``pose`` (4, 4) model -> world, mm.
    ``mass_kg`` for dynamic bodies."""
    name: str
    role: Literal["target", "distractor", "static"]
    pose: np.ndarray
    material: Material
    obj_id: int = 0
    mesh_path: Path | None = None
    mesh: Mesh | None = None
    mass_kg: float = 0.2

    @property
    def dynamic(self) -> bool:
        return self.role != "static"


@dataclass(frozen=True)
class Light:
    """``kind`` "point" (at ``position_mm``) or "area" (a square emitter of side ``size_mm`` at
    ``position_mm`` facing down -z). ``power_w``: radiant power in watts (Blender's convention;
    the rasteriser maps it to an intensity); ``color`` linear RGB in [0, 1]."""
    kind: Literal["point", "area"]
    position_mm: tuple[float, float, float]
    power_w: float
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    size_mm: float = 0.0


@dataclass(frozen=True)
class CameraView:
    """A camera pose: world -> camera (OpenCV), ``x_cam = R_w2c @ x_world + t_w2c_mm``."""
    R_w2c: np.ndarray
    t_w2c_mm: np.ndarray

    @property
    def T_w2c(self) -> np.ndarray:
        return rigid(self.R_w2c, self.t_w2c_mm)

    @property
    def center_mm(self) -> np.ndarray:
        """The camera centre in world coordinates (mm)."""
        return -self.R_w2c.T @ self.t_w2c_mm


@dataclass
class Scene:
    """A sampled scene: ``objects`` (targets first, in scene_gt order, then distractors, then
    statics), ``lights``, the camera intrinsics and ``views``. ``background`` is the linear RGB of
    the world (what a ray that hits nothing sees). ``bounds_mm``: the region inside which
    dynamic objects must come to rest (x, y half-extents and the max z above the floor, for the
    bin preset the bin's inner walls), used by physics to detect objects that escaped.
    ``physics`` records what physics reported (settling time, removed objects) for the summary."""
    dataset: str
    scene_id: int
    seed: int
    camera: CameraIntrinsics
    objects: list[SceneObject]
    lights: list[Light]
    views: list[CameraView] = field(default_factory=list)
    background: tuple[float, float, float] = (0.05, 0.05, 0.05)
    scene_type: str = "tabletop"
    bounds_mm: tuple[float, float, float] = (1000.0, 1000.0, 1000.0)
    physics: dict = field(default_factory=dict)

    @property
    def targets(self) -> list[SceneObject]:
        return [o for o in self.objects if o.role == "target"]

    @property
    def distractors(self) -> list[SceneObject]:
        return [o for o in self.objects if o.role == "distractor"]

    @property
    def statics(self) -> list[SceneObject]:
        return [o for o in self.objects if o.role == "static"]

    def pose_in_view(self, obj: SceneObject, view: CameraView) -> tuple[np.ndarray, np.ndarray]:
        """The BOP pose (R (3, 3), t (3,) mm) of ``obj`` in ``view``: model -> camera."""
        T = view.T_w2c @ obj.pose
        return T[:3, :3].copy(), T[:3, 3].copy()
