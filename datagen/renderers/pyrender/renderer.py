"""The pyrender renderer: one GL context, the scene built once, and the per-frame passes.

The passes (``seg``, ``masks``, ``rgb`` and the shadow maps) and what each guarantees are
described in :mod:`datagen.renderers.pyrender`; the scene building in :mod:`.build`, the lights
in :mod:`.lights`, the matrices and clipping planes in :mod:`.projection`, the colour program in
:mod:`.shaders`.
"""
from __future__ import annotations

import ctypes
import time

import numpy as np

from datagen.renderers import FrameImages
from datagen.renderers.gl_platform import select_platform
from datagen.renderers.pyrender.build import Built, SceneBuilder, scene_signature
from datagen.renderers.pyrender.exact_depth import exact_depth
from datagen.renderers.pyrender.lights import MAX_DIR
from datagen.renderers.pyrender.projection import (GL_FROM_CV, camera_pose_gl, clip_planes, gl_projection,
                                                   silhouette_crop)
from datagen.renderers.pyrender.shaders import (GEOM_FS, GEOM_VS, PBR_FS, PBR_VS, Uniforms, compile_program,
                                               geom_defines, index_color, pbr_defines)
from datagen.scene import CameraView, Scene
from dltpose.bop.camera import CameraIntrinsics

ATLAS_MAX_HEIGHT = 4096       # rows per page of the mask pass's atlas (also bounded by GL's renderbuffer size)
# Texture units of the colour pass: 0 base colour, 1..MAX_DIR the shadow maps, then these.
ROUGHNESS_UNIT, NORMAL_UNIT = MAX_DIR + 1, MAX_DIR + 2


