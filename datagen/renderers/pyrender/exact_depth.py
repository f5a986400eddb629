"""Depth in float64 from the triangle each pixel sees (numpy only).

The geometry pass writes, per pixel, the object index and the triangle drawn there, as the index
of its provoking vertex, which names one row of the primitive's index buffer
(:func:`datagen.renderers.pyrender.build.provoking_layout`). The depth along the pixel centre's
ray is then the intersection of that ray with the triangle's plane, computed in float64 from the
model's vertices (as uploaded: float32, mm, model frame) and the float64 model -> camera pose
(R, t): the ray x_cam = z d, d = ((u - cx) / fx, (v - cy) / fy, 1) (OpenCV pixel centres at
integer (u, v)), is x = R^T (z d - t) in the model frame, where the triangle's plane is
n . x = n . a (n = (b - a) x (c - a), a, b, c its model-frame corners, once per mesh), so with
the plane's normal in the camera frame m = R n

    z = (n . a + m . t) / (m . d).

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

from collections import OrderedDict
from typing import Iterable

import numpy as np


def exact_depth(depth_mm: np.ndarray, object_index: np.ndarray, provoking: np.ndarray, K: np.ndarray,
                meshes: Iterable[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
                max_change_mm: float = 0.5) -> np.ndarray:
    """``depth_mm`` (H, W) float32 with the pixels of the given objects replaced by the exact
    depth of the triangle they see.

    ``object_index`` (H, W) int: object index + 1 per pixel (0 none); ``provoking`` (H, W) uint32:
    the index of the provoking vertex of the triangle drawn; ``K`` (3, 3) px; ``meshes``: for each
    object to refine, (index + 1, vertices (V, 3) mm model frame, triangles (F, 3) vertex indices,
    T_m2c (4, 4) mm, triangle_of_vertex (V,) int: the row whose provoking vertex each vertex is,
    F for none). Returns a new array."""
    out = np.array(depth_mm, dtype=np.float32, copy=True)
    meshes = list(meshes)
    if not meshes:
        return out
    K = np.asarray(K, dtype=np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    # The objects' pixels in one pass over the image (a comparison per object would cost more
    # than the geometry), each with its object's slot k in ``meshes``.
    labels = np.array([m[0] for m in meshes], dtype=np.int64)
    lo = labels.min()
    slot_of = np.full(labels.max() - lo + 1, -1, dtype=np.int64)
    slot_of[labels - lo] = np.arange(len(meshes))
    idx = np.asarray(object_index).ravel()
    W = np.shape(object_index)[1]
    flat = np.flatnonzero((idx >= lo) & (idx <= labels.max()))     # 1-D takes: cheaper than 2-D indexing
    k = slot_of[idx.take(flat) - lo]
    flat, k = flat[k >= 0], k[k >= 0]
    rows, cols = np.divmod(flat, W)
    # The distinct meshes (a model's instances share its arrays): planes and tables, stacked.
    distinct: dict = {}
    mesh_of = np.empty(len(meshes), dtype=np.int64)
    for j, (_, V, F, _, lut) in enumerate(meshes):
        mesh_of[j] = distinct.setdefault((id(V), id(F)), (len(distinct), V, F, lut))[0]
    planes = [_planes(V, F) for _, V, F, _ in distinct.values()]
    luts = [np.asarray(lut, dtype=np.int64) for *_, lut in distinct.values()]
    n_tri, n_vert = np.array([len(p[0]) for p in planes]), np.array([len(t) for t in luts])
    tri_start = np.concatenate([[0], np.cumsum(n_tri)[:-1]])
    vert_start = np.concatenate([[0], np.cumsum(n_vert)[:-1]])
    # Per-triangle and per-object columns, contiguous, gathered per pixel with 1-D takes (a
    # gather from a 2- or 3-D array costs several times as much).
    normals = np.concatenate([p[0] for p in planes])
    nx, ny, nz = (np.ascontiguousarray(normals[:, i]) for i in range(3))
    offsets, lengths = (np.concatenate([p[i] for p in planes]) for i in (1, 2))
    # Each pixel's triangle: its provoking vertex through its mesh's table.
    mk = mesh_of.take(k)
    vid = np.asarray(provoking).ravel().take(flat).astype(np.int64)
    valid = vid < n_vert.take(mk)
    tri = np.concatenate(luts).take(vert_start.take(mk) + np.where(valid, vid, 0))
    valid &= tri < n_tri.take(mk)
    g = tri_start.take(mk) + np.where(valid, tri, 0)
    # m = R n, the plane's normal in the camera frame, and z = (n . a + m . t) / (m . d), per
    # pixel in element-wise arithmetic (the same bits on every CPU; a gathered (P, 3, 3) product
    # cost 5x as much).
    T = np.array([np.asarray(mm[3], dtype=np.float64) for mm in meshes]).reshape(len(meshes), 16)
    Tc = np.ascontiguousarray(T.T)                    # (16, objects): row 4 i + j is T_ij
    n = (nx.take(g), ny.take(g), nz.take(g))
    m = [Tc[4 * i].take(k) * n[0] + Tc[4 * i + 1].take(k) * n[1] + Tc[4 * i + 2].take(k) * n[2] for i in range(3)]
    dx, dy = (cols - cx) / fx, (rows - cy) / fy
    nd = m[0] * dx + m[1] * dy + m[2]
    ok = valid & (np.abs(nd) > 1e-9 * lengths.take(g) * np.sqrt(dx * dx + dy * dy + 1.0))
    z = (offsets.take(g) + m[0] * Tc[3].take(k) + m[1] * Tc[7].take(k) + m[2] * Tc[11].take(k)) / np.where(ok, nd, 1.0)
    flat_out = out.reshape(-1)
    ok &= (z > 0) & (np.abs(z - flat_out.take(flat)) <= max_change_mm)
    flat_out[flat[ok]] = z[ok]
    return out


_PLANES: OrderedDict = OrderedDict()      # (vertex, index buffer) -> per-triangle planes (LRU)
_PLANES_MAX = 64


def _planes(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per triangle of (V, F): the plane n . x = offset in the model frame (n = (b - a) x (c - a),
    offset = n . a; float64) and |n|, cached per buffer pair (the renderer keeps a model's
    uploaded arrays across frames and scenes; the cache holds them, so their addresses stay
    theirs)."""
    key = (id(V), id(F))
    hit = _PLANES.get(key)
    if hit is not None and hit[0] is V and hit[1] is F:
        _PLANES.move_to_end(key)
        return hit[2], hit[3], hit[4]
    Vd = np.asarray(V, dtype=np.float64)
    Fi = np.asarray(F, dtype=np.int64).reshape(-1, 3)
    a, b, c = Vd[Fi[:, 0]], Vd[Fi[:, 1]], Vd[Fi[:, 2]]
    n = np.cross(b - a, c - a)
    off = np.einsum("ij,ij->i", n, a)
    length = np.linalg.norm(n, axis=1)
    _PLANES[key] = (V, F, n, off, length)
    while len(_PLANES) > _PLANES_MAX:
        _PLANES.popitem(last=False)
    return n, off, length
