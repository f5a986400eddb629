"""Fast rasterised frames (RGB + exact geometry) with pyrender's OpenGL offscreen context.

    r = PyrenderRenderer(camera)                # options: see the class
    frame = r.render(scene, view)               # FrameImages
    r.close()

A pyrender scene (meshes, materials, lights) is built once per :class:`Scene`; per frame only the
camera moves. One OffscreenRenderer (one GL context) per instance, freed by ``close()``: several
EGL contexts alive in one process break EGL (eglMakeCurrent fails).

Passes per frame (timings keys)
-------------------------------
* ``rgb``: the colour pass (see "Colour"), single-sample by default. Without MSAA it also writes
  every fragment's object index + 1, as an exact 24-bit colour, to a second colour attachment
  and its depth to the depth buffer: the geometry of the frame costs no pass of its own.
* ``seg``: ``object_index`` and ``depth_mm`` read back from that pass (with ``msaa=True`` or
  ``rgb=False``: from a separate single-sample pass, pyrender's segmentation shader, into this
  module's framebuffer). Single-sample, no blending, no dithering: every pixel is evaluated at its
  centre (OpenCV: pixel (u, v) = (column, row) has its centre at integer coordinates) and is
  entirely one object or the background; the depth is that fragment's. pyrender's own
  ``RenderFlags.SEG`` path renders into its 4x multisampled framebuffer and linearises depth in
  float32; it is not used.
* ``masks``: every target alone (``full_masks``). Its crop (its convex hull's vertices projected
  with K, 1 px margin, clipped to the image; the whole image when it reaches behind the near
  plane; none when its box misses the view frustum) is packed into an atlas, and every target
  is drawn once, with the frame's projection, into a full-size viewport placed at an integer
  offset so that its crop lands on its tile, scissored to the tile; one read-back. Window
  coordinates are the full frame's plus integers, so coverage is the full frame's: the mask equals
  the target's silhouette rendered alone (tested), and it contains the target's visible pixels
  (measured: 0 exceptions in 1.0 M visible pixels of 15 IC-BIN frames; they are added anyway so
  that mask_visib is always within mask).
* ``scene``: building the pyrender scene (first frame of a scene) and the per-frame set-up.

Geometry conventions (verified by ``tests/test_render_pyrender.py``)
--------------------------------------------------------------------
* Pose: OpenGL cameras look down -z with y up, so the pyrender camera pose is
  inverse(T_w2c) @ diag(1, -1, -1, 1) and the view matrix diag(1, -1, -1, 1) @ T_w2c.
* Principal point: the projection is pyrender's ``IntrinsicsCamera`` one, whose cx, cy are in
  OpenGL's pixel-corner convention (pixel i spans [i, i + 1) in window coordinates): it is built
  with (cx + 0.5, cy + 0.5). The tests check depth on tilted planes and box silhouettes against
  rays through the OpenCV pixel centres with a fractional, off-centre principal point and
  fx != fy; without the +0.5 they fail by up to a millimetre and dozens of pixels.
* Exactness is that of the rasteriser: llvmpipe snaps vertices to 1/256 px, so a pixel whose
  centre lies within ~0.004 px of a silhouette edge can go either way.
* Depth: the raw 24-bit depth integers, linearised in float64: z = 2 f n / (f + n - ndc (f - n)).
  znear / zfar are chosen per frame: znear = 0.95 x the nearest point of any object's bounding
  box inside the view frustum (exact: box corners inside, box edges through the frustum's side
  planes, frustum edges through the box), at least ``znear_min_mm``; zfar just beyond the
  farthest box corner. Measured against exact planes at 650-3600 mm: max error 6e-4 mm, relative
  3e-7 (a fixed 10 mm znear: 4e-3 mm at 1 m, relative 3e-5 at 3.6 m). ``last_clip_mm`` holds the
  frame's (znear, zfar).
* Back faces: skipped (culled) for meshes that are closed and wound outwards (watertight after
  merging duplicate vertices, consistent winding, positive volume), drawn for every other mesh so
  that an open or inside-out model still shows its first surface (``double_sided``).

Colour
------
pyrender's scene objects carry it (``MetallicRoughnessMaterial``, ``PointLight``, ``SpotLight``,
``DirectionalLight``, texture uploads); the shading program is this module's ``_PBR_FS``, which
implements pyrender's metallic-roughness BRDF compactly (pyrender's mesh.frag costs about 4x as
much per pixel on llvmpipe). Materials: ``base_color`` sRGB -> linear; ``use_vertex_colors``: the
PLY's colours (sRGB -> linear) as base colour; ``texture``: :func:`datagen.textures.make_texture`
at u = x_world / texture_mm, v = y_world / texture_mm (UVs generated per object in its pose when
the scene is built; image row 0 at v = 1, repeated, mipmapped); ``roughness``, ``metallic``;
``emission`` (sRGB -> linear) x ``emission_strength`` added as radiance; ``specular`` has no
counterpart (dielectric F0 = 0.04). Output: the exact sRGB curve, clipped (Blender's "Standard"
view transform), background = ``Scene.background`` (linear) encoded the same way.

Lights, Blender's watts -> pyrender (distances in mm, hence the 1e6 mm^2/m^2). Both conversions
were checked against Cycles (bpy 5.0.1, a diffuse plane 2 m below a 100 W light: measured
radiance 0.316 for the point light, 1.257 for a 0.2 m area light; predicted 0.317 and 1.267).
* ``point``: radiant intensity P / (4 pi) W/sr: pyrender ``PointLight`` intensity P / (4 pi) x 1e6.
* ``area`` (square, facing down): a Lambertian emitter, on-axis intensity P / pi W/sr. With
  ``shadows=True`` (default) it is one shadow-mapped ``DirectionalLight`` straight down of
  irradiance (P / pi) / h^2 (h: panel height above the world origin, m); the shadow map
  (``shadow_map_px``^2, orthographic over the dynamic objects' region + 25 %, back faces of
  closed meshes, 2x2 PCF) is made once per scene. With ``shadows=False``:
  ``area_light_grid``^2 ``SpotLight``s at the panel's cell centres, intensity P / (pi n^2) x 1e6,
  falling off as cos^2 (inner cone 0, outer 90 degrees) instead of cos. At most 4 point, 8 spot
  and 2 directional lights are used (the first ones).
* Ambient (no global illumination in a rasteriser): ``Scene.background`` (a uniform sky) plus
  ``ambient`` x the direct irradiance at the world origin / pi, a stand-in for indirect light.
* ``exposure`` multiplies all light (lights, ambient, emission, background); 1 = Cycles' scale.

Caching and memory: meshes of model files are cached across scenes as pyrender meshes (key: path,
size, mtime, vertex colours; at most ``mesh_cache``, least recently used evicted); all instances of
a model share one GL upload and get their own material at draw time. Procedural and textured
meshes, materials, textures and lights belong to the pyrender scene of one :class:`Scene`, rebuilt
when the scene or anything in it (objects, poses, materials, lights, background) changes; GL
buffers of meshes and textures the new scene does not use are freed on its first frame, so memory
stays flat over many scenes.

Platform: ``platform="egl"`` (default, with ``EGL_PLATFORM=surfaceless``) or ``"osmesa"``
(fallback for machines without EGL). Without the option ``PYOPENGL_PLATFORM`` decides (set to egl
when unset, before pyrender is imported); the platform in use is the ``platform`` attribute.
OSMesa needs libOSMesa (Debian: libosmesa6) and PyOpenGL >= 3.1.10, while pyrender pins 3.1.0
(whose OSMesa binding fails): ``./dev.sh setup`` installs 3.1.10 on its own into
``.venv/gl-osmesa`` (:data:`OSMESA_PYOPENGL_DIR`), which :func:`select_platform` puts first on
``sys.path`` when osmesa is chosen, so the EGL path keeps pyrender's pin. Both give the same
bytes (measured: identical depth, instance ids and RGB on IC-BIN frames).
"""
from __future__ import annotations