class PyrenderRenderer:
    """Rasterised RGB + exact geometry for one camera (see :mod:`datagen.renderers.pyrender`).

    Options: ``platform`` ("egl" or "osmesa"; default $PYOPENGL_PLATFORM, else egl); ``rgb``
    (False: no colour pass, a black image, for callers that need only the geometry); ``msaa``
    (4x MSAA colour, about twice the colour cost on llvmpipe; default False); ``shadows``
    (shadow-mapped area lights, default True); ``exposure`` (default 1); ``ambient`` (default
    0.1); ``area_light_grid`` (spots per side per area light without shadows, default 1);
    ``double_sided`` ("auto": cull back faces of closed outward meshes only; True: never cull;
    False: always cull); ``znear_mm`` (a fixed near plane; default None: per frame),
    ``znear_min_mm`` (the automatic one's lower bound, default 10); ``crease_deg`` (normals of
    meshes without normals are smooth across edges below this angle, default 30);
    ``mesh_cache`` (model meshes kept across scenes, default 64); ``shadow_map_px`` (default
    1024)."""

    name = "pyrender"

    def __init__(self, camera: CameraIntrinsics, *, platform: str | None = None, rgb: bool = True,
                 msaa: bool = False, shadows: bool = True, exposure: float = 1.0, ambient: float = 0.1,
                 area_light_grid: int = 1, double_sided: bool | str = "auto",
                 znear_mm: float | None = None, znear_min_mm: float = 10.0, crease_deg: float = 30.0,
                 mesh_cache: int = 64, shadow_map_px: int = 1024):
        self.camera = camera
        self.W, self.H = int(camera.width), int(camera.height)
        self.fx, self.fy, self.cx, self.cy = camera.fx, camera.fy, camera.cx, camera.cy
        self.rgb, self.msaa, self.shadows = bool(rgb), bool(msaa), bool(shadows)
        self.exposure, self.ambient = float(exposure), float(ambient)
        self.area_light_grid = max(1, int(area_light_grid))
        if double_sided not in (True, False, "auto"):
            raise ValueError(f"double_sided must be True, False or 'auto', not {double_sided!r}")
        self.double_sided = double_sided
        self.znear_mm = None if znear_mm is None else float(znear_mm)
        self.znear_min_mm = float(znear_min_mm)
        self.crease_deg = float(crease_deg)
        self.mesh_cache = max(0, int(mesh_cache))
        self.shadow_map_px = int(shadow_map_px)
        self.platform = select_platform(platform)
        self.last_clip_mm: tuple[float, float] = (self.znear_min_mm, 0.0)
        self._built: Built | None = None
        self._fbo = None
        self._fbo_size = (0, 0)
        self._programs: dict = {}                        # (pass, layout...) -> Uniforms
        self._cull_state = None
        self._own_programs: list[int] = []

        import pyrender
        from OpenGL import GL
        from OpenGL import platform as gl_platform
        chosen = type(gl_platform.PLATFORM).__module__.rsplit(".", 1)[-1]
        if chosen != self.platform:
            raise RuntimeError(f"PyOpenGL was initialised for {chosen!r} before PYOPENGL_PLATFORM={self.platform!r} "
                               "took effect: set PYOPENGL_PLATFORM before anything imports OpenGL or pyrender")
        self._pr, self._gl = pyrender, GL
        self._builder = SceneBuilder(pyrender, camera, exposure=self.exposure, ambient=self.ambient,
                                     shadows=self.shadows, shadow_map_px=self.shadow_map_px,
                                     area_light_grid=self.area_light_grid, double_sided=self.double_sided,
                                     crease_deg=self.crease_deg, mesh_cache=self.mesh_cache,
                                     znear_min_mm=self.znear_min_mm, textures=self.rgb)
        self._cache = self._builder.cache                # model key -> Geometry, kept across scenes
        self._osr = pyrender.OffscreenRenderer(self.W, self.H)
        self._r = self._osr._renderer
        self._osr._platform.make_current()
        self._max_rb = int(GL.glGetIntegerv(GL.GL_MAX_RENDERBUFFER_SIZE))
        self._atlas_max_h = min(ATLAS_MAX_HEIGHT, self._max_rb)

    # --- public ---------------------------------------------------------------------------------

    def render(self, scene: Scene, view: CameraView) -> FrameImages:
        """One frame of ``scene`` seen from ``view`` with this renderer's camera (the scene's
        camera, when set, must be the same: its K is what the writer records)."""
        if self._osr is None:
            raise RuntimeError("PyrenderRenderer is closed")
        c = scene.camera
        if c is not None and ((int(c.width), int(c.height)) != (self.W, self.H)
                              or not np.allclose(np.asarray(c.K, dtype=np.float64), self.camera.K, rtol=0, atol=1e-9)):
            raise ValueError(f"scene {scene.scene_id}: its camera ({c.width}x{c.height}, K {np.asarray(c.K).tolist()}) "
                             f"is not this renderer's ({self.W}x{self.H}, K {self.camera.K.tolist()})")
        t = {}
        t0 = time.perf_counter()
        built = self._scene(scene)
        self._osr._platform.make_current()
        GL = self._gl
        GL.glDisable(GL.GL_DITHER)
        flags = self._pr.RenderFlags.OFFSCREEN
        if self.shadows:
            flags |= self._pr.RenderFlags.SHADOWS_DIRECTIONAL
        self._r._update_context(built.pscene, flags)           # uploads new meshes, frees old ones
        # Per frame: model -> camera transforms, clipping planes, camera matrices.
        T_w2c = view.T_w2c
        poses = np.stack([it.pose for it in built.items]) if built.items else np.zeros((0, 4, 4))
        T_m2c = T_w2c[None] @ poses
        in_view, znear, zfar = clip_planes(self.camera, T_m2c, built.lo, built.hi, self.znear_mm,
                                          self.znear_min_mm)
        self.last_clip_mm = (znear, zfar)
        V = GL_FROM_CV @ T_w2c
        P = gl_projection(self.fx, self.fy, self.cx + 0.5, self.cy + 0.5, self.W, self.H, znear, zfar)
        cam = built.camera_node.camera
        cam.znear, cam.zfar = znear, zfar
        built.pscene.set_pose(built.camera_node, camera_pose_gl(view))
        visible = [it for it, ok in zip(built.items, in_view) if ok]
        in_view_by_item = {id(it): ok for it, ok in zip(built.items, in_view)}
        T_by_item = {id(it): T for it, T in zip(built.items, T_m2c)}
        t["scene"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        fused = self.rgb and not self.msaa
        if self.rgb:
            centre_z = {id(it): float(T[2, :3] @ ((it.geo.lo + it.geo.hi) / 2) + T[2, 3])
                        for it, T in zip(built.items, T_m2c)}
            rgb = self._rgb_pass(built, visible, centre_z, V, P, view.center_mm, flags, with_ids=fused)
        else:
            rgb = np.zeros((self.H, self.W, 3), np.uint8)
        t["rgb"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        if fused:        # the colour pass wrote the index colours to attachment 1, and the depth
            object_index, depth, triangle = self._read_ids(self._gl.GL_COLOR_ATTACHMENT1)
        else:
            object_index, depth, triangle = self._seg_pass(visible, V, P, znear, zfar)
        # The targets' depth (what their ground-truth maps are computed from) in float64 from the
        # triangle each pixel sees: the same at the same pose however the pose was composed.
        depth = exact_depth(depth, object_index, triangle, self.camera.K,
                            [(it.index + 1, it.geo.prim.positions, it.geo.prim.indices, T_by_item[id(it)],
                              it.geo.triangle_of_vertex)
                             for it in built.targets if in_view_by_item[id(it)]])
        t["seg"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        masks = self._mask_pass(built.targets, T_m2c, in_view_by_item, built, V, P, znear, object_index)
        t["masks"] = time.perf_counter() - t0
        return FrameImages(rgb=rgb, depth_mm=depth, object_index=object_index, full_masks=masks, timings=t)

    def close(self) -> None:
        """Free the GL context and everything in it (idempotent). If the context is already gone
        (another EGL user in the process terminated the display), only the references are dropped."""
        if self._osr is None:
            return
        try:
            try:
                self._osr._platform.make_current()
                GL = self._gl
                self._delete_fbo()
                for pid in self._own_programs:
                    GL.glDeleteProgram(pid)
            except Exception:
                pass
            self._osr.delete()
        except Exception:
            pass
        finally:
            self._fbo = None
            self._built = None
            self._programs.clear()
            self._own_programs.clear()
            self._cache.clear()
            self._osr = self._r = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # --- scene building -------------------------------------------------------------------------

    def _scene(self, scene: Scene) -> Built:
        sig = scene_signature(scene)
        if self._built is not None and self._built.signature == sig:
            return self._built
        self._built = None                              # drop the old pyrender scene first
        self._built = self._builder.build(scene, sig)
        return self._built

    # --- per frame: the passes ------------------------------------------------------------------

    def _ensure_fbo(self, w: int, h: int) -> None:
        """Bind (as draw framebuffer, drawing to attachment 0) this module's single-sample
        framebuffer, grown to at least w x h: RGBA8 colour (0), RGBA8 index colour (1), R32F
        camera depth (2), R32UI triangle index (3) and a 24-bit depth buffer."""
        GL = self._gl
        cw, ch = self._fbo_size
        if self._fbo is None or w > cw or h > ch:
            self._delete_fbo()
            w, h = max(w, cw), max(h, ch)
            cb, ib, zb, tb, db = (int(x) for x in GL.glGenRenderbuffers(5))
            for rb, fmt in ((cb, GL.GL_RGBA8), (ib, GL.GL_RGBA8), (zb, GL.GL_R32F), (tb, GL.GL_R32UI),
                            (db, GL.GL_DEPTH_COMPONENT24)):
                GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, rb)
                GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, fmt, w, h)
            fb = int(GL.glGenFramebuffers(1))
            GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, fb)
            GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0, GL.GL_RENDERBUFFER, cb)
            GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT1, GL.GL_RENDERBUFFER, ib)
            GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT2, GL.GL_RENDERBUFFER, zb)
            GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT3, GL.GL_RENDERBUFFER, tb)
            GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, GL.GL_DEPTH_ATTACHMENT, GL.GL_RENDERBUFFER, db)
            status = GL.glCheckFramebufferStatus(GL.GL_FRAMEBUFFER)
            if status != GL.GL_FRAMEBUFFER_COMPLETE:
                raise RuntimeError(f"offscreen framebuffer {w}x{h} incomplete (status {status:#x})")
            self._fbo, self._fbo_size = (fb, cb, ib, zb, tb, db), (w, h)
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, self._fbo[0])
        GL.glDrawBuffers(1, [GL.GL_COLOR_ATTACHMENT0])

    def _delete_fbo(self) -> None:
        if self._fbo is not None:
            GL = self._gl
            GL.glDeleteFramebuffers(1, [self._fbo[0]])
            GL.glDeleteRenderbuffers(5, list(self._fbo[1:]))
            self._fbo, self._fbo_size = None, (0, 0)

    def _draw(self, prim) -> None:
        GL = self._gl
        prim._bind()
        GL.glDrawElementsInstanced(prim.mode, prim.indices.size, GL.GL_UNSIGNED_INT, ctypes.c_void_p(0), 1)
        prim._unbind()

    def _seg_program(self, prim, coverage_only: bool = False) -> Uniforms:
        """The geometry program (:data:`.shaders.GEOM_FS`) for this primitive's vertex layout,
        with ``coverage_only`` its flat colour alone (cached)."""
        key = ("geom", int(prim.buf_flags), coverage_only)
        u = self._programs.get(key)
        if u is None:
            u = self._programs[key] = Uniforms(self._gl, compile_program(
                self._gl, GEOM_VS, GEOM_FS, geom_defines(prim.buf_flags, coverage_only)))
            self._own_programs.append(u.pid)
        return u

    def _pbr_program(self, prim) -> Uniforms:
        """The colour pass's program (:data:`.shaders.PBR_FS`) for this primitive's vertex layout
        and the built scene's light counts (cached)."""
        counts = tuple(len(self._built.lights[k]) for k in ("point_rad", "spot_rad", "dir_rad"))
        defines = pbr_defines(prim.buf_flags, counts, self.shadows)
        key = ("pbr", *defines.items())
        u = self._programs.get(key)
        if u is None:
            u = self._programs[key] = Uniforms(self._gl, compile_program(self._gl, PBR_VS, PBR_FS, defines))
            self._own_programs.append(u.pid)
        return u

    def _cull(self, on: bool) -> None:
        """Back-face culling on or off (tracked, so that only changes reach GL)."""
        if on is not self._cull_state:
            self._cull_state = on
            if on:
                self._gl.glEnable(self._gl.GL_CULL_FACE)
            else:
                self._gl.glDisable(self._gl.GL_CULL_FACE)

    def _geometry_state(self, depth_test: bool) -> None:
        GL = self._gl
        GL.glDisable(GL.GL_MULTISAMPLE)
        GL.glDisable(GL.GL_BLEND)
        GL.glPolygonMode(GL.GL_FRONT_AND_BACK, GL.GL_FILL)
        GL.glFrontFace(GL.GL_CCW)
        GL.glCullFace(GL.GL_BACK)
        self._cull_state = None
        if depth_test:
            GL.glEnable(GL.GL_DEPTH_TEST)
            GL.glDepthMask(GL.GL_TRUE)
            GL.glDepthFunc(GL.GL_LESS)
            GL.glDepthRange(0.0, 1.0)
        else:
            GL.glDisable(GL.GL_DEPTH_TEST)

    def _seg_pass(self, items: list, V: np.ndarray, P: np.ndarray, znear: float, zfar: float):
        """object_index (H, W) int32, depth_mm (H, W) float32 and triangle (H, W) uint32 from one
        single-sample pass."""
        GL = self._gl
        W, H = self.W, self.H
        self._ensure_fbo(W, H)
        GL.glViewport(0, 0, W, H)
        GL.glDisable(GL.GL_SCISSOR_TEST)
        GL.glDrawBuffers(3, [GL.GL_COLOR_ATTACHMENT0, GL.GL_NONE, GL.GL_COLOR_ATTACHMENT2])
        GL.glClearColor(0.0, 0.0, 0.0, 0.0)
        GL.glClearDepth(1.0)
        GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)    # (glClear is undefined on integer buffers)
        GL.glDrawBuffers(4, [GL.GL_COLOR_ATTACHMENT0, GL.GL_NONE, GL.GL_COLOR_ATTACHMENT2, GL.GL_COLOR_ATTACHMENT3])
        self._geometry_state(depth_test=True)
        current = None
        for it in sorted(items, key=lambda it: (int(it.geo.prim.buf_flags), it.geo.closed)):
            u = self._seg_program(it.geo.prim)
            self._cull(it.geo.closed)
            if u is not current:
                u.bind()
                u.mat4("V", V)
                u.mat4("P", P)
                current = u
            u.vec3("color", index_color(it.index + 1))
            u.mat4("M", it.pose)
            self._draw(it.geo.prim)
        if current is not None:
            self._gl.glUseProgram(0)
        return self._read_ids(GL.GL_COLOR_ATTACHMENT0)

    def _read_ids(self, attachment):
        """object_index, depth_mm and triangle from this module's framebuffer: the 24-bit index
        colour of ``attachment``, the float32 camera depth of attachment 2 (0 where no object) and
        the triangle drawn of attachment 3 (its provoking vertex's index)."""
        GL = self._gl
        W, H = self.W, self.H
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._fbo[0])
        GL.glReadBuffer(attachment)
        buf = self._read_pixels(W, H, GL.GL_BGRA, GL.GL_UNSIGNED_INT_8_8_8_8_REV, np.uint32)
        idx = (buf & 0xFFFFFF)[::-1].astype(np.int32)
        GL.glReadBuffer(GL.GL_COLOR_ATTACHMENT2)
        z = self._read_pixels(W, H, GL.GL_RED, GL.GL_FLOAT, np.float32)[::-1]
        depth = np.where(idx > 0, z, np.float32(0)).astype(np.float32)
        GL.glReadBuffer(GL.GL_COLOR_ATTACHMENT3)
        tri = self._read_pixels(W, H, GL.GL_RED_INTEGER, GL.GL_UNSIGNED_INT, np.uint32)[::-1]
        return idx, depth, tri

    def _mask_tiles(self, built: Built, targets: list, T_m2c: np.ndarray, in_view: dict, znear: float):
        """Per target: its crop (u0, v0, w, h) of the image that holds every pixel centre its
        silhouette can cover, or None when it is outside the view."""
        pos = {id(it): k for k, it in enumerate(built.items)}
        return [silhouette_crop(self.camera, it.geo.hull, T_m2c[pos[id(it)]], znear) if in_view[id(it)] else None
                for it in targets]

    def _mask_pass(self, targets: list, T_m2c: np.ndarray, in_view: dict, built: Built, V: np.ndarray,
                   P: np.ndarray, znear: float, object_index: np.ndarray) -> list:
        """Each target alone: crops packed in an atlas (shelves, pages of at most
        ATLAS_MAX_HEIGHT rows). Every target is drawn with the frame's own projection into a
        full-size viewport placed at an integer offset so that its crop lands on its tile, with a
        scissor at the tile: window coordinates are the seg pass's plus an integer, so coverage
        is the same as in the full frame (measured: no visible pixel of a target outside its mask
        in 15 IC-BIN frames; the visible pixels are still added, so that the writer's
        mask_visib is always within mask)."""
        GL = self._gl
        W, H = self.W, self.H
        tiles = self._mask_tiles(built, targets, T_m2c, in_view, znear)
        masks = [np.zeros((H, W), dtype=bool) for _ in targets]
        todo = sorted((k for k, r in enumerate(tiles) if r is not None), key=lambda k: -tiles[k][3])
        if not todo:
            return masks
        aw = max(W, max(tiles[k][2] for k in todo))
        pages, page, x, y, shelf = [], [], 0, 0, 0
        for k in todo:
            w, h = tiles[k][2], tiles[k][3]
            if x + w > aw:
                x, y, shelf = 0, y + shelf, 0
            if y + h > self._atlas_max_h and page:       # (x == 0 here: heights are sorted)
                pages.append((page, y))
                page, x, y, shelf = [], 0, 0, 0
            page.append((k, x, y))
            x += w
            shelf = max(shelf, h)
        pages.append((page, y + shelf))
        white = np.ones(3)
        for page, ph in pages:
            self._ensure_fbo(aw, ph)
            GL.glDisable(GL.GL_SCISSOR_TEST)
            GL.glViewport(0, 0, aw, ph)
            GL.glClearColor(0.0, 0.0, 0.0, 0.0)
            GL.glClear(GL.GL_COLOR_BUFFER_BIT)
            self._geometry_state(depth_test=False)
            GL.glEnable(GL.GL_SCISSOR_TEST)
            current = None
            for k, x, y in page:
                u0, v0, w, h = tiles[k]
                it = targets[k]
                GL.glViewport(x - u0, y - (H - v0 - h), W, H)   # image GL row H-v0-h -> atlas row y
                GL.glScissor(x, y, w, h)
                u = self._seg_program(it.geo.prim, coverage_only=True)
                if u is not current:
                    u.bind()
                    u.mat4("V", V)
                    u.mat4("P", P)
                    u.vec3("color", white)
                    current = u
                self._cull(it.geo.closed)
                u.mat4("M", it.pose)
                self._draw(it.geo.prim)
            if current is not None:
                self._gl.glUseProgram(0)
            GL.glDisable(GL.GL_SCISSOR_TEST)
            GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._fbo[0])
            GL.glReadBuffer(GL.GL_COLOR_ATTACHMENT0)
            buf = self._read_pixels(aw, ph, GL.GL_RED, GL.GL_UNSIGNED_BYTE, np.uint8)
            for k, x, y in page:
                u0, v0, w, h = tiles[k]
                masks[k][v0:v0 + h, u0:u0 + w] = ((buf[y:y + h, x:x + w][::-1] != 0)
                                                  | (object_index[v0:v0 + h, u0:u0 + w] == targets[k].index + 1))
        return masks

    def _shadow_pass(self, built: Built) -> list:
        """Depth maps for the directional lights (area-light stand-ins with ``shadows=True``):
        orthographic along the light over the dynamic objects' region (all objects when there are
        none) grown by 25 %, every object drawn (back faces of closed meshes: no shadow acne on
        lit faces). Returns (texture, world -> shadow clip matrix, depth bias) per light."""
        GL, r = self._gl, self._r
        corners = built.world_corners                              # (N, 8, 3)
        if not len(corners):
            return []
        dyn = corners[built.dynamic] if built.dynamic.any() else corners
        out = []
        for ln in built.shadow_nodes:
            tex = ln.light.shadow_texture
            Rl = built.pscene.get_pose(ln)[:3, :3]                 # the light shines down its -z
            c_all = corners.reshape(-1, 3) @ Rl                    # light frame (R^T x)
            c_dyn = dyn.reshape(-1, 3) @ Rl
            lo, hi = c_dyn.min(0), c_dyn.max(0)
            grow = 0.125 * (hi - lo)[:2] + 20.0
            x0, y0 = lo[:2] - grow
            x1, y1 = hi[:2] + grow
            near, far = -c_all[:, 2].max() - 10.0, -c_all[:, 2].min() + 10.0   # distances along -z
            V = np.eye(4)
            V[:3, :3] = Rl.T
            P = np.array([[2 / (x1 - x0), 0, 0, -(x1 + x0) / (x1 - x0)],
                          [0, 2 / (y1 - y0), 0, -(y1 + y0) / (y1 - y0)],
                          [0, 0, -2 / (far - near), -(far + near) / (far - near)],
                          [0, 0, 0, 1.0]])
            size = int(tex.width)
            r._configure_shadow_framebuffer()
            GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, r._shadow_fb)
            tex._bind()
            for pname, val in ((GL.GL_TEXTURE_COMPARE_MODE, GL.GL_COMPARE_REF_TO_TEXTURE),
                               (GL.GL_TEXTURE_COMPARE_FUNC, GL.GL_LEQUAL), (GL.GL_TEXTURE_MIN_FILTER, GL.GL_LINEAR),
                               (GL.GL_TEXTURE_MAG_FILTER, GL.GL_LINEAR), (GL.GL_TEXTURE_WRAP_S, GL.GL_CLAMP_TO_EDGE),
                               (GL.GL_TEXTURE_WRAP_T, GL.GL_CLAMP_TO_EDGE)):
                GL.glTexParameteri(GL.GL_TEXTURE_2D, pname, val)
            tex._bind_as_depth_attachment()
            GL.glDrawBuffer(GL.GL_NONE)
            GL.glReadBuffer(GL.GL_NONE)
            GL.glViewport(0, 0, size, size)
            GL.glDisable(GL.GL_SCISSOR_TEST)
            GL.glClearDepth(1.0)
            GL.glClear(GL.GL_DEPTH_BUFFER_BIT)
            self._geometry_state(depth_test=True)
            GL.glCullFace(GL.GL_FRONT)
            current = None
            for it in built.items:
                u = self._seg_program(it.geo.prim, coverage_only=True)
                if u is not current:
                    u.bind()
                    u.mat4("V", V)
                    u.mat4("P", P)
                    u.vec3("color", np.ones(3))
                    current = u
                self._cull(it.geo.closed)
                u.mat4("M", it.pose)
                self._draw(it.geo.prim)
            GL.glUseProgram(0)
            GL.glCullFace(GL.GL_BACK)
            GL.glDrawBuffer(GL.GL_COLOR_ATTACHMENT0)
            GL.glReadBuffer(GL.GL_COLOR_ATTACHMENT0)
            out.append((tex, P @ V, 1.0 / (far - near)))            # bias: 0.5 mm in [0, 1] depth
        return out

    def _rgb_pass(self, built: Built, items: list, depth: dict, V: np.ndarray, P: np.ndarray,
                  cam_pos: np.ndarray, flags, with_ids: bool = False) -> np.ndarray:
        """Shaded colour (:data:`.shaders.PBR_FS`) from the pyrender materials and lights of the scene, objects
        front to back (early depth test)."""
        GL, r = self._gl, self._r
        W, H = self.W, self.H
        if self.shadows and built.shadow_maps is None:     # once per scene: lights and objects are fixed
            built.shadow_maps = self._shadow_pass(built)
        shadow_maps = built.shadow_maps or []
        if self.msaa:
            r.viewport_width, r.viewport_height = W, H
            r._configure_main_framebuffer()                 # pyrender's 4x MSAA framebuffer
            GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, r._main_fb_ms)
            GL.glEnable(GL.GL_MULTISAMPLE)
        else:
            self._ensure_fbo(W, H)
            GL.glDisable(GL.GL_MULTISAMPLE)
        GL.glViewport(0, 0, W, H)
        GL.glEnable(GL.GL_DEPTH_TEST)
        GL.glDepthMask(GL.GL_TRUE)
        GL.glDepthFunc(GL.GL_LESS)
        GL.glDepthRange(0.0, 1.0)
        GL.glDisable(GL.GL_SCISSOR_TEST)
        GL.glDisable(GL.GL_BLEND)
        GL.glPolygonMode(GL.GL_FRONT_AND_BACK, GL.GL_FILL)
        GL.glFrontFace(GL.GL_CCW)
        GL.glCullFace(GL.GL_BACK)
        self._cull_state = None
        GL.glClearColor(*built.clear_color, 1.0)
        GL.glClearDepth(1.0)
        GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)
        if with_ids:     # single-sample, so the index colours and depth are those of the seg pass
            GL.glDrawBuffers(4, [GL.GL_COLOR_ATTACHMENT0, GL.GL_COLOR_ATTACHMENT1, GL.GL_COLOR_ATTACHMENT2,
                                 GL.GL_COLOR_ATTACHMENT3])
            GL.glClearBufferfv(GL.GL_COLOR, 1, np.zeros(4, np.float32))
            GL.glClearBufferfv(GL.GL_COLOR, 2, np.zeros(4, np.float32))
        L = built.lights
        bound: set = set()
        current = None
        for it in sorted(items, key=lambda it: depth[id(it)]):
            prim, m = it.geo.prim, it.material
            u = self._pbr_program(prim)
            if u is not current:
                u.bind()
                current = u
                if u.pid not in bound:                   # camera and lights once per program and frame
                    bound.add(u.pid)
                    u.mat4("V", V)
                    u.mat4("P", P)
                    u.vec3("cam_pos", cam_pos)
                    u.vec3("ambient", L["ambient"])
                    for kind in ("point", "spot", "dir"):
                        for name in ("pos", "dir", "rad"):
                            if f"{kind}_{name}" in L:
                                u.vec3s(f"{kind}_{name}", L[f"{kind}_{name}"])
                    u.vec2s("spot_cone", L["spot_cone"])
                    u.int1("base_texture", 0)
                    u.int1("roughness_texture", ROUGHNESS_UNIT)
                    u.int1("normal_texture", NORMAL_UNIT)
                    if self.shadows:
                        u.int1("n_shadow", len(shadow_maps))
                        for i, (tex, mat, bias) in enumerate(shadow_maps):
                            GL.glActiveTexture(GL.GL_TEXTURE1 + i)
                            tex._bind()
                            u.int1(f"shadow{i}", 1 + i)
                            u.mat4(f"shadow_matrix[{i}]", mat)
                            u.float1(f"shadow_bias[{i}]", bias)
                        for i in range(len(shadow_maps), MAX_DIR):
                            u.int1(f"shadow{i}", 1 + i)
            self._cull(it.geo.closed)
            u.mat4("M", it.pose)
            u.mat3("N", it.normal_matrix)
            u.vec4("base_color", m.baseColorFactor)
            u.float1("metallic", m.metallicFactor)
            u.float1("roughness", m.roughnessFactor)
            u.vec3("emission", m.emissiveFactor)
            u.int1("unlit", int(it.unlit))
            if with_ids:
                u.vec3("index_color", index_color(it.index + 1))
            if m.baseColorTexture is not None:
                GL.glActiveTexture(GL.GL_TEXTURE0)
                m.baseColorTexture._bind()
            for unit, tex in ((ROUGHNESS_UNIT, m.metallicRoughnessTexture), (NORMAL_UNIT, m.normalTexture)):
                if tex is not None:
                    GL.glActiveTexture(GL.GL_TEXTURE0 + unit)
                    tex._bind()
            self._draw(prim)
        GL.glUseProgram(0)
        GL.glActiveTexture(GL.GL_TEXTURE0)
        if self.msaa:
            GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, r._main_fb_ms)
            GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, r._main_fb)
            GL.glBlitFramebuffer(0, 0, W, H, 0, 0, W, H, GL.GL_COLOR_BUFFER_BIT, GL.GL_NEAREST)
            GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, r._main_fb)
        else:
            GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._fbo[0])
            GL.glReadBuffer(GL.GL_COLOR_ATTACHMENT0)
        buf = self._read_pixels(W, H, GL.GL_BGRA, GL.GL_UNSIGNED_INT_8_8_8_8_REV, np.uint32)
        return np.ascontiguousarray(buf.view(np.uint8).reshape(H, W, 4)[::-1, :, 2::-1])     # BGRA -> RGB

    def _read_pixels(self, w: int, h: int, fmt, typ, dtype) -> np.ndarray:
        """(h, w) array (GL row order: bottom row first) of one value per pixel from the bound read
        framebuffer, read straight into numpy (BGRA / UNSIGNED_INT_8_8_8_8_REV is llvmpipe's native
        colour layout: about 8x faster than RGBA / UNSIGNED_BYTE)."""
        GL = self._gl
        out = np.empty((h, w), dtype=dtype)
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
        GL.glReadPixels(0, 0, w, h, fmt, typ, array=out)
        return out
