"""Rigid pose: Umeyama (single and batched), RANSAC-Umeyama and point-to-plane ICP.

Poses map object -> camera frame, x_cam = R @ x_obj + t, all lengths in mm."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import random_rotations
from dltpose import bop
from dltpose.geometry.rotations import rotation_angle_deg, rotation_from_axis_angle
from dltpose.pose import icp, ransac_umeyama, umeyama, umeyama_batch
from dltpose.geometry.shape import sample_surface


def _transform(R, t, pts):
    return pts @ R.T + t


def _cost(R, t, src, dst):
    return float(((dst - _transform(R, t, src)) ** 2).sum())


def _perturb(rng, R, t, angle_deg, shift_mm):
    """(R, t) moved by a rotation of angle_deg about a random axis and a shift of shift_mm
    (mm) in a random direction."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    return rotation_from_axis_angle(np.radians(angle_deg) * axis) @ R, t + shift_mm * d


# --------------------------------------------------------------------------- Umeyama


def test_umeyama_recovers_exact_pose(rng):
    for R in random_rotations(rng, 10):
        src = rng.normal(size=(40, 3)) * [30.0, 60.0, 90.0]
        t = rng.uniform(-100, 100, size=3) + [0.0, 0.0, 800.0]
        R_est, t_est = umeyama(src, _transform(R, t, src))
        assert np.abs(R_est - R).max() < 1e-6 and np.abs(t_est - t).max() < 1e-6
        assert np.isclose(np.linalg.det(R_est), 1.0)


def test_umeyama_hand_checkable_cases():
    cube = np.array([[x, y, z] for x in (-10.0, 10.0) for y in (-10.0, 10.0) for z in (-10.0, 10.0)])
    R, t = umeyama(cube, cube + [5.0, -3.0, 700.0])          # pure translation
    assert np.allclose(R, np.eye(3), atol=1e-12) and np.allclose(t, [5.0, -3.0, 700.0], atol=1e-12)
    Rz90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])   # x -> y, y -> -x
    src = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]]) * 50.0
    R, t = umeyama(src, src @ Rz90.T)
    assert np.allclose(R, Rz90, atol=1e-12) and np.allclose(t, 0.0, atol=1e-12)


def test_umeyama_weighted(rng):
    R = random_rotations(rng, 1)[0]
    t = np.array([12.0, -7.0, 650.0])
    src = rng.normal(size=(30, 3)) * 40.0
    dst = _transform(R, t, src)
    w = rng.uniform(0.1, 5.0, size=30)
    R_est, t_est = umeyama(src, dst, weights=w)
    assert np.abs(R_est - R).max() < 1e-6 and np.abs(t_est - t).max() < 1e-6
    # Zero weight on corrupted pairs: they are ignored entirely.
    bad = dst.copy()
    bad[:10] += rng.normal(scale=50.0, size=(10, 3))
    w = np.ones(30)
    w[:10] = 0.0
    R_est, t_est = umeyama(src, bad, weights=w)
    assert np.abs(R_est - R).max() < 1e-6 and np.abs(t_est - t).max() < 1e-6
    # On noisy data an integer weight is the same as repeating the pair.
    noisy = dst + rng.normal(scale=2.0, size=dst.shape)
    w = rng.integers(1, 4, size=30)
    R_w, t_w = umeyama(src, noisy, weights=w.astype(float))
    R_r, t_r = umeyama(np.repeat(src, w, axis=0), np.repeat(noisy, w, axis=0))
    assert np.allclose(R_w, R_r, atol=1e-12) and np.allclose(t_w, t_r, atol=1e-9)


def test_umeyama_reflection_gives_best_proper_rotation(rng):
    src = rng.normal(size=(60, 3)) * [20.0, 40.0, 80.0]
    dst = src * [-1.0, 1.0, 1.0] + [0.0, 0.0, 500.0]           # a mirror image: no rotation fits
    R, t = umeyama(src, dst)
    assert np.isclose(np.linalg.det(R), 1.0) and np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    # It is the least-squares optimum among proper rotations: no nearby rotation (with its
    # best translation) does better.
    base = _cost(R, t, src, dst)
    for dR in (rotation_from_axis_angle(v) for v in rng.normal(scale=0.05, size=(100, 3))):
        R2 = dR @ R
        t2 = dst.mean(0) - R2 @ src.mean(0)
        assert _cost(R2, t2, src, dst) >= base - 1e-9


