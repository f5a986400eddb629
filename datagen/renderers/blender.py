"""Photoreal RGB with Blender's Cycles; exact geometry from the pyrender renderer.

    r = BlenderRenderer(camera, samples=16, denoise=None, device="auto")
    frame = r.render(scene, view)          # FrameImages
    r.close()

Design
------
* **RGB: Cycles** (path tracing, Principled BSDF, the scene's point and area lights and world
  colour; OpenImageDenoise on request; GPU (OptiX, CUDA, HIP, oneAPI, Metal) when ``device="auto"``
  finds one, else CPU).
* **Geometry: delegated to** :class:`datagen.renderers.pyrender.PyrenderRenderer` (``depth_mm``,
  ``object_index``, ``full_masks`` of its output; its RGB is dropped). Why not Cycles passes:
  Cycles writes the Z and object-index passes from the first sample's camera ray, which the pixel
  filter jitters (even at the smallest ``filter_width``, 0.01 px, the ray lands up to 0.005 px
  off the pixel centre, at a random place), so they would need a second render; and the full
  (unoccluded) masks have no Cycles pass at all: they would cost one more render per target
  (15-25 per IC-BIN frame). pyrender rasterises all of them at the pixel centres (measured: 0.04
  to 0.15 s for a 640 x 480 IC-BIN frame with 25 targets on this 2-core CPU, against 10-30 s of
  Cycles at 16 samples), and with one implementation both renderers write *identical* ground
  truth for a scene: only the RGB differs. What this module must (and does, see the tests)
  guarantee is that the Cycles image is pixel-aligned with that geometry: measured at 256
  samples, a face-on rectangle's edges come out within 0.005 px of their projection.

Camera mapping (OpenCV K -> Blender camera), derived from Cycles' ``blender_camera_viewplane``
and checked by the tests: Cycles' pixel i (columns left to right, rows top to bottom as read
back) covers the raster interval [i, i + 1) and its camera ray, for a centred pixel filter, goes
through raster i + 0.5; OpenCV puts pixel i's centre at u = i. So the image spans
u in [-0.5, W - 0.5] and the optical axis (u = cx) sits cx + 0.5 px from the left edge:

* ``sensor_fit = HORIZONTAL``, ``sensor_width`` = 36 mm, ``lens = fx * 36 / W`` (mm): the width
  W px spans the sensor, so one px is 36 / W mm at focal length ``lens``: fx px.
* Non-square pixels: Blender's vertical pixel pitch is ``pixel_aspect_y / pixel_aspect_x`` times
  the horizontal one, so ``pixel_aspect_y / pixel_aspect_x = fx / fy`` (the smaller one 1).
* Principal point: ``shift_x`` is in units of the image width (W px) and moves the frame right,
  so ``shift_x = (W / 2 - 0.5 - cx) / W``; ``shift_y`` is in the same units (W horizontal px =
  W * fy / fx vertical px) and moves the frame up (v points down), so
  ``shift_y = (cy + 0.5 - H / 2) * (fx / fy) / W``.
* Pose: Blender's camera looks down its local -z with y up, OpenCV's down +z with y down:
  ``R_c2w(blender) = R_w2c.T @ diag(1, -1, -1)``, camera centre ``-R_w2c.T @ t_w2c``.

Units: the Blender scene is in **metres** (Cycles' ray offsets and light falloff assume metre-sized
worlds; the conversions are :mod:`datagen.blender_io`'s, shared with physics): mesh vertices are
scaled by 1e-3 once when the Blender mesh is made, pose and light translations and the area-light
size by 1e-3 at every hand-over; rotations are unitless, light powers in W (Blender's convention,
as :class:`datagen.scene.Light`).

Colours: ``Material.base_color`` (and ``emission``) are sRGB and are converted to linear for
Blender (:func:`datagen.renderers.color.srgb_to_linear`); ``Light.color`` and
``Scene.background`` are linear already. The image is written with the "Standard" view transform
(plain sRGB encoding, no AgX/Filmic tone mapping), no dithering. Textures are box-mapped: Image
Texture nodes with ``projection = "BOX"``, ``projection_blend = 0`` at the world position (m)
x 1000 / texture_mm (a Geometry node's Position through a Mapping node), linear interpolation,
repeated: each face takes the image plane of its normal's dominant axis
(:func:`datagen.scene.pbr_textures.box_projection` writes the same mapping out; the pyrender
renderer uses it, so both put the same texel at the same world point). Procedural textures
(:func:`datagen.scene.textures.make_texture`) become in-memory sRGB images. A photographed set
(``Material.pbr``) loads its files: Color (sRGB) as base colour, Roughness (Non-Color, green
channel) times ``Material.roughness``, the normal map (Non-Color; a DirectX map's green inverted
by nodes) through a tangent-space Normal Map node. Cycles takes tangents only from a UV map, so a
procedural mesh whose set has a normal map also gets the UV map :data:`BOX_UV`, the same box
mapping per face corner (on its flat faces, its tangents are the box projection's axes); a model
file's mesh (cached across scenes, pose-independent) gets none, and its normal map has no
effect. Displacement maps are not used (as in pyrender).

State: ``bpy`` is imported and reset (``read_factory_settings(use_empty=True)``) when the renderer
is constructed. Everything it creates lives in its own Blender scene and datablocks named with a
per-instance prefix; other users of ``bpy`` in the process (physics) may add and remove their
own. It renders its scene by name (``bpy.ops.render.render(scene=...)``), never through a context
override (see :meth:`BlenderRenderer.render_rgb` for the crash that avoids), and leaves the
window's scene alone. Every frame checks that its datablocks still exist and rebuilds what is
missing. A Blender scene is built once per :class:`Scene` (only changed poses are re-applied,
and per frame only the camera moves; Cycles' persistent data keeps the BVH between frames);
meshes of model files are cached across scenes (by path, size and modification time, at most
``mesh_cache`` of them); the materials, images, lights and procedural meshes of the previous
scene are removed when the next one is built, and Cycles' persistent data is dropped then too (it
is not freed with the datablocks: ~0.3 MB per scene otherwise), so memory stays flat over many
scenes.

Noise: Cycles' seed is a hash of (scene seed, scene id, view pose): a frame renders the same bytes
in any process and order, and the frames of a scene get different noise. ``Scene.camera`` is not
read: the renderer is made for one camera (``camera``), as every renderer of the registry.

``timings``: ``build`` (making the Blender scene; 0 when only the camera moved), ``rgb`` (the
Cycles render, including writing its PNG), ``read`` (reading it back), ``geometry`` (the pyrender
passes, also split as ``geometry_scene``, ``geometry_seg``, ``geometry_masks``), ``total``.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np

from datagen.blender_io import M_PER_MM, MM_PER_M, as_matrix, new_mesh, quiet_stdout, to_blender
from datagen.renderers import FrameImages
from datagen.renderers.color import linear_to_srgb, srgb_to_linear
from datagen.scene import CameraView, Light, Material, Scene, SceneObject
from dltpose.bop.camera import CameraIntrinsics

# What ``datagen.render_blender`` (this module's old name) offered, the colour curves included.
__all__ = ["BlenderRenderer", "blender_camera_params", "blender_camera_matrix", "srgb_to_linear", "linear_to_srgb",
           "SENSOR_WIDTH_MM", "GPU_BACKENDS", "DENOISE", "M_PER_MM", "MM_PER_M"]

SENSOR_WIDTH_MM = 36.0
GPU_BACKENDS = ("OPTIX", "CUDA", "HIP", "ONEAPI", "METAL")
DENOISE = {None: None, "none": None, "fast": "FAST", "accurate": "ACCURATE"}
# Named speed / quality settings (``datagen.render --cycles NAME``), measured by ``bench.cycles``
# (seconds per frame and error against a 256-sample render of the same frame; docs/datagen.md).
CYCLES_SETTINGS = {
    "default": {"samples": 16, "denoise": None, "max_bounces": 4},
    "fast": {"samples": 4, "denoise": "accurate", "max_bounces": 4},
}

BOX_UV = "box_uv"       # the UV map that gives normal-mapped meshes their tangents

_instances = 0


def blender_camera_params(camera: CameraIntrinsics) -> dict:
    """The Blender camera and render settings that reproduce an OpenCV ``K`` (see the module
    docstring for the derivation): lens and sensor (mm), shift, pixel aspect, resolution."""
    W, H = int(camera.width), int(camera.height)
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    if abs(camera.K[0, 1]) > 1e-9 * fx:
        raise ValueError("BlenderRenderer: a skewed K (K[0, 1] != 0) has no Blender camera")
    aspect_x, aspect_y = (1.0, fx / fy) if fx >= fy else (fy / fx, 1.0)
    return {
        "sensor_fit": "HORIZONTAL",
        "sensor_width": SENSOR_WIDTH_MM,
        "lens": fx * SENSOR_WIDTH_MM / W,
        "shift_x": (W / 2.0 - 0.5 - cx) / W,
        "shift_y": (cy + 0.5 - H / 2.0) * (fx / fy) / W,
        "pixel_aspect_x": aspect_x,
        "pixel_aspect_y": aspect_y,
        "resolution_x": W,
        "resolution_y": H,
    }


def blender_camera_matrix(view: CameraView) -> np.ndarray:
    """The Blender camera object's matrix_world (4x4, metres) for an OpenCV world->camera view."""
    R = np.asarray(view.R_w2c, dtype=np.float64)
    M = np.eye(4)
    M[:3, :3] = R.T @ np.diag([1.0, -1.0, -1.0])
    M[:3, 3] = view.center_mm * M_PER_MM
    return M


