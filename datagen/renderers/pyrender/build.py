"""A :class:`~datagen.scene.Scene` as a pyrender scene: meshes, materials, lights, and per object
what the passes draw (:class:`Built`).

Meshes: the PLY's normals when it has them, else normals smooth across edges below
``crease_deg`` (:func:`crease_normals`). Back faces are culled (``Geometry.closed``) for meshes
that are closed and wound outwards (watertight after merging duplicate vertices, consistent
winding, positive volume), drawn for every other mesh so that an open or inside-out model still
shows its first surface (``double_sided``).

Materials (``MetallicRoughnessMaterial``, drawn by :mod:`.shaders`' program): ``base_color`` sRGB
-> linear; ``use_vertex_colors``: the PLY's colours (sRGB -> linear) as base colour; ``texture``:
:func:`datagen.scene.textures.make_texture`, ``pbr``: a photographed set's maps
(:func:`datagen.scene.pbr_textures.load_map`, at most :data:`MAX_TEXTURE_PX` px a side): colour
(sRGB) as base colour, roughness (linear, multiplies ``roughness``; a 1 x 1 white map for
procedural textures and sets without one, so every textured program samples one) and the normal
map (tangent space, OpenGL convention; only for sets with one: their meshes carry tangents, which
is what switches the colour program's normal mapping on). Textures are box-mapped
(:func:`datagen.scene.pbr_textures.box_projection`, Cycles' BOX projection): UVs and tangents are
generated per vertex from its world position in the object's pose and its model-frame normal when
the scene is built (exact on flat faces, e.g. the box statics, whose corners
:func:`crease_normals` splits per face; image row 0 at v = 1, repeated, mipmapped);
``roughness``, ``metallic``; ``emission`` (sRGB -> linear) x ``emission_strength``
added as radiance; ``specular`` has no counterpart (dielectric F0 = 0.04). The background is
``Scene.background`` (linear) encoded with the exact sRGB curve; ``exposure`` multiplies all
light (lights, ambient, emission, background); 1 = Cycles' scale. A geometry-only renderer
(``rgb=False``: the builder's ``textures=False``) loads and maps no textures (its meshes are the
untextured ones: the same triangles, so the same geometry).

Caching: meshes of model files are cached across scenes as pyrender meshes (key: path, size,
mtime, vertex colours; at most ``mesh_cache``, least recently used evicted); all instances of a
model share one GL upload and get their own material at draw time. Procedural and textured
meshes, materials, textures and lights belong to the pyrender scene of one Scene.

Lengths in mm, poses model -> world. ``pr`` is the imported pyrender module.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datagen.renderers.color import linear_to_srgb, srgb_to_linear
from datagen.renderers.pyrender.lights import MAX_DIR, add_lights, direct_irradiance, light_uniforms
from datagen.renderers.pyrender.projection import box_corners
from datagen.scene import Material, Scene, SceneObject
from datagen.scene.pbr_textures import box_projection, load_map
from datagen.scene.textures import make_texture
from dltpose.bop.camera import CameraIntrinsics
from dltpose.bop.models import load_model
from dltpose.bop.ply import Mesh

MAX_TEXTURE_PX = 1024    # longer side of a photographed map as uploaded: 2K maps only cost memory at 640 x 480


@dataclass
class Geometry:
    """One uploaded mesh: a pyrender Mesh with one primitive, its model-frame AABB and hull (mm),
    and ``triangle_of_vertex`` (V,) int64: the row of the primitive's index buffer whose provoking
    vertex each vertex is, F (the row count) for none (:func:`provoking_layout`)."""
    pmesh: object
    prim: object
    lo: np.ndarray
    hi: np.ndarray
    hull: np.ndarray
    closed: bool            # watertight, consistently wound outwards: back faces may be culled
    triangle_of_vertex: np.ndarray


@dataclass
class Item:
    """One scene object as drawn: its node, geometry, material and pose (model -> world, mm)."""
    index: int              # into scene.objects
    node: object
    geo: Geometry
    material: object
    pose: np.ndarray
    normal_matrix: np.ndarray
    unlit: bool = False     # the scene material's ``unlit``: drawn in its colour, unshaded


@dataclass
class Built:
    """A Scene as the passes draw it (see :meth:`SceneBuilder.build`)."""
    signature: tuple
    pscene: object
    items: list
    targets: list           # items of scene.targets, in order
    camera_node: object
    clear_color: tuple
    lo: np.ndarray          # (N, 3) model AABBs of items
    hi: np.ndarray
    lights: dict            # the colour pass's light uniforms (from the pyrender light nodes)
    shadow_nodes: list      # directional light nodes, in order (shadow map i <-> directional light i)
    world_corners: np.ndarray   # (N, 8, 3) world corners of the items' model boxes
    dynamic: np.ndarray         # (N,) bool: targets and distractors
    shadow_maps: list | None = None   # made on the scene's first frame


def scene_signature(scene: Scene) -> tuple:
    """What the pyrender scene depends on: objects (identity, role, material, mesh, pose),
    lights and background. Another signature means another build."""
    objs = scene.objects
    poses = np.stack([np.asarray(o.pose, dtype=np.float64) for o in objs]).tobytes() if objs else b""
    return (id(scene), tuple(id(o) for o in objs), tuple(o.role for o in objs),
            tuple(o.material for o in objs), tuple(str(o.mesh_path) for o in objs),
            tuple(id(o.mesh) for o in objs), poses, tuple(scene.lights),
            tuple(float(c) for c in scene.background))


def crease_normals(vertices: np.ndarray, faces: np.ndarray, angle_deg: float = 30.0):
    """Per-corner normals that are smooth across edges whose faces meet at less than
    ``angle_deg`` and sharp elsewhere. Returns (corner_vertex (K,), normals (K, 3), faces (F, 3))
    with the corners deduplicated: K output vertices, each one original vertex with one normal."""
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    tri = V[F]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])          # area-weighted
    area = np.linalg.norm(fn, axis=1)
    unit = fn / np.where(area > 0, area, 1.0)[:, None]
    cv = F.ravel()
    cf = np.repeat(np.arange(len(F)), 3)
    order = np.argsort(cv, kind="stable")
    scv, scf = cv[order], cf[order]
    counts = np.bincount(scv, minlength=len(V))
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    k = counts[scv]
    a = np.repeat(np.arange(len(scv)), k)
    offs = np.arange(len(a)) - np.repeat(np.cumsum(k) - k, k)
    b = starts[scv][a] + offs
    keep = np.einsum("ij,ij->i", unit[scf[a]], unit[scf[b]]) >= np.cos(np.radians(angle_deg))
    acc = np.stack([np.bincount(a[keep], weights=fn[scf[b[keep]], d], minlength=len(scv)) for d in range(3)], 1)
    n = np.empty_like(acc)
    n[order] = acc
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    key = np.concatenate([cv[:, None].astype(np.float64), np.round(n * 1e4)], axis=1)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return cv[first], n[first], inverse.reshape(-1, 3)


def provoking_layout(faces: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A vertex layout in which every triangle's last corner, OpenGL's provoking vertex, is a
    vertex no other triangle has as its last corner, so that a flat varying of ``gl_VertexID``
    names the triangle drawn. (``gl_PrimitiveID`` in a fragment shader makes llvmpipe assemble
    primitives one by one: a 4,608-triangle cup cost 1.09 ms a draw against 0.48 ms this way,
    although the vertices double.)

    A triangle's provoking vertex is the first of its corners that no earlier triangle uses; a
    triangle whose corners all appear in earlier ones gets a copy of its last corner (about half
    the triangles of a closed mesh). Triangles keep their rows and their winding (corners
    rotated cyclically). Returns ``source`` (V',): the input vertex each output vertex copies
    (the first ``n_vertices`` are the inputs themselves), ``faces`` (F, 3) in output vertices,
    and ``triangle_of_vertex`` (V',) int64: the row whose provoking vertex each output vertex
    is, F for none."""
    F = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    n_f = len(F)
    claimed = np.zeros(F.size, dtype=bool)
    if n_f:
        claimed[np.unique(F.ravel(), return_index=True)[1]] = True      # each vertex's first corner
    claimed = claimed.reshape(-1, 3)
    has = claimed.any(axis=1)
    slot = np.where(has, np.argmax(claimed, axis=1), 2)
    lonely = np.flatnonzero(~has)
    F = F.copy()
    source = np.concatenate([np.arange(n_vertices, dtype=np.int64), F[lonely, 2]])
    F[lonely, 2] = n_vertices + np.arange(len(lonely))
    shift = (slot + 1) % 3                       # the chosen corner moves to position 2
    F = np.take_along_axis(F, (np.arange(3)[None, :] + shift[:, None]) % 3, axis=1)
    triangle_of_vertex = np.full(len(source), n_f, dtype=np.int64)
    triangle_of_vertex[F[:, 2]] = np.arange(n_f)
    return source, F, triangle_of_vertex


