"""Symmetry detection (dltpose.geometry.symmetry): shapes with known symmetry groups, the built-in IC-BIN
models, the real YCB-V scans, and ``python -m dltpose.models_info --symmetries``."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import random_rotations, run_module
from dltpose import bop
from dltpose.bop.ply import Mesh
from dltpose.datasets.builtin_models import cylinder, extrude_x, make_coffee_cup, make_juice_carton, revolve, signed_volume
from dltpose.datasets.models_info import compute_model_info
from dltpose.geometry.shape import chamfer, sample_surface
from dltpose.geometry.rotations import axis_angle, rotation_about
from dltpose.geometry.symmetry import _Params, _Surface, _try_continuous, _try_rotation, detect_symmetries, surface_deviation


def rotation_distance_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle (degrees) of Ra Rb^T from its trace (independent of the library's chord formula)."""
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra @ Rb.T) - 1.0) / 2.0, -1.0, 1.0))))


# --- shapes ----------------------------------------------------------------------------------

def box(sx: float, sy: float, sz: float) -> Mesh:
    """Closed box centred at the origin with sides sx, sy, sz (mm) along x, y, z."""
    outline = np.array([(-sy / 2, -sz / 2), (sy / 2, -sz / 2), (sy / 2, sz / 2), (-sy / 2, sz / 2)])
    v, f = extrude_x(outline, -sx / 2, sx / 2)
    return Mesh(v, f)


def posed(mesh: Mesh, R: np.ndarray, t: np.ndarray) -> Mesh:
    """The mesh moved by x -> R x + t (so that its symmetry axes are not the model axes)."""
    return Mesh(mesh.vertices @ R.T + t, mesh.faces)