def _mesh_file_key(path: Path) -> tuple:
    st = os.stat(path)
    return ("file", str(Path(path).resolve()), st.st_size, st.st_mtime_ns)


class BlenderRenderer:
    """Cycles RGB + exact geometry (see the module docstring).

    ``samples``: Cycles samples per pixel; ``denoise``: None, ``"fast"`` or ``"accurate"``
    (OpenImageDenoise with that prefilter, albedo and normal guides); ``device``: ``"auto"`` (a
    GPU if Cycles finds one, else the CPU), ``"cpu"`` or ``"gpu"`` (an error without one);
    ``max_bounces`` (total; diffuse and glossy at most 2 each, no caustics), ``threads`` (CPU
    threads, 0 = all), ``persistent_data`` (keep Cycles' scene between frames),
    ``mesh_cache`` (model meshes kept across scenes), ``pixel_filter_width`` (px, the RGB's
    Blackman-Harris anti-aliasing filter), ``geometry``: a renderer that supplies depth_mm,
    object_index and full_masks (default: a :class:`datagen.renderers.pyrender.PyrenderRenderer`
    for the same camera with ``rgb=False`` and ``geometry_options``, made on first use and
    closed by :meth:`close`; one given here is left open); ``quiet``: silence Blender's
    per-frame output on stdout."""

    name = "blender"

    def __init__(self, camera: CameraIntrinsics, *, samples: int = 16, denoise: str | None = None,
                 device: str = "auto", max_bounces: int = 4, threads: int = 0, persistent_data: bool = True,
                 mesh_cache: int = 64, pixel_filter_width: float = 1.5, geometry=None,
                 geometry_options: dict | None = None, quiet: bool = True):
        global _instances
        if denoise not in DENOISE:
            raise ValueError(f"denoise must be None, 'fast' or 'accurate', got {denoise!r}")
        if device not in ("auto", "cpu", "gpu"):
            raise ValueError(f"device must be 'auto', 'cpu' or 'gpu', got {device!r}")
        if int(samples) < 1:
            raise ValueError(f"samples must be >= 1, got {samples}")
        self.camera = camera
        self.samples = int(samples)
        self.denoise = DENOISE[denoise]
        self.device_request = device
        self.max_bounces = int(max_bounces)
        self.threads = int(threads)
        self.persistent_data = bool(persistent_data)
        self.mesh_cache_size = int(mesh_cache)
        self.pixel_filter_width = float(pixel_filter_width)
        self.quiet = bool(quiet)
        self._geometry = geometry
        self._geometry_options = dict(geometry_options or {})
        self._owns_geometry = geometry is None
        _instances += 1
        self._prefix = f"dltpose_blender{os.getpid()}_{_instances}"
        self._tmp = Path(tempfile.mkdtemp(prefix="dltpose_blender_"))
        self._rgb_path = self._tmp / "rgb.png"
        self._closed = False

        import bpy                                    # lazily: importing bpy takes seconds
        self._bpy = bpy
        bpy.ops.wm.read_factory_settings(use_empty=True)
        self.device = self._choose_device()
        self._meshes: OrderedDict[tuple, str] = OrderedDict()   # model-file key -> Blender mesh name
        self._built = None          # what the Blender scene holds now (see _build)
        self._frames = 0

    # --- Blender datablocks -------------------------------------------------------------------

    @property
    def _scene_name(self) -> str:
        return self._prefix

    def _choose_device(self) -> str:
        """``"GPU:<backend>"`` or ``"CPU"``: the compute device Cycles is told to use."""
        if self.device_request == "cpu":
            return "CPU"
        bpy = self._bpy
        try:
            prefs = bpy.context.preferences.addons["cycles"].preferences
        except KeyError:
            prefs = None
        if prefs is not None:
            for backend in GPU_BACKENDS:
                try:
                    prefs.compute_device_type = backend
                except TypeError:             # this build or machine lacks the backend
                    continue
                try:
                    prefs.refresh_devices()
                except Exception:             # noqa: BLE001 - older API: get_devices
                    prefs.get_devices()
                devices = [d for d in prefs.devices if d.type == backend]
                if devices:
                    for d in prefs.devices:
                        d.use = d.type == backend
                    return f"GPU:{backend}"
            try:
                prefs.compute_device_type = "NONE"
            except TypeError:
                pass
        if self.device_request == "gpu":
            raise RuntimeError("BlenderRenderer(device='gpu'): Cycles found no GPU (OptiX, CUDA, HIP, oneAPI, Metal)")
        return "CPU"

    def _setup_scene(self):
        """Create the dedicated Blender scene with every render setting, its camera and world."""
        bpy = self._bpy
        self.device = self._choose_device()     # again: an outside reset also resets the preferences
        bs = bpy.data.scenes.new(self._scene_name)
        bs.render.engine = "CYCLES"
        cy = bs.cycles
        cy.device = "GPU" if self.device.startswith("GPU") else "CPU"
        cy.samples = self.samples
        cy.use_adaptive_sampling = False       # a fixed cost per frame, deterministic
        cy.pixel_filter_type = "BLACKMAN_HARRIS"
        cy.filter_width = self.pixel_filter_width
        cy.seed = 0
        cy.max_bounces = self.max_bounces
        cy.diffuse_bounces = min(2, self.max_bounces)
        cy.glossy_bounces = min(2, self.max_bounces)
        cy.transmission_bounces = min(2, self.max_bounces)
        cy.volume_bounces = 0
        cy.transparent_max_bounces = 4
        cy.caustics_reflective = False
        cy.caustics_refractive = False
        cy.sample_clamp_indirect = 10.0
        cy.use_denoising = self.denoise is not None
        if self.denoise is not None:
            cy.denoiser = "OPENIMAGEDENOISE"
            cy.denoising_prefilter = self.denoise
            cy.denoising_input_passes = "RGB_ALBEDO_NORMAL"
            cy.denoising_use_gpu = self.device.startswith("GPU")
        r = bs.render
        if self.threads > 0:
            r.threads_mode = "FIXED"
            r.threads = self.threads
        r.use_persistent_data = self.persistent_data
        r.film_transparent = False
        r.dither_intensity = 0.0
        r.use_compositing = False
        r.use_sequencer = False
        p = blender_camera_params(self.camera)
        r.resolution_x, r.resolution_y, r.resolution_percentage = p["resolution_x"], p["resolution_y"], 100
        r.pixel_aspect_x, r.pixel_aspect_y = p["pixel_aspect_x"], p["pixel_aspect_y"]
        r.use_border = False
        im = r.image_settings
        im.media_type = "IMAGE"
        im.file_format = "PNG"
        im.color_mode = "RGB"
        im.color_depth = "8"
        im.compression = 0
        r.filepath = str(self._rgb_path)
        r.use_file_extension = False
        bs.display_settings.display_device = "sRGB"
        bs.view_settings.view_transform = "Standard"
        bs.view_settings.look = "None"
        bs.view_settings.exposure = 0.0
        bs.view_settings.gamma = 1.0
        vl = bs.view_layers[0]
        vl.use_pass_combined = True
        vl.use_pass_z = False

        cam = bpy.data.cameras.new(self._prefix + "_camera")
        cam.sensor_fit = p["sensor_fit"]
        cam.sensor_width = p["sensor_width"]
        cam.lens = p["lens"]
        cam.shift_x, cam.shift_y = p["shift_x"], p["shift_y"]
        cam.clip_start, cam.clip_end = 0.001, 1000.0
        cam_obj = bpy.data.objects.new(self._prefix + "_camera", cam)
        bs.collection.objects.link(cam_obj)
        bs.camera = cam_obj

        world = bpy.data.worlds.new(self._prefix + "_world")
        bs.world = world
        coll = bpy.data.collections.new(self._prefix + "_objects")
        bs.collection.children.link(coll)
        return bs

    def _root(self):
        """The dedicated scene, rebuilt (with its content) if someone removed any part of it."""
        bpy = self._bpy
        bs = bpy.data.scenes.get(self._scene_name)
        ok = (bs is not None and bs.camera is not None and bs.camera.name == self._prefix + "_camera"
              and bs.world is not None and (self._prefix + "_objects") in bs.collection.children)
        if not ok:
            self._remove_root(bs)
            self._remove_content()
            bs = self._setup_scene()
        return bs

    def _remove_root(self, bs=None):
        bpy = self._bpy
        if bs is None:
            bs = bpy.data.scenes.get(self._scene_name)
        for name, coll in ((self._prefix + "_camera", bpy.data.objects), (self._prefix + "_camera", bpy.data.cameras),
                           (self._prefix + "_world", bpy.data.worlds),
                           (self._prefix + "_objects", bpy.data.collections)):
            d = coll.get(name)
            if d is not None:
                coll.remove(d)
        if bs is not None:
            bpy.data.scenes.remove(bs)

    # --- scene content ------------------------------------------------------------------------

    def _signature(self, scene: Scene) -> tuple:
        """What the Blender scene's content depends on, poses aside (they are updated in place).
        Procedural meshes enter by identity: the renderer holds them while built, so an id can't
        be reused by another mesh meanwhile."""
        objs = tuple((o.name, o.role, str(o.mesh_path) if o.mesh_path is not None else id(o.mesh), o.material)
                     for o in scene.objects)
        return (objs, tuple(scene.lights), tuple(float(c) for c in scene.background))

    def _remove_content(self):
        """Remove the objects, lights, materials, images and procedural meshes of the built scene."""
        bpy = self._bpy
        b = self._built
        self._built = None
        if b is None:
            return
        for name in b["objects"]:
            o = bpy.data.objects.get(name)
            if o is not None:
                bpy.data.objects.remove(o, do_unlink=True)
        for name in b["lights"]:
            o = bpy.data.objects.get(name)
            if o is not None:
                bpy.data.objects.remove(o, do_unlink=True)
            d = bpy.data.lights.get(name)
            if d is not None:
                bpy.data.lights.remove(d)
        for blocks, key in ((bpy.data.meshes, "meshes"), (bpy.data.materials, "materials"),
                            (bpy.data.images, "images")):
            for name in b[key]:
                d = blocks.get(name)
                if d is not None:
                    blocks.remove(d)

    def _check_content(self, bs) -> bool:
        b = self._built
        if b is None:
            return False
        coll = bs.collection.children.get(self._prefix + "_objects")
        if coll is None or len(coll.objects) != len(b["objects"]) + len(b["lights"]):
            return False
        objs = self._bpy.data.objects
        return all(objs.get(n) is not None and objs.get(n).data is not None for n in b["objects"])

    def _new_mesh(self, name: str, mesh, smooth: bool = True):
        """A Blender mesh (metres) of a project mesh (mm): positions, faces, normals (custom split
        normals from the model's vertex normals, else smooth shading with sharp edges over 30 deg),
        PLY colours as the colour attribute "Col" (sRGB bytes)."""
        n_vertices = len(mesh.vertices)
        F = np.asarray(mesh.faces, dtype=np.int32).reshape(-1, 3)
        me = new_mesh(self._bpy, name, mesh.vertices, F)
        if smooth and len(F):
            me.polygons.foreach_set("use_smooth", np.ones(len(F), dtype=bool))
            N = getattr(mesh, "normals", None)
            if N is not None and len(N) == n_vertices and np.all(np.isfinite(N)):
                n = np.asarray(N, dtype=np.float64)
                n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
                me.normals_split_custom_set_from_vertices(n.astype(np.float32))
            else:
                me.set_sharp_from_angle(angle=np.radians(30.0))
        C = getattr(mesh, "colors", None)
        if C is not None and len(C) == n_vertices:
            attr = me.color_attributes.new("Col", "BYTE_COLOR", "POINT")
            rgba = np.ones((n_vertices, 4), dtype=np.float32)
            rgba[:, :3] = np.asarray(C, dtype=np.float32)[:, :3] / 255.0
            attr.data.foreach_set("color_srgb", rgba.ravel())
        me.update()
        me.materials.append(None)     # one slot; the material is linked per object
        return me

    def _model_mesh(self, obj: SceneObject):
        """The cached Blender mesh of a model file (made on first use, kept across scenes)."""
        from dltpose.bop.models import load_model
        bpy = self._bpy
        key = _mesh_file_key(obj.mesh_path)
        name = self._meshes.get(key)
        me = bpy.data.meshes.get(name) if name is not None else None
        if me is not None:
            self._meshes.move_to_end(key)
            return me
        name = f"{self._prefix}_model{hashlib.sha1(repr(key).encode()).hexdigest()[:12]}"
        old = bpy.data.meshes.get(name)
        if old is not None:
            bpy.data.meshes.remove(old)
        me = self._new_mesh(name, load_model(obj.mesh_path))
        me.use_fake_user = False
        self._meshes[key] = name
        self._meshes.move_to_end(key)
        return me

    def _trim_mesh_cache(self, in_use: set[str]):
        bpy = self._bpy
        while len(self._meshes) > self.mesh_cache_size:
            victim = next((k for k, n in self._meshes.items() if n not in in_use), None)
            if victim is None:
                break
            d = bpy.data.meshes.get(self._meshes.pop(victim))
            if d is not None:
                bpy.data.meshes.remove(d)

    def _texture_image(self, spec, name: str):
        from datagen.scene.textures import make_texture
        bpy = self._bpy
        tex = make_texture(spec)
        h, w = tex.shape[:2]
        img = bpy.data.images.new(name, width=w, height=h, alpha=False)
        img.colorspace_settings.name = "sRGB"     # before the pixels: setting it reloads the buffer
        rgba = np.ones((h, w, 4), dtype=np.float32)
        rgba[..., :3] = tex[::-1].astype(np.float32) / 255.0     # Blender's rows start at the bottom
        img.pixels.foreach_set(rgba.ravel())
        img.pack()             # kept as packed data: survives any reload of the datablock
        return img

    def _file_image(self, path: str, colorspace: str, images: list[str]):
        """The image datablock of a texture file in ``colorspace`` ("sRGB" or "Non-Color"), loaded
        once per built scene (its name goes to ``images``, removed with the scene)."""
        from dltpose.errors import DltposeError
        bpy = self._bpy
        name = f"{self._prefix}_file{hashlib.sha1(f'{path}|{colorspace}'.encode()).hexdigest()[:12]}"
        img = bpy.data.images.get(name)
        if img is None:
            try:
                img = bpy.data.images.load(path, check_existing=False)
            except RuntimeError as exc:
                raise DltposeError(f"texture map {path}: Blender cannot read it ({exc})") from None
            img.name = name
            img.colorspace_settings.name = colorspace
            images.append(img.name)
        return img

    @staticmethod
    def _image_node(nodes, links, img, vector):
        tex = nodes.new("ShaderNodeTexImage")
        tex.image = img
        tex.interpolation = "Linear"
        tex.extension = "REPEAT"
        tex.projection = "BOX"
        tex.projection_blend = 0.0
        links.new(vector, tex.inputs["Vector"])
        return tex

    def _pbr_nodes(self, mat: Material, nodes, links, bsdf, vector, images: list[str]) -> None:
        """A photographed set's image nodes into the Principled BSDF (see the module docstring)."""
        p = mat.pbr
        col = self._image_node(nodes, links, self._file_image(p.color, "sRGB", images), vector)
        links.new(col.outputs["Color"], bsdf.inputs["Base Color"])
        if p.roughness is not None:
            r = self._image_node(nodes, links, self._file_image(p.roughness, "Non-Color", images), vector)
            sep = nodes.new("ShaderNodeSeparateColor")
            mul = nodes.new("ShaderNodeMath")
            mul.operation = "MULTIPLY"
            mul.use_clamp = True
            mul.inputs[1].default_value = float(np.clip(mat.roughness, 0, 1))
            links.new(r.outputs["Color"], sep.inputs["Color"])
            links.new(sep.outputs["Green"], mul.inputs[0])     # the channel pyrender reads
            links.new(mul.outputs["Value"], bsdf.inputs["Roughness"])
        if p.normal is not None:
            n = self._image_node(nodes, links, self._file_image(p.normal, "Non-Color", images), vector)
            out = n.outputs["Color"]
            if p.normal_convention == "dx":
                sep = nodes.new("ShaderNodeSeparateColor")
                inv = nodes.new("ShaderNodeMath")
                inv.operation = "SUBTRACT"
                inv.inputs[0].default_value = 1.0
                comb = nodes.new("ShaderNodeCombineColor")
                links.new(out, sep.inputs["Color"])
                links.new(sep.outputs["Red"], comb.inputs["Red"])
                links.new(sep.outputs["Green"], inv.inputs[1])
                links.new(inv.outputs["Value"], comb.inputs["Green"])
                links.new(sep.outputs["Blue"], comb.inputs["Blue"])
                out = comb.outputs["Color"]
            nm = nodes.new("ShaderNodeNormalMap")
            nm.space = "TANGENT"
            nm.uv_map = BOX_UV
            links.new(out, nm.inputs["Color"])
            links.new(nm.outputs["Normal"], bsdf.inputs["Normal"])

    def _add_box_uv(self, me, mesh, pose: np.ndarray, texture_mm: float) -> None:
        """The UV map :data:`BOX_UV` of a triangle mesh made by :meth:`_new_mesh` from ``mesh``
        (mm) at ``pose``: :func:`datagen.scene.pbr_textures.box_projection` per face corner,
        with the face's model-frame normal. Made at the build's pose: statics do not move (a
        changed pose re-applies only the object's matrix)."""
        from datagen.scene.pbr_textures import box_projection
        V = np.asarray(mesh.vertices, dtype=np.float64)
        F = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
        n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
        T = np.asarray(pose, dtype=np.float64)
        uv, _ = box_projection(V[F.ravel()] @ T[:3, :3].T + T[:3, 3], np.repeat(n, 3, axis=0), texture_mm)
        layer = me.uv_layers.new(name=BOX_UV)
        layer.data.foreach_set("uv", uv.astype(np.float32).ravel())

    def _new_material(self, mat: Material, name: str, images: list[str], vertex_colors: bool):
        bpy = self._bpy
        m = bpy.data.materials.new(name)
        if m.node_tree is None:        # Blender < 5 made materials without nodes
            m.use_nodes = True
        nt = m.node_tree
        nodes, links = nt.nodes, nt.links
        bsdf = nodes.get("Principled BSDF")
        if bsdf is None:
            bsdf = nodes.new("ShaderNodeBsdfPrincipled")
            links.new(bsdf.outputs["BSDF"], nodes.get("Material Output").inputs["Surface"])
        base = srgb_to_linear(mat.base_color)
        bsdf.inputs["Base Color"].default_value = (*base, 1.0)
        bsdf.inputs["Roughness"].default_value = float(np.clip(mat.roughness, 0, 1))
        bsdf.inputs["Metallic"].default_value = float(np.clip(mat.metallic, 0, 1))
        bsdf.inputs["Specular IOR Level"].default_value = float(max(mat.specular, 0.0))
        if mat.pbr is not None or mat.texture is not None:
            geo = nodes.new("ShaderNodeNewGeometry")        # Position = world position (m)
            mapping = nodes.new("ShaderNodeMapping")
            mapping.vector_type = "POINT"
            s = MM_PER_M / float(mat.texture_mm)
            mapping.inputs["Scale"].default_value = (s, s, s)
            links.new(geo.outputs["Position"], mapping.inputs["Vector"])
            if mat.pbr is not None:
                self._pbr_nodes(mat, nodes, links, bsdf, mapping.outputs["Vector"], images)
            else:
                img = self._texture_image(mat.texture, name + "_tex")
                images.append(img.name)
                tex = self._image_node(nodes, links, img, mapping.outputs["Vector"])
                links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
        elif vertex_colors:
            vc = nodes.new("ShaderNodeVertexColor")
            vc.layer_name = "Col"
            links.new(vc.outputs["Color"], bsdf.inputs["Base Color"])
        if mat.emission is not None and mat.emission_strength > 0:
            bsdf.inputs["Emission Color"].default_value = (*srgb_to_linear(mat.emission), 1.0)
            bsdf.inputs["Emission Strength"].default_value = float(mat.emission_strength)
        else:
            bsdf.inputs["Emission Strength"].default_value = 0.0
        if mat.unlit:
            # The colour as it is: an emission of the base colour (what feeds the BSDF's) of
            # strength 1, which the Standard view transform writes back as the same sRGB.
            emit = nodes.new("ShaderNodeEmission")
            emit.inputs["Strength"].default_value = 1.0
            feed = bsdf.inputs["Base Color"].links
            if feed:
                links.new(feed[0].from_socket, emit.inputs["Color"])
            else:
                emit.inputs["Color"].default_value = (*base, 1.0)
            links.new(emit.outputs["Emission"], nodes.get("Material Output").inputs["Surface"])
        return m

    def _new_light(self, light: Light, name: str, coll):
        bpy = self._bpy
        if light.kind == "point":
            ld = bpy.data.lights.new(name, type="POINT")
            ld.shadow_soft_size = 0.0
        elif light.kind == "area":
            ld = bpy.data.lights.new(name, type="AREA")
            ld.shape = "SQUARE"
            ld.size = max(float(light.size_mm), 1.0) * M_PER_MM
        else:
            raise ValueError(f"unknown light kind {light.kind!r} (point, area)")
        ld.energy = float(light.power_w)
        ld.color = tuple(float(c) for c in light.color)
        lo = bpy.data.objects.new(name, ld)
        T = np.eye(4)                   # an area light emits along its local -z: down
        T[:3, 3] = np.asarray(light.position_mm, dtype=np.float64) * M_PER_MM
        lo.matrix_world = as_matrix(T)
        lo.visible_camera = False       # lights are not part of the geometry: never seen directly
        coll.objects.link(lo)
        return lo

    def _build(self, bs, scene: Scene):
        """Fill the dedicated scene with ``scene``'s objects, materials, lights and world."""
        bpy = self._bpy
        if bs.render.use_persistent_data:
            # Cycles' persistent data of the previous scene is not freed by removing its
            # datablocks (measured: ~0.3 MB per scene switch); switching the option off frees it.
            bs.render.use_persistent_data = False
            bs.render.use_persistent_data = True
        self._remove_content()
        coll = bs.collection.children[self._prefix + "_objects"]
        built = {"signature": self._signature(scene), "objects": [], "lights": [], "meshes": [], "materials": [],
                 "images": [], "poses": [], "hold": [o.mesh for o in scene.objects]}
        self._built = built
        tag = f"{self._prefix}_s{self._frames}"
        materials: dict[tuple, object] = {}
        in_use: set[str] = set()
        for k, o in enumerate(scene.objects):
            if o.mesh_path is not None:
                me = self._model_mesh(o)
                in_use.add(me.name)
            elif o.mesh is not None:
                me = self._new_mesh(f"{tag}_mesh{k:03d}", o.mesh)
                built["meshes"].append(me.name)
                if o.material.pbr is not None and o.material.pbr.normal is not None:
                    self._add_box_uv(me, o.mesh, o.pose, o.material.texture_mm)
            else:
                raise ValueError(f"scene object {o.name!r} has neither mesh_path nor mesh")
            # use_vertex_colors on a mesh without colours falls back to base_color
            vc = o.material.use_vertex_colors and me.color_attributes.get("Col") is not None
            mat = materials.get((o.material, vc))
            if mat is None:
                mat = self._new_material(o.material, f"{tag}_mat{len(materials):03d}", built["images"], vc)
                materials[(o.material, vc)] = mat
                built["materials"].append(mat.name)
            bo = bpy.data.objects.new(f"{tag}_obj{k:03d}", me)
            bo.material_slots[0].link = "OBJECT"
            bo.material_slots[0].material = mat
            bo.pass_index = k + 1
            bo.matrix_world = to_blender(o.pose)
            coll.objects.link(bo)
            built["objects"].append(bo.name)
            built["poses"].append(np.array(o.pose, dtype=np.float64))
        for i, light in enumerate(scene.lights):
            lo = self._new_light(light, f"{tag}_light{i}", coll)
            built["lights"].append(lo.name)
        world = bs.world
        if world.node_tree is None:
            world.use_nodes = True
        bg = world.node_tree.nodes.get("Background")
        if bg is None:
            bg = world.node_tree.nodes.new("ShaderNodeBackground")
            out = world.node_tree.nodes.get("World Output") or world.node_tree.nodes.new("ShaderNodeOutputWorld")
            world.node_tree.links.new(bg.outputs["Background"], out.inputs["Surface"])
        bg.inputs["Color"].default_value = (*(float(c) for c in scene.background), 1.0)
        bg.inputs["Strength"].default_value = 1.0
        self._trim_mesh_cache(in_use)

    def _update_poses(self, scene: Scene):
        objs = self._bpy.data.objects
        b = self._built
        for k, o in enumerate(scene.objects):
            if not np.array_equal(b["poses"][k], o.pose):
                objs[b["objects"][k]].matrix_world = to_blender(o.pose)
                b["poses"][k] = np.array(o.pose, dtype=np.float64)

    def prepare(self, scene: Scene) -> float:
        """Make the Blender scene hold ``scene`` (build, or update poses); returns seconds spent
        building (0 when only poses changed)."""
        t0 = time.perf_counter()
        bs = self._root()
        if self._built is None or self._built["signature"] != self._signature(scene) or not self._check_content(bs):
            self._build(bs, scene)
            return time.perf_counter() - t0
        self._update_poses(scene)
        return 0.0

    # --- rendering ----------------------------------------------------------------------------

    def render_rgb(self, scene: Scene, view: CameraView) -> tuple[np.ndarray, dict]:
        """Only the Cycles image (H, W, 3) uint8 sRGB, and the timings."""
        import cv2

        if self._closed:
            raise RuntimeError("BlenderRenderer: render() after close()")
        bpy = self._bpy
        t = {"build": self.prepare(scene)}
        t0 = time.perf_counter()
        bs = bpy.data.scenes[self._scene_name]
        bs.camera.matrix_world = as_matrix(blender_camera_matrix(view))
        bs.cycles.seed = _frame_seed(scene, view)
        if self._rgb_path.exists():
            self._rgb_path.unlink()
        # The scene goes by name, never through bpy.context.temp_override: the render operator
        # reads an override's (Python) context dict while it has released the GIL, which crashes
        # (segfault in BPY_context_member_get) whenever another Python thread runs meanwhile,
        # e.g. the writer encoding the previous frame.
        with quiet_stdout(self.quiet):
            bpy.ops.render.render(write_still=True, scene=bs.name)
        t["rgb"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        bgr = cv2.imread(str(self._rgb_path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise RuntimeError(f"BlenderRenderer: Cycles wrote no image to {self._rgb_path}")
        rgb = np.ascontiguousarray(bgr[..., ::-1])
        H, W = self.camera.height, self.camera.width
        if rgb.shape != (H, W, 3):
            raise RuntimeError(f"BlenderRenderer: Cycles image is {rgb.shape}, expected {(H, W, 3)}")
        t["read"] = time.perf_counter() - t0
        self._frames += 1
        return rgb, t

    def geometry_renderer(self):
        """The renderer of this one's geometry (``depth_mm``, ``object_index``, ``full_masks``;
        made on first use): what :meth:`render` writes beside the Cycles image, and what a caller
        may render first to judge a view before Cycles spends seconds on it."""
        if self._geometry is None:
            from datagen.renderers.pyrender import PyrenderRenderer
            options = {"rgb": False, **self._geometry_options}       # its colour pass is not needed
            self._geometry = PyrenderRenderer(self.camera, **options)
        return self._geometry

    def render(self, scene: Scene, view: CameraView) -> FrameImages:
        t_all = time.perf_counter()
        rgb, t = self.render_rgb(scene, view)
        t0 = time.perf_counter()
        geo = self.geometry_renderer().render(scene, view)
        t["geometry"] = time.perf_counter() - t0
        t.update({f"geometry_{k}": v for k, v in geo.timings.items() if k != "rgb"})
        t["total"] = time.perf_counter() - t_all
        return FrameImages(rgb=rgb, depth_mm=geo.depth_mm, object_index=geo.object_index,
                           full_masks=geo.full_masks, timings=t)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._remove_content()
            bpy = self._bpy
            for name in self._meshes.values():
                d = bpy.data.meshes.get(name)
                if d is not None:
                    bpy.data.meshes.remove(d)
            self._meshes.clear()
            self._remove_root()
        finally:
            if self._owns_geometry and self._geometry is not None:
                self._geometry.close()
            self._geometry = None
            shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _frame_seed(scene: Scene, view: CameraView) -> int:
    """Cycles' noise seed for a frame: a function of the scene and the view only, so a frame
    renders the same in any process or order, and frames of a scene get different noise."""
    h = hashlib.sha1()
    h.update(np.asarray([scene.seed, scene.scene_id], dtype=np.int64).tobytes())
    h.update(np.asarray(view.T_w2c, dtype=np.float64).tobytes())
    return int.from_bytes(h.digest()[:4], "little") & 0x7FFFFFFF
