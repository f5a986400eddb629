"""ICP from several starts (the shape's half-turns), its voxel nearest-sample lookup, and the
RANSAC subset scoring that keeps the pose stage fast.

Poses map object -> camera frame, x_cam = R @ x_obj + t, all lengths in mm."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dltpose.bop.models_info import ContinuousSymmetry, ModelInfo
from dltpose.pose.icp_starts import half_turns, turned_starts
from dltpose.pose.nearest_grid import NearestGrid
from dltpose.geometry.rotations import rotation_angle_deg, rotation_from_axis_angle
from dltpose.pose import icp, ransac_umeyama
from dltpose.geometry.shape import sample_surface


@pytest.fixture(scope="module")
def carton_surface(carton):
    return sample_surface(carton, 20000, seed=0, return_normals=True)


def _info(**kw) -> ModelInfo:
    return ModelInfo(100.0, np.zeros(3), np.ones(3), **kw)


def _view(carton, R, t, n=3000):
    """Camera-facing points (camera frame, mm) of the carton under (R, t)."""
    pts, nrm = sample_surface(carton, 4 * n, seed=1, return_normals=True)
    cam = pts @ R.T + t
    return cam[np.einsum("ij,ij->i", nrm @ R.T, cam) < 0][:n]


# --------------------------------------------------------------------------- half-turns


def test_half_turns_of_the_carton_are_its_box_turns(carton_surface):
    pts, _ = carton_surface
    turns = half_turns(pts)
    assert len(turns) == 3
    tree = cKDTree(pts)
    for Q, c in turns:
        assert np.allclose(Q @ Q, np.eye(3), atol=1e-9) and np.isclose(np.trace(Q), -1.0)   # 180 degrees
        # About an axis of the model frame (the carton is axis-aligned) through the box centre.
        axis = np.linalg.eigh((Q + np.eye(3)) / 2.0)[1][:, -1]
        assert np.isclose(np.abs(axis).max(), 1.0, atol=1e-6)
        assert np.allclose(c, 0.5 * (pts.min(0) + pts.max(0)), atol=0.5)
        # The turned carton lies close to itself (the box body), but not exactly (roof, cap).
        moved = (pts - c) @ Q.T + c
        d = tree.query(moved)[0]
        assert np.median(d) < 2.0 and d.max() > 5.0


def test_half_turns_with_symmetries():
    # A cylinder about z (radius 30, height 100): one turn, about +x through the axis.
    rng = np.random.default_rng(0)
    phi, z = rng.uniform(0, 2 * np.pi, 3000), rng.uniform(-50, 50, 3000)
    cyl = np.stack([30 * np.cos(phi), 30 * np.sin(phi), z + 7.0], axis=1)
    info = _info(symmetries_continuous=[ContinuousSymmetry(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.0]))])
    (Q, c), = half_turns(cyl, info)
    assert np.allclose(Q, np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    assert np.allclose(c, [0.0, 0.0, 7.0], atol=0.5)
    # A box with the turn about its long axis listed as a discrete symmetry: that turn is dropped.
    box = rng.uniform(-1, 1, (4000, 3)) * [20.0, 40.0, 60.0]
    Tz = np.eye(4)
    Tz[:3, :3] = np.diag([-1.0, -1.0, 1.0])
    kept = half_turns(box, _info(symmetries_discrete=[Tz]))
    assert len(kept) == 2 and not any(np.allclose(Q, Tz[:3, :3], atol=0.01) for Q, _ in kept)


def test_turned_starts_place_the_turned_model():
    R = rotation_from_axis_angle(np.array([0.3, -0.2, 0.9]))
    t = np.array([10.0, -5.0, 700.0])
    Q, c = np.diag([-1.0, -1.0, 1.0]), np.array([3.0, 4.0, 5.0])
    (R2, t2), = turned_starts(R, t, [(Q, c)])
    p = np.array([[1.0, 2.0, 3.0], [-20.0, 7.0, 40.0]])
    assert np.allclose(p @ R2.T + t2, ((p - c) @ Q.T + c) @ R.T + t, atol=1e-9)
    assert np.allclose(c @ R2.T + t2, c @ R.T + t)              # the turn's centre stays put


# --------------------------------------------------------------------------- nearest grid


def test_nearest_grid_matches_the_kd_tree_within_its_bound(carton_surface):
    pts, nrm = carton_surface
    voxel, margin = 1.5, 40.0
    grid = NearestGrid(pts, voxel, margin)
    rng = np.random.default_rng(3)
    k = rng.integers(0, len(pts), 5000)
    q = pts[k] + nrm[k] * rng.uniform(-30, 30, (5000, 1)) + rng.normal(scale=2.0, size=(5000, 3))
    d, j = grid.query(q)
    d_true = cKDTree(pts).query(q)[0]
    assert np.all(np.isfinite(d)) and np.allclose(d, np.linalg.norm(q - pts[j], axis=1))
    assert np.all(d >= d_true - 1e-9) and np.all(d <= d_true + 2 * np.sqrt(3) * voxel)
    assert np.mean(d - d_true < 0.5) > 0.9                     # nearly always (almost) the nearest
    # Beyond the grid, or farther than the bound: no match, like cKDTree.
    far = np.array([[0.0, 0.0, 500.0], [-300.0, 0.0, 0.0]])
    d2, j2 = grid.query(far)
    assert np.all(np.isinf(d2)) and np.all(j2 == len(pts))
    d3, j3 = grid.query(q[:100], distance_upper_bound=5.0)
    assert np.all((d3 <= 5.0) | (np.isinf(d3) & (j3 == len(pts))))
    with pytest.raises(ValueError, match="voxels"):
        NearestGrid(pts, 0.01, margin, max_voxels=1000)


def test_icp_with_the_grid_agrees_with_the_kd_tree(carton, carton_surface):
    pts, nrm = carton_surface
    R = rotation_from_axis_angle(np.radians(140.0) * np.array([1.0, 0.0, 0.0]))
    t = np.array([20.0, -10.0, 650.0])
    obs = _view(carton, R, t)
    R0 = rotation_from_axis_angle(np.radians(6.0) * np.array([0.0, 0.6, 0.8])) @ R
    t0 = t + [6.0, -4.0, 5.0]
    exact = icp(pts, nrm, obs, R0, t0, max_dist_mm=30.0, trim_fraction=1.0)
    fast = icp(pts, nrm, obs, R0, t0, max_dist_mm=30.0, trim_fraction=1.0, tree=NearestGrid(pts, 1.5, 40.0))
    for res in (exact, fast):
        assert np.linalg.norm(res.t - t) < 0.5 and rotation_angle_deg(res.R, R) < 0.2, res
    assert np.linalg.norm(fast.t - exact.t) < 0.3 and rotation_angle_deg(fast.R, exact.R) < 0.1


# --------------------------------------------------------------------------- several starts


def test_icp_alternatives_recover_a_turned_estimate(carton, carton_surface):
    pts, nrm = carton_surface
    R = rotation_from_axis_angle(np.radians(140.0) * np.array([1.0, 0.0, 0.0]))   # roof and cap in view
    t = np.array([20.0, -10.0, 650.0])
    obs = _view(carton, R, t)
    turns = half_turns(pts)
    z_turn = next(k for k, (Q, _) in enumerate(turns) if np.isclose(Q[2, 2], 1.0))
    # The estimate: the carton turned about its long axis (cap on the wrong roof slope), a bit off.
    (Rw, tw), = turned_starts(R, t, [turns[z_turn]])
    Rw = rotation_from_axis_angle(np.radians(4.0) * np.array([0.0, 0.0, 1.0])) @ Rw
    tw = tw + [3.0, 2.0, -3.0]
    kw = dict(max_dist_mm=30.0, trim_fraction=1.0)
    alone = icp(pts, nrm, obs, Rw, tw, **kw)
    assert rotation_angle_deg(alone.R, R) > 90.0 and alone.start == 0      # ICP alone stays turned
    both = icp(pts, nrm, obs, Rw, tw, alternatives=turned_starts(Rw, tw, turns), **kw)
    assert both.start == 1 + z_turn
    assert rotation_angle_deg(both.R, R) < 0.3 and np.linalg.norm(both.t - t) < 0.5, both
    assert both.fitness > alone.fitness + 0.02
    # A start that is already right keeps its result exactly: the extra starts only compete.
    right = icp(pts, nrm, obs, R, t + [2.0, 0.0, 0.0], **kw)
    right_alt = icp(pts, nrm, obs, R, t + [2.0, 0.0, 0.0], alternatives=[(Rw, tw)], **kw)
    assert right_alt.start == 0
    assert np.allclose(right_alt.R, right.R, atol=1e-12) and np.allclose(right_alt.t, right.t, atol=1e-9)
    # Without a coarse stage (few points) the final fitness decides.
    few = icp(pts, nrm, obs[:600], Rw, tw, alternatives=turned_starts(Rw, tw, turns), **kw)
    assert few.start == 1 + z_turn and rotation_angle_deg(few.R, R) < 0.5
    with pytest.raises(ValueError, match=r"alternatives\[0\]"):
        icp(pts, nrm, obs, R, t, alternatives=[(-np.eye(3), t)])


# --------------------------------------------------------------------------- RANSAC subset


def test_ransac_scores_on_a_subset_and_refits_on_all(rng):
    R = rotation_from_axis_angle(np.array([0.4, 0.1, -0.3]))
    t = np.array([5.0, 10.0, 700.0])
    obj = rng.normal(size=(3000, 3)) * [30.0, 40.0, 60.0]
    cam = obj @ R.T + t
    bad = rng.random(3000) < 0.3
    cam[bad] += rng.normal(scale=80.0, size=(int(bad.sum()), 3))
    res = ransac_umeyama(obj, cam, 5.0, seed=1, max_points=300)
    assert res.inliers.shape == (3000,)
    assert np.allclose(res.R, R, atol=1e-6) and np.allclose(res.t, t, atol=1e-4)
    assert abs(res.inlier_ratio - (1 - bad.mean())) < 0.01
    again = ransac_umeyama(obj, cam, 5.0, seed=1, max_points=300)
    assert np.array_equal(res.R, again.R) and np.array_equal(res.inliers, again.inliers)