import ctypes
import os
import sys
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datagen.renderer import FrameImages
from datagen.scene import CameraView, Light, Material, Scene, SceneObject
from datagen.textures import make_texture
from dltpose.bop.camera import CameraIntrinsics
from dltpose.bop.models import load_model
from dltpose.bop.ply import Mesh

PLATFORMS = ("egl", "osmesa")
OSMESA_PYOPENGL_DIR = Path(sys.prefix) / "gl-osmesa"     # PyOpenGL >= 3.1.10 for OSMesa, see above
OSMESA_MIN_PYOPENGL = (3, 1, 10)
GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])      # OpenCV camera frame -> OpenGL camera frame
MM2_PER_M2 = 1e6
ATLAS_MAX_HEIGHT = 4096
MAX_POINT, MAX_SPOT, MAX_DIR = 4, 8, 2

# The colour pass's program: pyrender's metallic-roughness BRDF (``compute_brdf`` of its
# mesh.frag: Schlick Fresnel with F0 = 0.04 for dielectrics, Smith-Schlick G with
# k = (r + 1)^2 / 8, GGX D with alpha = r^2, diffuse (1 - F) c_diff / pi, roughness clamped to
# [0.04, 1]) and its light models (point: I / d^2; spot: I (clamp(cos * scale + offset))^2 / d^2;
# directional: E), written compactly: pyrender's own shader (struct arrays, generic paths) costs
# about 4x as much per pixel on llvmpipe (a full 640x480 plane: 68 ms against 18 ms). Differences
# on purpose: the normal faces the viewer on back faces, vertex colours are the base colour (not a
# multiplier of the shaded colour), emission is added as given (pyrender adds its factor squared)
# and the output is encoded with the exact sRGB curve (pyrender: a 2.2 gamma).
_PBR_VS = """#version 330 core
layout(location = 0) in vec3 position;
layout(location = 1) in vec3 normal;
layout(location = INST_M_LOC) in mat4 inst_m;       // pyrender's (identity) instance matrix
#ifdef UV_LOC
layout(location = UV_LOC) in vec2 texcoord_0;
out vec2 uv;
#endif
#ifdef COLOR_LOC
layout(location = COLOR_LOC) in vec4 color_0;
out vec3 vcolor;
#endif
uniform mat4 M;
uniform mat4 V;
uniform mat4 P;
uniform mat3 N;
out vec3 frag_position;
out vec3 frag_normal;
void main() {
    frag_position = (M * vec4(position, 1.0)).xyz;
    frag_normal = N * normal;
#ifdef UV_LOC
    uv = texcoord_0;
#endif
#ifdef COLOR_LOC
    vcolor = color_0.rgb;
#endif
    mat4 light_matrix = P * V;          // as pyrender's segmentation.vert: the same clip coordinates
    gl_Position = light_matrix * M * inst_m * vec4(position, 1.0);
}
"""

