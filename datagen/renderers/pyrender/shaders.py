"""The colour pass's GLSL program, its compilation, and cached uniform setters.

The program (:data:`PBR_VS`, :data:`PBR_FS`) implements pyrender's metallic-roughness BRDF
(``compute_brdf`` of its mesh.frag: Schlick Fresnel with F0 = 0.04 for dielectrics, Smith-Schlick
G with k = (r + 1)^2 / 8, GGX D with alpha = r^2, diffuse (1 - F) c_diff / pi, roughness clamped
to [0.04, 1]) and its light models (point: I / d^2; spot: I (clamp(cos * scale + offset))^2 /
d^2; directional: E), written compactly: pyrender's own shader (struct arrays, generic paths)
costs about 4x as much per pixel on llvmpipe (a full 640x480 plane: 68 ms against 18 ms).
Differences on purpose: the normal faces the viewer on back faces, vertex colours are the base
colour (not a multiplier of the shaded colour), emission is added as given (pyrender adds its
factor squared) and the output is encoded with the exact sRGB curve (pyrender: a 2.2 gamma), the
GLSL twin of :mod:`datagen.renderers.color`. Textured programs (``UV_LOC``) multiply the
roughness by the material's roughness map and, with tangents (``TANGENT_LOC``: only normal-mapped
primitives have them), perturb the normal by the tangent-space normal map (OpenGL convention);
untextured programs are as before. Without MSAA it also writes the object index colour
to a second attachment (``frag_index``), so the colour pass doubles as the segmentation pass.

The geometry passes use :data:`GEOM_VS` / :data:`GEOM_FS`: the same clip coordinates as the colour
pass (so the same coverage), a flat colour (the object index, or white for the masks), on a
third attachment (float32) the camera depth z (mm) interpolated perspective-correctly (exact for a
planar triangle up to float32 rounding, about 1e-7 relative, where the 24-bit depth buffer's
resolution is z^2 / znear * 2^-24: 0.02 mm at 1 m with a 10 mm near plane) and on a fourth
(uint32) the triangle drawn, as the index of its provoking vertex (``gl_VertexID`` of the last
corner, flat; :func:`.build.provoking_layout` gives every triangle its own), from which
:mod:`.exact_depth` computes the targets' depth in float64. With ``COVERAGE_ONLY`` (the masks,
the shadow maps) only the flat colour is written. Both
programs get their uniforms through :class:`Uniforms`. ``GL`` arguments are PyOpenGL's ``OpenGL.GL`` module, imported by the
renderer once the platform is set.
"""
from __future__ import annotations

import numpy as np

from datagen.renderers.pyrender.lights import MAX_DIR, MAX_POINT, MAX_SPOT

PBR_VS = """#version 330 core
layout(location = 0) in vec3 position;
layout(location = 1) in vec3 normal;
layout(location = INST_M_LOC) in mat4 inst_m;       // pyrender's (identity) instance matrix
#ifdef TANGENT_LOC
layout(location = TANGENT_LOC) in vec4 tangent;
out vec4 frag_tangent;
#endif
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
out float cam_z;
flat out uint provoking;            // the triangle's provoking vertex: names it (build.provoking_layout)
void main() {
    provoking = uint(gl_VertexID);
    frag_position = (M * vec4(position, 1.0)).xyz;
    cam_z = -(V * (M * inst_m * vec4(position, 1.0))).z;   // as GEOM_VS: the same camera depth
    frag_normal = N * normal;
#ifdef TANGENT_LOC
    frag_tangent = vec4(mat3(M) * tangent.xyz, tangent.w);   // a direction on the surface: rotates with M
#endif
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

PBR_FS = """#version 330 core
in vec3 frag_position;
in vec3 frag_normal;
#ifdef UV_LOC
in vec2 uv;
uniform sampler2D base_texture;
uniform sampler2D roughness_texture;     // linear roughness factor in .g (glTF's channel): 1 x 1 white if none
#endif
#ifdef TANGENT_LOC
in vec4 frag_tangent;
uniform sampler2D normal_texture;        // tangent-space normal map, OpenGL convention (green = +v)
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
uniform int unlit;                                // 1: the base colour as it is, no shading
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
in float cam_z;
flat in uint provoking;
layout(location = 0) out vec4 frag_color;
layout(location = 1) out vec4 frag_index;         // the seg pass's colour, for the fused pass
layout(location = 2) out float frag_z;            // the seg pass's camera depth, for the fused pass
layout(location = 3) out uint frag_triangle;      // and the triangle drawn, by its provoking vertex (exact_depth.py)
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
#ifdef UV_LOC
    float r = clamp(roughness * texture(roughness_texture, uv).g, 0.04, 1.0);
