"""Sampling a scene from a dataset preset and a seed (domain randomisation as BOP's PBR recipe).

``sample_scene(source, scene_id, seed)`` lays out the statics (a bin of five boxes standing in a
room, or a room of floor and walls), textures (procedural, or with ``textures=`` photographed
sets), lights, the target objects and distractors at random drop poses.
``candidate_views(scene, seed, ...)`` draws cameras after physics, on a shell around points of
interest (settled target objects) within the recipe's radius and elevation ranges, with a random
in-plane rotation, flagging views that come closer to an object than ``min_clearance_mm``;
:mod:`datagen.views` chooses among them the views that see the targets, ``sample_views`` takes
the first clear ones.

Randomness: each scene draws from its own streams, seeded by (seed, scene_id, stream), so a
scene is the same whichever process, shard or order renders it.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Iterator

import numpy as np
import trimesh

from datagen.scene import CameraView, Light, Material, PbrTextureSet, Scene, SceneObject, TextureSpec
from dltpose.bop.ply import Mesh
from dltpose.bop.scene_gt import rigid as pose
from dltpose.datasets import DatasetSource

STREAMS = {"layout": 1, "views": 2, "textures": 3}
PBR_TEXTURE_MM = (500.0, 2000.0)   # one repeat of a photographed set, mm: its bricks, planks, tiles at about life size
TEXTURE_KINDS = ("noise", "checker", "wood", "marble")
WALL_MM = 10.0        # thickness of bin walls and room planes


def scene_rng(seed: int, scene_id: int, stream: str) -> np.random.Generator:
    """The random stream ``stream`` of one scene (independent of every other scene and stream)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(scene_id), STREAMS[stream]]))


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly distributed rotation (3, 3) from a normalised Gaussian quaternion."""
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def box_mesh(extents_mm) -> Mesh:
    """A closed box centred at the origin (mm)."""
    b = trimesh.creation.box(extents=np.asarray(extents_mm, dtype=np.float64))
    return Mesh(np.asarray(b.vertices, dtype=np.float64), np.asarray(b.faces, dtype=np.int64))


def _colour(rng: np.random.Generator, lo: float = 0.05, hi: float = 0.95) -> tuple[float, float, float]:
    return tuple(float(c) for c in rng.uniform(lo, hi, 3))


def _static_material(rng: np.random.Generator) -> Material:
    tex = TextureSpec(kind=str(rng.choice(TEXTURE_KINDS)), colors=(_colour(rng), _colour(rng)),
                      scale=float(rng.uniform(2, 8)), seed=int(rng.integers(2 ** 31)), size=256)
    return Material(base_color=(0.5, 0.5, 0.5), roughness=float(rng.uniform(0.3, 1.0)),
                    specular=float(rng.uniform(0.0, 0.5)), texture=tex, texture_mm=float(rng.uniform(150, 600)))


def build_bin(rng: np.random.Generator, inner_mm: tuple[float, float, float]) -> list[SceneObject]:
    """Floor and four walls of an open bin whose interior is ``inner_mm`` (x, y, height), the
    interior floor at z = 0."""
    ix, iy, h = inner_mm
    w = WALL_MM
    mat = _static_material(rng)
    parts = {
        "bin_floor": ((ix + 2 * w, iy + 2 * w, w), (0.0, 0.0, -w / 2)),
        "bin_wall_px": ((w, iy + 2 * w, h), ((ix + w) / 2, 0.0, h / 2)),
        "bin_wall_nx": ((w, iy + 2 * w, h), (-(ix + w) / 2, 0.0, h / 2)),
        "bin_wall_py": ((ix, w, h), (0.0, (iy + w) / 2, h / 2)),
        "bin_wall_ny": ((ix, w, h), (0.0, -(iy + w) / 2, h / 2)),
    }
    return [SceneObject(name, "static", pose(np.eye(3), np.array(c)), mat, mesh=box_mesh(e))
            for name, (e, c) in parts.items()]


def build_room(rng: np.random.Generator, side_mm: float, floor_z_mm: float = 0.0) -> list[SceneObject]:
    """A square room: floor (top face at ``floor_z_mm``) and four walls ``side_mm`` apart."""
    s, w, z0 = side_mm, WALL_MM, floor_z_mm
    floor_mat, wall_mat = _static_material(rng), _static_material(rng)
    parts = {
        "floor": ((s, s, w), (0.0, 0.0, z0 - w / 2), floor_mat),
        "wall_px": ((w, s, s / 2), (s / 2, 0.0, z0 + s / 4), wall_mat),
        "wall_nx": ((w, s, s / 2), (-s / 2, 0.0, z0 + s / 4), wall_mat),
        "wall_py": ((s, w, s / 2), (0.0, s / 2, z0 + s / 4), wall_mat),
        "wall_ny": ((s, w, s / 2), (0.0, -s / 2, z0 + s / 4), wall_mat),
    }
    return [SceneObject(name, "static", pose(np.eye(3), np.array(c)), m, mesh=box_mesh(e))
            for name, (e, c, m) in parts.items()]


def distractor_mesh(rng: np.random.Generator) -> Mesh:
    """A random primitive 20-80 mm across: box, cylinder, capsule or icosphere."""
    kind = rng.integers(4)
    a, b, c = rng.uniform(20, 80, 3)
    if kind == 0:
        m = trimesh.creation.box(extents=(a, b, c))
    elif kind == 1:
        m = trimesh.creation.cylinder(radius=a / 2, height=b, sections=32)
    elif kind == 2:
        m = trimesh.creation.capsule(height=b, radius=a / 3, count=[16, 16])
    else:
        m = trimesh.creation.icosphere(subdivisions=2, radius=a / 2)
    return Mesh(np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64))


def pack_drop_positions(rng: np.random.Generator, extents: np.ndarray, half_xy: tuple[float, float],
                        gap_mm: float = 5.0) -> np.ndarray:
    """Drop positions (n, 3) mm for bodies whose rotated axis-aligned extents are ``extents``
    (n, 3): shelf packing in rows and layers over the drop area, so that no two bodies start
    overlapping, each layer starting just above the previous one's tallest body."""
    n = len(extents)
    out = np.empty((n, 3))
    x, y, z = -half_xy[0], -half_xy[1], 20.0
    row_depth = layer_height = 0.0
    for k in range(n):
        ex, ey, ez = extents[k] + gap_mm
        if x + ex > half_xy[0] and x > -half_xy[0]:          # next row
            x, y = -half_xy[0], y + row_depth
            row_depth = 0.0
        if y + ey > half_xy[1] and y > -half_xy[1]:          # next layer
            x, y, z = -half_xy[0], -half_xy[1], z + layer_height
            layer_height = 0.0
        slack = max(0.0, 2 * half_xy[0] - ex) * 0.02
        out[k] = [x + ex / 2 + rng.uniform(0, slack), y + ey / 2, z + ez / 2]
        x += ex
        row_depth, layer_height = max(row_depth, ey), max(layer_height, ez)
    return out