_PBR_FS = """#version 330 core
in vec3 frag_position;
in vec3 frag_normal;
#ifdef UV_LOC
in vec2 uv;
uniform sampler2D base_texture;
#endif
#ifdef COLOR_LOC
in vec3 vcolor;
#endif
uniform vec3 cam_pos;
uniform vec3 ambient;
uniform vec4 base_color;
uniform float metallic;
uniform float roughness;
uniform vec3 emission;
uniform vec3 point_pos[MAX_POINT];
uniform vec3 point_rad[MAX_POINT];
uniform vec3 spot_pos[MAX_SPOT];
uniform vec3 spot_dir[MAX_SPOT];
uniform vec3 spot_rad[MAX_SPOT];
uniform vec2 spot_cone[MAX_SPOT];
uniform vec3 dir_dir[MAX_DIR];
uniform vec3 dir_rad[MAX_DIR];
#ifdef SHADOWS
uniform sampler2DShadow shadow0;
uniform sampler2DShadow shadow1;
uniform mat4 shadow_matrix[MAX_DIR];
uniform float shadow_bias[MAX_DIR];
uniform int n_shadow;
#endif
uniform vec3 index_color;
layout(location = 0) out vec4 frag_color;
layout(location = 1) out vec4 frag_index;         // the seg pass's colour, for the fused pass
const float PI = 3.141592653589793;

vec3 srgb_to_linear(vec3 c) {
    return mix(c / 12.92, pow((c + 0.055) / 1.055, vec3(2.4)), step(vec3(0.04045), c));
}
vec3 linear_to_srgb(vec3 c) {
    c = clamp(c, 0.0, 1.0);
    return mix(12.92 * c, 1.055 * pow(c, vec3(1.0 / 2.4)) - 0.055, step(vec3(0.0031308), c));
}
vec3 brdf(vec3 n, vec3 v, vec3 l, float nv, float k, float a2, vec3 f0, vec3 c_diff) {
    vec3 h = normalize(l + v);
    float nl = clamp(dot(n, l), 0.001, 1.0);
    float nh = clamp(dot(n, h), 0.0, 1.0);
    float vh = clamp(dot(v, h), 0.0, 1.0);
    float t = 1.0 - vh;
    float t2 = t * t;
    vec3 F = f0 + (1.0 - f0) * (t2 * t2 * t);
    float G = nv / (nv * (1.0 - k) + k) * nl / (nl * (1.0 - k) + k);
    float d = nh * nh * (a2 - 1.0) + 1.0;
    float D = a2 / (PI * d * d);
    return nl * ((1.0 - F) * c_diff / PI + F * (G * D / (4.0 * nl * nv + 0.001)));
}
#ifdef SHADOWS
float shadow(sampler2DShadow map, mat4 m, float bias) {
    vec3 c = (m * vec4(frag_position, 1.0)).xyz * 0.5 + 0.5;       // orthographic: w = 1
    if (any(lessThan(c, vec3(0.0))) || any(greaterThan(c, vec3(1.0)))) return 0.0;
    return 1.0 - texture(map, vec3(c.xy, c.z - bias));            // 2x2 PCF by the sampler
}
#endif
void main() {
    vec3 base = base_color.rgb;
#ifdef UV_LOC
    base *= srgb_to_linear(texture(base_texture, uv).rgb);
#endif
#ifdef COLOR_LOC
    base *= vcolor;
#endif
    float r = clamp(roughness, 0.04, 1.0);
    float m = clamp(metallic, 0.0, 1.0);
    float a = r * r;
    float a2 = a * a;
    float k = (r + 1.0) * (r + 1.0) / 8.0;
    vec3 c_diff = base * (1.0 - 0.04) * (1.0 - m);
    vec3 f0 = mix(vec3(0.04), base, m);
    vec3 n = normalize(frag_normal);
    vec3 v = normalize(cam_pos - frag_position);
    if (!gl_FrontFacing) n = -n;
    float nv = clamp(abs(dot(n, v)), 0.001, 1.0);
    vec3 color = base * ambient + emission;
    for (int i = 0; i < N_POINT; i++) {
        vec3 d = point_pos[i] - frag_position;
        float d2 = dot(d, d);
        color += brdf(n, v, d * inversesqrt(d2), nv, k, a2, f0, c_diff) * point_rad[i] / d2;
    }
    for (int i = 0; i < N_SPOT; i++) {
        vec3 d = spot_pos[i] - frag_position;
        float d2 = dot(d, d);
        vec3 l = d * inversesqrt(d2);
        float att = clamp(clamp(dot(spot_dir[i], -l), 0.0, 1.0) * spot_cone[i].x + spot_cone[i].y, 0.0, 1.0);
        color += brdf(n, v, l, nv, k, a2, f0, c_diff) * spot_rad[i] * (att * att / d2);
    }
    for (int i = 0; i < N_DIR; i++) {
        vec3 l = -dir_dir[i];
        float lit = 1.0;
#ifdef SHADOWS
        if (i == 0 && n_shadow > 0) lit = 1.0 - shadow(shadow0, shadow_matrix[0], shadow_bias[0]);
        if (i == 1 && n_shadow > 1) lit = 1.0 - shadow(shadow1, shadow_matrix[1], shadow_bias[1]);
#endif
        color += brdf(n, v, l, nv, k, a2, f0, c_diff) * dir_rad[i] * lit;
    }
    frag_color = vec4(linear_to_srgb(color), 1.0);
    frag_index = vec4(index_color, 1.0);
}
"""

_BOX_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1])


# --- small helpers ------------------------------------------------------------------------------

def srgb_to_linear(c) -> np.ndarray:
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c) -> np.ndarray:
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)


def gl_projection(fx: float, fy: float, cx_gl: float, cy_gl: float, width: int, height: int,
                  znear: float, zfar: float) -> np.ndarray:
    """pyrender's ``IntrinsicsCamera`` projection (principal point in OpenGL's pixel-corner
    convention, measured from the top-left corner) for a viewport of ``width`` x ``height``."""
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * fx / width
    P[1, 1] = 2.0 * fy / height
    P[0, 2] = 1.0 - 2.0 * cx_gl / width
    P[1, 2] = 2.0 * cy_gl / height - 1.0
    P[2, 2] = (zfar + znear) / (znear - zfar)
    P[2, 3] = 2.0 * zfar * znear / (znear - zfar)
    P[3, 2] = -1.0
    return P


def camera_pose_gl(view: CameraView) -> np.ndarray:
    """pyrender (OpenGL) camera-to-world pose of an OpenCV view: inverse(T_w2c) @ diag(1, -1, -1, 1)."""
    return np.linalg.inv(view.T_w2c) @ GL_FROM_CV


