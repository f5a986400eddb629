"""Built-in stand-ins for IC-BIN's two objects, so that the default dataset works without a BOP root.

    python -m dltpose.builtin_models                          # every rung, into assets/ (below)
    python -m dltpose.builtin_models --rung nocs              # one rung: plain, nocs, printed or all
    python -m dltpose.builtin_models --out DIR [--rung plain] # one rung into DIR (default: the plain one)

Object 1, the coffee cup: a paper cup with a rolled rim and a recessed base, a surface of
revolution about the model z axis (BOP lists IC-BIN's cup as its symmetric object; its models_info
entry here records the continuous symmetry about z). Object 2, the juice carton: a gable-top
carton with a sealing fin and a screw cap on one roof slope, off-centre, so that it has no
rotational symmetry, and a print (vertex colours, orange to green across x) that tells its sides
apart as a real carton's does. Both are watertight, counter-clockwise from outside, in millimetres, with
the origin at the bounding-box centre (the BOP model frame). Dimensions (below) follow the
proportions of the real objects; they are stand-ins, not the real scans, and scores computed on
them are not comparable with BOP's.

The objects come in three rungs of appearance, each a dataset preset of its own, with the same
geometry (same surface, bounding box, frame and object ids) and only the colours changed:

* ``plain`` (preset ``icbinplain``, ``assets/icbin/models``): the stand-ins above, the cup in one
  colour (continuously symmetric about z), the carton with its linear gradient.
* ``nocs`` (preset ``icbinnocs``, ``assets/icbinnocs/models``): colour-coded. Every vertex is
  coloured by its NOCS coordinate (:func:`dltpose.geometry.dense_maps.nocs`, from the model's
  models_info bounding box): ``sRGB = round(255 * (v - bbox_min) / bbox_size)`` per axis (x red,
  y green, z blue), so the bbox's min corner is black and its max corner white. The colour is the
  training target itself: the sanity rung that any working training loop learns in minutes.
* ``printed`` (preset ``icbinprinted``, and ``icbin`` without a BOP root: the default stand-ins,
  which learn on 2 cores where the plain ones do not; ``assets/icbinprinted/models``): a seeded procedural
  print that breaks every symmetry, as a real carton's print does: a solid (3-D) colour field of
  the model point (:func:`print_colors`), a base colour under tilted stripes and soft-edged blobs
  of distinct colours with features of 10-30 mm, deterministic from ``PRINT_SEED``.

The nocs and printed rungs' meshes are the plain ones made finer, to edges of at most
``MAX_EDGE_MM`` (4 mm), without moving the surface (renderers interpolate vertex colours across
triangles, so a vertex colour must not span more than a few mm): the cup by points inserted on
its profile's straight segments (:func:`make_refined_cup`), the carton by splitting its long
edges at their midpoints (:func:`refine_edges`); every plain vertex is kept and every new one
lies on a plain triangle. Their normals are the area-weighted vertex normals of the finer mesh
(as the plain models' are of theirs). Their models_info lists no symmetries
(their colours leave none), and their ``models_eval/`` are the plain model's evaluation models (the
same surface, so scores compare across rungs) with their own models_info.

The output is deterministic: the committed files under ``assets/icbin*/`` are exactly what this
module writes (a test regenerates and compares them byte for byte). This module writes models
only. The data generator's physics collides the rung cups as the plain cup's convex parts,
shipped under the rung cups' keys in ``assets/convex_parts/`` by the generator's own command: after
regenerating the models here, refresh them with ``python -m datagen.convex_parts --ship-builtin``
(:mod:`datagen.convex_parts`; the keys are the files' content digests).
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

import numpy as np

from dltpose.bop.layout import model_path, models_info_path
from dltpose.assets import ASSETS_DIR, ICBIN_PLAIN_MODELS_DIR
from dltpose.bop.models_info import ContinuousSymmetry, ModelInfo, save_models_info
from dltpose.bop.ply import Mesh, write_ply
from dltpose.cli import run_cli
from dltpose.datasets.models_info import compute_model_info


# Coffee cup (mm): outer radius at the foot and at the top of the wall, wall height, wall and
# base thickness, height of the recessed base above the foot, rim bead radius.
CUP = dict(r_foot=26.0, r_top=40.0, wall_height=92.0, wall=0.9, base=1.0, recess=6.0, bead=1.6, segments=128)
# Juice carton (mm): square body, gable roof rise, sealing fin, screw cap on the +y roof slope.
CARTON = dict(width=60.0, body_height=110.0, roof_rise=18.0, fin_half=1.5, fin_top=136.0,
              cap_radius=10.0, cap_height=9.0, cap_y=15.0, cap_x=12.0, cap_segments=48)
CUP_COLOR = (236, 234, 226)
# The carton's print, as a colour that is a linear function of the model point (sRGB 0-255 at the
# bbox centre, and its change per half-width along x and along y): orange shading to green
# towards +x and brighter towards +y (the cap's side). A real carton's print is what tells its
# sides apart; rendered in one colour the stand-in would look the same turned 180 degrees about z
# whenever its small cap is hidden, and its radial targets would not be a function of the view.
# Barycentric interpolation reproduces a linear field exactly on every triangle.
CARTON_COLOR = (195, 140, 60)
CARTON_COLOR_PER_X = (-40, 40, 30)
CARTON_COLOR_PER_Y = (20, 20, 20)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (V, 3), unit length."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.where(length > 0, length, 1.0)


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Volume enclosed by a closed mesh (positive when faces are counter-clockwise from outside)."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def revolve(profile_rz: np.ndarray, segments: int) -> tuple[np.ndarray, np.ndarray]:
    """Revolve an open profile polyline (r, z) about the z axis into a closed mesh.

    The first and last profile points must lie on the axis (r = 0); they become single poles,
    so the result is a closed genus-0 surface."""
    prof = np.asarray(profile_rz, dtype=np.float64)
    assert prof[0, 0] == 0.0 and prof[-1, 0] == 0.0 and (prof[1:-1, 0] > 0).all()
    theta = 2.0 * np.pi * np.arange(segments) / segments
    c, s = np.cos(theta), np.sin(theta)
    inner = prof[1:-1]
    m = len(inner)
    ring = np.stack([inner[:, :1] * c[None, :], inner[:, :1] * s[None, :],
                     np.repeat(inner[:, 1:2], segments, axis=1)], axis=2).reshape(-1, 3)
    verts = np.vstack([[0.0, 0.0, prof[0, 1]], ring, [0.0, 0.0, prof[-1, 1]]])
    first, last = 0, len(verts) - 1

    def vid(i: int, j: int) -> int:  # profile point i (0-based within ``inner``), angle j
        return 1 + i * segments + (j % segments)

    faces = []
    for j in range(segments):
        faces.append((first, vid(0, j + 1), vid(0, j)))
        for i in range(m - 1):
            a, b, c2, d = vid(i, j), vid(i, j + 1), vid(i + 1, j + 1), vid(i + 1, j)
            faces += [(a, b, c2), (a, c2, d)]
        faces.append((last, vid(m - 1, j), vid(m - 1, j + 1)))
    F = np.asarray(faces, dtype=np.int64)
    if signed_volume(verts, F) < 0:
        F = F[:, ::-1].copy()
    return verts, F


def cup_profile(p: dict = CUP) -> np.ndarray:
    """(r, z) profile of the cup in mm, from the underside centre of the base to the inside-bottom
    centre: base underside, foot skirt, outer wall, rolled rim bead, inner wall, inside bottom."""
    r0, r1, h, w, base, recess, b = (p[k] for k in ("r_foot", "r_top", "wall_height", "wall", "base",
                                                     "recess", "bead"))
    slope = (r1 - r0) / h                        # dr/dz of the conical wall
    pts = [(0.0, recess), (r0 - w, recess), (r0 - w, 0.0), (r0, 0.0),
           (r0 + slope * (h - b), h - b)]        # outer wall up to the bead
    cx = r1 - w + b                              # bead centre: flush with the inner wall, curling outward
    for a in np.linspace(-0.5 * np.pi, np.pi, 13):
        pts.append((cx + b * np.cos(a), h + b * np.sin(a)))
    z_in = recess + base                         # inner wall down to the top of the base disc
    pts += [(r0 - w + slope * z_in, z_in), (0.0, z_in)]
    return np.asarray(pts)


def make_coffee_cup(p: dict = CUP) -> Mesh:
    """IC-BIN object 1 stand-in: a paper coffee cup, axis = model z, origin at the bbox centre (mm)."""
    v, f = revolve(cup_profile(p), int(p["segments"]))
    v = np.round(v, 6)  # fixes the last bits of sin/cos so the file is the same on every machine
    return _finish(v, f, CUP_COLOR)


def carton_profile(p: dict = CARTON) -> np.ndarray:
    """(y, z) outline of the carton seen along x, counter-clockwise: body, gable roof, fin."""
    a, hb, rise, fh, ft = (p[k] for k in ("width", "body_height", "roof_rise", "fin_half", "fin_top"))
    a /= 2.0
    z_fin = hb + rise * (1.0 - fh / a)            # where the fin leaves the roof slopes
    return np.array([(-a, 0.0), (a, 0.0), (a, hb), (fh, z_fin), (fh, ft), (-fh, ft), (-fh, z_fin), (-a, hb)])


def extrude_x(outline_yz: np.ndarray, x0: float, x1: float) -> tuple[np.ndarray, np.ndarray]:
    """Prism of a star-shaped (about its vertex mean) outline extruded from x0 to x1, closed by
    fans around the outline's centre."""
    o = np.asarray(outline_yz, dtype=np.float64)
    n = len(o)
    centre = o.mean(0)
    verts = np.vstack([np.column_stack([np.full(n, x0), o]), np.column_stack([np.full(n, x1), o]),
                       [[x0, *centre], [x1, *centre]]])
    c0, c1 = 2 * n, 2 * n + 1
    faces = []
    for i in range(n):
        j = (i + 1) % n
        faces += [(i, j, n + j), (i, n + j, n + i), (c0, j, i), (c1, n + i, n + j)]
    F = np.asarray(faces, dtype=np.int64)
    if signed_volume(verts, F) < 0:
        F = F[:, ::-1].copy()
    return verts, F


