"""Targets of symmetric objects (issue: discrete symmetries): the canonical symmetric pose of
:func:`dltpose.geometry.canonical_pose.target_pose` for a half-turn (C2), a plain box (D2), a square
prism (D4) and a can (a continuous axis and a flip).

(a) every symmetric twin of a view (R and R S, S in the group) gets the same target pose, hence
the same radial and NOCS maps; (b) exact radial targets -> DLT -> Umeyama give a pose whose BOP
MSSD error, over the symmetries, is below 0.1 mm for every pose, with the keypoints the project
makes (the DLT-optimised ones and the paper's Algorithm 1)."""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dltpose.bop.models_info import ContinuousSymmetry, ModelInfo
from dltpose.bop.ply import Mesh
from dltpose.datasets.builtin_models import cylinder
from dltpose.eval.errors import mssd, symmetry_transforms
from dltpose.geometry.canonical_pose import (SymmetryGroupError, canonical_discrete, close_group, symmetry_group,
                                             target_pose)
from dltpose.geometry.keypoints import make_keypoints
from dltpose.geometry.shape import sample_surface
from dltpose.pose.dlt import solve_dlt
from dltpose.pose.ransac import umeyama


def T_of(R: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    return T


def rot(axis: str, deg: float) -> np.ndarray:
    return Rotation.from_euler(axis, deg, degrees=True).as_matrix()


def box(sx: float, sy: float, sz: float, centre=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Closed box (mm), outward counter-clockwise faces."""
    c = np.asarray(centre, dtype=np.float64)
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64) * [sx / 2, sy / 2, sz / 2] + c
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = [(a, b, c_) for a, b, c_, d in quads] + [(a, c_, d) for a, b, c_, d in quads]
    return v, np.asarray(f, np.int64)


def union(*parts) -> Mesh:
    vs, fs, n = [], [], 0
    for v, f in parts:
        vs.append(v)
        fs.append(f + n)
        n += len(v)
    v = np.vstack(vs)
    return Mesh(vertices=v, faces=np.vstack(fs), colors=np.tile(np.array([180, 120, 60], np.uint8), (len(v), 1)))


def info_of(mesh: Mesh, discrete=(), axis=None) -> ModelInfo:
    v = mesh.vertices
    d = float(np.max(np.linalg.norm(v[:, None] - v[None], axis=2)))
    cont = [] if axis is None else [ContinuousSymmetry(np.asarray(axis, np.float64), np.zeros(3))]
    return ModelInfo(d, v.min(0), v.max(0) - v.min(0), [np.asarray(T, np.float64) for T in discrete], cont)


def half_turn(axis: str) -> np.ndarray:
    return T_of(rot(axis, 180))


def make_objects() -> dict[str, tuple[Mesh, ModelInfo]]:
    """{name: (mesh, models_info entry listing the whole group, as BOP does)}, mm, model frame."""
    # a tab on top leaves only the half-turn about the vertical axis, here the line x = 15, y = -10
    # (not through the origin, so that the symmetry's translation takes part)
    c2 = union(box(80, 50, 24, (15, -10, 0)), box(20, 20, 12, (15, -10, 18)))
    c2_turn = half_turn("z")
    c2_turn[:3, 3] = np.array([15.0, -10.0, 0.0]) - c2_turn[:3, :3] @ [15.0, -10.0, 0.0]
    d2 = union(box(90, 60, 30))
    d4 = union(box(40, 40, 100))
    can = union(cylinder(35.0, -50.0, 50.0, 96))
    d4_group = [T_of(rot("z", a)) for a in (90, 180, 270)] + [T_of(rot("z", a) @ rot("x", 180)) for a in (0, 90, 180, 270)]
    return {"c2": (c2, info_of(c2, [c2_turn])),
            "d2": (d2, info_of(d2, [half_turn("x"), half_turn("y"), half_turn("z")])),
            "d4": (d4, info_of(d4, d4_group)),
            "can": (can, info_of(can, [half_turn("x")], axis=[0, 0, 1]))}


OBJECTS = make_objects()


@lru_cache(maxsize=None)
def keypoints(name: str, method: str) -> np.ndarray:
    return make_keypoints(OBJECTS[name][0], method, seed=0).keypoints


def twins(info: ModelInfo, rng: np.random.Generator) -> list[np.ndarray]:
    """Symmetries S (4, 4) of the object: the discrete group, each times a random turn about the
    continuous axis when there is one."""
    g = close_group(info.symmetries_discrete, 0.01 * info.diameter_mm)
    if not info.symmetries_continuous:
        return list(g)
    a = info.symmetries_continuous[0].axis
    return [T_of(Rotation.from_rotvec(a * rng.uniform(0, 2 * np.pi)).as_matrix()) @ S for S in g]


def compose(R, t, S):
    return R @ S[:3, :3], R @ S[:3, 3] + t


def random_pose(rng):
    return Rotation.random(random_state=rng).as_matrix(), rng.uniform([-150, -150, 400], [150, 150, 900])


def test_close_group_by_hand():
    # two half-turns generate the third: the plain box's D2
    g = close_group([half_turn("x"), half_turn("y")], 0.5)
    assert len(g) == 4 and np.allclose(g[0], np.eye(4))
    assert any(np.allclose(T, half_turn("z"), atol=1e-9) for T in g)
    # a quarter turn and a flip generate the square prism's 8 (flips about the diagonals among them)
    g = close_group([T_of(rot("z", 90)), half_turn("x")], 0.5)
    assert len(g) == 8
    diag = T_of(Rotation.from_rotvec(np.pi * np.array([1.0, 1.0, 0.0]) / np.sqrt(2)).as_matrix())
    assert any(np.allclose(T, diag, atol=1e-9) for T in g)
    # rounded values as models_info files hold them land on the same elements
    rounded = [np.round(T, 4) for T in OBJECTS["d4"][1].symmetries_discrete]
    assert len(close_group(rounded, 0.5)) == 8
    # a turn about an axis off the origin: its translation composes too
    T = T_of(rot("z", 180))
    T[:3, 3] = [20.0, 0.0, 0.0]                   # the half-turn about the line x = 10, y = 0
    g = close_group([T], 0.5)
    assert len(g) == 2 and np.allclose(g[1] @ g[1], np.eye(4))
    with pytest.raises(SymmetryGroupError, match="do not close"):
        close_group([T_of(rot("z", 360 / 7))], 0.5, max_size=5)


def test_symmetry_group_with_a_continuous_axis():
    mesh, info = OBJECTS["can"]
    g = symmetry_group(info)
    assert len(g.transforms) == 2 and np.allclose(g.axis, [0, 0, 1])           # identity and the flip
    # turns about the axis listed as discrete are part of the continuous symmetry
    more = info_of(mesh, [T_of(rot("z", 90)), half_turn("x"), half_turn("y")], axis=[0, 0, 1])
    assert len(symmetry_group(more).transforms) == 2
    assert len(symmetry_group(info_of(mesh, [], axis=[0, 0, 1])).transforms) == 1   # a cup: no flip
    with pytest.raises(SymmetryGroupError, match="symmetries_discrete\\[0\\]"):
        symmetry_group(info_of(mesh, [T_of(rot("x", 90))], axis=[0, 0, 1]))
    assert symmetry_group(info_of(mesh)).trivial


def test_canonical_choice_by_hand():
    transforms = close_group([half_turn("z")], 0.5)
    # recorded at a turn of 100 degrees about z: its twin at -80 degrees is nearer the camera axes
    R, t, k = canonical_discrete(rot("z", 100), np.array([0.0, 0.0, 500.0]), transforms)
    assert k == 1 and np.allclose(R, rot("z", -80))
    assert np.allclose(t, [0, 0, 500])           # the turn is about the origin: t unchanged
    # the C2 object's turn is about the line x = 15, y = -10: the twin's origin lies at (30, -20, 0)
    R, t = target_pose(OBJECTS["c2"][1], rot("z", 100), np.array([0.0, 0.0, 500.0]))
    assert np.allclose(R, rot("z", -80)) and np.allclose(t, rot("z", 100) @ [30.0, -20.0, 0.0] + [0, 0, 500])
    # the box recorded upside down about x comes back as the identity
    info = OBJECTS["d2"][1]
    R, t = target_pose(info, rot("x", 180), np.array([10.0, 20.0, 600.0]))
    assert np.allclose(R, np.eye(3)) and np.allclose(t, [10, 20, 600])
    # the can seen along its axis: rotation 0 and no flip; flipped, the flip is undone
    info = OBJECTS["can"][1]
    R, t = target_pose(info, np.eye(3), np.array([0.0, 0.0, 500.0]))
    assert np.allclose(R, np.eye(3))
    R, t = target_pose(info, rot("x", 180), np.array([0.0, 0.0, 500.0]))
    assert np.allclose(R, np.eye(3), atol=1e-9) and np.allclose(t, [0, 0, 500])
    # no symmetry: the recorded pose itself
    R0 = rot("y", 33)
    R, t = target_pose(info_of(OBJECTS["d2"][0]), R0, np.array([1.0, 2.0, 3.0]))
    assert np.array_equal(R, R0) and np.array_equal(t, [1, 2, 3])


@pytest.mark.parametrize("name", sorted(OBJECTS))
def test_twins_get_identical_targets(name):
    mesh, info = OBJECTS[name]
    rng = np.random.default_rng(7)
    kp = keypoints(name, "optimized")
    pts = sample_surface(mesh, 300, seed=1)                         # model points, mm
    for _ in range(100):
        R, t = random_pose(rng)
        Rt, tt = target_pose(info, R, t)
        cam = pts @ R.T + t                                          # the surface the camera sees
        ref = np.linalg.norm(((cam - tt) @ Rt)[:, None] - kp[None], axis=2)
        for S in twins(info, rng):
            R2, t2 = compose(R, t, S)
            Rt2, tt2 = target_pose(info, R2, t2)
            assert np.allclose(Rt2, Rt, atol=1e-9) and np.allclose(tt2, tt, atol=1e-6), (name, S)
            # the radial maps of the same camera points
            r2 = np.linalg.norm(((cam - tt2) @ Rt2)[:, None] - kp[None], axis=2)
            assert np.abs(r2 - ref).max() < 1e-6


@pytest.mark.parametrize("method", ["optimized", "symmetric"])
@pytest.mark.parametrize("name", sorted(OBJECTS))
def test_exact_targets_give_the_pose_for_every_pose(name, method):
    """Exact radial targets -> DLT -> Umeyama: MSSD (BOP's, over the object's symmetries; the
    continuous one at a 0.1 % step, so that its discretisation stays under 0.05 mm) < 0.1 mm."""
    mesh, info = OBJECTS[name]
    kp = keypoints(name, method)
    syms = symmetry_transforms(info, max_sym_disc_step=0.001)
    pts = sample_surface(mesh, 400, seed=2)
    verts = mesh.vertices[np.random.default_rng(0).choice(len(mesh.vertices), min(100, len(mesh.vertices)), replace=False)]
    rng = np.random.default_rng(11)
    worst = 0.0
    for _ in range(100):
        R, t = random_pose(rng)
        cam = pts @ R.T + t
        Rt, tt = target_pose(info, R, t)
        radii = np.linalg.norm(((cam - tt) @ Rt)[:, None] - kp[None], axis=2)
        obj = solve_dlt(radii, kp)
        Re, te = umeyama(obj, cam)
        worst = max(worst, mssd(Re, te, R, t, verts, syms))
    assert worst < 0.1, (name, method, worst)



# --- a generated split of a custom dataset of these objects -----------------------------------------

SYM_IDS = {"c2": 1, "d2": 2, "d4": 3, "can": 4}


@pytest.fixture(scope="module")
def symparts(tmp_path_factory, render_split) -> Path:
    """``--out`` of a tiny render (pyrender, 320 x 240, 1 scene x 3 frames) of the custom dataset
    ``symparts`` (ROOT/symparts/models: the four objects above, with their models_info)."""
    from dltpose.bop.layout import models_info_path
    from dltpose.bop.models_info import save_models_info
    from dltpose.bop.ply import write_ply
    from dltpose.datasets.models_info import compute_model_info

    root = tmp_path_factory.mktemp("symroot")
    models = root / "symparts" / "models"
    infos = {}
    for name, obj_id in SYM_IDS.items():
        mesh, info = OBJECTS[name]
        write_ply(models / f"obj_{obj_id:06d}.ply", mesh)
        geo = compute_model_info(mesh)
        geo.symmetries_discrete, geo.symmetries_continuous = info.symmetries_discrete, info.symmetries_continuous
        infos[obj_id] = geo
    save_models_info(models_info_path(models), infos)
    (root / "symparts" / "dataset.yaml").write_text(
        "symmetric_obj_ids: [1, 2, 3, 4]\nrecipe:\n  instances: [4, 4]\n  duplicates: false\n  distractors: [0, 2]\n"
        "  camera_radius_m: [0.45, 0.7]\n  camera_elevation_deg: [35.0, 85.0]\n")
    return render_split(("train_pbr", 5), ("test", 6), dataset="symparts", scenes=1, frames=3, scale=0.5,
                        bop_path=root)


def test_oracle_radial_on_discrete_symmetries_scores_ar_099_without_icp(symparts, tmp_path):
    import json

    from dltpose.eval.__main__ import main as eval_main
    from dltpose.infer.command import main as infer_main
    csv = tmp_path / "oracle_symparts-test.csv"
    assert infer_main(["--oracle-radial", "--data", str(symparts), "--dataset", "symparts", "--split", "test",
                       "--no-icp", "--out", str(csv)]) == 0
    assert eval_main(["--results", str(csv), "--bop-path", str(symparts), "--split", "test",
                      "--out", str(tmp_path / "eval")]) == 0
    scores = json.loads((tmp_path / "eval" / "scores.json").read_text())
    assert sorted(int(o) for o in scores["per_object"]) == [1, 2, 3, 4]
    for obj, s in scores["per_object"].items():
        assert s["AR"] >= 0.99, (obj, s["AR"])


def test_training_targets_of_discrete_symmetries(symparts, tmp_path):
    """The samples training sees: (a) recording every pose as a symmetric twin (the same images)
    changes no target; (b) their radial maps -> DLT -> Umeyama with the EXR's camera points give the
    recorded pose up to the symmetry, MSSD < 0.1 mm. And a short training run on them works."""
    import json

    from conftest import run_module
    from dltpose.bop.gt_exr import read_gt_exr
    from dltpose.bop import layout
    from dltpose.learn.samples import InstanceDataset

    data = symparts / "symparts"
    a = InstanceDataset(data, "train_pbr", crop_size=64)
    b = InstanceDataset(data, "train_pbr", crop_size=64)
    rng = np.random.default_rng(5)
    names = {v: k for k, v in SYM_IDS.items()}
    for i, ref in enumerate(b.refs):
        S = twins(OBJECTS[names[ref.obj_id]][1], rng)
        S = S[rng.integers(1, len(S))] if len(S) > 1 else S[0]
        b._R[i], b._t[i] = compose(b._R[i], b._t[i], S)
    b._from_exr = dict.fromkeys(b._from_exr, False)   # the EXR holds the maps of a's poses, not the twins'
    seen, changed, worst = set(), 0, 0.0
    for i, ref in enumerate(a.refs):
        sa, sb = a[i], b[i]
        changed += not np.allclose(sa["R_gt"].numpy(), sb["R_gt"].numpy(), atol=1e-3)
        assert np.allclose(sa["radial"].numpy(), sb["radial"].numpy(), atol=1e-4)         # (a), dm
        m = sa["target_mask"].numpy()[0] > 0
        if m.sum() < 20:
            continue
        info = OBJECTS[names[ref.obj_id]][1]
        kp = a.specs[ref.obj_id].keypoints
        obj = solve_dlt(np.moveaxis(sa["radial"].numpy(), 0, -1)[m].astype(np.float64) * 100.0, kp)
        exr = read_gt_exr(layout.gt_exr_path(layout.scene_dir(data / "train_pbr", ref.scene_id), ref.im_id))
        rows, cols = np.meshgrid(sa["src_rows"].numpy(), sa["src_cols"].numpy(), indexing="ij")
        z = exr.depth_mm[rows[m], cols[m]].astype(np.float64)
        K = sa["K"].numpy().astype(np.float64)
        cam = np.stack([(cols[m] - K[0, 2]) * z / K[0, 0], (rows[m] - K[1, 2]) * z / K[1, 1], z], -1)
        Re, te = umeyama(obj, cam)
        err = mssd(Re, te, a._R[i], a._t[i], OBJECTS[names[ref.obj_id]][0].vertices[::4],
                   symmetry_transforms(info, max_sym_disc_step=0.001))
        worst = max(worst, err)
        seen.add(ref.obj_id)
    assert changed == len(a) and seen == {1, 2, 3, 4}
    assert worst < 0.1, worst                                                         # (b)
    r = run_module("dltpose.train", "--data", str(symparts), "--dataset", "symparts", "--backbone", "resnet18",
                   "--decoder-width", "8", "--batch-size", "4", "--crop-size", "32", "--epochs", "1",
                   "--max-steps", "2", "--per-dataset", "--out", str(tmp_path / "run"))
    assert r.returncode == 0, r.stderr[-3000:]
    card = json.loads((tmp_path / "run" / "models" / "all" / "model.json").read_text())
    assert card["obj_ids"] == [1, 2, 3, 4] and all(o["symmetric"] for o in card["objects"].values())
    assert (tmp_path / "run" / "models" / "all" / "last.pt").is_file()
