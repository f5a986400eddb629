"""A numpy z-buffer that renders a triangle mesh's depth image (no OpenGL, so it runs anywhere).

VSD needs the depth of the object model rendered in the estimated and in the ground-truth pose.
:class:`DepthRenderer` rasterises every triangle (both orientations: like the BOP toolkit's
renderers it does no back-face culling) and keeps, at each pixel, the camera z of the nearest
surface point. Frames and units: model vertices in mm; a pose (R, t_mm) maps model -> camera
(OpenCV: x right, y down, z forward); depth is the camera z in mm, 0 where no surface is seen.

Pixel sampling. Pixel (row r, column c) samples the image point ``(u, v) = (c + o, r + o)`` where
``o = pixel_offset``: ``o = 0`` is the OpenCV convention (pixel centres at integer coordinates);
``o = 0.5`` (:data:`BOP_PIXEL_OFFSET`) is what the BOP toolkit's OpenGL renderers do: their
projection matrix maps u to window x unchanged and OpenGL samples fragments at half-integer
window coordinates. A pixel is covered when its sample point lies inside the projected triangle
or on its edge (to a relative 1e-9, so no pixel falls between two triangles sharing an edge).

Depth is perspective-correct: 1/z is affine in the image, so it is interpolated with the
screen-space barycentric coordinates and inverted (exactly the depth of the planar triangle along
the pixel's ray). A triangle with any vertex at z <= ``near_mm`` is skipped entirely (OpenGL would
clip it instead); objects in front of the camera are unaffected. Work is limited to the pixels
inside each triangle's projected bounding box, so it scales with the model's image area.
"""
from __future__ import annotations

import numpy as np

#: Offset of the sample point within a pixel used by the BOP toolkit's OpenGL renderers.
BOP_PIXEL_OFFSET = 0.5
#: Default near plane (mm): triangles with a vertex at or in front of it are not drawn.
NEAR_MM = 1.0
_EDGE_EPS = 1e-9          # barycentric tolerance that makes edges inclusive
_MAX_CANDIDATES = 1 << 22  # pixel candidates processed at once (bounds memory to ~0.5 GB)