def cylinder(radius: float, z0: float, z1: float, segments: int) -> tuple[np.ndarray, np.ndarray]:
    """Closed cylinder about z from z0 to z1 (mm)."""
    return revolve(np.array([(0.0, z0), (radius, z0), (radius, z1), (0.0, z1)]), segments)


def make_juice_carton(p: dict = CARTON) -> Mesh:
    """IC-BIN object 2 stand-in: a gable-top juice carton with a screw cap (mm, bbox-centred)."""
    import pymeshlab  # only needed here, for the boolean union of body and cap

    a = p["width"] / 2.0
    body_v, body_f = extrude_x(carton_profile(p), -a, a)
    # The cap stands on the +y roof slope, its axis along the slope's outward normal.
    normal_yz = np.array([p["roof_rise"], a]) / np.hypot(p["roof_rise"], a)
    base_yz = np.array([p["cap_y"], p["body_height"] + p["roof_rise"] * (1.0 - p["cap_y"] / a)])
    cap_v, cap_f = cylinder(p["cap_radius"], -3.0, p["cap_height"], int(p["cap_segments"]))
    z_axis = np.array([0.0, *normal_yz])
    x_axis = np.array([1.0, 0.0, 0.0])
    y_axis = np.cross(z_axis, x_axis)
    R = np.column_stack([x_axis, y_axis, z_axis])
    cap_v = cap_v @ R.T + np.array([p["cap_x"], *base_yz])
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.round(body_v, 6), body_f.astype(np.int32)))
    ms.add_mesh(pymeshlab.Mesh(np.round(cap_v, 6), cap_f.astype(np.int32)))
    ms.generate_boolean_union(first_mesh=0, second_mesh=1)
    m = ms.current_mesh()
    v = np.round(m.vertex_matrix().astype(np.float64), 6)
    f = m.face_matrix().astype(np.int64)
    if signed_volume(v, f) < 0:
        f = f[:, ::-1].copy()
    mesh = _finish(v, f, CARTON_COLOR)
    mesh.colors = carton_colors(mesh.vertices, a)
    return mesh