#else
    float r = clamp(roughness, 0.04, 1.0);
#endif
    float m = clamp(metallic, 0.0, 1.0);
    float a = r * r;
    float a2 = a * a;
    float k = (r + 1.0) * (r + 1.0) / 8.0;
    vec3 c_diff = base * (1.0 - 0.04) * (1.0 - m);
    vec3 f0 = mix(vec3(0.04), base, m);
    vec3 n = normalize(frag_normal);
#ifdef TANGENT_LOC
    // Gram-Schmidt: interpolation (and mipmapped maps) leave the frame and the sample not unit
    vec3 t = normalize(frag_tangent.xyz - n * dot(n, frag_tangent.xyz));
    vec3 b = frag_tangent.w * cross(n, t);
    vec3 tn = texture(normal_texture, uv).rgb * 2.0 - 1.0;
    n = normalize(tn.x * t + tn.y * b + tn.z * n);
#endif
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
    if (unlit != 0) color = base;
    frag_color = vec4(linear_to_srgb(color), 1.0);
    frag_index = vec4(index_color, 1.0);
    frag_z = cam_z;
    frag_triangle = provoking;
}
"""

GEOM_VS = """#version 330 core
layout(location = 0) in vec3 position;
layout(location = INST_M_LOC) in mat4 inst_m;
uniform mat4 M;
uniform mat4 V;
uniform mat4 P;
#ifndef COVERAGE_ONLY
out float cam_z;
flat out uint provoking;
#endif
void main() {
#ifndef COVERAGE_ONLY
    cam_z = -(V * (M * inst_m * vec4(position, 1.0))).z;
    provoking = uint(gl_VertexID);
#endif
    mat4 light_matrix = P * V;          // as PBR_VS and pyrender's segmentation.vert: the same coverage
    gl_Position = light_matrix * M * inst_m * vec4(position, 1.0);
}
"""

GEOM_FS = """#version 330 core
uniform vec3 color;
layout(location = 0) out vec4 frag_index;
#ifndef COVERAGE_ONLY
in float cam_z;
flat in uint provoking;
layout(location = 2) out float frag_z;
layout(location = 3) out uint frag_triangle;
#endif
void main() {
    frag_index = vec4(color, 1.0);
#ifndef COVERAGE_ONLY
    frag_z = cam_z;
    frag_triangle = provoking;
#endif
}
"""


class Uniforms:
    """A shader program (GL id) with its uniform locations cached (pyrender's ``set_uniform``
    looks each one up on every call). The setters call PyOpenGL's raw entry points, without its
    per-call wrapper and error check (a 4 x 4 matrix: about 10 us against 29 us; a frame sets a
    few hundred); a GL error they raise surfaces at the next checked call."""

    def __init__(self, GL, program_id: int):
        from OpenGL.raw.GL.VERSION import GL_2_0
        self.GL, self.pid, self.loc = GL, int(program_id), {}
        self._raw = GL_2_0

    def bind(self) -> None:
        self.GL.glUseProgram(self.pid)

    def _l(self, name: str) -> int:
        loc = self.loc.get(name)
        if loc is None:
            loc = self.loc[name] = int(self.GL.glGetUniformLocation(self.pid, name))
        return loc

    def mat4(self, name: str, M: np.ndarray) -> None:
        self._raw.glUniformMatrix4fv(self._l(name), 1, True, np.ascontiguousarray(M, dtype=np.float32))

    def mat3(self, name: str, M: np.ndarray) -> None:
        self._raw.glUniformMatrix3fv(self._l(name), 1, True, np.ascontiguousarray(M, dtype=np.float32))

    def vec3(self, name: str, v) -> None:
        self._raw.glUniform3f(self._l(name), float(v[0]), float(v[1]), float(v[2]))

    def vec4(self, name: str, v) -> None:
        self._raw.glUniform4f(self._l(name), float(v[0]), float(v[1]), float(v[2]), float(v[3]))

    def vec3s(self, name: str, a: np.ndarray) -> None:
        if len(a):
            self._raw.glUniform3fv(self._l(name), len(a), np.ascontiguousarray(a, dtype=np.float32))

    def vec2s(self, name: str, a: np.ndarray) -> None:
        if len(a):
            self._raw.glUniform2fv(self._l(name), len(a), np.ascontiguousarray(a, dtype=np.float32))

    def float1(self, name: str, x: float) -> None:
        self._raw.glUniform1f(self._l(name), float(x))

    def int1(self, name: str, x: int) -> None:
        self._raw.glUniform1i(self._l(name), int(x))


def compile_program(GL, vs: str, fs: str, defines: dict) -> int:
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


def geom_defines(buf_flags: int, coverage_only: bool = False) -> dict:
    """The ``#define``s of the geometry program for a primitive's vertex layout (:func:`pbr_defines`'
    instance-matrix location); ``coverage_only``: the flat colour alone (the masks and the shadow
    maps), without the depth and triangle outputs."""
    defines = {"INST_M_LOC": pbr_defines(buf_flags, (0, 0, 0), False)["INST_M_LOC"]}
    if coverage_only:
        defines["COVERAGE_ONLY"] = 1
    return defines


def pbr_defines(buf_flags: int, light_counts: tuple[int, int, int], shadows: bool) -> dict:
    """The ``#define``s of the colour program for a primitive's vertex layout (pyrender's
    attribute order: position 0, normal 1, then tangent, texcoord_0, texcoord_1, color_0, joints,
    weights, and the instance matrix after them), its scene's (point, spot, directional) light
    counts and the shadow switch. Loop bounds are constants: llvmpipe runs loops with uniform
    bounds about 1.6x slower."""
    from pyrender.constants import BufFlags
    bf = int(buf_flags)
    loc, uv_loc, color_loc, tangent_loc = 2, None, None, None
    if bf & BufFlags.TANGENT:
        tangent_loc, loc = loc, loc + 1
    if bf & BufFlags.TEXCOORD_0:
        uv_loc, loc = loc, loc + 1
    if bf & BufFlags.TEXCOORD_1:
        loc += 1
    if bf & BufFlags.COLOR_0:
        color_loc, loc = loc, loc + 1
    for flag in (BufFlags.JOINTS_0, BufFlags.WEIGHTS_0):
        if bf & flag:
            loc += 1
    defines = {"MAX_POINT": MAX_POINT, "MAX_SPOT": MAX_SPOT, "MAX_DIR": MAX_DIR, "INST_M_LOC": loc,
               "N_POINT": light_counts[0], "N_SPOT": light_counts[1], "N_DIR": light_counts[2]}
    if uv_loc is not None:
        defines["UV_LOC"] = uv_loc
    if color_loc is not None:
        defines["COLOR_LOC"] = color_loc
    if tangent_loc is not None and uv_loc is not None:
        defines["TANGENT_LOC"] = tangent_loc        # tangents only come with a normal map
    if shadows:
        defines["SHADOWS"] = 1
    return defines


def index_color(k: int) -> np.ndarray:
    """Object index + 1 ``k`` as a 24-bit colour (r, g, b in [0, 1]): read back as BGRA /
    UNSIGNED_INT_8_8_8_8_REV (the fast native readback), a pixel is the uint32
    A << 24 | R << 16 | G << 8 | B, whose low 24 bits are ``k``."""
    return np.array([(k >> 16) & 255, (k >> 8) & 255, k & 255], dtype=np.float64) / 255.0
