"""Ground truth from geometry, checked against an independent forward projection."""
from __future__ import annotations

import numpy as np

from conftest import random_rotations
from dltpose import bop
from dltpose.datasets.builtin_models import make_coffee_cup
from dltpose.geometry.dense_maps import backproject, frame_maps, nocs, nocs_map, object_points, radial_distances, radial_map
from dltpose.datasets.models_info import compute_model_info
from dltpose.geometry.shape import sample_surface

K = np.array([[550.0, 0.0, 316.0], [0.0, 540.0, 244.0], [0.0, 0.0, 1.0]])


def splat(pts_cam: np.ndarray, shape=(480, 640)):
    """Forward-project camera points to pixels and build a depth map holding exactly those points
    (one point per pixel, the point moved along its ray onto the pixel centre)."""
    uvw = pts_cam @ K.T
    u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
    cols, rows = np.rint(u).astype(int), np.rint(v).astype(int)
    keep = (cols >= 0) & (cols < shape[1]) & (rows >= 0) & (rows < shape[0])
    depth = np.zeros(shape)
    depth[rows[keep], cols[keep]] = pts_cam[keep, 2]
    mask = depth > 0
    return depth, mask


def test_backprojection_of_a_pixel_by_hand():
    depth = np.zeros((480, 640))
    depth[244, 316] = 800.0                                 # the principal point: straight ahead
    depth[244, 371] = 1100.0                                # 55 px right of it
    pts, rows, cols = backproject(depth, K)
    assert rows.tolist() == [244, 244] and cols.tolist() == [316, 371]
    assert np.allclose(pts, [[0, 0, 800], [55 * 1100 / 550, 0, 1100]])


def test_object_points_invert_the_pose(rng):
    R = random_rotations(rng, 1)[0]
    t = np.array([20.0, -15.0, 700.0])
    mesh = make_coffee_cup()
    p_obj = sample_surface(mesh, 20000, seed=0)
    depth, mask = splat(p_obj @ R.T + t)
    est, rows, cols = object_points(depth, mask, K, R, t)
    # Independent check: every recovered point projects back to its own pixel centre and lies on
    # the pose-transformed ray: R p + t = z K^-1 [u v 1].
    cam = est @ R.T + t
    uvw = cam @ K.T
    assert np.allclose(uvw[:, 0] / uvw[:, 2], cols, atol=1e-9) and np.allclose(uvw[:, 1] / uvw[:, 2], rows, atol=1e-9)
    assert np.allclose(cam[:, 2], depth[rows, cols])
    # Points moved along their rays by < half a pixel stay within a millimetre of the surface.
    from scipy.spatial import cKDTree
    assert np.median(cKDTree(p_obj).query(est)[0]) < 1.0


def test_radial_and_nocs_maps(rng):
    R = random_rotations(rng, 1)[0]
    t = np.array([0.0, 10.0, 600.0])
    mesh = make_coffee_cup()
    info = compute_model_info(mesh)
    depth, mask = splat(sample_surface(mesh, 30000, seed=2) @ R.T + t)
    kp = np.array([[60.0, 0, 0], [-60.0, 0, 0], [0, 60.0, 40], [0, -60.0, -40]])
    rad = radial_map(depth, mask, K, R, t, kp)
    noc = nocs_map(depth, mask, K, R, t, info)
    assert rad.shape == (480, 640, 4) and noc.shape == (480, 640, 3)
    assert (rad[~mask] == 0).all() and (noc[~mask] == 0).all()
    p, rows, cols = object_points(depth, mask, K, R, t)
    for j in range(4):
        assert np.allclose(rad[rows, cols, j], np.linalg.norm(p - kp[j], axis=1))
    # NOCS: (p - min) / size per axis; surface points map into [0, 1] (up to the splat's ray shift).
    assert np.allclose(noc[rows, cols], (p - info.min_mm) / info.size_mm)
    vals = noc[rows, cols]
    assert vals.min() > -0.02 and vals.max() < 1.02
    corner = nocs(np.array([info.min_mm, info.min_mm + info.size_mm]), info)
    assert np.allclose(corner, [[0, 0, 0], [1, 1, 1]])


def test_frame_maps_per_instance(rng):
    R = random_rotations(rng, 2)
    mesh = make_coffee_cup()
    info = compute_model_info(mesh)
    poses = [bop.GtPose(1, R[0], np.array([-80.0, 0, 700])), bop.GtPose(2, R[1], np.array([80.0, 0, 700]))]
    depth = np.zeros((480, 640))
    inst = np.zeros((480, 640), dtype=np.uint32)
    for i, ps in enumerate(poses):
        d, m = splat(sample_surface(mesh, 20000, seed=i) @ ps.R.T + ps.t_mm)
        depth[m], inst[m] = d[m], i + 1
    kps = {1: np.eye(4, 3) * 50 + [0, 0, -10], 2: np.eye(4, 3) * -40 + [5, 0, 10]}
    maps = frame_maps(depth, inst, K, poses, kps, {1: info, 2: info})
    for i, ps in enumerate(poses):
        m = inst == i + 1
        p, rows, cols = object_points(depth, m, K, ps.R, ps.t_mm)
        assert np.allclose(maps["radial"][rows, cols], radial_distances(p, kps[ps.obj_id]), rtol=0, atol=1e-9)
        assert np.allclose(maps["nocs"][rows, cols], (p - info.min_mm) / info.size_mm, rtol=0, atol=1e-12)
    assert (maps["radial"][inst == 0] == 0).all() and (maps["nocs"][inst == 0] == 0).all()
    # each channel is one contiguous image, as the EXR stores it
    assert all(maps["radial"][:, :, j].flags.c_contiguous for j in range(4))
    assert maps["radial"].shape == (480, 640, 4) and maps["nocs"].shape == (480, 640, 3)