def carton_colors(vertices_mm: np.ndarray, half_width_mm: float) -> np.ndarray:
    """(V, 3) uint8 sRGB of the carton's print at bbox-centred vertices (see ``CARTON_COLOR``)."""
    x = vertices_mm[:, :1] / half_width_mm
    y = vertices_mm[:, 1:2] / half_width_mm
    c = (np.asarray(CARTON_COLOR, np.float64) + x * np.asarray(CARTON_COLOR_PER_X, np.float64)
         + y * np.asarray(CARTON_COLOR_PER_Y, np.float64))
    return np.clip(np.round(c), 0, 255).astype(np.uint8)


def _finish(v: np.ndarray, f: np.ndarray, color: tuple[int, int, int]) -> Mesh:
    """Centre on the bounding box (the BOP model frame), add normals and a uniform colour."""
    v = v - 0.5 * (v.min(0) + v.max(0))
    # Stored as float32 in the PLY: keep exactly those values so that in-memory mesh, file and
    # models_info agree to the last bit.
    v = np.round(v, 6).astype(np.float32).astype(np.float64)
    colors = np.tile(np.asarray(color, dtype=np.uint8), (len(v), 1))
    return Mesh(vertices=v, faces=f, normals=vertex_normals(v, f), colors=colors)


# ---------------------------------------------------------------------------------------------
# The rungs: the same meshes, coloured by their NOCS coordinate or by a seeded print