def _box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(..., 8, 3) corners of boxes (..., 3); corner i takes hi on axis k where bit k of i is set."""
    bits = (np.arange(8)[:, None] >> np.arange(3)[None, :]) & 1          # (8, 3)
    return np.where(bits.astype(bool), hi[..., None, :], lo[..., None, :])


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


def _hull_points(vertices: np.ndarray) -> np.ndarray:
    """The vertices of the convex hull (their projection bounds the silhouette), or the bounding
    box corners for degenerate (flat) point sets."""
    V = np.asarray(vertices, dtype=np.float64)
    try:
        from scipy.spatial import ConvexHull
        return V[ConvexHull(V).vertices]
    except Exception:                              # flat or tiny: the box corners bound it too
        return _box_corners(V.min(0), V.max(0))


# --- pyrender-side data ----------------------------------------------------------------------------

@dataclass
class _Geometry:
    """One uploaded mesh: a pyrender Mesh with one primitive, its model-frame AABB and hull."""
    pmesh: object
    prim: object
    lo: np.ndarray
    hi: np.ndarray
    hull: np.ndarray
    closed: bool            # watertight, consistently wound outwards: back faces may be culled


@dataclass
class _Item:
    """One scene object as drawn: its node, geometry, material and pose (model -> world, mm)."""
    index: int              # into scene.objects
    node: object
    geo: _Geometry
    material: object
    pose: np.ndarray
    normal_matrix: np.ndarray


@dataclass
class _Built:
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


class _Uniforms:
    """A shader program (GL id) with its uniform locations cached (pyrender's ``set_uniform``
    looks each one up on every call)."""

    def __init__(self, GL, program_id: int):
        self.GL, self.pid, self.loc = GL, int(program_id), {}

    def bind(self) -> None:
        self.GL.glUseProgram(self.pid)

    def _l(self, name: str) -> int:
        loc = self.loc.get(name)
        if loc is None:
            loc = self.loc[name] = int(self.GL.glGetUniformLocation(self.pid, name))
        return loc

    def mat4(self, name: str, M: np.ndarray) -> None:
        self.GL.glUniformMatrix4fv(self._l(name), 1, self.GL.GL_TRUE, np.ascontiguousarray(M, dtype=np.float32))

    def mat3(self, name: str, M: np.ndarray) -> None:
        self.GL.glUniformMatrix3fv(self._l(name), 1, self.GL.GL_TRUE, np.ascontiguousarray(M, dtype=np.float32))

    def vec3(self, name: str, v) -> None:
        self.GL.glUniform3f(self._l(name), float(v[0]), float(v[1]), float(v[2]))

    def vec4(self, name: str, v) -> None:
        self.GL.glUniform4f(self._l(name), float(v[0]), float(v[1]), float(v[2]), float(v[3]))

    def vec3s(self, name: str, a: np.ndarray) -> None:
        if len(a):
            self.GL.glUniform3fv(self._l(name), len(a), np.ascontiguousarray(a, dtype=np.float32))

    def vec2s(self, name: str, a: np.ndarray) -> None:
        if len(a):
            self.GL.glUniform2fv(self._l(name), len(a), np.ascontiguousarray(a, dtype=np.float32))

    def float1(self, name: str, x: float) -> None:
        self.GL.glUniform1f(self._l(name), float(x))

    def int1(self, name: str, x: int) -> None:
        self.GL.glUniform1i(self._l(name), int(x))


def _compile_program(GL, vs: str, fs: str, defines: dict) -> int:
    """Compile and link a vertex + fragment program with ``#define``s after the version line."""
    head = "".join(f"#define {k} {v}\n" for k, v in defines.items())

    def text(log) -> str:            # PyOpenGL returns the info logs as bytes or str
        return log.decode(errors="replace") if isinstance(log, bytes) else str(log)

    def shader(src: str, kind) -> int:
        version, body = src.split("\n", 1)
        sid = GL.glCreateShader(kind)
        GL.glShaderSource(sid, version + "\n" + head + body)
        GL.glCompileShader(sid)
        if not GL.glGetShaderiv(sid, GL.GL_COMPILE_STATUS):
            raise RuntimeError(f"shader compilation failed: {text(GL.glGetShaderInfoLog(sid))}")
        return sid

    v, f = shader(vs, GL.GL_VERTEX_SHADER), shader(fs, GL.GL_FRAGMENT_SHADER)
    pid = GL.glCreateProgram()
    GL.glAttachShader(pid, v)
    GL.glAttachShader(pid, f)
    GL.glLinkProgram(pid)
    GL.glDeleteShader(v)
    GL.glDeleteShader(f)
    if not GL.glGetProgramiv(pid, GL.GL_LINK_STATUS):
        raise RuntimeError(f"shader link failed: {text(GL.glGetProgramInfoLog(pid))}")
    return pid


