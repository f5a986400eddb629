"""BOP pose errors (dltpose.eval.errors) and the numpy z-buffer (dltpose.eval.depth_render),
against hand-computed cases and independent computations (plain loops, ray casting)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from scipy.spatial.distance import cdist

import dltpose.eval.depth_render as depth_render
import dltpose.eval.errors as E
from dltpose.bop.models_info import ContinuousSymmetry, ModelInfo
from dltpose.bop.ply import Mesh
from dltpose.eval.depth_render import BOP_PIXEL_OFFSET, DepthRenderer, render_depth
from dltpose.geometry.rotations import rotation_from_axis_angle

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])


def rot(axis, angle) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    return rotation_from_axis_angle(a / np.linalg.norm(a) * angle)


def about_point(R: np.ndarray, c) -> np.ndarray:
    """4x4 rotation R about the point c (mm)."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.asarray(c, float) - R @ np.asarray(c, float)
    return T


def info(disc=(), cont=()) -> ModelInfo:
    return ModelInfo(100.0, np.zeros(3), np.ones(3), symmetries_discrete=list(disc),
                     symmetries_continuous=[ContinuousSymmetry(np.asarray(a, float), np.asarray(o, float))
                                            for a, o in cont])


def apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def same_point_set(a: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> bool:
    d = cdist(a, b)
    return bool((d.min(axis=1) < tol).all() and (d.min(axis=0) < tol).all())


# ----------------------------------------------------------------------------- constants


def test_constants_are_built_as_the_toolkit_builds_them():
    assert len(E.VSD_TAUS) == 10 and E.VSD_TAUS[0] == 0.05 and E.VSD_TAUS[-1] == 0.5
    # np.arange accumulates: the third tau is not the literal 0.15 (a score at exactly 0.15 differs).
    assert E.VSD_TAUS[2] == 0.05 + 2 * 0.05 == 0.15000000000000002
    assert np.array_equal(E.CORRECT_TH_VSD, E.VSD_TAUS) and np.array_equal(E.CORRECT_TH_MSSD, E.VSD_TAUS)
    assert E.CORRECT_TH_MSPD.tolist() == [5, 10, 15, 20, 25, 30, 35, 40, 45, 50]
    assert E.MAX_SYM_DISC_STEP == 0.01 and E.VISIB_GT_MIN == 0.1
    assert E.vsd_delta_mm("itodd") == 5.0
    assert all(E.vsd_delta_mm(d) == 15.0 for d in ("lmo", "tless", "ycbv", "hb", "icbin", "tudl", "hope", "xyz"))


# ----------------------------------------------------------------------------- symmetries


def test_no_or_only_discrete_symmetries_give_identity_then_the_list():
    assert np.array_equal(E.symmetry_transforms(None), np.eye(4)[None])
    assert np.array_equal(E.symmetry_transforms(info()), np.eye(4)[None])
    flip = about_point(rot([1, 0, 0], np.pi), [0, 0, 5.0])
    S = E.symmetry_transforms(info(disc=[flip]))
    assert S.shape == (2, 4, 4) and np.array_equal(S[0], np.eye(4)) and np.array_equal(S[1], flip)


def test_continuous_symmetry_is_315_steps_from_the_identity_about_the_offset_axis():
    axis, offset = np.array([0.0, 0.0, 2.0]), np.array([10.0, -5.0, 3.0])   # axis not unit length
    S = E.symmetry_transforms(info(cont=[(axis, offset)]))
    n = math.ceil(math.pi / 0.01)
    assert n == 315 and S.shape == (315, 4, 4)
    assert np.allclose(S[0], np.eye(4), atol=1e-15)              # i = 0 is included
    for i in (1, 2, 157, 314):
        assert np.allclose(S[i], about_point(rot([0, 0, 1], i * 2 * np.pi / 315), offset), atol=1e-12)
    assert np.allclose(apply_all(S, offset), offset, atol=1e-9)  # every step fixes the axis point
    assert np.allclose(S[:, :3, :3] @ np.array([0, 0, 1.0]), [0, 0, 1], atol=1e-12)
    angles = np.arccos(np.clip((np.trace(S[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1))
    i = np.arange(315)
    assert np.allclose(angles, np.minimum(i, 315 - i) * 2 * np.pi / 315, atol=1e-7)


def apply_all(S: np.ndarray, p: np.ndarray) -> np.ndarray:
    return np.einsum("sij,j->si", S[:, :3, :3], p) + S[:, :3, 3]


def test_discrete_and_continuous_combine_discrete_major():
    flip = about_point(rot([1, 0, 0], np.pi), [0, 0, 0])
    sym = info(disc=[flip], cont=[([0, 0, 1], [0, 0, 0])])
    S = E.symmetry_transforms(sym, max_sym_disc_step=0.25)     # ceil(pi / 0.25) = 13 steps
    assert S.shape == (26, 4, 4)
    for i in range(13):
        C = about_point(rot([0, 0, 1], i * 2 * np.pi / 13), [0, 0, 0])
        assert np.allclose(S[i], C, atol=1e-12)                # identity x each step
        assert np.allclose(S[13 + i], C @ flip, atol=1e-12)    # then the flip x each step
    # The raw models_info.json entry gives the same list.
    raw = {"symmetries_discrete": [flip.ravel().tolist()],
           "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    assert np.allclose(E.symmetry_transforms(raw, 0.25), S)


def test_skip_zero_step_reproduces_the_old_toolkit_without_the_identity():
    sym = info(cont=[([0, 1, 0], [1.0, 2.0, 3.0])])
    old = E.symmetry_transforms(sym, skip_zero_step=True)
    assert old.shape == (314, 4, 4)
    assert np.allclose(old, E.symmetry_transforms(sym)[1:])
    assert min(np.abs(T - np.eye(4)).max() for T in old) > 1e-3     # the identity is absent
    # ... so a perfect estimate of a continuously symmetric object got MSSD > 0 there.
    pts = np.random.default_rng(0).normal(size=(200, 3)) * 30
    R, t = rot([1, 2, 3], 0.4), np.array([0, 0, 700.0])
    assert E.mssd(R, t, R, t, pts, old) > 0.1 and E.mssd(R, t, R, t, pts, E.symmetry_transforms(sym)) == 0.0


def test_every_transform_maps_a_symmetric_cylinder_and_box_onto_themselves():
    # A 13-sided prism with its axis along z through c: invariant to the 13 steps of 2 pi / 13
    # (what max_sym_disc_step = 0.25 discretises to) and to the flip about x through c.
    c = np.array([10.0, -5.0, 2.0])
    prism = trimesh.creation.cylinder(radius=30.0, height=80.0, sections=13).vertices + c
    flip = about_point(rot([1, 0, 0], np.pi), c)
    S = E.symmetry_transforms(info(disc=[flip], cont=[([0, 0, 1], c)]), max_sym_disc_step=0.25)
    assert len(S) == 26
    for T in S:
        assert same_point_set(apply(T, prism), prism, 1e-9)
    # A box: rotations by pi about each axis through its centre.
    box = trimesh.creation.box(extents=(50, 30, 40)).vertices + c
    disc = [about_point(rot(a, np.pi), c) for a in ([1, 0, 0], [0, 1, 0], [0, 0, 1])]
    S = E.symmetry_transforms(info(disc=disc))
    assert len(S) == 4
    for T in S:
        assert same_point_set(apply(T, box), box)
    # ... while a rotation that is not a symmetry does not map it onto itself.
    assert not same_point_set(apply(about_point(rot([0, 0, 1], np.pi / 2), c), box), box)


# ----------------------------------------------------------------------------- MSSD, MSPD, ADD, ADI


def box_points() -> np.ndarray:
    return trimesh.creation.box(extents=(50, 30, 40)).vertices


def test_identity_pose_gives_zero_for_every_error():
    pts = box_points()
    syms = E.symmetry_transforms(info(disc=[about_point(rot([0, 0, 1], np.pi), [0, 0, 0])]))
    R, t = rot([0.3, -1, 0.2], 1.1), np.array([12.0, -30.0, 650.0])
    assert E.mssd(R, t, R, t, pts, syms) == 0.0 and E.mspd(R, t, R, t, K, pts, syms) == 0.0
    assert E.add(R, t, R, t, pts) == 0.0 and E.adi(R, t, R, t, pts) == 0.0


def test_pure_translation_gives_its_length_for_mssd_and_add():
    pts = box_points()
    R, t = rot([1, 1, 0], 0.5), np.array([0.0, 0.0, 800.0])
    dt = np.array([3.0, 0.0, 4.0])                              # 5 mm
    assert np.isclose(E.mssd(R, t + dt, R, t, pts), 5.0, atol=1e-12)
    assert np.isclose(E.add(R, t + dt, R, t, pts), 5.0, atol=1e-12)


def test_discrete_symmetry_rotation_is_free_for_mssd_but_not_for_add():
    c = np.array([5.0, 0.0, 0.0])
    pts = box_points() + c
    flip = about_point(rot([0, 0, 1], np.pi), c)
    syms = E.symmetry_transforms(info(disc=[flip]))
    R_g, t_g = rot([1, -2, 0.5], 0.8), np.array([20.0, 10.0, 700.0])
    R_e, t_e = R_g @ flip[:3, :3], R_g @ flip[:3, 3] + t_g     # the twin pose
    assert E.mssd(R_e, t_e, R_g, t_g, pts, syms) < 1e-9
    assert E.mspd(R_e, t_e, R_g, t_g, K, pts, syms) < 1e-9
    assert E.mssd(R_e, t_e, R_g, t_g, pts) > 40                # not symmetric without the list
    # ADD: each corner moves to the opposite one in x, y: distance 2 * hypot(25, 15) for all.
    assert np.isclose(E.add(R_e, t_e, R_g, t_g, pts), 2 * math.hypot(25, 15))
    assert E.adi(R_e, t_e, R_g, t_g, pts) < 1e-9               # the point set maps onto itself


def test_mspd_of_a_shift_parallel_to_the_image_is_fx_dx_over_z_of_the_nearest_point():
    pts = np.array([[0.0, 0, 0], [40, 0, 0], [0, 40, 0], [10, 10, -100]])
    R, t = np.eye(3), np.array([0.0, 0.0, 1000.0])             # depths 1000 and 900 mm
    dx = np.array([2.0, 0.0, 0.0])
    assert np.isclose(E.mspd(R, t + dx, R, t, K, pts), 600 * 2 / 900, atol=1e-9)
    assert np.isclose(E.mspd(R, t + dx, R, t, K, pts[:3]), 600 * 2 / 1000, atol=1e-9)


def test_adi_averages_gt_points_to_their_nearest_estimated_point():
    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.normal(size=(30, 3)) * [60, 5, 5], rng.normal(size=(5, 3)) * 5 + [0, 80, 0]])
    R_g, t_g = np.eye(3), np.array([0, 0, 600.0])
    R_e, t_e = rot([0, 0, 1], 0.6), np.array([10, 0, 610.0])
    g, e = pts @ R_g.T + t_g, pts @ R_e.T + t_e
    gt_to_est, est_to_gt = cdist(g, e).min(axis=1).mean(), cdist(e, g).min(axis=1).mean()
    assert abs(gt_to_est - est_to_gt) > 0.5                     # the direction matters here
    assert np.isclose(E.adi(R_e, t_e, R_g, t_g, pts), gt_to_est, rtol=1e-12)


def loop_mssd_mspd(R_e, t_e, R_g, t_g, pts, syms):
    """The definition, one symmetry and one point at a time."""
    def proj(p):
        q = K @ p
        return q[:2] / q[2]
    best3, best2 = np.inf, np.inf
    for S in syms:
        worst3 = worst2 = 0.0
        for x in pts:
            pe = R_e @ x + t_e
            pg = R_g @ (S[:3, :3] @ x + S[:3, 3]) + t_g
            worst3 = max(worst3, float(np.linalg.norm(pe - pg)))
            worst2 = max(worst2, float(np.linalg.norm(proj(pe) - proj(pg))))
        best3, best2 = min(best3, worst3), min(best2, worst2)
    return best3, best2


def test_vectorised_mssd_mspd_equal_a_plain_loop_also_across_chunks(monkeypatch):
    rng = np.random.default_rng(7)
    pts = rng.normal(size=(40, 3)) * 30
    syms = E.symmetry_transforms(info(disc=[about_point(rot([1, 0, 0], np.pi), [0, 0, 1.0])],
                                      cont=[([0, 0.3, 1], [2.0, 1.0, 0])]), max_sym_disc_step=0.4)
    assert len(syms) == 16
    for k in range(3):
        R_g, t_g = rot(rng.normal(size=3), 1.0 + k), np.array([10.0, -20.0, 600.0])
        R_e, t_e = R_g @ rot(rng.normal(size=3), 0.2), t_g + rng.normal(size=3) * 5
        ref3, ref2 = loop_mssd_mspd(R_e, t_e, R_g, t_g, pts, syms)
        assert np.isclose(E.mssd(R_e, t_e, R_g, t_g, pts, syms), ref3, rtol=1e-12)
        assert np.isclose(E.mspd(R_e, t_e, R_g, t_g, K, pts, syms), ref2, rtol=1e-12)
        monkeypatch.setattr(E, "_CHUNK_POINTS", 90)                # 2 symmetries per chunk
        assert np.isclose(E.mssd(R_e, t_e, R_g, t_g, pts, syms), ref3, rtol=1e-12)
        assert np.isclose(E.mspd(R_e, t_e, R_g, t_g, K, pts, syms), ref2, rtol=1e-12)
        monkeypatch.undo()


def test_branch_and_bound_equals_the_full_minimum_over_hundreds_of_symmetries():
    """With many points and a continuous symmetry, mssd / mspd visit symmetries by a lower
    bound and stop early: the result must be the full min-max, bit for bit."""
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(3000, 3)) * np.array([40.0, 40.0, 70.0])
    syms = E.symmetry_transforms(info(cont=[([0, 0, 1.0], [0, 0, 0])]))
    assert len(syms) == 315
    for k in range(6):
        R_g, t_g = rot(rng.normal(size=3), 0.5 + k), np.array([30.0, -10.0, 700.0])
        R_e, t_e = R_g @ rot(rng.normal(size=3), 0.05 * k), t_g + rng.normal(size=3) * 4
        Rs, ts = E._gt_poses(R_g, t_g, syms)
        est3 = E.transform_points(R_e, t_e, pts)
        full3 = np.sqrt(E._sq_max_dist(est3, pts, Rs, ts, None).min())
        est2 = E.project_points(K, est3)
        full2 = np.sqrt(E._sq_max_dist(est2, pts, Rs, ts, K).min())
        assert E.mssd(R_e, t_e, R_g, t_g, pts, syms) == full3
        assert E.mspd(R_e, t_e, R_g, t_g, K, pts, syms) == full2


def test_pose_error_module_keeps_its_old_interface():
    from dltpose import pose_error

    pts = box_points()
    R, t = np.eye(3), np.array([0.0, 0, 1000])
    assert pose_error.mssd is E.mssd and pose_error.symmetry_transforms is E.symmetry_transforms
    assert np.isclose(pose_error.mspd(R, t + [1, 0, 0], R, t, pts, K), E.mspd(R, t + [1, 0, 0], R, t, K, pts))


# ----------------------------------------------------------------------------- shortcuts


def test_sphere_shortcuts_by_hand():
    t = np.array([0.0, 0.0, 500.0])
    assert E.spheres_overlap(100.0, t, t + [0, 99.9, 0]) and not E.spheres_overlap(100.0, t, t + [0, 100.0, 0])
    # Radius 50 at z = 500 both: overlap iff x / 500 < 50 * 2 / 500, i.e. x < 100 mm.
    assert E.sphere_projections_overlap(50.0, t, t + [99.0, 0, 0])
    assert not E.sphere_projections_overlap(50.0, t, t + [101.0, 0, 0])
    assert not E.sphere_projections_overlap(50.0, t, [0.0, 0.0, 0.0])            # z = 0
    # Far in depth but on the same ray: the projections overlap.
    assert E.sphere_projections_overlap(50.0, t, [0.0, 0.0, 5000.0])
    pts, R = box_points(), np.eye(3)
    far = t + [0, 0, 150.0]
    assert E.mssd_bop(R, far, R, t, pts, None, 100.0) == math.inf
    assert E.add_bop(R, far, R, t, pts, 100.0) == math.inf and E.adi_bop(R, far, R, t, pts, 100.0) == math.inf
    assert np.isclose(E.mssd_bop(R, far, R, t, pts, None, 200.0), 150.0)
    assert np.isclose(E.add_bop(R, far, R, t, pts, 200.0), 150.0)


def test_vsd_bop_is_one_without_rendering_when_the_projections_do_not_overlap():
    def never():
        raise AssertionError("rendered although the sphere projections do not overlap")

    z = np.zeros((4, 4))
    e = E.vsd_bop([0, 0, 500.0], [200.0, 0, 500.0], 100.0, never, never, z, 15.0)
    assert e.tolist() == [1.0] * 10
    d = np.full((4, 4), 500.0)
    assert E.vsd_bop([0, 0, 500.0], [1.0, 0, 500.0], 100.0, lambda: d, lambda: d, d, 15.0).tolist() == [0.0] * 10


# ----------------------------------------------------------------------------- VSD


def test_depth_to_dist_is_the_norm_of_the_back_projected_point():
    Kd = np.array([[500.0, 0, 2.0], [0, 400.0, 1.0], [0, 0, 1]])
    depth = np.array([[1000.0, 0, 800, 1000, 1200], [1000, 1000, 1000, 0, 1000], [900, 900, 900, 900, 900]],
                     dtype=np.float32)
    dist = E.depth_to_dist(depth, Kd)
    assert dist.dtype == np.float64 and dist.shape == depth.shape
    assert dist[1, 2] == 1000.0 and dist[0, 1] == 0.0 and dist[1, 3] == 0.0   # principal point; holes
    assert np.isclose(dist[1, 4], 1000 * math.sqrt(1 + (2 / 500) ** 2), rtol=1e-15)
    for v in range(3):
        for u in range(5):
            p = np.linalg.solve(Kd, [u, v, 1.0]) * depth[v, u]
            assert np.isclose(dist[v, u], np.linalg.norm(p), rtol=1e-12)


def rect(shape, rows, cols, value) -> np.ndarray:
    a = np.zeros(shape)
    a[rows, cols] = value
    return a


def test_vsd_identical_poses_is_zero_and_empty_union_is_one():
    d = rect((20, 20), slice(2, 12), slice(3, 15), 500.0)
    test = np.where(d > 0, d, 1000.0)
    assert E.vsd(d, d, test, 15.0, E.VSD_TAUS, 100.0).tolist() == [0.0] * 10
    z = np.zeros((20, 20))
    assert E.vsd(z, z, test, 15.0, E.VSD_TAUS, 100.0).tolist() == [1.0] * 10


def test_vsd_with_an_occluder_and_missing_depth_by_counting_pixels():
    shape = (10, 20)
    gt = rect(shape, slice(0, 10), slice(0, 10), 500.0)           # object: columns 0-9
    est = rect(shape, slice(0, 10), slice(3, 13), 505.0)          # shifted 3 columns, 5 mm behind
    test = np.full(shape, 1000.0)                                  # background wall
    test[:, 5:10] = 500.0                                          # the object where it is seen
    test[:, 0:5] = 400.0                                           # an occluder over columns 0-4
    # visible gt: columns 5-9 (500 - 400 > delta elsewhere) = 50 px; visible est: columns 5-12
    # (in front of the wall, or within delta of the object) = 80 px; both: 50 px, all 5 mm apart.
    e = E.vsd(est, gt, test, 15.0, E.VSD_TAUS, 100.0)
    expected = [(50 + 30) / 80] + [30 / 80] * 9                     # 5 / 100 >= tau only for 0.05
    assert np.allclose(e, expected, rtol=0, atol=1e-15)
    # Missing depth counts as visible: rows 0-1 of the occluded columns have no measurement.
    test[0:2, 0:5] = 0.0
    # gt visible 50 + 10 = 60 px; est visible 80 + 4 (columns 3-4 in rows 0-1) = 84 px;
    # both 54; union 90.
    e = E.vsd(est, gt, test, 15.0, E.VSD_TAUS, 100.0)
    assert np.allclose(e, [1.0] + [36 / 90] * 9, rtol=0, atol=1e-15)
    # Without the diameter the distances stay in mm (5 mm >= every tau).
    assert np.allclose(E.vsd(est, gt, test, 15.0, E.VSD_TAUS), 1.0)


def test_vsd_estimate_hidden_behind_the_scene_and_estimate_seen_through_the_gt():
    shape = (10, 20)
    gt = rect(shape, slice(0, 10), slice(0, 10), 500.0)
    test = np.where(gt > 0, 500.0, 300.0)                           # an occluder right of the object
    est = rect(shape, slice(0, 10), slice(10, 20), 500.0)          # entirely behind the occluder
    assert np.allclose(E.vsd(est, gt, test, 15.0, E.VSD_TAUS, 100.0), 1.0)   # union = gt, no overlap
    # An estimate 35 mm behind the gt surface fails its own visibility test (35 > delta) but is
    # visible where the gt is: the intersection is the whole gt, 35 mm = 0.35 diameters apart.
    est = rect(shape, slice(0, 10), slice(0, 10), 535.0)
    e = E.vsd(est, gt, test, 15.0, E.VSD_TAUS, 100.0)
    assert E.VSD_TAUS[6] > 35 / 100                                  # arange's 0.35000000000000003
    assert e.tolist() == [1.0] * 6 + [0.0] * 4                      # 0.35 >= tau for the first six


def loop_vsd(d_est, d_gt, d_test, delta, taus, diameter):
    """The definition pixel by pixel (float32 visibility difference as the toolkit takes it)."""
    f = np.float32
    visib_gt, visib_est = np.zeros(d_gt.shape, bool), np.zeros(d_gt.shape, bool)
    for idx in np.ndindex(d_gt.shape):
        visib_gt[idx] = d_gt[idx] > 0 and (f(d_gt[idx]) - f(d_test[idx]) <= f(delta) or d_test[idx] == 0)
    for idx in np.ndindex(d_gt.shape):
        own = d_est[idx] > 0 and (f(d_est[idx]) - f(d_test[idx]) <= f(delta) or d_test[idx] == 0)
        visib_est[idx] = own or (visib_gt[idx] and d_est[idx] > 0)
    union = int((visib_gt | visib_est).sum())
    inter = visib_gt & visib_est
    if union == 0:
        return [1.0] * len(taus)
    dists = np.abs(d_gt[inter] - d_est[inter]) / diameter
    return [(int((dists >= tau).sum()) + union - int(inter.sum())) / union for tau in taus]


def test_vsd_equals_the_pixel_loop_on_random_images():
    rng = np.random.default_rng(11)
    for k in range(4):
        shape = (12, 16)
        d_gt = np.where(rng.random(shape) < 0.6, rng.uniform(480, 520, shape), 0.0)
        d_est = np.where(rng.random(shape) < 0.6, rng.uniform(470, 540, shape), 0.0)
        d_test = np.where(rng.random(shape) < 0.9, rng.uniform(450, 560, shape), 0.0)
        d_test[0, :4] = d_gt[0, :4] - 15.0                            # on the delta boundary
        diameter = 60.0 + 20 * k
        assert np.allclose(E.vsd(d_est, d_gt, d_test, 15.0, E.VSD_TAUS, diameter),
                           loop_vsd(d_est, d_gt, d_test, 15.0, E.VSD_TAUS, diameter), rtol=0, atol=1e-15)


# ----------------------------------------------------------------------------- depth renderer


def facing_box(offset: float) -> np.ndarray:
    box = trimesh.creation.box(extents=(50, 30, 40))        # front face at z = 500 - 20
    return DepthRenderer(box.vertices, box.faces).render(np.eye(3), [0, 0, 500.0], K, 640, 480, pixel_offset=offset)


@pytest.mark.parametrize("offset, rows, cols", [(0.0, (222, 258), (289, 351)), (0.5, (221, 258), (289, 350))])
def test_box_facing_the_camera_renders_its_front_face_rectangle(offset, rows, cols):
    # The front face projects to u in 320 -+ 600 * 25 / 480 = [288.75, 351.25] and v in
    # 240 -+ 600 * 15 / 480 = [221.25, 258.75]; pixel (r, c) samples (c + offset, r + offset).
    depth = facing_box(offset)
    assert depth.dtype == np.float32 and depth.shape == (480, 640)
    expected = np.zeros((480, 640), bool)
    expected[rows[0]:rows[1] + 1, cols[0]:cols[1] + 1] = True
    assert np.array_equal(depth > 0, expected)
    assert np.abs(depth[expected] - 480.0).max() < 1e-4


def test_a_pixel_centre_on_the_silhouette_edge_is_covered():
    # Half width 24.8 mm at 480 mm: the edges project onto u = 289 and u = 351, pixel centres.
    box = trimesh.creation.box(extents=(49.6, 30, 40))
    depth = DepthRenderer(box.vertices, box.faces).render(np.eye(3), [0, 0, 500.0], K, 640, 480)
    cols = np.flatnonzero(depth[240] > 0)
    assert cols[0] == 289 and cols[-1] == 351


def square(side: float) -> tuple[np.ndarray, np.ndarray]:
    h = side / 2
    return np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]]), np.array([[0, 1, 2], [0, 2, 3]])