def test_umeyama_coplanar_points_exact(rng):
    # Coplanar points leave the third singular vector's sign to the SVD: the sign correction
    # must still pick the rotation, never the reflection through the plane.
    for R in random_rotations(rng, 10):
        src = np.column_stack([rng.normal(size=(20, 2)) * 50.0, np.zeros(20)])
        R_est, t_est = umeyama(src, _transform(R, [1.0, 2.0, 3.0], src))
        assert np.abs(R_est - R).max() < 1e-6 and np.allclose(t_est, [1.0, 2.0, 3.0], atol=1e-6)
    R_est, _ = umeyama(src[:3], _transform(R, [1.0, 2.0, 3.0], src[:3]))   # the minimal sample
    assert np.abs(R_est - R).max() < 1e-6


def test_umeyama_rejects_bad_input():
    line = np.outer(np.arange(10.0), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="collinear"):
        umeyama(line, line + 5.0)
    with pytest.raises(ValueError, match="collinear"):
        umeyama(np.ones((5, 3)), np.ones((5, 3)))              # coincident
    with pytest.raises(ValueError, match="at least 3"):
        umeyama(np.eye(3)[:2], np.eye(3)[:2])
    with pytest.raises(ValueError, match="at least 3"):
        umeyama(np.eye(3) * 10, np.eye(3) * 10, weights=np.array([1.0, 1.0, 0.0]))
    with pytest.raises(ValueError, match="same shape"):
        umeyama(np.eye(3), np.ones((4, 3)))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        umeyama(np.ones((4, 2)), np.ones((4, 2)))


def test_umeyama_batch_equals_single(rng):
    H, n = 25, 12
    src = rng.normal(size=(H, n, 3)) * 40.0
    Rs = random_rotations(rng, H)
    dst = np.einsum("hij,hnj->hni", Rs, src) + rng.normal(size=(H, 1, 3)) * 100.0
    dst += rng.normal(scale=3.0, size=dst.shape)
    dst[0] = src[0] * [1.0, -1.0, 1.0]                         # one reflection case in the batch
    w = rng.uniform(0.5, 2.0, size=(H, n))
    for weights in (None, w):
        R_b, t_b = umeyama_batch(src, dst, weights)
        assert R_b.shape == (H, 3, 3) and t_b.shape == (H, 3)
        for h in range(H):
            R_s, t_s = umeyama(src[h], dst[h], None if weights is None else weights[h])
            assert np.allclose(R_b[h], R_s, atol=1e-10) and np.allclose(t_b[h], t_s, atol=1e-8)
        assert np.allclose(np.linalg.det(R_b), 1.0)


# --------------------------------------------------------------------------- RANSAC


def _correspondences(rng, n, outlier_fraction, noise_mm):
    """n object points in a 100 x 150 x 200 mm box, their camera-frame images under a random
    pose with Gaussian noise (per axis, mm), and a fraction replaced by gross outliers."""
    R = random_rotations(rng, 1)[0]
    t = np.array([40.0, -25.0, 800.0])
    obj = rng.uniform(-1, 1, size=(n, 3)) * [50.0, 75.0, 100.0]
    cam = _transform(R, t, obj)
    if noise_mm:
        cam += rng.normal(scale=noise_mm, size=(n, 3))
    bad = rng.random(n) < outlier_fraction
    obj[bad] = rng.uniform(-1, 1, size=(int(bad.sum()), 3)) * [50.0, 75.0, 100.0]
    return R, t, obj, cam, ~bad


