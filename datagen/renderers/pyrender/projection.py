"""OpenCV camera -> OpenGL matrices, and the per-frame clipping planes and crops (numpy only).

* Pose: OpenGL cameras look down -z with y up, so the pyrender camera pose is
  inverse(T_w2c) @ diag(1, -1, -1, 1) and the view matrix diag(1, -1, -1, 1) @ T_w2c.
* Principal point: the projection is pyrender's ``IntrinsicsCamera`` one, whose cx, cy are in
  OpenGL's pixel-corner convention (pixel i spans [i, i + 1) in window coordinates): it is built
  with (cx + 0.5, cy + 0.5). The tests check depth on tilted planes and box silhouettes against
  rays through the OpenCV pixel centres with a fractional, off-centre principal point and
  fx != fy; without the +0.5 they fail by up to a millimetre and dozens of pixels.
* Near and far planes per frame (:func:`clip_planes`): znear = 0.95 x the nearest point of any
  object's bounding box inside the view frustum, zfar just beyond the farthest box corner, so
  that the 24-bit depth buffer's resolution is spent where the objects are (see the package
  docstring for the measured accuracy).

Lengths in mm; camera frames are OpenCV's (x right, y down, z forward) unless named GL.
"""
from __future__ import annotations

import numpy as np

from datagen.scene import CameraView
from dltpose.bop.camera import CameraIntrinsics

GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])      # OpenCV camera frame -> OpenGL camera frame
BOX_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1])


def gl_projection(fx: float, fy: float, cx_gl: float, cy_gl: float, width: int, height: int,
                  znear: float, zfar: float) -> np.ndarray:
    """pyrender's ``IntrinsicsCamera`` projection (principal point in OpenGL's pixel-corner
    convention, measured from the top-left corner) for a viewport of ``width`` x ``height``."""
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * fx / width
    P[1, 1] = 2.0 * fy / height
    P[0, 2] = 1.0 - 2.0 * cx_gl / width
    P[1, 2] = 2.0 * cy_gl / height - 1.0
    P[2, 2] = (zfar + znear) / (znear - zfar)
    P[2, 3] = 2.0 * zfar * znear / (znear - zfar)
    P[3, 2] = -1.0
    return P


def camera_pose_gl(view: CameraView) -> np.ndarray:
    """pyrender (OpenGL) camera-to-world pose of an OpenCV view: inverse(T_w2c) @ diag(1, -1, -1, 1)."""
    return np.linalg.inv(view.T_w2c) @ GL_FROM_CV