def _pbr_statics(statics: list[SceneObject], textures: Sequence[PbrTextureSet], rng: np.random.Generator) -> None:
    """Give each distinct static material (bin, floor, walls) a texture set of ``textures`` drawn
    with ``rng`` in place of its procedural texture, and a size on the surface in
    :data:`PBR_TEXTURE_MM`; a set with a roughness map takes it as it is (roughness factor 1).
    The set list is in :func:`datagen.scene.pbr_textures.scan_texture_sets`' (sorted) order."""
    done: dict[int, Material] = {}
    for o in statics:
        m = o.material
        if id(m) not in done:
            s = textures[int(rng.integers(len(textures)))]
            done[id(m)] = replace(m, texture=None, pbr=s, texture_mm=float(rng.uniform(*PBR_TEXTURE_MM)),
                                  roughness=1.0 if s.roughness is not None else m.roughness)
        o.material = done[id(m)]


def sample_scene(source: DatasetSource, scene_id: int, seed: int,
                 textures: Sequence[PbrTextureSet] | None = None) -> Scene:
    """A scene of ``source``'s dataset with drop poses (to be settled by physics). With
    ``textures`` (photographed sets, :func:`datagen.scene.pbr_textures.scan_texture_sets`) the
    statics wear sets drawn from the scene's own "textures" stream instead of procedural textures;
    everything else (layout, objects, lights) is drawn as without them, so it is the same scene."""
    rng = scene_rng(seed, scene_id, "layout")
    preset, recipe = source.preset, source.preset.recipe
    if recipe.scene == "bin":
        # The bin stands on the floor of a room (its floor plate, WALL_MM thick, rests on z = -WALL_MM).
        statics = build_bin(rng, recipe.bin_size_mm) + build_room(rng, recipe.room_size_mm, -WALL_MM)
        half_x, half_y, height = recipe.bin_size_mm[0] / 2, recipe.bin_size_mm[1] / 2, recipe.bin_size_mm[2]
        bounds = (half_x, half_y, max(4.0 * height, 1000.0))
        drop_half = (half_x - 5.0, half_y - 5.0)     # inside the walls: packing keeps whole bodies within
    else:
        statics = build_room(rng, recipe.room_size_mm)
        half = recipe.room_size_mm / 2
        bounds = (half, half, recipe.room_size_mm / 2)
        drop_half = (min(300.0, half * 0.5),) * 2
    if textures:
        _pbr_statics(statics, textures, scene_rng(seed, scene_id, "textures"))
    lo, hi = recipe.instances
    n = int(rng.integers(lo, hi + 1))
    ids = preset.obj_ids
    if not recipe.duplicates:
        n = min(n, len(ids))
    chosen = [int(i) for i in rng.choice(ids, size=n, replace=recipe.duplicates)]
    diam = {i: source.models_info[i].diameter_mm for i in ids}
    n_distractors = int(rng.integers(recipe.distractors[0], recipe.distractors[1] + 1))
    bodies = []          # (role, obj_id, mesh, rotation, half-size of its box (3,))
    for obj_id in chosen:
        info = source.models_info[obj_id]
        bodies.append(("target", obj_id, None, random_rotation(rng), info.size_mm, info.bbox_center_mm))
    for _ in range(n_distractors):
        m = distractor_mesh(rng)
        lo_, hi_ = m.vertices.min(0), m.vertices.max(0)
        bodies.append(("distractor", 0, m, random_rotation(rng), hi_ - lo_, (lo_ + hi_) / 2))
    order = rng.permutation(len(bodies))
    bodies = [bodies[i] for i in order]
    extents = np.array([np.abs(R) @ size for _, _, _, R, size, _ in bodies]).reshape(-1, 3)
    centres = pack_drop_positions(rng, extents, drop_half)
    objects: list[SceneObject] = []
    distractors: list[SceneObject] = []
    for k, ((role, obj_id, mesh, R, _size, box_c), c) in enumerate(zip(bodies, centres)):
        t = c - R @ box_c                                  # place the box centre at the slot
        if role == "target":
            # The model's own colours (its print: BOP's PBR recipe for textured datasets); the random
            # grey is what a model without colours is drawn in (the renderers fall back to it).
            grey = float(rng.uniform(0.3, 0.9))
            mat = Material(base_color=(grey, grey, grey), roughness=float(rng.uniform(0.0, 1.0)),
                           specular=float(rng.uniform(0.0, 1.0)), use_vertex_colors=True,
                           unlit=recipe.unlit_targets)
            objects.append(SceneObject(f"obj_{obj_id:06d}_{len(objects):03d}", "target", pose(R, t), mat,
                                       obj_id=obj_id, mesh_path=source.model_path(obj_id),
                                       mass_kg=float(np.clip(diam[obj_id] / 1000.0, 0.05, 1.0))))
        else:
            mat = Material(base_color=_colour(rng), roughness=float(rng.uniform(0.1, 1.0)),
                           specular=float(rng.uniform(0.0, 1.0)))
            distractors.append(SceneObject(f"distractor_{len(distractors):03d}", "distractor", pose(R, t), mat,
                                           mesh=mesh, mass_kg=0.1))
    objects += distractors
    # Lights: an emissive ceiling panel and a point light on a shell (BOP PBR recipe).
    ceiling = (0.0, 0.0, float(rng.uniform(1800.0, 2600.0)))
    warm = tuple(float(c) for c in rng.uniform(0.7, 1.0, 3))
    az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(20, 80))
    r = rng.uniform(1000.0, 1500.0)
    point = (float(r * np.cos(el) * np.cos(az)), float(r * np.cos(el) * np.sin(az)), float(r * np.sin(el)))
    # Powers in W as Blender reads them; these give a white diffuse surface a radiance of about
    # 0.3-0.8 (in [0, 1] after sRGB encoding), like BOP's PBR scenes, without saturating.
    lights = [Light("area", ceiling, float(rng.uniform(20.0, 60.0)), warm, size_mm=1500.0),
              Light("point", point, float(rng.uniform(5.0, 20.0)), tuple(float(c) for c in rng.uniform(0.6, 1.0, 3)))]
    return Scene(dataset=preset.name, scene_id=scene_id, seed=seed, camera=preset.camera,
                 objects=objects + statics, lights=lights, background=(0.02, 0.02, 0.02),
                 scene_type=recipe.scene, bounds_mm=bounds)


