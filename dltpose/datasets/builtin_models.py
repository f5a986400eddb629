"""Built-in stand-ins for IC-BIN's two objects, so that the default dataset works without a BOP root.

    python -m dltpose.builtin_models [--out assets/icbin/models]

Object 1, the coffee cup: a paper cup with a rolled rim and a recessed base, a surface of
revolution about the model z axis (BOP lists IC-BIN's cup as its symmetric object; its models_info
entry here records the continuous symmetry about z). Object 2, the juice carton: a gable-top
carton with a sealing fin and a screw cap on one roof slope, off-centre, so that it has no
rotational symmetry, and a print (vertex colours, orange to green across x) that tells its sides
apart as a real carton's does. Both are watertight, counter-clockwise from outside, in millimetres, with
the origin at the bounding-box centre (the BOP model frame). Dimensions (below) follow the
proportions of the real objects; they are stand-ins, not the real scans, and scores computed on
them are not comparable with BOP's.

The output is deterministic: the committed files under ``assets/icbin/models`` are exactly what
this module writes (a test regenerates and compares them byte for byte).
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

import numpy as np

from dltpose.bop.layout import models_info_path
from dltpose.assets import ICBIN_MODELS_DIR
from dltpose.bop.models_info import ContinuousSymmetry, save_models_info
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


def write_icbin_models(out_dir: str | Path = ICBIN_MODELS_DIR) -> Path:
    """Write ``obj_000001.ply``, ``obj_000002.ply`` and ``models_info.json`` into ``out_dir``."""
    out_dir = Path(out_dir)
    cup, carton = make_coffee_cup(), make_juice_carton()
    note = "dltpose built-in stand-in for IC-BIN object {} ({}), millimetres, bbox-centred"
    write_ply(out_dir / "obj_000001.ply", cup, comments=[note.format(1, "coffee cup")])
    write_ply(out_dir / "obj_000002.ply", carton, comments=[note.format(2, "juice carton")])
    info = {1: compute_model_info(cup), 2: compute_model_info(carton)}
    info[1].symmetries_continuous = [ContinuousSymmetry(np.array([0.0, 0.0, 1.0]), np.zeros(3))]
    save_models_info(models_info_path(out_dir), info)
    return out_dir


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dltpose.builtin_models", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=ICBIN_MODELS_DIR, help="output folder (default: %(default)s)")
    args = ap.parse_args(argv)
    out = write_icbin_models(args.out)
    from dltpose.datasets.models_eval import ensure_models_eval, models_eval_dir
    ev = models_eval_dir(out.parent)
    for old in ev.glob("obj_*.ply"):         # made again from the models just written
        old.unlink()
    ensure_models_eval(out, ev)
    print(f"wrote the built-in IC-BIN models to {out} and their evaluation models to {ev}")
    return 0


if __name__ == "__main__":
    run_cli(main)
