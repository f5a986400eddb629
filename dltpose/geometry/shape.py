"""Shape utilities shared by keypoint selection, symmetry detection and models_info: surface
sampling, the minimum-volume oriented bounding box, the diameter, Chamfer distances and the exact
point-to-surface distance. All lengths in the mesh's unit (mm)."""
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


def point_triangle_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(N,) exact Euclidean distance from each point ``p[i]`` (N, 3) to the triangle
    ``(a[i], b[i], c[i])`` (each (N, 3)), same unit: the distance to the triangle's plane when the
    point projects inside it, else to the nearest of its three edges (segments). Degenerate
    (zero-area) triangles are measured by their edges."""
    p, a, b, c = (np.asarray(x, dtype=np.float64) for x in (p, a, b, c))
    n = np.cross(b - a, c - a)
    nn = np.linalg.norm(n, axis=1)
    flat = nn > 1e-12 * np.maximum(1.0, np.einsum("ij,ij->i", b - a, b - a))
    unit = n / np.where(flat, nn, 1.0)[:, None]
    h = np.einsum("ij,ij->i", p - a, unit)                 # signed height above the plane
    q = p - h[:, None] * unit                              # the point's projection onto the plane
    inside = flat.copy()
    for u, v in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("ij,ij->i", np.cross(v - u, q - u), n) >= 0.0
    edge = np.full(len(p), np.inf)
    for u, v in ((a, b), (b, c), (c, a)):
        e = v - u
        ee = np.einsum("ij,ij->i", e, e)
        s = np.clip(np.einsum("ij,ij->i", p - u, e) / np.where(ee > 0.0, ee, 1.0), 0.0, 1.0)
        edge = np.minimum(edge, np.linalg.norm(p - (u + s[:, None] * e), axis=1))
    return np.where(inside, np.abs(h), edge)


def _bisect_long_triangles(tri: np.ndarray, max_radius: float) -> np.ndarray:
    """(T', 3, 3) the triangles (T, 3, 3) split across the midpoint of their longest edge until
    each one's circumradius about its centroid (largest centroid-to-corner distance) is at most
    ``max_radius``: the same surface, in pieces small enough for a centroid search."""
    done = []
    while len(tri):
        cen = tri.mean(axis=1)
        small = np.linalg.norm(tri - cen[:, None], axis=2).max(axis=1) <= max_radius
        done.append(tri[small])
        big = tri[~small]
        if not len(big):
            break
        lengths = np.linalg.norm(big - np.roll(big, -1, axis=1), axis=2)     # edges (0,1), (1,2), (2,0)
        k = lengths.argmax(axis=1)
        order = np.stack([k, (k + 1) % 3, (k + 2) % 3], axis=1)
        r = np.take_along_axis(big, order[:, :, None], axis=1)               # longest edge first
        mid = 0.5 * (r[:, 0] + r[:, 1])
        tri = np.concatenate([np.stack([r[:, 0], mid, r[:, 2]], axis=1), np.stack([mid, r[:, 1], r[:, 2]], axis=1)])
    return np.concatenate(done)


class SurfaceDistance:
    """Exact distance from points to a triangle mesh's surface (same unit as the mesh, mm).

        d = SurfaceDistance(mesh)(points)        # (N,) for points (N, 3), model frame

    Exact, not sampled: each point's distance to its nearest vertex bounds its distance to the
    surface from above, so only triangles whose bounding sphere (about the centroid) comes within
    that bound can hold the nearest point; those are measured exactly
    (:func:`point_triangle_distance`). Long triangles are first split across their longest edge
    (:func:`_bisect_long_triangles`, to twice the median triangle's radius) so that one long
    sliver does not make every point a candidate of it. Vertices no face uses are ignored."""

    def __init__(self, mesh: Mesh):
        V = np.asarray(mesh.vertices, dtype=np.float64)
        F = np.asarray(mesh.faces, dtype=np.int64)
        if not len(F):
            raise ValueError("the mesh has no faces")
        self._vertex_tree = cKDTree(V[np.unique(F)])
        tri = V[F]
        radius = np.linalg.norm(tri - tri.mean(axis=1)[:, None], axis=2).max(axis=1)
        self._tri = _bisect_long_triangles(tri, 2.0 * float(np.median(radius)))
        cen = self._tri.mean(axis=1)
        self._radius = float(np.linalg.norm(self._tri - cen[:, None], axis=2).max())
        self._tree = cKDTree(cen)

    def __call__(self, points: np.ndarray, batch: int = 2048, chunk: int = 1_000_000) -> np.ndarray:
        """(N,) distance of each point (N, 3) to the surface. Points are taken ``batch`` at a
        time and their (point, triangle) candidates measured ``chunk`` pairs at a time, which
        bounds the memory for points far from the surface (whose candidates are many)."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        d = self._vertex_tree.query(pts)[0]
        tri = self._tri
        for b0 in range(0, len(pts), batch):
            q = pts[b0:b0 + batch]
            near = self._tree.query_ball_point(q, d[b0:b0 + batch] + self._radius)
            counts = np.fromiter((len(x) for x in near), dtype=np.int64, count=len(near))
            pi = b0 + np.repeat(np.arange(len(q)), counts)
            ti = np.fromiter((j for x in near for j in x), dtype=np.int64, count=int(counts.sum()))
            for s in range(0, len(pi), chunk):
                p, t = pi[s:s + chunk], ti[s:s + chunk]
                np.minimum.at(d, p, point_triangle_distance(pts[p], tri[t, 0], tri[t, 1], tri[t, 2]))
        return d