RUNGS = ("plain", "nocs", "printed")
RUNG_MODELS_DIRS = {"plain": ICBIN_PLAIN_MODELS_DIR, "nocs": ASSETS_DIR / "icbinnocs" / "models",
                    "printed": ASSETS_DIR / "icbinprinted" / "models"}
MAX_EDGE_MM = 4.0            # the coloured rungs' longest edge: the size of one vertex colour's patch
PRINT_SEED = 280_2024        # the print's seed (object id appended): change it and the print changes
# The print's palette (sRGB): distinct, saturated colours and a paper white and a near black.
PRINT_PALETTE = ((214, 39, 40), (31, 94, 200), (250, 204, 21), (34, 153, 84), (242, 240, 232), (33, 33, 38),
                 (240, 125, 20), (140, 60, 170), (40, 190, 210), (236, 120, 170))
PRINT_STRIPES = 2            # stripe sets per object: period 20-40 mm, a tilted direction
PRINT_BLOBS = 14             # blobs per object: radius 10-30 mm, centres within the bounding box
PRINT_EDGE_MM = 4.0          # width of the soft edge of a stripe or blob (about one edge: no staircase)


def refine_edges(vertices: np.ndarray, faces: np.ndarray,
                 max_edge_mm: float = MAX_EDGE_MM) -> tuple[np.ndarray, np.ndarray]:
    """The mesh with every edge longer than ``max_edge_mm`` split at its midpoint, round after
    round, until none is (a conforming split: an edge is split in both its faces, so the mesh
    stays closed and consistently wound; a face with one split edge is halved, with two it is
    cut into its corner triangle and a quad along the quad's shorter diagonal, with three into
    four). The vertices are kept and the new ones lie on the old triangles, so the surface does
    not move. Deterministic. Meant for meshes of roughly even triangles (a needle triangle ends
    up as many thin ones: see :func:`make_refined_cup` for the cup's)."""
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    while True:
        nv, nf = len(V), len(F)
        e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])       # edge k of face i: row k * nf + i
        lo, hi = e.min(1), e.max(1)
        long = np.linalg.norm(V[lo] - V[hi], axis=1) > max_edge_mm
        if not long.any():
            break
        keys, inv = np.unique(lo[long] * nv + hi[long], return_inverse=True)
        mid = np.full(3 * nf, -1, dtype=np.int64)
        mid[long] = nv + inv.reshape(-1)
        M = mid.reshape(3, nf).T                                               # (nf, 3): midpoint of edge k or -1
        V = np.vstack([V, 0.5 * (V[keys // nv] + V[keys % nv])])
        split = M >= 0
        count = split.sum(1)
        # Rotate each face so that its pattern is canonical: one split edge -> edge 0 (v0 v1);
        # two -> the unsplit one is edge 2 (v2 v0).
        r = np.zeros(nf, dtype=np.int64)
        r[count == 1] = np.argmax(split[count == 1], axis=1)
        r[count == 2] = (np.argmin(split[count == 2], axis=1) + 1) % 3
        idx = (np.arange(3)[None, :] + r[:, None]) % 3
        x, y, z = np.take_along_axis(F, idx, 1).T
        m0, m1, m2 = np.take_along_axis(M, idx, 1).T
        s1, s2, s3 = count == 1, count == 2, count == 3
        short_x = np.linalg.norm(V[x] - V[m1], axis=1) <= np.linalg.norm(V[m0] - V[z], axis=1)
        s2a, s2b = s2 & short_x, s2 & ~short_x
        tri = lambda sel, *cols: np.column_stack([c[sel] for c in cols])      # noqa: E731
        F = np.concatenate([F[count == 0],
                            tri(s1, x, m0, z), tri(s1, m0, y, z),
                            tri(s2, m0, y, m1), tri(s2a, x, m0, m1), tri(s2a, x, m1, z),
                            tri(s2b, x, m0, z), tri(s2b, m0, m1, z),
                            tri(s3, x, m0, m2), tri(s3, m0, y, m1), tri(s3, m2, m1, z), tri(s3, m0, m1, m2)])
    return V, F


def refine_profile(profile_rz: np.ndarray, max_step_mm: float) -> np.ndarray:
    """The profile polyline with points inserted evenly on every segment longer than
    ``max_step_mm`` (the old points kept, the new ones on the segments)."""
    prof = np.asarray(profile_rz, dtype=np.float64)
    out = [prof[:1]]
    for a, b in zip(prof[:-1], prof[1:]):
        n = max(1, int(np.ceil(np.hypot(*(b - a)) / max_step_mm)))
        t = np.arange(1, n + 1)[:, None] / n
        out.append(a + t * (b - a))
        out[-1][-1] = b
    return np.vstack(out)


def make_refined_cup(p: dict = CUP, max_edge_mm: float = MAX_EDGE_MM) -> Mesh:
    """The plain cup's surface with edges of at most ``max_edge_mm``: the same profile with points
    inserted on its straight segments, revolved with the same segments. Between two rings the
    plain mesh is a planar isosceles trapezoid (two triangles), so new rings inside it keep the
    surface; a generic edge split would cut the 92 mm by 2 mm wall trapezoids into slivers."""
    segments = int(p["segments"])
    prof = cup_profile(p)
    chord = 2.0 * prof[:, 0].max() * np.sin(np.pi / segments)                 # the widest ring's edge
    v, f = revolve(refine_profile(prof, np.sqrt(max_edge_mm ** 2 - chord ** 2)), segments)
    v = np.round(v, 6)
    return _finish(v, f, CUP_COLOR)


def nocs_colors(vertices_mm: np.ndarray, info: ModelInfo) -> np.ndarray:
    """(V, 3) uint8 sRGB of the colour-coded rung: ``round(255 * (v - bbox_min) / bbox_size)`` per
    axis (x red, y green, z blue; numpy's rounding, half to even), i.e. 255 times the project's NOCS
    coordinate (:func:`dltpose.geometry.dense_maps.nocs` of ``info``'s box, per-axis divisor
    :func:`~dltpose.geometry.dense_maps.nocs_scale`)."""
    from dltpose.geometry.dense_maps import nocs
    return np.clip(np.round(255.0 * nocs(vertices_mm, info)), 0, 255).astype(np.uint8)


def _smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def print_colors(vertices_mm: np.ndarray, obj_id: int, info: ModelInfo, seed: int = PRINT_SEED) -> np.ndarray:
    """(V, 3) uint8 sRGB of the printed rung at model points (mm): a solid colour field of the
    point, given the object's id and bounding box (``info``), so the same point gets the same
    colour whatever the mesh or the other points. Drawn from
    ``default_rng([seed, obj_id])``: a base colour, then ``PRINT_STRIPES`` sets of parallel
    stripes (a direction at least 30 degrees from every axis, period 20-40 mm, 30-50 % of it
    inked), then ``PRINT_BLOBS`` balls (centres uniform within the model's bounding box,
    radius 10-30 mm) composited over it, each in a palette colour other than the one below the
    previous layer, with edges ``PRINT_EDGE_MM`` soft. Only + - * / floor and sqrt (exactly
    rounded in IEEE arithmetic) touch the points, so the bytes are the same on every machine."""
    rng = np.random.default_rng([int(seed), int(obj_id)])
    p = np.asarray(vertices_mm, dtype=np.float64).reshape(-1, 3)
    lo, size = np.asarray(info.min_mm, dtype=np.float64), np.asarray(info.size_mm, dtype=np.float64)
    pal = np.asarray(PRINT_PALETTE, dtype=np.float64)
    last = int(rng.integers(len(pal)))
    col = np.tile(pal[last], (len(p), 1))

    def pick() -> np.ndarray:
        nonlocal last
        last = (last + 1 + int(rng.integers(len(pal) - 1))) % len(pal)       # never the previous colour
        return pal[last]

    def over(w: np.ndarray, c: np.ndarray) -> None:
        col[:] = col * (1.0 - w[:, None]) + c[None, :] * w[:, None]

    for _ in range(PRINT_STRIPES):
        while True:                                         # a direction away from the axes
            d = rng.uniform(-1.0, 1.0, 3)
            ln = float(np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]))
            if 0.2 < ln <= 1.0 and np.abs(d / ln).max() < np.cos(np.radians(30.0)):
                d = d / ln
                break
        period, duty, phase = rng.uniform(20.0, 40.0), rng.uniform(0.3, 0.5), rng.uniform(0.0, 1.0)
        s = (p[:, 0] * d[0] + p[:, 1] * d[1] + p[:, 2] * d[2]) / period + phase
        s = (s - np.floor(s)) * period                      # mm into the period
        inside = np.minimum(s, duty * period - s)           # mm from the stripe's nearer edge (< 0: outside)
        over(_smoothstep(inside / PRINT_EDGE_MM + 0.5), pick())
    for _ in range(PRINT_BLOBS):
        c = lo + rng.uniform(0.0, 1.0, 3) * size
        radius = rng.uniform(10.0, 30.0)
        q = p - c
        dist = np.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2])
        over(_smoothstep((radius - dist) / PRINT_EDGE_MM + 0.5), pick())
    return np.clip(np.round(col), 0, 255).astype(np.uint8)