def hull_points(vertices: np.ndarray) -> np.ndarray:
    """The vertices of the convex hull (their projection bounds the silhouette), or the bounding
    box corners for degenerate (flat) point sets."""
    V = np.asarray(vertices, dtype=np.float64)
    try:
        from scipy.spatial import ConvexHull
        return V[ConvexHull(V).vertices]
    except Exception:                              # flat or tiny: the box corners bound it too
        return box_corners(V.min(0), V.max(0))


def mesh_of(obj: SceneObject) -> Mesh:
    if obj.mesh is not None:
        return obj.mesh
    if obj.mesh_path is None:
        raise ValueError(f"object {obj.name!r} has neither mesh nor mesh_path")
    return load_model(obj.mesh_path)


class SceneBuilder:
    """Builds pyrender scenes for one camera with one renderer's options (see
    :class:`~datagen.renderers.pyrender.PyrenderRenderer`), keeping the model mesh ``cache``."""

    def __init__(self, pr, camera: CameraIntrinsics, *, exposure: float, ambient: float, shadows: bool,
                 shadow_map_px: int, area_light_grid: int, double_sided: bool | str, crease_deg: float,
                 mesh_cache: int, znear_min_mm: float, textures: bool = True):
        self.pr = pr
        # Without a colour pass (geometry-only renderers) textures are never sampled: not loaded either.
        self.textures = textures
        self.fx, self.fy, self.cx, self.cy = camera.fx, camera.fy, camera.cx, camera.cy
        self.exposure, self.ambient, self.shadows = exposure, ambient, shadows
        self.shadow_map_px, self.area_light_grid = shadow_map_px, area_light_grid
        self.double_sided, self.crease_deg = double_sided, crease_deg
        self.mesh_cache, self.znear_min_mm = mesh_cache, znear_min_mm
        self.cache: OrderedDict = OrderedDict()         # model key -> Geometry

    def build(self, scene: Scene, sig: tuple) -> Built:
        """The pyrender scene of ``scene`` (objects in order, then lights, then the camera)."""
        pr = self.pr
        ex = self.exposure
        bg = np.clip(np.asarray(scene.background, dtype=np.float64) * ex, 0, None)
        clear = tuple(float(c) for c in linear_to_srgb(bg))
        ambient = bg + self.ambient * ex * direct_irradiance(scene.lights) / np.pi
        ps = pr.Scene(bg_color=(*clear, 1.0), ambient_light=ambient)
        materials: dict = {}
        local_geo: dict = {}
        items = []
        for i, obj in enumerate(scene.objects):
            mat = obj.material
            textured = self.textures and (mat.texture is not None or mat.pbr is not None)
            if textured:
                geo = self.make_geometry(mesh_of(obj), False, obj.pose, mat.texture_mm,
                                         tangents=mat.pbr is not None and mat.pbr.normal is not None)
            elif obj.mesh_path is not None:
                geo = self.cached_model(Path(obj.mesh_path), mat.use_vertex_colors)
            else:
                key = (id(obj.mesh), bool(mat.use_vertex_colors))
                if key not in local_geo:
                    local_geo[key] = self.make_geometry(obj.mesh, mat.use_vertex_colors)
                geo = local_geo[key]
            has_vc = geo.prim.color_0 is not None
            mkey = (mat, has_vc)
            if mkey not in materials:
                materials[mkey] = self.make_material(mat, has_vc)
            pm = materials[mkey]
            if textured:
                geo.prim.material = pm
            pose = np.asarray(obj.pose, dtype=np.float64)
            node = ps.add(geo.pmesh, pose=pose, name=f"obj_{i}")
            items.append(Item(i, node, geo, pm, pose, np.linalg.inv(pose[:3, :3]).T, bool(mat.unlit)))
        light_nodes = add_lights(pr, ps, scene.lights, exposure=ex, shadows=self.shadows, grid=self.area_light_grid)
        cam = pr.IntrinsicsCamera(self.fx, self.fy, self.cx + 0.5, self.cy + 0.5, znear=self.znear_min_mm,
                                  zfar=10000.0)
        cam_node = ps.add(cam, pose=np.eye(4))
        ps.main_camera_node = cam_node
        lo = np.array([it.geo.lo for it in items]).reshape(-1, 3)
        hi = np.array([it.geo.hi for it in items]).reshape(-1, 3)
        targets = [it for it, o in zip(items, scene.objects) if o.role == "target"]
        shadow_nodes = [n for n in light_nodes if isinstance(n.light, pr.DirectionalLight)][:MAX_DIR]
        for n in shadow_nodes:
            if self.shadows:
                n.light._generate_shadow_texture(size=self.shadow_map_px)
        poses = np.stack([it.pose for it in items]) if items else np.zeros((0, 4, 4))
        world = np.einsum("nij,nkj->nki", poses[:, :3, :3], box_corners(lo, hi)) + poses[:, None, :3, 3]
        dynamic = np.array([o.dynamic for o in scene.objects], dtype=bool)
        return Built(sig, ps, items, targets, cam_node, clear, lo, hi, light_uniforms(pr, ps, light_nodes),
                     shadow_nodes, world, dynamic)

    def cached_model(self, path: Path, vertex_colors: bool) -> Geometry:
        st = path.stat()
        key = (str(path.resolve()), st.st_size, st.st_mtime_ns, bool(vertex_colors))
        geo = self.cache.get(key)
        if geo is not None:
            self.cache.move_to_end(key)
            return geo
        geo = self.make_geometry(load_model(path), vertex_colors)
        if self.mesh_cache > 0:
            self.cache[key] = geo
            while len(self.cache) > self.mesh_cache:
                self.cache.popitem(last=False)      # its GL buffers go when no scene uses it
        return geo

    def make_geometry(self, mesh: Mesh, vertex_colors: bool, pose: np.ndarray | None = None,
                      texture_mm: float | None = None, tangents: bool = False) -> Geometry:
        """A pyrender mesh for ``mesh``: the PLY's normals when it has them (else normals smooth
        within ``crease_deg``), vertex colours (sRGB -> linear RGBA) when asked for and present,
        and for textured objects the box-mapped UVs (world position with the object at ``pose``
        / texture_mm) and, with ``tangents``, the tangents (model frame, w = +1) of that mapping."""
        pr = self.pr
        V = np.asarray(mesh.vertices, dtype=np.float64)
        F = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
        closed = self.cull_back_faces(V, F)
        C = mesh.colors if (vertex_colors and mesh.colors is not None) else None
        N = None
        if mesh.normals is not None:
            N = np.asarray(mesh.normals, dtype=np.float64)
            ln = np.linalg.norm(N, axis=1)
            N = N / np.where(ln > 0, ln, 1.0)[:, None] if np.all(np.isfinite(N)) and np.all(ln > 0) else None
        if N is None:
            src, N, F = crease_normals(V, F, self.crease_deg)
            V = V[src]
            C = None if C is None else np.asarray(C)[src]
        col = None
        if C is not None:
            col = np.ones((len(V), 4), dtype=np.float32)
            col[:, :3] = srgb_to_linear(np.asarray(C, dtype=np.float64) / 255.0)
        uv = tan = None
        if texture_mm is not None:
            T = np.asarray(pose, dtype=np.float64)
            w = V @ T[:3, :3].T + T[:3, 3]
            uv, tan = box_projection(w, N, texture_mm)
            uv = uv.astype(np.float32)
            tan[:, :3] = tan[:, :3] @ T[:3, :3]              # world -> model frame (the shader applies M)
            tan = tan.astype(np.float32) if tangents else None
        src, F, triangle_of_vertex = provoking_layout(F, len(V))
        V, N = V[src], N[src]
        col, uv, tan = (None if a is None else a[src] for a in (col, uv, tan))
        prim = pr.Primitive(positions=V.astype(np.float32), normals=N.astype(np.float32), tangents=tan,
                            indices=F.astype(np.uint32), color_0=col, texcoord_0=uv,
                            material=pr.MetallicRoughnessMaterial(), mode=pr.constants.GLTF.TRIANGLES)
        pmesh = pr.Mesh([prim])
        return Geometry(pmesh, prim, V.min(0), V.max(0), hull_points(V), closed, triangle_of_vertex)

    def cull_back_faces(self, V: np.ndarray, F: np.ndarray) -> bool:
        """Whether back faces of this mesh can be skipped: ``double_sided`` False (always) or
        "auto" and the mesh is closed and wound outwards (watertight after merging duplicate
        vertices, consistent winding, positive volume), so that no back face is ever the first
        surface seen from outside."""
        if self.double_sided is True:
            return False
        if self.double_sided is False:
            return True
        import trimesh
        try:
            tm = trimesh.Trimesh(V, F, process=True)
            return bool(tm.is_watertight and tm.is_winding_consistent and tm.volume > 0)
        except Exception:
            return False

    def texture(self, img: np.ndarray):
        """A repeated, mipmapped pyrender texture of an (H, W) or (H, W, 3) uint8 image (row 0 at
        v = 1), uploaded as RGBA: 4 bytes a texel keep every row aligned for GL's default
        unpack alignment whatever the width."""
        pr = self.pr
        rgba = np.full(img.shape[:2] + (4,), 255, np.uint8)
        rgba[..., :3] = img[..., None] if img.ndim == 2 else img
        G = pr.constants.GLTF
        return pr.Texture(source=rgba, source_channels="RGBA",
                          sampler=pr.Sampler(magFilter=G.LINEAR, minFilter=G.LINEAR_MIPMAP_LINEAR,
                                             wrapS=G.REPEAT, wrapT=G.REPEAT))

    def make_material(self, mat: Material, has_vertex_colors: bool):
        tex = rough = normal = None
        if self.textures and mat.pbr is not None:
            p = mat.pbr
            tex = self.texture(load_map(p.color, "color", MAX_TEXTURE_PX))
            if p.roughness is not None:
                rough = self.texture(load_map(p.roughness, "roughness", MAX_TEXTURE_PX))
            if p.normal is not None:
                normal = self.texture(load_map(p.normal, f"normal_{p.normal_convention}", MAX_TEXTURE_PX))
        elif self.textures and mat.texture is not None:
            tex = self.texture(make_texture(mat.texture))
        if tex is not None and rough is None:
            rough = self.texture(np.full((1, 1), 255, np.uint8))     # roughness x 1, exactly
        pr = self.pr
        base = np.ones(4)
        if tex is None and not has_vertex_colors:
            base[:3] = srgb_to_linear(mat.base_color)
        emissive = np.zeros(3)
        if mat.emission is not None and mat.emission_strength > 0:
            # radiance, added as it is by the colour program (pyrender's own mesh.frag would add its square)
            emissive = np.clip(srgb_to_linear(mat.emission) * mat.emission_strength * self.exposure, 0, None)
        return pr.MetallicRoughnessMaterial(
            baseColorFactor=base, metallicFactor=float(np.clip(mat.metallic, 0, 1)),
            roughnessFactor=float(np.clip(mat.roughness, 0, 1)), baseColorTexture=tex,
            metallicRoughnessTexture=rough, normalTexture=normal,
            emissiveFactor=emissive, doubleSided=True, alphaMode="OPAQUE")