def test_ransac_noisy_with_30_percent_outliers(rng):
    for _ in range(3):
        R, t, obj, cam, good = _correspondences(rng, 5000, 0.3, 1.0)
        res = ransac_umeyama(obj, cam, inlier_thresh_mm=5.0, seed=1)
        assert np.linalg.norm(res.t - t) < 1.0
        assert rotation_angle_deg(res.R, R) < 0.5
        assert np.isclose(np.linalg.det(res.R), 1.0)
        assert res.inliers.shape == (5000,) and res.n_inliers == res.inliers.sum()
        assert (res.inliers & good).sum() > 0.99 * good.sum()   # 5 mm ~ 4.6 sigma of a 3D residual
        assert (res.inliers & ~good).sum() < 0.01 * (~good).sum()
        assert res.rmse_mm < 2.5 and 0.65 < res.inlier_ratio < 0.75


def test_ransac_noise_free_is_exact(rng):
    R, t, obj, cam, good = _correspondences(rng, 2000, 0.4, 0.0)
    res = ransac_umeyama(obj, cam, inlier_thresh_mm=1.0, seed=3)
    assert np.abs(res.R - R).max() < 1e-6 and np.abs(res.t - t).max() < 1e-6
    assert np.array_equal(res.inliers, good)


def test_ransac_is_deterministic_in_seed(rng):
    R, t, obj, cam, _ = _correspondences(rng, 3000, 0.3, 1.0)
    a = ransac_umeyama(obj, cam, 5.0, seed=7)
    b = ransac_umeyama(obj, cam, 5.0, seed=7)
    assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t) and np.array_equal(a.inliers, b.inliers)
    assert a.n_hypotheses == b.n_hypotheses
    c = ransac_umeyama(obj, cam, 5.0, seed=8, confidence=1.0, iterations=100)
    assert c.n_hypotheses == 100                                # confidence 1: every hypothesis scored
    assert np.linalg.norm(c.t - t) < 1.0 and rotation_angle_deg(c.R, R) < 0.5


def test_ransac_high_outlier_rate(rng):
    R, t, obj, cam, _ = _correspondences(rng, 2000, 0.6, 1.0)
    res = ransac_umeyama(obj, cam, 5.0, seed=0)
    assert np.linalg.norm(res.t - t) < 1.0 and rotation_angle_deg(res.R, R) < 0.5


def test_ransac_rejects_bad_input():
    line = np.outer(np.arange(50.0), [1.0, 0.5, 0.0])
    with pytest.raises(ValueError, match="no usable minimal sample"):
        ransac_umeyama(line, line + 1.0, 2.0)
    with pytest.raises(ValueError, match="at least 3"):
        ransac_umeyama(np.zeros((2, 3)), np.zeros((2, 3)), 2.0)
    with pytest.raises(ValueError, match="same shape"):
        ransac_umeyama(np.zeros((5, 3)), np.zeros((6, 3)), 2.0)
    with pytest.raises(ValueError, match="positive"):
        ransac_umeyama(np.eye(3), np.eye(3), 0.0)


# --------------------------------------------------------------------------- ICP


def _scene(mesh, rng, n_obs=3000, noise_mm=0.0, seed=1):
    """Model samples (object frame) and camera-facing observed points (camera frame) of
    ``mesh`` under a random pose about 700 mm in front of the camera."""
    model_pts, model_nrm = sample_surface(mesh, 20000, seed=0, return_normals=True)
    R = random_rotations(rng, 1)[0]
    t = np.array([30.0, -20.0, 700.0])
    pts, nrm = sample_surface(mesh, 4 * n_obs, seed=seed, return_normals=True)
    cam = _transform(R, t, pts)
    facing = np.einsum("ij,ij->i", nrm @ R.T, cam) < 0
    obs = cam[facing][:n_obs]
    if noise_mm:
        obs = obs + rng.normal(scale=noise_mm, size=obs.shape)
    return model_pts, model_nrm, obs, R, t


def _check_icp_converges(mesh, rng, n_poses=3):
    for k in range(n_poses):
        model_pts, model_nrm, obs, R, t = _scene(mesh, rng, seed=k + 1)
        R0, t0 = _perturb(rng, R, t, 5.0, 10.0)
        res = icp(model_pts, model_nrm, obs, R0, t0)
        assert res.converged
        assert np.linalg.norm(res.t - t) < 0.5, (k, res)
        assert rotation_angle_deg(res.R, R) < 0.2, (k, res)
        assert res.fitness > 0.99 and res.rmse_mm < 0.3
        assert np.isclose(np.linalg.det(res.R), 1.0)