def make_rung_models(rung: str) -> dict[int, Mesh]:
    """The two objects of one rung (``plain``, ``nocs`` or ``printed``), by object id."""
    if rung not in RUNGS:
        raise ValueError(f"unknown rung {rung!r}: one of {', '.join(RUNGS)}")
    plain = {1: make_coffee_cup(), 2: make_juice_carton()}
    if rung == "plain":
        return plain
    out = {1: make_refined_cup()}
    carton = plain[2]
    out[2] = _finish(*refine_edges(carton.vertices, carton.faces), CARTON_COLOR)
    for obj_id, fine in out.items():
        if rung == "nocs":
            fine.colors = nocs_colors(fine.vertices, compute_model_info(fine))
        else:
            fine.colors = print_colors(fine.vertices, obj_id, compute_model_info(fine))
    return out


_OBJECT_NAMES = {1: "coffee cup", 2: "juice carton"}
_RUNG_NOTES = {"nocs": "vertex colours = round(255 * NOCS)", "printed": f"seeded print (seed {PRINT_SEED})"}


def write_icbin_models(out_dir: str | Path = ICBIN_PLAIN_MODELS_DIR, rung: str = "plain") -> Path:
    """Write ``obj_000001.ply``, ``obj_000002.ply`` and ``models_info.json`` of ``rung`` into
    ``out_dir`` (the plain rung's models_info records the cup's symmetry; the others none)."""
    out_dir = Path(out_dir)
    models = make_rung_models(rung)
    note = "dltpose built-in stand-in for IC-BIN object {} ({}), millimetres, bbox-centred"
    for obj_id, mesh in models.items():
        comments = [note.format(obj_id, _OBJECT_NAMES[obj_id])]
        if rung != "plain":
            comments.append(f"{rung} rung: plain model, edges split to <= {MAX_EDGE_MM:g} mm, {_RUNG_NOTES[rung]}")
        write_ply(model_path(out_dir, obj_id), mesh, comments=comments)
    info = {obj_id: compute_model_info(mesh) for obj_id, mesh in models.items()}
    if rung == "plain":
        info[1].symmetries_continuous = [ContinuousSymmetry(np.array([0.0, 0.0, 1.0]), np.zeros(3))]
    save_models_info(models_info_path(out_dir), info)
    return out_dir