def box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(..., 8, 3) corners of boxes (..., 3); corner i takes hi on axis k where bit k of i is set."""
    bits = (np.arange(8)[:, None] >> np.arange(3)[None, :]) & 1          # (8, 3)
    return np.where(bits.astype(bool), hi[..., None, :], lo[..., None, :])


def clip_planes(camera: CameraIntrinsics, T_m2c: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                znear_mm: float | None, znear_min_mm: float) -> tuple[np.ndarray, float, float]:
    """Which objects' boxes meet the view frustum (1 px beyond the outer pixel centres), and
    znear / zfar (mm) from them: the nearest point of any box inside the frustum (exact: box
    corners inside, box edges through the frustum's side planes, frustum edges through the
    box), the farthest box corner.

    ``T_m2c`` (N, 4, 4) model -> camera; ``lo``, ``hi`` (N, 3) the model-frame boxes;
    ``znear_mm``: a fixed near plane (None: per frame, at least ``znear_min_mm``).
    Returns (in view (N,) bool, znear, zfar)."""
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    W, H = int(camera.width), int(camera.height)
    n_obj = len(T_m2c)
    if n_obj == 0:
        return np.zeros(0, bool), znear_mm or znear_min_mm, 10000.0
    a0, a1 = (-1.0 - cx) / fx, (W - cx) / fx
    b0, b1 = (-1.0 - cy) / fy, (H - cy) / fy
    planes = np.array([[1, 0, -a0], [-1, 0, a1], [0, 1, -b0], [0, -1, b1]], dtype=np.float64)
    rays = np.array([[a0, b0, 1], [a1, b0, 1], [a1, b1, 1], [a0, b1, 1]], dtype=np.float64)
    R, t = T_m2c[:, :3, :3], T_m2c[:, :3, 3]
    corners = box_corners(lo, hi)                                    # (N, 8, 3) model
    cc = np.einsum("nij,nkj->nki", R, corners) + t[:, None, :]       # camera
    scale = 1e-9 * (np.abs(cc).max(axis=(1, 2)) + 1.0)[:, None, None]
    s = cc @ planes.T                                                # (N, 8, 4)
    inside = (s >= -scale).all(-1) & (cc[..., 2] > 0)
    z_corner = np.where(inside, cc[..., 2], np.inf).min(1)
    P, Q = cc[:, BOX_EDGES[:, 0]], cc[:, BOX_EDGES[:, 1]]            # (N, 12, 3)
    sp, sq = P @ planes.T, Q @ planes.T                              # (N, 12, 4)
    cross = sp * sq < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        tt = np.where(cross, sp / np.where(cross, sp - sq, 1.0), 0.0)
    X = P[:, :, None, :] + tt[..., None] * (Q - P)[:, :, None, :]    # (N, 12, 4, 3)
    ok = cross & ((X @ planes.T) >= -scale[..., None]).all(-1) & (X[..., 2] > 0)
    z_edge = np.where(ok, X[..., 2], np.inf).min(axis=(1, 2))
    o = -np.einsum("nji,nj->ni", R, t)                               # camera centre, model frame
    d = np.einsum("nji,kj->nki", R, rays)                            # (N, 4, 3) ray directions
    d = np.where(d == 0, 1e-30, d)
    t1 = (lo[:, None, :] - o[:, None, :]) / d
    t2 = (hi[:, None, :] - o[:, None, :]) / d
    tmin = np.minimum(t1, t2).max(-1)
    tmax = np.maximum(t1, t2).min(-1)
    hit = tmax >= np.maximum(tmin, 0.0)
    z_ray = np.where(hit, np.maximum(tmin, 0.0), np.inf).min(1)      # rays have z = 1: t = z
    zmin = np.minimum(np.minimum(z_corner, z_edge), z_ray)
    vis = np.isfinite(zmin)
    if znear_mm is not None:
        znear = znear_mm
    else:
        znear = max(znear_min_mm, 0.95 * float(zmin[vis].min())) if vis.any() else znear_min_mm
    zfar = float(cc[vis][..., 2].max()) * 1.05 + 1.0 if vis.any() else 10000.0
    zfar = max(zfar, znear * 1.5 + 1.0)
    return vis, znear, zfar


def silhouette_crop(camera: CameraIntrinsics, hull_mm: np.ndarray, T_m2c: np.ndarray,
                    znear: float) -> tuple[int, int, int, int] | None:
    """The crop (u0, v0, w, h) px of the image that holds every pixel centre an object's
    silhouette can cover: its convex hull's vertices ``hull_mm`` (model frame) projected with K
    in the pose ``T_m2c``, 1 px margin, clipped to the image; the whole image when the hull
    reaches behind the near plane; None when the crop is empty."""
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    W, H = int(camera.width), int(camera.height)
    pc = hull_mm @ T_m2c[:3, :3].T + T_m2c[:3, 3]
    if pc[:, 2].min() <= znear * 1.001:          # cut by the near plane: take the whole image
        return (0, 0, W, H)
    u = fx * pc[:, 0] / pc[:, 2] + cx
    v = fy * pc[:, 1] / pc[:, 2] + cy
    u0, u1 = max(0, int(np.floor(u.min())) - 1), min(W, int(np.ceil(u.max())) + 2)
    v0, v1 = max(0, int(np.floor(v.min())) - 1), min(H, int(np.ceil(v.max())) + 2)
    return (u0, v0, u1 - u0, v1 - v0) if u1 > u0 and v1 > v0 else None
