"""Dense ground truth from geometry: per-pixel object-frame points, radial maps and NOCS maps.

Inputs follow BOP: depth in mm (planar z along the optical axis, 0 = no surface), K in px with
pixel centres at integer coordinates (OpenCV), and a pose (R, t_mm) mapping model -> camera.

A pixel (u, v) = (column, row) with depth z back-projects to the camera-frame point
``x_cam = z * K^-1 [u, v, 1]^T`` and to the object-frame point ``p = R^T (x_cam - t)``.

Radial maps hold ``||p - k_j||`` (mm) for each keypoint k_j of the pixel's object.
NOCS maps hold the object coordinates normalised per axis by the model's bounding box from
models_info: ``nocs_i = (p_i - min_i) / size_i`` for i in x, y, z, so the model's surface spans
[0, 1] on each axis (not aspect-preserving; points of a noisy depth map may fall slightly outside).
Every map is 0 outside the object's mask.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from dltpose.bop.models_info import ModelInfo


def pixel_grid(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) int arrays of the True pixels of an (H, W) mask, in row-major order."""
    return np.nonzero(np.asarray(mask, dtype=bool))


def backproject(depth_mm: np.ndarray, K: np.ndarray, mask: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-frame points (P, 3) mm of the pixels in ``mask`` that have depth (> 0).

    Returns (points, rows, cols); ``mask`` None means every pixel with depth."""
    depth = np.asarray(depth_mm, dtype=np.float64)
    valid = depth > 0
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    rows, cols = pixel_grid(valid)
    z = depth[rows, cols]
    K = np.asarray(K, dtype=np.float64)
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    y = (rows - cy) * z / fy
    x = ((cols - cx) * z - s * y) / fx
    return np.stack([x, y, z], axis=1), rows, cols


def camera_to_object(pts_cam: np.ndarray, R: np.ndarray, t_mm: np.ndarray) -> np.ndarray:
    """Object-frame points ``R^T (x_cam - t)`` (P, 3) mm."""
    return (np.asarray(pts_cam, dtype=np.float64) - np.asarray(t_mm, dtype=np.float64).reshape(1, 3)) @ np.asarray(R)


def object_points(depth_mm: np.ndarray, mask: np.ndarray, K: np.ndarray, R: np.ndarray, t_mm: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Object-frame points (P, 3) mm of the masked pixels with depth, and their (rows, cols)."""
    cam, rows, cols = backproject(depth_mm, K, mask)
    return camera_to_object(cam, R, t_mm), rows, cols


def radial_distances(pts_obj: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
    """(P, N_k) distances mm from each object-frame point to each keypoint (N_k, 3) mm."""
    p = np.asarray(pts_obj, dtype=np.float64)
    k = np.asarray(keypoints, dtype=np.float64)
    out = np.empty((len(p), len(k)), dtype=np.float64)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    for j, (kx, ky, kz) in enumerate(k):     # per keypoint: no (P, N_k, 3) temporary
        dx, dy, dz = x - kx, y - ky, z - kz
        out[:, j] = np.sqrt(dx * dx + dy * dy + dz * dz)
    return out


def nocs_scale(info: ModelInfo) -> np.ndarray:
    """(3,) mm the NOCS coordinates divide by: the box's size per axis, 1 where it is flat."""
    return np.where(info.size_mm > 0, info.size_mm, 1.0)


def nocs(pts_obj: np.ndarray, info: ModelInfo) -> np.ndarray:
    """(P, 3) NOCS coordinates ``(p - min) / size`` per axis (see the module docstring)."""
    return (np.asarray(pts_obj, dtype=np.float64) - info.min_mm) / nocs_scale(info)


def scatter(shape: tuple[int, int], rows: np.ndarray, cols: np.ndarray, values: np.ndarray) -> np.ndarray:
    """An (H, W, C) float64 map holding ``values`` (P, C) at the given pixels, 0 elsewhere."""
    v = np.asarray(values, dtype=np.float64)
    v = v.reshape(len(v), -1)
    out = np.zeros((*shape, v.shape[1]), dtype=np.float64)
    out[rows, cols] = v
    return out


def radial_map(depth_mm: np.ndarray, mask: np.ndarray, K: np.ndarray, R: np.ndarray, t_mm: np.ndarray,
               keypoints: np.ndarray) -> np.ndarray:
    """(H, W, N_k) radial map mm of one object instance (0 outside its mask or without depth)."""
    p, rows, cols = object_points(depth_mm, mask, K, R, t_mm)
    return scatter(np.shape(depth_mm), rows, cols, radial_distances(p, keypoints))


def nocs_map(depth_mm: np.ndarray, mask: np.ndarray, K: np.ndarray, R: np.ndarray, t_mm: np.ndarray,
             info: ModelInfo) -> np.ndarray:
    """(H, W, 3) NOCS map of one object instance (0 outside its mask or without depth)."""
    p, rows, cols = object_points(depth_mm, mask, K, R, t_mm)
    return scatter(np.shape(depth_mm), rows, cols, nocs(p, info))


def frame_maps(depth_mm: np.ndarray, instance: np.ndarray, K: np.ndarray, poses: Sequence,
               keypoints: dict[int, np.ndarray], infos: dict[int, ModelInfo], dtype=np.float64) -> dict[str, np.ndarray]:
    """All ground-truth maps of one frame.

    ``instance`` (H, W) holds, per pixel, the index into ``poses`` + 1 (0 = background);
    ``poses`` are objects with ``obj_id``, ``R``, ``t_mm`` (e.g. :class:`dltpose.bop.GtPose`);
    ``keypoints[obj_id]`` (N_k, 3) mm, the same N_k for every object. Returns maps of ``dtype``
    ``"radial"`` (H, W, N_k) mm and ``"nocs"`` (H, W, 3), 0 on background and where depth is 0;
    values are computed in float64 whatever ``dtype`` (float32 is what the EXR stores). Both
    maps are channel-major in memory (views of (N_k, H, W) and (3, H, W) arrays), so that
    ``radial[:, :, j]`` is one contiguous image, as the EXR's channels are.
    """
    H, W = np.shape(depth_mm)
    nk = {len(np.asarray(k)) for k in keypoints.values()}
    if len(nk) != 1:
        raise ValueError(f"every object needs the same number of keypoints, got {sorted(nk)}")
    n_k = nk.pop()
    # One pass over the object pixels with depth (flat row-major indices); every pixel gets its
    # instance's pose, keypoints and box by a gather, so all instances are done in one
    # element-wise pass (a loop over the instances costs more in calls than in arithmetic).
    inst = np.asarray(instance).reshape(-1)
    lin = np.flatnonzero(inst)
    ids = inst[lin].astype(np.intp)
    z = np.asarray(depth_mm).reshape(-1)[lin].astype(np.float64)
    ok = (z > 0) & (ids <= len(poses))
    lin, ids, z = lin[ok], ids[ok], z[ok]
    # Per instance (row 0: none) a table of its R (9), t (3), keypoints (3 N_k), box min (3) and
    # size (3); each column is gathered per pixel with a 1-D take.
    table = np.zeros((len(poses) + 1, 18 + 3 * n_k))
    table[0, 15:18] = 1.0
    for i, pose in enumerate(poses, start=1):
        info = infos[pose.obj_id]
        table[i] = np.concatenate([np.asarray(pose.R, dtype=np.float64).reshape(9),
                                   np.asarray(pose.t_mm, dtype=np.float64).reshape(3), info.min_mm,
                                   nocs_scale(info),
                                   np.asarray(keypoints[pose.obj_id], dtype=np.float64).reshape(3 * n_k)])
    cols_of = np.ascontiguousarray(table.T)

    def col(j: int) -> np.ndarray:
        return cols_of[j].take(ids)

    K = np.asarray(K, dtype=np.float64)
    r, c = np.divmod(lin, W)
    y = (r - K[1, 2]) * z / K[1, 1]
    x = ((c - K[0, 2]) * z - K[0, 1] * y) / K[0, 0]
    # p = R^T (x_cam - t): p_i = sum_j R_ji d_j (R row-major in columns 0-8).
    d = (x - col(9), y - col(10), z - col(11))
    p = [d[0] * col(i) + d[1] * col(3 + i) + d[2] * col(6 + i) for i in range(3)]
    radial = np.zeros((n_k, H * W), dtype=dtype)
    nocs_out = np.zeros((3, H * W), dtype=dtype)
    for j in range(n_k):
        dx, dy, dz = p[0] - col(18 + 3 * j), p[1] - col(19 + 3 * j), p[2] - col(20 + 3 * j)
        radial[j, lin] = np.sqrt(dx * dx + dy * dy + dz * dz)
    for i in range(3):
        nocs_out[i, lin] = (p[i] - col(12 + i)) / col(15 + i)
    return {"radial": radial.reshape(n_k, H, W).transpose(1, 2, 0), "nocs": nocs_out.reshape(3, H, W).transpose(1, 2, 0)}