def look_at(center_mm: np.ndarray, target_mm: np.ndarray, inplane_rad: float = 0.0) -> CameraView:
    """OpenCV camera at ``center_mm`` looking at ``target_mm`` (world z up), rotated by
    ``inplane_rad`` about its optical axis."""
    z = np.asarray(target_mm, dtype=np.float64) - np.asarray(center_mm, dtype=np.float64)
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-6:                      # looking straight down or up
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(inplane_rad), np.sin(inplane_rad)
    x, y = c * x + s * y, -s * x + c * y
    R = np.stack([x, y, z])
    return CameraView(R, -R @ np.asarray(center_mm, dtype=np.float64))


def candidate_views(scene: Scene, seed: int, radius_m: tuple[float, float], elevation_deg: tuple[float, float],
                    min_clearance_mm: float = 150.0) -> Iterator[tuple[CameraView, np.ndarray, bool]]:
    """Endless candidate views of the settled ``scene``: per draw ``(view, point of interest
    (3,) mm, clear)``, the camera on the recipe's shell around a random target's origin, looking
    at it with a random in-plane rotation; ``clear`` is False when it is closer than
    ``min_clearance_mm`` to a dynamic object's origin. The stream is seeded by (seed, scene id)."""
    rng = scene_rng(seed, scene.scene_id, "views")
    centres = np.array([o.pose[:3, 3] for o in scene.targets]) if scene.targets else np.zeros((1, 3))
    dyn = np.array([o.pose[:3, 3] for o in scene.objects if o.dynamic]) if scene.targets else np.zeros((0, 3))
    while True:
        poi = centres[rng.integers(len(centres))]
        r = rng.uniform(radius_m[0], radius_m[1]) * 1000.0
        el = np.radians(rng.uniform(elevation_deg[0], elevation_deg[1]))
        az = rng.uniform(0.0, 2.0 * np.pi)
        c = poi + r * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        if len(dyn) and np.linalg.norm(dyn - c, axis=1).min() < min_clearance_mm:
            yield None, poi, False
            continue
        yield look_at(c, poi, rng.uniform(-np.pi, np.pi)), poi, True


def sample_views(scene: Scene, n: int, seed: int, radius_m: tuple[float, float],
                 elevation_deg: tuple[float, float], min_clearance_mm: float = 150.0,
                 max_tries: int = 1000) -> list[CameraView]:
    """The first ``n`` clear views of :func:`candidate_views` (no visibility rule: that is
    :mod:`datagen.views`'s)."""
    views: list[CameraView] = []
    tries = 0
    for view, _poi, clear in candidate_views(scene, seed, radius_m, elevation_deg, min_clearance_mm):
        if len(views) == n:
            break
        tries += 1
        if tries > max_tries * n:
            raise RuntimeError(f"scene {scene.scene_id}: could not place {n} cameras clear of the objects "
                               f"(min clearance {min_clearance_mm} mm) in {tries} tries")
        if clear:
            views.append(view)
    return views