def test_tilted_plane_matches_the_ray_plane_intersection():
    V, F = square(200.0)
    R, t = rot([1, 0, 0], np.radians(20)) @ rot([0, 1, 0], np.radians(35)), np.array([10.0, -5.0, 600.0])
    depth = DepthRenderer(V, F).render(R, t, K, 640, 480)
    n, p0 = R[:, 2], t                                           # plane normal and a point (camera frame)
    v, u = np.mgrid[0:480, 0:640]
    rays = np.stack([(u - 320) / 600.0, (v - 240) / 600.0, np.ones(u.shape)], axis=-1)   # z = 1
    s = (n @ p0) / (rays @ n)                                    # ray parameter = depth (z) here
    hit = rays * s[..., None]
    local = (hit - t) @ R                                        # back in the square's frame
    margin = 100.0 - np.abs(local[..., :2]).max(axis=-1)        # > 0 inside the square
    inside, outside = margin > 1e-6, margin < -1e-6
    assert inside.sum() > 20000
    assert (depth[inside] > 0).all() and (depth[outside] == 0).all()
    assert np.abs(depth[inside] - s[inside]).max() < 1e-3


def test_nearer_surface_wins_whatever_the_winding():
    V, F = square(100.0)
    near, far = V + [20.0, 0, -100.0], V                         # near square 100 mm closer, shifted
    for flip_near in (False, True):
        Fn = F[:, ::-1] if flip_near else F
        verts = np.concatenate([far, near])
        faces = np.concatenate([F, Fn + 4])
        depth = DepthRenderer(verts, faces).render(np.eye(3), [0, 0, 600.0], K, 640, 480)
        only_far = DepthRenderer(far, F).render(np.eye(3), [0, 0, 600.0], K, 640, 480)
        only_near = DepthRenderer(near, Fn).render(np.eye(3), [0, 0, 600.0], K, 640, 480)
        both = np.where(only_near > 0, only_near, only_far)
        assert np.array_equal(depth, both)
        assert np.isclose(depth[240, 320 + 40], 500.0) and np.isclose(depth[240, 320 - 50], 600.0)