class PyrenderRenderer:
    """Rasterised RGB + exact geometry for one camera (see the module docstring).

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
        self._cache: OrderedDict = OrderedDict()         # model key -> _Geometry
        self._built: _Built | None = None
        self._fbo = None
        self._fbo_size = (0, 0)
        self._programs: dict = {}                        # (pass, layout...) -> _Uniforms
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
        in_view, znear, zfar = self._clip_planes(T_m2c, built.lo, built.hi)
        self.last_clip_mm = (znear, zfar)
        V = GL_FROM_CV @ T_w2c
        P = gl_projection(self.fx, self.fy, self.cx + 0.5, self.cy + 0.5, self.W, self.H, znear, zfar)
        cam = built.camera_node.camera
        cam.znear, cam.zfar = znear, zfar
        built.pscene.set_pose(built.camera_node, camera_pose_gl(view))
        visible = [it for it, ok in zip(built.items, in_view) if ok]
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
            object_index, depth = self._read_ids(self._gl.GL_COLOR_ATTACHMENT1, znear, zfar)
        else:
            object_index, depth = self._seg_pass(visible, V, P, znear, zfar)
        t["seg"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        in_view_by_item = {id(it): ok for it, ok in zip(built.items, in_view)}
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

    @staticmethod
    def _signature(scene: Scene) -> tuple:
        objs = scene.objects
        poses = np.stack([np.asarray(o.pose, dtype=np.float64) for o in objs]).tobytes() if objs else b""
        return (id(scene), tuple(id(o) for o in objs), tuple(o.role for o in objs),
                tuple(o.material for o in objs), tuple(str(o.mesh_path) for o in objs),
                tuple(id(o.mesh) for o in objs), poses, tuple(scene.lights),
                tuple(float(c) for c in scene.background))

    def _scene(self, scene: Scene) -> _Built:
        sig = self._signature(scene)
        if self._built is not None and self._built.signature == sig:
            return self._built
        self._built = None                              # drop the old pyrender scene first
        self._built = self._build(scene, sig)
        return self._built

    def _build(self, scene: Scene, sig: tuple) -> _Built:
        pr = self._pr
        ex = self.exposure
        bg = np.clip(np.asarray(scene.background, dtype=np.float64) * ex, 0, None)
        clear = tuple(float(c) for c in linear_to_srgb(bg))
        ambient = bg + self.ambient * ex * self._direct_irradiance(scene.lights) / np.pi
        ps = pr.Scene(bg_color=(*clear, 1.0), ambient_light=ambient)
        materials: dict = {}
        local_geo: dict = {}
        items = []
        for i, obj in enumerate(scene.objects):
            mat = obj.material
            textured = mat.texture is not None
            if textured:
                geo = self._make_geometry(self._mesh_of(obj), False, obj.pose, mat.texture_mm)
            elif obj.mesh_path is not None:
                geo = self._cached_model(Path(obj.mesh_path), mat.use_vertex_colors)
            else:
                key = (id(obj.mesh), bool(mat.use_vertex_colors))
                if key not in local_geo:
                    local_geo[key] = self._make_geometry(obj.mesh, mat.use_vertex_colors)
                geo = local_geo[key]
            has_vc = geo.prim.color_0 is not None
            mkey = (mat, has_vc)
            if mkey not in materials:
                materials[mkey] = self._make_material(mat, has_vc)
            pm = materials[mkey]
            if textured:
                geo.prim.material = pm
            pose = np.asarray(obj.pose, dtype=np.float64)
            node = ps.add(geo.pmesh, pose=pose, name=f"obj_{i}")
            items.append(_Item(i, node, geo, pm, pose, np.linalg.inv(pose[:3, :3]).T))
        light_nodes = self._add_lights(ps, scene.lights)
        cam = pr.IntrinsicsCamera(self.fx, self.fy, self.cx + 0.5, self.cy + 0.5, znear=self.znear_min_mm,
                                  zfar=10000.0)
        cam_node = ps.add(cam, pose=np.eye(4))
        ps.main_camera_node = cam_node
        lo = np.array([it.geo.lo for it in items]).reshape(-1, 3)
        hi = np.array([it.geo.hi for it in items]).reshape(-1, 3)
        targets = [it for it, o in zip(items, scene.objects) if o.role == "target"]
        shadow_nodes = [n for n in light_nodes if isinstance(n.light, self._pr.DirectionalLight)][:MAX_DIR]
        for n in shadow_nodes:
            if self.shadows:
                n.light._generate_shadow_texture(size=self.shadow_map_px)
        poses = np.stack([it.pose for it in items]) if items else np.zeros((0, 4, 4))
        world = np.einsum("nij,nkj->nki", poses[:, :3, :3], _box_corners(lo, hi)) + poses[:, None, :3, 3]
        dynamic = np.array([o.dynamic for o in scene.objects], dtype=bool)
        return _Built(sig, ps, items, targets, cam_node, clear, lo, hi, self._light_uniforms(ps, light_nodes),
                      shadow_nodes, world, dynamic)

    @staticmethod
    def _light_uniforms(ps, nodes: list) -> dict:
        """The pyrender scene's lights as the colour program's uniform arrays (radiance terms are
        colour x intensity; pyrender's spot cone: scale, offset of the cosine)."""
        def rows(a, n=3):
            return np.asarray(a, dtype=np.float64).reshape(-1, n)
        import pyrender as pr
        pts = [n for n in nodes if isinstance(n.light, pr.PointLight)][:MAX_POINT]
        spots = [n for n in nodes if isinstance(n.light, pr.SpotLight)][:MAX_SPOT]
        dirs = [n for n in nodes if isinstance(n.light, pr.DirectionalLight)][:MAX_DIR]
        cones = []
        for n in spots:
            las = 1.0 / max(0.001, np.cos(n.light.innerConeAngle) - np.cos(n.light.outerConeAngle))
            cones.append((las, -np.cos(n.light.outerConeAngle) * las))
        return {
            "ambient": np.asarray(ps.ambient_light, dtype=np.float64),
            "point_pos": rows([ps.get_pose(n)[:3, 3] for n in pts]),
            "point_rad": rows([n.light.color * n.light.intensity for n in pts]),
            "spot_pos": rows([ps.get_pose(n)[:3, 3] for n in spots]),
            "spot_dir": rows([-ps.get_pose(n)[:3, 2] for n in spots]),
            "spot_rad": rows([n.light.color * n.light.intensity for n in spots]),
            "spot_cone": rows(cones, 2),
            "dir_dir": rows([-ps.get_pose(n)[:3, 2] for n in dirs]),
            "dir_rad": rows([n.light.color * n.light.intensity for n in dirs]),
        }

    @staticmethod
    def _mesh_of(obj: SceneObject) -> Mesh:
        if obj.mesh is not None:
            return obj.mesh
        if obj.mesh_path is None:
            raise ValueError(f"object {obj.name!r} has neither mesh nor mesh_path")
        return load_model(obj.mesh_path)

    def _cached_model(self, path: Path, vertex_colors: bool) -> _Geometry:
        st = path.stat()
        key = (str(path.resolve()), st.st_size, st.st_mtime_ns, bool(vertex_colors))
        geo = self._cache.get(key)
        if geo is not None:
            self._cache.move_to_end(key)
            return geo
        geo = self._make_geometry(load_model(path), vertex_colors)
        if self.mesh_cache > 0:
            self._cache[key] = geo
            while len(self._cache) > self.mesh_cache:
                self._cache.popitem(last=False)      # its GL buffers go when no scene uses it
        return geo

    def _make_geometry(self, mesh: Mesh, vertex_colors: bool, pose: np.ndarray | None = None,
                       texture_mm: float | None = None) -> _Geometry:
        """A pyrender mesh for ``mesh``: the PLY's normals when it has them (else normals smooth
        within ``crease_deg``), vertex colours (sRGB -> linear RGBA) when asked for and present,
        and for textured objects UVs = world xy / texture_mm with the object at ``pose``."""
        pr = self._pr
        V = np.asarray(mesh.vertices, dtype=np.float64)
        F = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
        closed = self._cull_back_faces(V, F)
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
        uv = None
        if texture_mm is not None:
            T = np.asarray(pose, dtype=np.float64)
            w = V @ T[:3, :3].T + T[:3, 3]
            uv = (w[:, :2] / float(texture_mm)).astype(np.float32)
        prim = pr.Primitive(positions=V.astype(np.float32), normals=N.astype(np.float32),
                            indices=F.astype(np.uint32), color_0=col, texcoord_0=uv,
                            material=pr.MetallicRoughnessMaterial(), mode=pr.constants.GLTF.TRIANGLES)
        pmesh = pr.Mesh([prim])
        return _Geometry(pmesh, prim, V.min(0), V.max(0), _hull_points(V), closed)

    def _cull_back_faces(self, V: np.ndarray, F: np.ndarray) -> bool:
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

    def _make_material(self, mat: Material, has_vertex_colors: bool):
        pr = self._pr
        tex = None
        if mat.texture is not None:
            img = make_texture(mat.texture)
            rgba = np.concatenate([img, np.full(img.shape[:2] + (1,), 255, np.uint8)], axis=2)
            G = pr.constants.GLTF
            tex = pr.Texture(source=rgba, source_channels="RGBA",
                             sampler=pr.Sampler(magFilter=G.LINEAR, minFilter=G.LINEAR_MIPMAP_LINEAR,
                                                wrapS=G.REPEAT, wrapT=G.REPEAT))
        base = np.ones(4)
        if tex is None and not has_vertex_colors:
            base[:3] = srgb_to_linear(mat.base_color)
        emissive = np.zeros(3)
        if mat.emission is not None and mat.emission_strength > 0:
            # radiance, added as it is by _PBR_FS (pyrender's own mesh.frag would add its square)
            emissive = np.clip(srgb_to_linear(mat.emission) * mat.emission_strength * self.exposure, 0, None)
        return pr.MetallicRoughnessMaterial(
            baseColorFactor=base, metallicFactor=float(np.clip(mat.metallic, 0, 1)),
            roughnessFactor=float(np.clip(mat.roughness, 0, 1)), baseColorTexture=tex,
            emissiveFactor=emissive, doubleSided=True, alphaMode="OPAQUE")

    @staticmethod
    def _direct_irradiance(lights) -> float:
        """Irradiance (W/m^2, grey) on a horizontal surface at the world origin from ``lights``."""
        e = 0.0
        for lt in lights:
            p = np.asarray(lt.position_mm, dtype=np.float64) / 1000.0
            d2 = max(float(p @ p), 1e-6)
            cos = max(p[2] / np.sqrt(d2), 0.0)
            power = lt.power_w * float(np.mean(lt.color))
            i0 = power / (4 * np.pi) if lt.kind == "point" else power / np.pi * cos
            e += i0 * cos / d2
        return e

    def _add_lights(self, ps, lights: list[Light]) -> list:
        """Add the scene's lights to the pyrender scene; returns their nodes in order."""
        pr = self._pr
        ex = self.exposure
        nodes = []
        for lt in lights:
            color = np.asarray(lt.color, dtype=np.float64)
            pos = np.asarray(lt.position_mm, dtype=np.float64)
            if lt.kind == "point":
                pose = np.eye(4)
                pose[:3, 3] = pos
                nodes.append(ps.add(pr.PointLight(color=color, intensity=lt.power_w / (4 * np.pi) * MM2_PER_M2 * ex),
                                    pose=pose))
            elif lt.kind == "area":
                if self.shadows:
                    d_m = max(pos[2] / 1000.0, 1e-3)
                    nodes.append(ps.add(pr.DirectionalLight(color=color, intensity=lt.power_w / np.pi / d_m ** 2 * ex),
                                        pose=np.eye(4)))
                    continue
                n = self.area_light_grid
                offs = (np.arange(n) + 0.5) / n - 0.5
                for ox in offs:
                    for oy in offs:
                        pose = np.eye(4)                      # a spot light shines down its -z
                        pose[:3, 3] = pos + np.array([ox, oy, 0.0]) * float(lt.size_mm)
                        spot = pr.SpotLight(color=color, intensity=lt.power_w / np.pi / n ** 2 * MM2_PER_M2 * ex,
                                            innerConeAngle=0.0, outerConeAngle=np.pi / 2)
                        nodes.append(ps.add(spot, pose=pose))
            else:
                raise ValueError(f"unknown light kind {lt.kind!r} (point, area)")
        return nodes

    # --- per frame: clipping planes -------------------------------------------------------------

    def _clip_planes(self, T_m2c: np.ndarray, lo: np.ndarray, hi: np.ndarray):
        """Which objects' boxes meet the view frustum (1 px beyond the outer pixel centres), and
        znear / zfar from them: the nearest point of any box inside the frustum (exact: box
        corners inside, box edges through the frustum's side planes, frustum edges through the
        box), the farthest box corner."""
        n_obj = len(T_m2c)
        if n_obj == 0:
            return np.zeros(0, bool), self.znear_mm or self.znear_min_mm, 10000.0
        a0, a1 = (-1.0 - self.cx) / self.fx, (self.W - self.cx) / self.fx
        b0, b1 = (-1.0 - self.cy) / self.fy, (self.H - self.cy) / self.fy
        planes = np.array([[1, 0, -a0], [-1, 0, a1], [0, 1, -b0], [0, -1, b1]], dtype=np.float64)
        rays = np.array([[a0, b0, 1], [a1, b0, 1], [a1, b1, 1], [a0, b1, 1]], dtype=np.float64)
        R, t = T_m2c[:, :3, :3], T_m2c[:, :3, 3]
        corners = _box_corners(lo, hi)                                   # (N, 8, 3) model
        cc = np.einsum("nij,nkj->nki", R, corners) + t[:, None, :]       # camera
        scale = 1e-9 * (np.abs(cc).max(axis=(1, 2)) + 1.0)[:, None, None]
        s = cc @ planes.T                                                # (N, 8, 4)
        inside = (s >= -scale).all(-1) & (cc[..., 2] > 0)
        z_corner = np.where(inside, cc[..., 2], np.inf).min(1)
        P, Q = cc[:, _BOX_EDGES[:, 0]], cc[:, _BOX_EDGES[:, 1]]          # (N, 12, 3)
        sp, sq = P @ planes.T, Q @ planes.T                              # (N, 12, 4)
        cross = sp * sq < 0
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = np.where(cross, sp / np.where(cross, sp - sq, 1.0), 0.0)
        X = P[:, :, None, :] + tt[..., None] * (Q - P)[:, :, None, :]    # (N, 12, 4, 3)
        ok = cross & ((X @ planes.T) >= -scale[..., None]).all(-1) & (X[..., 2] > 0)
        z_edge = np.where(ok, X[..., 2], np.inf).min(axis=(1, 2))
        o = -np.einsum("nji,nj->ni", R, t)                               # camera centre, model frame
        d = np.einsum("nji,kj->nki", R, rays)                            # (N, 4, 3) ray directions
        d = np.where(d == 0, 1e-30, d)
        t1 = (lo[:, None, :] - o[:, None, :]) / d
        t2 = (hi[:, None, :] - o[:, None, :]) / d
        tmin = np.minimum(t1, t2).max(-1)
        tmax = np.maximum(t1, t2).min(-1)
        hit = tmax >= np.maximum(tmin, 0.0)
        z_ray = np.where(hit, np.maximum(tmin, 0.0), np.inf).min(1)      # rays have z = 1: t = z
        zmin = np.minimum(np.minimum(z_corner, z_edge), z_ray)
        vis = np.isfinite(zmin)
        if self.znear_mm is not None:
            znear = self.znear_mm
        else:
            znear = max(self.znear_min_mm, 0.95 * float(zmin[vis].min())) if vis.any() else self.znear_min_mm
        zfar = float(cc[vis][..., 2].max()) * 1.05 + 1.0 if vis.any() else 10000.0
        zfar = max(zfar, znear * 1.5 + 1.0)
        return vis, znear, zfar

    # --- per frame: the passes ------------------------------------------------------------------

    def _ensure_fbo(self, w: int, h: int) -> None:
        """Bind (as draw framebuffer) this module's single-sample RGBA8 + depth24 framebuffer,
        grown to at least w x h."""
        GL = self._gl
        cw, ch = self._fbo_size
        if self._fbo is None or w > cw or h > ch:
            self._delete_fbo()
            w, h = max(w, cw), max(h, ch)
            cb, ib, db = (int(x) for x in GL.glGenRenderbuffers(3))
            for rb, fmt in ((cb, GL.GL_RGBA8), (ib, GL.GL_RGBA8), (db, GL.GL_DEPTH_COMPONENT24)):
                GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, rb)
                GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, fmt, w, h)
            fb = int(GL.glGenFramebuffers(1))
            GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, fb)
            GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0, GL.GL_RENDERBUFFER, cb)
            GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT1, GL.GL_RENDERBUFFER, ib)
            GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, GL.GL_DEPTH_ATTACHMENT, GL.GL_RENDERBUFFER, db)
            status = GL.glCheckFramebufferStatus(GL.GL_FRAMEBUFFER)
            if status != GL.GL_FRAMEBUFFER_COMPLETE:
                raise RuntimeError(f"offscreen framebuffer {w}x{h} incomplete (status {status:#x})")
            self._fbo, self._fbo_size = (fb, cb, ib, db), (w, h)
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, self._fbo[0])
        GL.glDrawBuffers(1, [GL.GL_COLOR_ATTACHMENT0])

    def _delete_fbo(self) -> None:
        if self._fbo is not None:
            GL = self._gl
            GL.glDeleteFramebuffers(1, [self._fbo[0]])
            GL.glDeleteRenderbuffers(3, list(self._fbo[1:]))
            self._fbo, self._fbo_size = None, (0, 0)

    def _draw(self, prim) -> None:
        GL = self._gl
        prim._bind()
        GL.glDrawElementsInstanced(prim.mode, prim.indices.size, GL.GL_UNSIGNED_INT, ctypes.c_void_p(0), 1)
        prim._unbind()

    def _seg_program(self, prim) -> _Uniforms:
        """pyrender's segmentation program for this primitive's vertex layout (cached)."""
        key = ("seg", int(prim.buf_flags))
        u = self._programs.get(key)
        if u is None:
            from pyrender.constants import ProgramFlags
            program = self._r._get_primitive_program(prim, self._pr.RenderFlags.SEG, ProgramFlags.USE_MATERIAL)
            if not program._in_context():
                program._add_to_context()
            u = self._programs[key] = _Uniforms(self._gl, program._program_id)
        return u

    def _pbr_program(self, prim) -> _Uniforms:
        """The colour pass's program (``_PBR_FS``) for this primitive's vertex layout (pyrender's
        attribute order: position 0, normal 1, then tangent, texcoord_0, texcoord_1, color_0)."""
        from pyrender.constants import BufFlags
        bf = int(prim.buf_flags)
        loc, uv_loc, color_loc = 2, None, None
        if bf & BufFlags.TANGENT:
            loc += 1
        if bf & BufFlags.TEXCOORD_0:
            uv_loc, loc = loc, loc + 1
        if bf & BufFlags.TEXCOORD_1:
            loc += 1
        if bf & BufFlags.COLOR_0:
            color_loc, loc = loc, loc + 1
        for flag in (BufFlags.JOINTS_0, BufFlags.WEIGHTS_0):
            if bf & flag:
                loc += 1
        counts = tuple(len(self._built.lights[k]) for k in ("point_rad", "spot_rad", "dir_rad"))
        key = ("pbr", uv_loc, color_loc, loc, self.shadows, counts)
        u = self._programs.get(key)
        if u is None:
            # constant loop bounds (llvmpipe runs loops with uniform bounds about 1.6x slower)
            defines = {"MAX_POINT": MAX_POINT, "MAX_SPOT": MAX_SPOT, "MAX_DIR": MAX_DIR, "INST_M_LOC": loc,
                       "N_POINT": counts[0], "N_SPOT": counts[1], "N_DIR": counts[2]}
            if uv_loc is not None:
                defines["UV_LOC"] = uv_loc
            if color_loc is not None:
                defines["COLOR_LOC"] = color_loc
            if self.shadows:
                defines["SHADOWS"] = 1
            u = self._programs[key] = _Uniforms(self._gl, _compile_program(self._gl, _PBR_VS, _PBR_FS, defines))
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
        """object_index (H, W) int32 and depth_mm (H, W) float32 from one single-sample pass."""
        GL = self._gl
        W, H = self.W, self.H
        self._ensure_fbo(W, H)
        GL.glViewport(0, 0, W, H)
        GL.glDisable(GL.GL_SCISSOR_TEST)
        GL.glClearColor(0.0, 0.0, 0.0, 0.0)
        GL.glClearDepth(1.0)
        GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)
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
            # index + 1 as 24 bits: read back as BGRA / UNSIGNED_INT_8_8_8_8_REV (the fast native
            # readback), a pixel is the uint32 A << 24 | R << 16 | G << 8 | B.
            k = it.index + 1
            u.vec3("color", np.array([(k >> 16) & 255, (k >> 8) & 255, k & 255], dtype=np.float64) / 255.0)
            u.mat4("M", it.pose)
            self._draw(it.geo.prim)
        if current is not None:
            self._gl.glUseProgram(0)
        return self._read_ids(GL.GL_COLOR_ATTACHMENT0, znear, zfar)

    def _read_ids(self, attachment, znear: float, zfar: float):
        """object_index and depth_mm from this module's framebuffer: the 24-bit index colour of
        ``attachment`` and the depth buffer, linearised in float64."""
        GL = self._gl
        W, H = self.W, self.H
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._fbo[0])
        GL.glReadBuffer(attachment)
        buf = self._read_pixels(W, H, GL.GL_BGRA, GL.GL_UNSIGNED_INT_8_8_8_8_REV, np.uint32)
        idx = (buf & 0xFFFFFF)[::-1].astype(np.int32)
        d24 = (self._read_pixels(W, H, GL.GL_DEPTH_COMPONENT, GL.GL_UNSIGNED_INT, np.uint32) >> 8)[::-1]
        depth = np.zeros((H, W), dtype=np.float32)
        fg = idx > 0
        ndc = d24[fg].astype(np.float64) * (2.0 / (2 ** 24 - 1)) - 1.0
        depth[fg] = 2.0 * zfar * znear / (zfar + znear - ndc * (zfar - znear))
        return idx, depth

    def _mask_tiles(self, built: _Built, targets: list, T_m2c: np.ndarray, in_view: dict, znear: float):
        """Per target: its crop (u0, v0, w, h) of the image that holds every pixel centre its
        silhouette can cover, or None when it is outside the view."""
        out = []
        pos = {id(it): k for k, it in enumerate(built.items)}
        for it in targets:
            if not in_view[id(it)]:
                out.append(None)
                continue
            T = T_m2c[pos[id(it)]]
            pc = it.geo.hull @ T[:3, :3].T + T[:3, 3]
            if pc[:, 2].min() <= znear * 1.001:          # cut by the near plane: take the whole image
                out.append((0, 0, self.W, self.H))
                continue
            u = self.fx * pc[:, 0] / pc[:, 2] + self.cx
            v = self.fy * pc[:, 1] / pc[:, 2] + self.cy
            u0, u1 = max(0, int(np.floor(u.min())) - 1), min(self.W, int(np.ceil(u.max())) + 2)
            v0, v1 = max(0, int(np.floor(v.min())) - 1), min(self.H, int(np.ceil(v.max())) + 2)
            out.append((u0, v0, u1 - u0, v1 - v0) if u1 > u0 and v1 > v0 else None)
        return out

    def _mask_pass(self, targets: list, T_m2c: np.ndarray, in_view: dict, built: _Built, V: np.ndarray,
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
                u = self._seg_program(it.geo.prim)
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

    def _shadow_pass(self, built: _Built) -> list:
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
                u = self._seg_program(it.geo.prim)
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

    def _rgb_pass(self, built: _Built, items: list, depth: dict, V: np.ndarray, P: np.ndarray,
                  cam_pos: np.ndarray, flags, with_ids: bool = False) -> np.ndarray:
        """Shaded colour (``_PBR_FS``) from the pyrender materials and lights of the scene, objects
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
            GL.glDrawBuffers(2, [GL.GL_COLOR_ATTACHMENT0, GL.GL_COLOR_ATTACHMENT1])
            GL.glClearBufferfv(GL.GL_COLOR, 1, np.zeros(4, np.float32))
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
            if with_ids:
                k = it.index + 1
                u.vec3("index_color", np.array([(k >> 16) & 255, (k >> 8) & 255, k & 255], dtype=np.float64) / 255.0)
            if m.baseColorTexture is not None:
                GL.glActiveTexture(GL.GL_TEXTURE0)
                m.baseColorTexture._bind()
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


def select_platform(platform: str | None = None) -> str:
    """Choose the PyOpenGL platform before pyrender is imported: the option, else
    $PYOPENGL_PLATFORM, else egl (with EGL_PLATFORM=surfaceless unless set)."""
    current = os.environ.get("PYOPENGL_PLATFORM")
    if platform is not None:
        if platform not in PLATFORMS:
            raise ValueError(f"unknown platform {platform!r}; choose from {', '.join(PLATFORMS)}")
        if current != platform and "OpenGL.platform" in sys.modules:
            raise RuntimeError(f"PyOpenGL is already initialised for PYOPENGL_PLATFORM={current!r} in this "
                               f"process; cannot switch to {platform!r} (set it before anything imports OpenGL)")
        os.environ["PYOPENGL_PLATFORM"] = platform
    else:
        platform = os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
        if platform not in PLATFORMS:
            raise ValueError(f"PYOPENGL_PLATFORM={platform!r} is not supported; use one of {', '.join(PLATFORMS)}")
    if platform == "egl":
        os.environ.setdefault("EGL_PLATFORM", "surfaceless")
    elif "OpenGL" not in sys.modules:
        _use_osmesa_pyopengl()
    return platform


def _pyopengl_version() -> tuple[int, ...]:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return tuple(int(x) for x in version("PyOpenGL").split(".")[:3] if x.isdigit())
    except PackageNotFoundError:
        return ()


def _use_osmesa_pyopengl() -> None:
    """Make ``import OpenGL`` find a PyOpenGL that works with OSMesa, or fail with the fix."""
    import ctypes.util
    if ctypes.util.find_library("OSMesa") is None:
        raise RuntimeError("PYOPENGL_PLATFORM=osmesa needs the OSMesa library (Debian/Ubuntu: apt install "
                           "libosmesa6; ./dev.sh setup installs it)")
    if _pyopengl_version() >= OSMESA_MIN_PYOPENGL:
        return
    if (OSMESA_PYOPENGL_DIR / "OpenGL").is_dir():
        sys.path.insert(0, str(OSMESA_PYOPENGL_DIR))
        os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(OSMESA_PYOPENGL_DIR), os.environ.get("PYTHONPATH")]))
        if _pyopengl_version() >= OSMESA_MIN_PYOPENGL:
            return
    raise RuntimeError(f"PYOPENGL_PLATFORM=osmesa needs PyOpenGL >= 3.1.10 (pyrender pins 3.1.0, whose OSMesa "
                       f"binding fails): ./dev.sh setup installs it into {OSMESA_PYOPENGL_DIR}, or run "
                       f"pip install --no-deps --target {OSMESA_PYOPENGL_DIR} PyOpenGL==3.1.10")
