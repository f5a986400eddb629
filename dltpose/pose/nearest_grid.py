"""Nearest model-surface sample by voxel lookup: a drop-in for ``cKDTree.query`` in ICP.

ICP spends nearly all of its time matching observed points to their nearest model sample. A
KD-tree query costs about 1.5-2.5 us per point here; the lookup below about 0.1 us: the box
around the model (its samples' bounds grown by ``margin_mm`` on every side) is cut into cubic
voxels of side ``voxel_mm``. A voxel holding samples stores the one nearest its centre; every
other voxel stores the sample of the nearest such voxel (centre to centre, by a Euclidean
distance transform, about 0.15 s for 10^6 voxels).

A query point q is matched to the sample stored for its voxel, s. With h = sqrt(3) / 2 voxels
(half a voxel's diagonal), the triangle inequality through the voxel centres bounds the error:
``|q - s| <= d* + 4 h = d* + 2 sqrt(3) voxel_mm``, where d* is the distance to the true nearest
sample; near the surface s usually is that sample, or a neighbour of it (tested). For
point-to-plane ICP the match enters through its tangent plane, which neighbouring samples of a
face share, so the approximation moves the fitted pose far less than that bound. Points outside
the box have no match (distance ``inf``, index ``M``), like ``cKDTree.query`` beyond
``distance_upper_bound``; keep ``margin_mm`` at least as large as the farthest match wanted.

Units: mm, object frame (the samples' frame). Memory: one int32 per voxel (about 30 bytes per voxel
while the table is built).
"""
from __future__ import annotations

import numpy as np
from scipy.ndimage import distance_transform_edt


class NearestGrid:
    """Voxel table of the nearest sample of ``points`` (M, 3) mm.

    voxel_mm: voxel side (mm); margin_mm: how far beyond the samples' bounds the table reaches
    (mm); max_voxels: refuse grids larger than this (ValueError), to keep memory bounded.
    """

    def __init__(self, points: np.ndarray, voxel_mm: float, margin_mm: float, max_voxels: int = 20_000_000):
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
            raise ValueError(f"points must be a non-empty (M, 3) array, got shape {pts.shape}")
        if not (voxel_mm > 0 and margin_mm >= 0):
            raise ValueError(f"voxel_mm must be positive and margin_mm non-negative, got {voxel_mm}, {margin_mm}")
        self.points = pts
        self.voxel_mm = float(voxel_mm)
        self.origin = pts.min(axis=0) - float(margin_mm)
        shape = np.ceil((pts.max(axis=0) + float(margin_mm) - self.origin) / self.voxel_mm).astype(np.int64) + 1
        if int(np.prod(shape)) > max_voxels:
            raise ValueError(f"a {self.voxel_mm} mm grid over this model needs {int(np.prod(shape))} voxels "
                             f"(limit {max_voxels}): use larger voxels or a smaller margin")
        self.shape = tuple(int(s) for s in shape)
        # Voxels holding samples keep the sample nearest their centre; every other voxel takes the
        # sample of the nearest such voxel (Euclidean distance transform, centre to centre), which
        # costs a fraction of a second where a KD-tree query per voxel would take many seconds.
        ijk = np.floor((pts - self.origin) / self.voxel_mm).astype(np.int64)
        flat = np.ravel_multi_index(ijk.T, self.shape)
        centre = self.origin + (ijk + 0.5) * self.voxel_mm
        off = np.einsum("ij,ij->i", pts - centre, pts - centre)
        order = np.lexsort((off, flat))                  # by voxel, nearest-to-centre first
        first = np.ones(len(order), dtype=bool)
        first[1:] = flat[order][1:] != flat[order][:-1]
        owner = np.full(int(np.prod(shape)), -1, dtype=np.int64)
        owner[flat[order][first]] = order[first]
        owner = owner.reshape(self.shape)
        near = distance_transform_edt(owner < 0, return_distances=False, return_indices=True)
        table = owner[near[0], near[1], near[2]].astype(np.int32)
        # A one-voxel border of -1 (no match) around the table: indices of points outside it clip
        # into the border, so a query is one clip and one gather with no inside test.
        self.table = np.pad(table, 1, constant_values=-1)
        self._corner = self.origin - self.voxel_mm
        self._hi = np.asarray(self.table.shape, dtype=np.int64) - 1
        self._strides = np.array([self.table.shape[1] * self.table.shape[2], self.table.shape[2], 1], dtype=np.int64)

    def query(self, q: np.ndarray, distance_upper_bound: float = np.inf, workers: int = 1
              ) -> tuple[np.ndarray, np.ndarray]:
        """``(d, j)`` like ``cKDTree.query(q, distance_upper_bound=...)`` for (K, 3) points q mm:
        j (K,) the matched sample's index, d (K,) the distance to it (mm); unmatched points (outside
        the grid, or farther than ``distance_upper_bound``) get ``d = inf`` and ``j = M``.
        ``workers`` is accepted for signature compatibility and ignored."""
        q = np.asarray(q, dtype=np.float64)
        # Truncation toward zero is the floor here: every coordinate below 0 clips into the border.
        ijk = ((q - self._corner) * (1.0 / self.voxel_mm)).astype(np.int64)
        np.clip(ijk, 0, self._hi, out=ijk)
        jj = self.table.ravel()[ijk @ self._strides]
        diff = q - self.points[jj]
        d = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        miss = (jj < 0) | (d > distance_upper_bound)
        d[miss] = np.inf
        j = jj.astype(np.int64)
        j[miss] = len(self.points)
        return d, j