def bent_tube(arc_radius: float, tube_radius: float, centre: np.ndarray, a0: float, a1: float,
              n_arc: int = 48, n_ring: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Closed tube (mm) swept along the arc ``centre + arc_radius (cos a, 0, sin a)``, a0 <= a <= a1,
    in the xz plane, with flat end caps."""
    ring = 2.0 * np.pi * np.arange(n_ring) / n_ring
    pts = []
    for a in np.linspace(a0, a1, n_arc):
        radial = np.array([np.cos(a), 0.0, np.sin(a)])
        c = centre + arc_radius * radial
        pts += [c + tube_radius * (np.cos(p) * radial + np.sin(p) * np.array([0.0, 1.0, 0.0])) for p in ring]
    ends = [centre + arc_radius * np.array([np.cos(a), 0.0, np.sin(a)]) for a in (a0, a1)]
    v = np.vstack([pts, ends])
    c0, c1 = len(pts), len(pts) + 1

    def vid(i: int, j: int) -> int:
        return i * n_ring + j % n_ring

    f = []
    for i in range(n_arc - 1):
        for j in range(n_ring):
            f += [(vid(i, j), vid(i, j + 1), vid(i + 1, j + 1)), (vid(i, j), vid(i + 1, j + 1), vid(i + 1, j))]
    for j in range(n_ring):
        f += [(c0, vid(0, j + 1), vid(0, j)), (c1, vid(n_arc - 1, j), vid(n_arc - 1, j + 1))]
    f = np.asarray(f, dtype=np.int64)
    return v, (f if signed_volume(v, f) > 0 else f[:, ::-1].copy())


def mug() -> Mesh:
    """A mug (mm): a revolved cup body (outer radius 40, 8 mm wall, 95 mm tall, open top) and a
    handle, a tube of radius 4 bent on a 25 mm arc whose ends sit inside the wall (centreline at
    r = 36, the middle of the wall), joined by a boolean union into one watertight solid.
    Bounding-box centred, like a BOP model (so the body axis is at x = -14.5)."""
    import pymeshlab

    body_v, body_f = revolve(np.array([(0, 0), (40, 0), (40, 95), (32, 95), (32, 8), (0, 8)], float), 96)
    a = np.arccos((36.0 - 40.0) / 25.0)            # where the arc's centreline reaches r = 36
    tube_v, tube_f = bent_tube(25.0, 4.0, np.array([40.0, 0.0, 47.5]), -a, a)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(body_v, body_f.astype(np.int32)))
    ms.add_mesh(pymeshlab.Mesh(tube_v, tube_f.astype(np.int32)))
    ms.generate_boolean_union(first_mesh=0, second_mesh=1)
    m = ms.current_mesh()
    v, f = m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64)
    return Mesh(v - 0.5 * (v.min(0) + v.max(0)), f)


# --- checks ----------------------------------------------------------------------------------

def apply(T: np.ndarray, x: np.ndarray) -> np.ndarray:
    return x @ T[:3, :3].T + T[:3, 3]


def assert_maps_onto_itself(mesh: Mesh, T: np.ndarray, rel: float = 2e-3) -> None:
    """Independent check (shape.chamfer on fresh samples, point-to-point): the transformed
    surface is as close to the surface as a second sampling of the surface itself is."""
    a, b = sample_surface(mesh, 3000, seed=11), sample_surface(mesh, 3000, seed=12)
    diameter = compute_model_info(mesh).diameter_mm
    assert chamfer(apply(T, a), b) <= chamfer(a, b) + rel * diameter
    assert np.allclose(T[3], [0, 0, 0, 1]) and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    assert np.linalg.det(T[:3, :3]) > 0


def assert_same_rotations(found: list[np.ndarray], expected: list[np.ndarray], deg: float = 0.5) -> None:
    """The found transforms' rotations are the expected ones, one to one (within ``deg``)."""
    assert len(found) == len(expected), f"{len(found)} symmetries, expected {len(expected)}"
    left = list(expected)
    for T in found:
        d = [rotation_distance_deg(T[:3, :3], R) for R in left]
        assert min(d) < deg, f"unexpected rotation {axis_angle(T[:3, :3])}"
        left.pop(int(np.argmin(d)))


def conj(P: np.ndarray, Rs: list[np.ndarray]) -> list[np.ndarray]:
    """Rotations of the model frame, seen after the pose P: P R P^T."""
    return [P @ R @ P.T for R in Rs]


X, Y, Z = np.eye(3)


@pytest.fixture
def pose(rng) -> tuple[np.ndarray, np.ndarray]:
    return random_rotations(rng, 1)[0], np.array([5.0, -3.0, 12.0])


# --- shapes with known answers ---------------------------------------------------------------

def test_box_with_three_distinct_sides_has_exactly_its_three_pi_rotations(pose):
    P, t = pose
    base = box(40.0, 60.0, 100.0)
    mesh = posed(base, P, t)
    discrete, continuous = detect_symmetries(mesh)
    assert continuous == []
    assert_same_rotations(discrete, conj(P, [rotation_about(a, np.pi) for a in (X, Y, Z)]))
    corners = np.unique(mesh.vertices[:8].round(6), axis=0)   # extrude_x: the 8 corners come first
    for T in discrete:
        assert_maps_onto_itself(mesh, T)
        # Exact for a CAD box: each symmetry permutes its corners and fixes its centre t.
        moved = apply(T, corners)
        assert np.abs(moved[:, None, :] - corners[None]).max(axis=2).min(axis=1).max() < 1e-6
        assert np.allclose(apply(T, t[None])[0], t, atol=1e-6)


def test_square_prism_has_the_seven_non_identity_elements_of_its_dihedral_group(pose):
    P, t = pose
    mesh = posed(box(100.0, 40.0, 40.0), P, t)            # long axis x, square cross-section
    sym = detect_symmetries(mesh)
    assert sym.continuous == []
    diagonals = [(Y + Z) / np.sqrt(2), (Y - Z) / np.sqrt(2)]
    expected = [rotation_about(X, k * np.pi / 2) for k in (1, 2, 3)] + \
               [rotation_about(a, np.pi) for a in (Y, Z, *diagonals)]
    assert_same_rotations(sym.discrete, conj(P, expected))
    for T in sym.discrete:
        assert_maps_onto_itself(mesh, T)
        assert np.allclose(apply(T, t[None])[0], t, atol=1e-6)


def test_cube_gets_the_full_rotation_group_through_products_of_generators():
    sym = detect_symmetries(box(50.0, 50.0, 50.0))
    assert len(sym.discrete) == 23                        # the cube's 24 rotations minus the identity
    angles = sorted(round(np.degrees(axis_angle(T[:3, :3])[1])) for T in sym.discrete)
    assert angles.count(120) == 8 and angles.count(90) == 6 and angles.count(180) == 9


def test_cylinder_is_continuous_about_its_axis_plus_a_perpendicular_flip(pose):
    P, t = pose
    mesh = posed(Mesh(*cylinder(30.0, -40.0, 40.0, 256)), P, t)
    sym = detect_symmetries(mesh)
    assert len(sym.continuous) == 1
    c = sym.continuous[0]
    axis = P @ Z
    assert abs(abs(float(c.axis @ axis)) - 1.0) < 1e-6 and np.isclose(np.linalg.norm(c.axis), 1.0)
    # The offset lies on the axis (the line through t along P z), its point closest to the origin.
    off_line = (c.offset_mm - t) - axis * (axis @ (c.offset_mm - t))
    assert np.linalg.norm(off_line) < 1e-3 and abs(float(c.offset_mm @ c.axis)) < 1e-6
    # A closed cylinder also flips: one pi rotation about an axis perpendicular to the axis,
    # through the centre (BOP composes it with the rotations about the continuous axis).
    assert len(sym.discrete) == 1
    T = sym.discrete[0]
    b, angle = axis_angle(T[:3, :3])
    assert np.isclose(angle, np.pi) and abs(float(b @ axis)) < 1e-6
    assert np.allclose(apply(T, t[None])[0], t, atol=1e-3)
    assert_maps_onto_itself(mesh, T)


def test_detected_symmetries_expand_as_bop_does_into_transforms_that_all_fit(pose):
    """BOP's tools (here dltpose.eval.errors, as bop_toolkit) compose each discrete symmetry with
    the rotations about each continuous axis: the single flip recorded for a cylinder then
    stands for all of its flips."""
    from dltpose.eval.errors import symmetry_transforms

    P, t = pose
    mesh = posed(Mesh(*cylinder(30.0, -40.0, 40.0, 256)), P, t)
    sym = detect_symmetries(mesh)
    info = compute_model_info(mesh)
    info.symmetries_discrete, info.symmetries_continuous = sym.discrete, sym.continuous
    transforms = symmetry_transforms(info, max_sym_disc_step=0.125)
    assert len(transforms) == 52                          # (identity + flip) x ceil(pi / 0.125) rotations
    for T in transforms:
        assert_maps_onto_itself(mesh, T)


def test_mug_with_a_handle_has_no_symmetry():
    mesh = mug()
    edges = np.sort(np.concatenate([mesh.faces[:, [0, 1]], mesh.faces[:, [1, 2]], mesh.faces[:, [2, 0]]]), axis=1)
    assert (np.unique(edges, axis=0, return_counts=True)[1] == 2).all()      # one watertight solid
    sym = detect_symmetries(mesh)
    assert not sym.is_symmetric
    # Why the peak test is there: about the body axis, the handle (4 % of the area) leaves the
    # mean deviation under the 1 % tolerance; only the peak deviation sees it.
    diameter = compute_model_info(mesh).diameter_mm
    T = np.eye(4)
    T[:3, :3] = rotation_about(Z, np.pi / 2)
    T[:3, 3] = np.array([-14.5, 0, 0]) - T[:3, :3] @ [-14.5, 0, 0]
    mean, peak = surface_deviation(mesh, T)
    assert mean < 0.01 * diameter and peak > 0.1 * diameter


def test_builtin_icbin_cup_is_continuous_about_z_and_carton_has_none():
    cup = detect_symmetries(make_coffee_cup())
    assert len(cup.continuous) == 1 and cup.discrete == []     # open cup: no flip
    assert np.allclose(cup.continuous[0].axis, [0, 0, 1], atol=1e-6)
    assert np.allclose(cup.continuous[0].offset_mm, 0, atol=1e-3)
    # The carton's body alone would have the pi rotation about z; its off-centre cap breaks it.
    carton = detect_symmetries(make_juice_carton())
    assert not carton.is_symmetric


def test_refinement_recovers_a_misaligned_axis():
    """A candidate axis 3 degrees off (as a scan's box axes can be) fails as it is and is
    refined onto the true one (the exact angle kept)."""
    mesh = box(40.0, 60.0, 100.0)
    s = _Surface(mesh, 4000, 40000, 0, None)
    p = _Params(0.01 * s.diameter, 0.03 * s.diameter, 0.995, refine=True, refine_gate=3.0)
    s.cap = 3.0 * 0.03 * s.diameter + s.spacing
    tilted = rotation_about(Y, np.radians(3.0)) @ Z
    centre = np.array([1.0, -1.0, 0.5])
    R = rotation_about(tilted, np.pi)
    assert not p.passes(s.deviation(R, centre - R @ centre, p.quantile))
    axis, point, dev = _try_rotation(s, p, tilted, np.pi, [centre])
    assert np.degrees(np.arccos(abs(axis @ Z))) < 0.2 and np.linalg.norm(point[:2]) < 0.2
    assert p.passes(dev)
    assert _try_rotation(s, p, tilted, np.pi / 2, [centre]) is None          # not a 4-fold axis
    # Same for a surface of revolution, tilted 2 degrees and shifted 1 mm.
    cyl = Mesh(*cylinder(30.0, -40.0, 40.0, 256))
    s = _Surface(cyl, 4000, 40000, 0, None)
    p = _Params(0.01 * s.diameter, 0.03 * s.diameter, 0.995, refine=True, refine_gate=3.0)
    s.cap = 3.0 * 0.03 * s.diameter + s.spacing
    axis, point, _ = _try_continuous(s, p, rotation_about(X, np.radians(2.0)) @ Z, [np.array([1.0, 0.0, 0.0])])
    assert np.degrees(np.arccos(abs(axis @ Z))) < 0.2 and np.linalg.norm(point[:2]) < 0.2


def test_detection_is_deterministic_and_unpacks():
    mesh = box(40.0, 60.0, 100.0)
    a, b = detect_symmetries(mesh), detect_symmetries(mesh)
    assert all(np.array_equal(x, y) for x, y in zip(a.discrete, b.discrete)) and len(a.discrete) == 3
    discrete, continuous = a
    assert discrete is a.discrete and continuous is a.continuous


# --- real YCB-V scans ------------------------------------------------------------------------

def test_ycbv_master_chef_can_is_continuous_about_its_long_axis(ycbv_models):
    mesh = bop.load_model(ycbv_models / "obj_000001.ply")
    sym = detect_symmetries(mesh)
    assert len(sym.continuous) == 1
    c = sym.continuous[0]
    assert np.degrees(np.arccos(abs(c.axis[2]))) < 1.0           # the model z axis, approximately
    assert np.linalg.norm(c.offset_mm[:2]) < 2.0                  # through the model origin (mm)
    # Geometrically the can also flips end over end (its two rims are alike within 1.5 % of
    # the diameter); any flip reported is a pi rotation about a perpendicular axis that
    # crosses the can's axis.
    for T in sym.discrete:
        b, angle = axis_angle(T[:3, :3])
        assert np.isclose(angle, np.pi) and abs(float(b @ c.axis)) < 1e-6
        assert_maps_onto_itself(mesh, T, rel=5e-3)


def test_ycbv_cracker_box_has_the_three_pi_rotations_geometrically(ycbv_models):
    """BOP lists no symmetry for the cracker box: its print tells the poses apart. Geometry
    alone cannot see texture, so detection finds the box's three pi rotations."""
    mesh = bop.load_model(ycbv_models / "obj_000002.ply")
    assert not bop.load_models_info(ycbv_models / "models_info.json")[2].is_symmetric
    sym = detect_symmetries(mesh)
    assert sym.continuous == []
    assert_same_rotations(sym.discrete, [rotation_about(a, np.pi) for a in (X, Y, Z)], deg=2.0)
    for T in sym.discrete:
        assert_maps_onto_itself(mesh, T, rel=1e-2)                # a bulging cardboard box


# --- the command line ------------------------------------------------------------------------

def test_models_info_cli_writes_detected_symmetries(tmp_path):
    models = tmp_path / "models"
    bop.write_ply(models / "obj_000001.ply", make_coffee_cup())
    bop.write_ply(models / "obj_000002.ply", make_juice_carton())
    # A symmetry recorded for the carton is replaced by what detection finds (none).
    (models / "models_info.json").write_text('{"2": {"diameter": 1.0, "min_x": 0, "min_y": 0, "min_z": 0, '
                                             '"size_x": 0, "size_y": 0, "size_z": 0, "symmetries_continuous": '
                                             '[{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}}')
    r = run_module("dltpose.models_info", "--models", str(models), "--symmetries")
    assert r.returncode == 0, r.stderr
    assert "continuous about [0, 0, 1]" in r.stdout
    info = bop.load_models_info(models / "models_info.json")
    assert len(info[1].symmetries_continuous) == 1 and info[1].symmetries_discrete == []
    assert np.allclose(info[1].symmetries_continuous[0].axis, [0, 0, 1], atol=1e-6)
    assert np.allclose(info[1].symmetries_continuous[0].offset_mm, 0, atol=1e-3)
    assert not info[2].is_symmetric
    # Discrete symmetries are written as BOP's row-wise 4x4 (t in mm) and read back.
    bop.write_ply(models / "obj_000003.ply", box(40.0, 60.0, 100.0))
    out = tmp_path / "info.json"
    r = run_module("dltpose.models_info", "--models", str(models), "--out", str(out), "--symmetries",
                   "--symmetry-tol", "0.01", "--symmetry-peak-tol", "0.03")
    assert r.returncode == 0, r.stderr
    info = bop.load_models_info(out)
    assert_same_rotations(info[3].symmetries_discrete, [rotation_about(a, np.pi) for a in (X, Y, Z)])
    # The tolerances without --symmetries are a usage error (exit 2, one line).
    r = run_module("dltpose.models_info", "--models", str(models), "--symmetry-tol", "0.02")
    assert r.returncode == 2 and "only apply with --symmetries" in r.stderr