def write_rung_models_eval(models_dir: Path, plain_eval_dir: Path) -> Path:
    """``models_eval/`` beside ``models_dir``: the plain models' evaluation models (the same
    surface), copied, and ``models_dir``'s own models_info.json."""
    import shutil

    from dltpose.datasets.models_eval import ensure_models_eval, models_eval_dir
    ensure_models_eval(ICBIN_PLAIN_MODELS_DIR, plain_eval_dir)     # made there when missing
    ev = models_eval_dir(models_dir.parent)
    ev.mkdir(parents=True, exist_ok=True)
    for obj_id in (1, 2):
        shutil.copyfile(model_path(plain_eval_dir, obj_id), model_path(ev, obj_id))
    shutil.copyfile(models_info_path(models_dir), models_info_path(ev))
    return ev


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dltpose.builtin_models", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="Models only: after regenerating them, refresh the convex parts shipped for\n"
                                        "the rung cups (assets/convex_parts/) with\n"
                                        "  python -m datagen.convex_parts --ship-builtin")
    ap.add_argument("--rung", choices=RUNGS + ("all",),
                    help="which rung: plain, nocs (colour-coded), printed, or all (default: all; plain with --out)")
    ap.add_argument("--out", type=Path, help="output folder of one rung's models (default: assets/icbin*/models; "
                                            "models_eval/ is written beside it)")
    args = ap.parse_args(argv)
    rung = args.rung or ("plain" if args.out else "all")
    if args.out and rung == "all":
        ap.error("--out takes one rung: add --rung plain, nocs or printed")
    from dltpose.datasets.models_eval import ensure_models_eval, models_eval_dir
    plain_eval = models_eval_dir(ICBIN_PLAIN_MODELS_DIR.parent)
    for r in (RUNGS if rung == "all" else (rung,)):
        out = write_icbin_models(args.out or RUNG_MODELS_DIRS[r], r)
        ev = models_eval_dir(out.parent)
        if r == "plain":
            for old in ev.glob("obj_*.ply"):         # made again from the models just written
                old.unlink()
            ensure_models_eval(out, ev)
            if args.out is None:
                plain_eval = ev
        else:
            write_rung_models_eval(out, plain_eval)
        print(f"wrote the {r} rung of the built-in IC-BIN models to {out} and their evaluation models to {ev}")
    if args.out is None:
        print("to refresh the convex parts shipped for them (assets/convex_parts/): "
              "python -m datagen.convex_parts --ship-builtin")
    return 0


if __name__ == "__main__":
    run_cli(main)