def test_icp_converges_on_builtin_carton(carton, rng):
    _check_icp_converges(carton, rng)


def test_icp_converges_on_real_ycbv_scan(ycbv_models, rng):
    _check_icp_converges(bop.load_model(ycbv_models / "obj_000002.ply"), rng)   # cracker box


def test_icp_with_20_percent_outliers(carton, rng):
    model_pts, model_nrm, obs, R, t = _scene(carton, rng, n_obs=2400, noise_mm=0.5)
    # 20 % of the points are clutter in and around the object's box (some near the surface).
    lo, hi = obs.min(0) - 30.0, obs.max(0) + 30.0
    clutter = rng.uniform(lo, hi, size=(600, 3))
    mixed = np.concatenate([obs, clutter])[rng.permutation(3000)]
    R0, t0 = _perturb(rng, R, t, 5.0, 10.0)
    res = icp(model_pts, model_nrm, mixed, R0, t0)
    assert np.linalg.norm(res.t - t) < 0.5 and rotation_angle_deg(res.R, R) < 0.3, res
    assert 0.8 <= res.fitness < 0.9                    # the clutter near the surface counts too
    untrimmed = icp(model_pts, model_nrm, mixed, R0, t0, trim_fraction=1.0, max_dist_mm=50.0)
    assert np.linalg.norm(untrimmed.t - t) > np.linalg.norm(res.t - t)


def test_icp_fitness_scores_the_pose(carton, rng):
    model_pts, model_nrm, obs, R, t = _scene(carton, rng)
    at_truth = icp(model_pts, model_nrm, obs, R, t, max_iterations=0)     # scoring only
    assert at_truth.iterations == 0 and np.allclose(at_truth.R, R, atol=1e-12)
    assert at_truth.fitness > 0.99 and at_truth.rmse_mm < 0.15
    assert at_truth.inliers.shape == (len(obs),)
    R_bad, t_bad = _perturb(rng, R, t, 20.0, 25.0)
    wrong = icp(model_pts, model_nrm, obs, R_bad, t_bad, max_iterations=0)
    assert wrong.fitness < 0.5


def test_icp_pure_translation_on_a_box(rng):
    # A 60 x 80 x 100 mm box seen whole: a start shifted by (4, -3, 2) mm comes back to the truth.
    from dltpose.bop.ply import Mesh
    c = np.array([[x, y, z] for x in (-30.0, 30.0) for y in (-40.0, 40.0) for z in (-50.0, 50.0)])
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    box = Mesh(c, faces)
    model_pts, model_nrm = sample_surface(box, 20000, seed=0, return_normals=True)
    assert np.allclose(np.abs(model_nrm).max(1), 1.0)   # axis-aligned outward normals
    obs = sample_surface(box, 3000, seed=1) + [0.0, 0.0, 600.0]   # R = I, t = (0, 0, 600)
    res = icp(model_pts, model_nrm, obs, np.eye(3), np.array([4.0, -3.0, 602.0]))
    assert res.converged and np.allclose(res.t, [0.0, 0.0, 600.0], atol=0.05)
    assert rotation_angle_deg(res.R, np.eye(3)) < 0.05


def test_icp_is_deterministic_and_checks_input(carton, rng):
    model_pts, model_nrm, obs, R, t = _scene(carton, rng, noise_mm=1.0)
    R0, t0 = _perturb(rng, R, t, 3.0, 5.0)
    a = icp(model_pts, model_nrm, obs, R0, t0, seed=4)
    b = icp(model_pts, model_nrm, obs, R0, t0, seed=4)
    assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t) and a.iterations == b.iterations
    with pytest.raises(ValueError, match="rotation"):
        icp(model_pts, model_nrm, obs, -np.eye(3), t0)
    with pytest.raises(ValueError, match="model_normals"):
        icp(model_pts, model_nrm[:10], obs, R0, t0)
    with pytest.raises(ValueError, match="trim_fraction"):
        icp(model_pts, model_nrm, obs, R0, t0, trim_fraction=0.0)