def raycast_depth(V: np.ndarray, F: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Nearest hit z of rays from the camera centre along ``dirs`` (n, 3) with z = 1 (Moller-
    Trumbore against every triangle), 0 for a miss."""
    a, e1, e2 = V[F[:, 0]], V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]
    d = dirs[:, None, :]
    p = np.cross(d, e2[None])
    det = np.einsum("rtk,tk->rt", p, e1)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -a[None]
        bu = np.einsum("rtk,tk->rt", p, -a) / det
        q = np.cross(s, e1[None])
        bv = np.einsum("rtk,rk->rt", q, dirs) / det
        tt = np.einsum("rtk,tk->rt", q, e2) / det
    hit = (np.abs(det) > 1e-12) & (bu >= 0) & (bv >= 0) & (bu + bv <= 1) & (tt > 0)
    z = np.where(hit, tt, np.inf).min(axis=1)                  # dirs have z = 1: t is the depth
    return np.where(np.isinf(z), 0.0, z)


@pytest.mark.parametrize("offset", [0.0, BOP_PIXEL_OFFSET])
def test_mesh_depth_equals_independent_ray_casting(offset):
    sphere = trimesh.creation.icosphere(subdivisions=1, radius=40.0)
    R, t = rot([1, 2, 3], 0.7), np.array([15.0, -10.0, 400.0])
    depth = DepthRenderer(sphere.vertices, sphere.faces).render(R, t, K, 640, 480, pixel_offset=offset)
    v, u = np.mgrid[170:320:3, 250:400:3]
    dirs = np.stack([(u.ravel() + offset - 320) / 600, (v.ravel() + offset - 240) / 600, np.ones(u.size)], 1)
    ref = raycast_depth(sphere.vertices @ R.T + t, sphere.faces, dirs)
    got = depth[v.ravel(), u.ravel()]
    assert (ref > 0).sum() > 500 and np.array_equal(got > 0, ref > 0)
    assert np.abs(got - ref).max() < 1e-3


def test_renderer_near_plane_offscreen_grouping_and_convenience(monkeypatch):
    V, F = square(100.0)
    R = rot([0, 1, 0], np.radians(80))                           # nearly edge-on, crosses z = 0
    assert not DepthRenderer(V, F).render(R, [0, 0, 10.0], K, 64, 48).any()
    assert not DepthRenderer(V, F).render(np.eye(3), [5000.0, 0, 600], K, 64, 48).any()   # off-screen
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=40.0)
    R, t = rot([1, 0, 1], 0.3), np.array([0.0, 10.0, 300.0])
    ref = render_depth(Mesh(sphere.vertices, sphere.faces), R, t, K, 640, 480)
    assert np.array_equal(ref, DepthRenderer(sphere.vertices, sphere.faces).render(R, t, K, 640, 480))
    monkeypatch.setattr(depth_render, "_MAX_CANDIDATES", 64)      # many small triangle groups
    assert np.array_equal(DepthRenderer(sphere.vertices, sphere.faces).render(R, t, K, 640, 480), ref)


def test_rendered_vsd_of_the_ground_truth_itself_is_zero():
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=40.0)
    ren = DepthRenderer(sphere.vertices, sphere.faces)
    R, t = rot([0, 1, 1], 0.5), np.array([-20.0, 15.0, 450.0])
    dist = E.render_dist(ren, R, t, K, 640, 480)
    assert np.array_equal(dist, E.depth_to_dist(ren.render(R, t, K, 640, 480, pixel_offset=0.5), K))
    depth_test = ren.render(R, t, K, 640, 480, pixel_offset=0.5)
    dist_test = E.depth_to_dist(depth_test, K)
    assert E.vsd_bop(t, t, 80.0, dist, dist, dist_test, 15.0).tolist() == [0.0] * 10
    # An estimate 10 mm further away: every visible pixel is about 10 mm = 0.125 diameters off.
    t2 = t * (1 + 10 / np.linalg.norm(t))
    e = E.vsd_bop(t2, t, 80.0, lambda: E.render_dist(ren, R, t2, K, 640, 480), dist, dist_test, 15.0)
    assert e[0] > 0.9 and e[1] > 0.9 and e[3] < 0.1              # taus 0.05, 0.1 vs 0.2
