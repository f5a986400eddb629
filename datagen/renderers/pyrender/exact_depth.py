"""Depth in float64 from the triangle each pixel sees (numpy only).

The geometry pass writes, per pixel, the object index and the index of the triangle drawn there
(``gl_PrimitiveID``, the row of the primitive's index buffer). The depth along the pixel centre's
ray is then the intersection of that ray with the triangle's plane, computed in float64 from the
model's vertices (as uploaded: float32, mm, model frame) and the float64 model -> camera pose:

    d = ((u - cx) / fx, (v - cy) / fy, 1),   n = (b - a) x (c - a),   z = (n . a) / (n . d)

with a, b, c the triangle's corners in the camera frame (OpenCV pixel centres at integer (u, v)).
This is exact up to float64 rounding, where the interpolated float32 camera depth is good to
about 1e-7 relative and depends on how the pose was split into matrices (model -> world ->
camera, or model -> camera directly). Measured on 6 IC-BIN frames rendered by the generator and
again by ``datagen.annotate`` (the models alone, model -> camera): the targets' float32 depth is
bit-identical on all 67,810 visible pixels, where the interpolated depth differed by 1e-4 mm
typically and up to 0.01 mm.
A pixel whose plane is seen edge-on (|n . d| below 1e-9 |n|) or whose exact depth departs from
the interpolated one by more than ``max_change_mm`` (a triangle index that is not that pixel's)
keeps the interpolated value.
"""
from __future__ import annotations

from typing import Iterable

import numpy as np


def exact_depth(depth_mm: np.ndarray, object_index: np.ndarray, triangle: np.ndarray, K: np.ndarray,
                meshes: Iterable[tuple[int, np.ndarray, np.ndarray, np.ndarray]],
                max_change_mm: float = 0.5) -> np.ndarray:
    """``depth_mm`` (H, W) float32 with the pixels of the given objects replaced by the exact
    depth of the triangle they see.

    ``object_index`` (H, W) int: object index + 1 per pixel (0 none); ``triangle`` (H, W) uint32:
    the triangle's row in its object's index buffer; ``K`` (3, 3) px; ``meshes``: for each object
    to refine, (index + 1, vertices (V, 3) mm model frame, triangles (F, 3) vertex indices,
    T_m2c (4, 4) mm). Returns a new array."""
    out = np.array(depth_mm, dtype=np.float32, copy=True)
    K = np.asarray(K, dtype=np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    for label, V, F, T in meshes:
        rows, cols = np.nonzero(object_index == label)
        if len(rows) == 0:
            continue
        tri = np.asarray(triangle[rows, cols], dtype=np.int64)
        F = np.asarray(F, dtype=np.int64).reshape(-1, 3)
        valid = tri < len(F)
        T = np.asarray(T, dtype=np.float64)
        corners = np.asarray(V, dtype=np.float64)[F[np.where(valid, tri, 0)]]          # (P, 3, 3)
        a, b, c = (corners[:, k] @ T[:3, :3].T + T[:3, 3] for k in range(3))
        n = np.cross(b - a, c - a)
        d = np.stack([(cols - cx) / fx, (rows - cy) / fy, np.ones(len(rows))], axis=1)
        den = np.einsum("ij,ij->i", n, d)
        ok = valid & (np.abs(den) > 1e-9 * np.linalg.norm(n, axis=1) * np.linalg.norm(d, axis=1))
        z = np.einsum("ij,ij->i", n, a) / np.where(ok, den, 1.0)
        ok &= (z > 0) & (np.abs(z - out[rows, cols]) <= max_change_mm)
        out[rows[ok], cols[ok]] = z[ok]
    return out