class DepthRenderer:
    """Depth renderer for one mesh: ``vertices`` (N, 3) mm in the model frame, ``faces`` (F, 3)
    vertex indices (any orientation; both sides are drawn)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        v = np.ascontiguousarray(vertices, dtype=np.float64)
        f = np.ascontiguousarray(faces, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vertices must be (N, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"faces must be (F, 3) triangles, got {f.shape}")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError("faces index vertices out of range")
        self.vertices = v
        self.faces = f
        self._f0, self._f1, self._f2 = (np.ascontiguousarray(f[:, i]) for i in range(3))

    def render(self, R: np.ndarray, t_mm: np.ndarray, K: np.ndarray, width: int, height: int, *,
               pixel_offset: float = 0.0, near_mm: float = NEAR_MM) -> np.ndarray:
        """Depth image (height, width) float32 in mm of the mesh in pose (R (3, 3), t_mm (3,)) seen
        by a camera with intrinsics K (3, 3) px; 0 where no triangle covers the pixel's sample
        point ``(c + pixel_offset, r + pixel_offset)``."""
        width, height = int(width), int(height)
        depth = np.zeros((height, width), dtype=np.float32)
        tris = self._setup(np.asarray(R, np.float64), np.asarray(t_mm, np.float64).reshape(3),
                           np.asarray(K, np.float64), width, height, float(pixel_offset), float(near_mm))
        if tris is None:
            return depth
        cmin, rmin, bw, bh = tris["cmin"], tris["rmin"], tris["bw"], tris["bh"]
        c0, r0 = int(cmin.min()), int(rmin.min())
        c1, r1 = int((cmin + bw).max()), int((rmin + bh).max())      # exclusive bounds
        box_w = c1 - c0
        inv_z = np.zeros((r1 - r0) * box_w, dtype=np.float64)       # 0 = nothing drawn yet
        tris["base"] = (rmin - r0) * box_w + (cmin - c0)            # flat index of each bbox corner
        cum = np.cumsum(bw * bh)
        start = 0
        while start < len(cum):          # triangles in groups whose candidate pixels fit in memory
            limit = (cum[start - 1] if start else 0) + _MAX_CANDIDATES
            end = max(int(np.searchsorted(cum, limit, side="right")), start + 1)
            _rasterise({k: v[start:end] for k, v in tris.items()}, box_w, inv_z)
            start = end
        seen = inv_z > 0
        box = np.zeros(inv_z.shape, dtype=np.float64)
        box[seen] = 1.0 / inv_z[seen]
        depth[r0:r1, c0:c1] = box.reshape(r1 - r0, box_w)
        return depth

    def _setup(self, R, t, K, width, height, off, near):
        """Per-triangle raster set-up for the triangles in front of the near plane, not degenerate
        and whose bbox holds a sample point; None if there is none. Returns 1D arrays (T,): bbox
        corner ``cmin, rmin`` and size ``bw, bh`` (px, int64), and for the two barycentric
        coordinates l1, l2 and for 1/z the affine coefficients ``value = k0 + kc c + kr r`` in
        terms of the column c and row r inside the bbox (keys ``l1_0, l1_c, l1_r, l2_*, iz_*``)."""
        V = self.vertices @ R.T + t
        z = V[:, 2]
        f0, f1, f2 = self._f0, self._f1, self._f2
        ok = z > near
        front = ok[f0] & ok[f1] & ok[f2]
        if not front.any():
            return None
        if not front.all():
            f0, f1, f2 = f0[front], f1[front], f2[front]
        with np.errstate(divide="ignore", invalid="ignore"):
            iz = 1.0 / z
            uvw = V @ K.T
            x = uvw[:, 0] * iz - off      # sample coordinates: pixel column c samples x = c
            y = uvw[:, 1] * iz - off
        x0, x1, x2 = x[f0], x[f1], x[f2]
        y0, y1, y2 = y[f0], y[f1], y[f2]
        cmin = np.maximum(np.ceil(np.minimum(np.minimum(x0, x1), x2)), 0.0)
        cmax = np.minimum(np.floor(np.maximum(np.maximum(x0, x1), x2)), width - 1.0)
        rmin = np.maximum(np.ceil(np.minimum(np.minimum(y0, y1), y2)), 0.0)
        rmax = np.minimum(np.floor(np.maximum(np.maximum(y0, y1), y2)), height - 1.0)
        e1x, e1y, e2x, e2y = x1 - x0, y1 - y0, x2 - x0, y2 - y0
        det = e1x * e2y - e1y * e2x                      # twice the signed projected area (px^2)
        scale = np.maximum(np.abs(e1x) + np.abs(e1y), np.abs(e2x) + np.abs(e2y))
        keep = np.flatnonzero((cmin <= cmax) & (rmin <= rmax) & (np.abs(det) > 1e-12 * scale * scale))
        if not len(keep):
            return None
        idet = 1.0 / det[keep]
        e1x, e1y, e2x, e2y = e1x[keep], e1y[keep], e2x[keep], e2y[keep]
        cmin, rmin, cmax, rmax = cmin[keep], rmin[keep], cmax[keep], rmax[keep]
        iz0, iz1, iz2 = iz[f0[keep]], iz[f1[keep]], iz[f2[keep]]
        # Barycentric coordinates of (x0 + dx, y0 + dy): l1 = a1 dx + b1 dy, l2 = a2 dx + b2 dy.
        a1, b1 = e2y * idet, -e2x * idet
        a2, b2 = -e1y * idet, e1x * idet
        d1, d2 = iz1 - iz0, iz2 - iz0
        az, bz = a1 * d1 + a2 * d2, b1 * d1 + b2 * d2    # gradient of 1/z (per px)
        ox, oy = cmin - x0[keep], rmin - y0[keep]        # bbox corner relative to vertex 0
        return {
            "cmin": cmin.astype(np.int64), "rmin": rmin.astype(np.int64),
            "bw": (cmax - cmin + 1).astype(np.int64), "bh": (rmax - rmin + 1).astype(np.int64),
            "l1_0": a1 * ox + b1 * oy, "l1_c": a1 + 0.0, "l1_r": b1,   # + 0.0 turns -0.0 into +0.0
            "l2_0": a2 * ox + b2 * oy, "l2_c": a2 + 0.0, "l2_r": b2,
            "iz_0": iz0 + az * ox + bz * oy, "iz_c": az, "iz_r": bz,
        }


def _rasterise(tris: dict, box_w: int, inv_z: np.ndarray) -> None:
    """Z-test a group of triangles (``DepthRenderer._setup`` arrays plus ``base``, the flat index
    of each bbox corner) into ``inv_z`` (flat, the model's bbox, row length ``box_w``), keeping
    the largest 1/z (the nearest surface) at each pixel.

    Works row by row: on each bbox row of a triangle the covered pixels form one span of columns,
    bounded by the three barycentric constraints ``p + a c >= -eps`` (c = column in the bbox;
    l0 = 1 - l1 - l2). A constraint with a > 0 bounds the span from below, a < 0 from above; with
    a == 0 it holds on the whole row or on none of it."""
    bh = tris["bh"]
    n_rows = int(bh.sum())
    tri = np.repeat(np.arange(len(bh)), bh)
    r = (np.arange(n_rows) - np.repeat(np.cumsum(bh) - bh, bh)).astype(np.float64)
    p1 = tris["l1_0"][tri] + tris["l1_r"][tri] * r
    p2 = tris["l2_0"][tri] + tris["l2_r"][tri] * r
    a1, a2 = tris["l1_c"][tri], tris["l2_c"][tri]
    lo = np.zeros(n_rows)
    hi = (tris["bw"][tri] - 1).astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        for p, a in ((p1, a1), (p2, a2), (1.0 - p1 - p2, 0.0 - (a1 + a2))):
            # b: the column where p + a c = -eps. With a == +0.0 it is +inf where the constraint
            # fails (an empty row), -inf where it holds and nan on the boundary (fmax/fmin skip nan).
            b = (-_EDGE_EPS - p) / a
            lo = np.fmax(lo, np.where(a >= 0, b, -np.inf))
            hi = np.fmin(hi, np.where(a < 0, b, np.inf))
    lo = np.ceil(lo)
    length = np.floor(hi) - lo + 1.0
    rows = np.flatnonzero(length > 0)
    if not len(rows):
        return
    length = length[rows].astype(np.int64)
    lo = lo[rows].astype(np.int64)
    tri, r = tri[rows], r[rows].astype(np.int64)
    iz_c = tris["iz_c"][tri]
    iz_lo = tris["iz_0"][tri] + tris["iz_r"][tri] * r + iz_c * lo   # 1/z at each span's first pixel
    first = tris["base"][tri] + r * box_w + lo                      # flat index of that pixel
    n_pix = int(length.sum())
    span = np.repeat(np.arange(len(rows)), length)
    dc = np.arange(n_pix) - np.repeat(np.cumsum(length) - length, length)   # column in the span
    np.maximum.at(inv_z, first[span] + dc, iz_lo[span] + iz_c[span] * dc)


def render_depth(mesh, R: np.ndarray, t_mm: np.ndarray, K: np.ndarray, width: int, height: int, *,
                 pixel_offset: float = 0.0, near_mm: float = NEAR_MM) -> np.ndarray:
    """One-off :meth:`DepthRenderer.render` of ``mesh`` (anything with ``vertices`` (N, 3) mm and
    ``faces`` (F, 3), e.g. :class:`dltpose.bop.ply.Mesh` or a trimesh). Returns (H, W) float32 mm.
    Build a :class:`DepthRenderer` once instead when rendering the same mesh many times."""
    return DepthRenderer(mesh.vertices, mesh.faces).render(R, t_mm, K, width, height,
                                                           pixel_offset=pixel_offset, near_mm=near_mm)
