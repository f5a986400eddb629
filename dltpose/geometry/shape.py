"""Shape utilities shared by keypoint selection, symmetry detection and models_info: surface
sampling, the minimum-volume oriented bounding box, the diameter and Chamfer distances. All lengths in the mesh's unit (mm)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

from dltpose.bop.ply import Mesh


def sample_surface(mesh: Mesh, n: int, seed: int = 0, return_normals: bool = False):
    """``n`` points (n, 3) drawn uniformly by area from the mesh's triangles (deterministic in
    ``seed``); with ``return_normals`` also their unit face normals (n, 3), outward for a mesh
    whose faces are counter-clockwise seen from outside."""
    rng = np.random.default_rng(seed)
    tri = np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces)]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    if not area.sum() > 0:
        raise ValueError("the mesh has no surface area")
    idx = rng.choice(len(tri), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    t = tri[idx]
    pts = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    if not return_normals:
        return pts
    return pts, cross[idx] / (2.0 * area[idx, None])


@dataclass(frozen=True)
class OrientedBox:
    """An oriented bounding box: ``axes`` (3, 3) has the box axes as columns (a proper rotation,
    model frame), ``center`` (3,) and ``extents`` (3,) full side lengths along those axes.
    A point x has box coordinates ``axes.T @ (x - center)``."""
    axes: np.ndarray
    center: np.ndarray
    extents: np.ndarray

    def to_box(self, pts: np.ndarray) -> np.ndarray:
        return (np.asarray(pts) - self.center) @ self.axes

    def from_box(self, q: np.ndarray) -> np.ndarray:
        return np.asarray(q) @ self.axes.T + self.center

    def corners(self) -> np.ndarray:
        """(8, 3) box corners in the model frame."""
        s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
        return self.from_box(s * (self.extents / 2.0))


def oriented_bounding_box(points: np.ndarray) -> OrientedBox:
    """Minimum-volume oriented bounding box of a point set (trimesh's search over hull directions),
    with axes ordered by decreasing extent and made right-handed."""
    import trimesh

    pts = np.asarray(points, dtype=np.float64)
    to_origin, extents = trimesh.bounds.oriented_bounds(pts)
    R = to_origin[:3, :3].T                      # box axes as columns, in the model frame
    center = -R @ to_origin[:3, 3]
    order = np.argsort(-np.asarray(extents), kind="stable")
    R, extents = R[:, order], np.asarray(extents)[order]
    if np.linalg.det(R) < 0:
        R[:, 2] = -R[:, 2]
    # Recentre exactly on the points' extent along each axis.
    q = (pts - center) @ R
    center = center + R @ (0.5 * (q.min(0) + q.max(0)))
    return OrientedBox(R, center, q.max(0) - q.min(0))


def chamfer(a: np.ndarray, b: np.ndarray, tree_b: cKDTree | None = None, tree_a: cKDTree | None = None) -> float:
    """Bidirectional Chamfer distance: mean nearest-neighbour distance a->b plus b->a, halved
    (same unit as the points)."""
    tb = tree_b or cKDTree(b)
    ta = tree_a or cKDTree(a)
    return 0.5 * (float(tb.query(a)[0].mean()) + float(ta.query(b)[0].mean()))


def max_pairwise_distance(points: np.ndarray, chunk: int = 256) -> float:
    """Largest Euclidean distance between two of ``points`` (N, 3), in their unit.

    Exact: the farthest pair lies on the convex hull, so only hull vertices are compared,
    with direct differences (no |a|^2 + |b|^2 - 2ab cancellation)."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 2:
        return 0.0
    try:
        pts = pts[ConvexHull(pts).vertices]
    except (QhullError, ValueError):
        pass  # flat or degenerate point sets: compare all points
    best = 0.0
    for i in range(0, len(pts), chunk):
        d = np.linalg.norm(pts[i:i + chunk, None, :] - pts[None, :, :], axis=2)
        best = max(best, float(d.max()))
    return best
