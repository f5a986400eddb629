"""The structure of a surface-point error: what a rigid motion explains and what it does not.

Given one instance's predicted object-frame points P (the DLT's, mm) and the true ones Q (the same
pixels' exact depth back-projected into the frame the targets were computed in, mm), paired row
by row:

* :func:`rigid_residual_mm`: the RMS distance (mm) left after the best rigid fit (Umeyama,
  rotation + translation, no scale) of P onto Q. A prediction that is the truth moved rigidly
  (turned, shifted) has residual 0 however large its pose error; noise, bending and collapse do
  not.
* :func:`spread_ratio`: RMS distance of P from its centroid over that of Q. 1 for a rigid copy,
  below 1 when the maps collapse toward each crop's mean (0 for constant maps).
* :func:`turned_fit`: whether P lies closer (RMS, mm) to Q turned by one of the shape's
  half-turns (:func:`dltpose.pose.icp_starts.half_turns`) than to Q itself: the prediction matches
  the object turned end over end better than the true pose.
* :func:`pose_error`: rotation (deg) and translation (mm) error of a pose, the minimum over the
  object's symmetry transforms (:func:`dltpose.eval.errors.symmetry_transforms`).

Frames and units: model frame, mm; poses map model -> OpenCV camera; a turn ``(Q (3, 3), c (3,) mm)``
maps the model point p to ``Q (p - c) + c``.
"""
from __future__ import annotations

import math

import numpy as np

from dltpose.pose import umeyama_batch


def _pts(a) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"expected (N, 3) points, got shape {a.shape}")
    return a


def rms_distance_mm(a: np.ndarray, b: np.ndarray) -> float:
    """sqrt(mean |a_i - b_i|^2) (mm) of two (N, 3) point sets paired row by row; NaN when empty."""
    a, b = _pts(a), _pts(b)
    if len(a) == 0:
        return math.nan
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def rigid_residual_mm(pred: np.ndarray, true: np.ndarray) -> float:
    """RMS distance (mm) between ``true`` and the best rigid motion of ``pred`` onto it (Umeyama,
    no scale; NaN without points). Degenerate ``pred`` has a minimum too, reached by a rotation
    that is not unique: collinear points; coincident ones (constant radial maps), whose residual
    is the RMS spread of ``true`` about its centroid."""
    p, q = _pts(pred), _pts(true)
    if p.shape != q.shape:
        raise ValueError(f"pred and true must be paired, got shapes {p.shape} and {q.shape}")
    if len(p) == 0:
        return math.nan
    R, t = umeyama_batch(p[None], q[None])      # no degeneracy test: any optimal rotation will do
    return rms_distance_mm(p @ R[0].T + t[0], q)


def spread_ratio(pred: np.ndarray, true: np.ndarray) -> float:
    """RMS distance of ``pred`` (N, 3) from its centroid over that of ``true`` (M, 3): 1 for a
    rigid copy, < 1 for collapsed points; NaN when ``true`` has no spread or either is empty."""
    p, q = _pts(pred), _pts(true)
    if len(p) == 0 or len(q) == 0:
        return math.nan
    sp = float(np.sqrt(np.mean(np.sum((p - p.mean(axis=0)) ** 2, axis=1))))
    sq = float(np.sqrt(np.mean(np.sum((q - q.mean(axis=0)) ** 2, axis=1))))
    return sp / sq if sq > 0 else math.nan


def turn_points(points_mm: np.ndarray, turn: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """(N, 3) the model points turned by ``turn = (Q, c)``: ``Q (p - c) + c`` (mm)."""
    Q, c = np.asarray(turn[0], dtype=np.float64), np.asarray(turn[1], dtype=np.float64).reshape(3)
    return (_pts(points_mm) - c) @ Q.T + c


def turned_fit(pred: np.ndarray, true: np.ndarray, turns: list[tuple[np.ndarray, np.ndarray]]
               ) -> tuple[bool, float, float]:
    """(a turn fits better, RMS mm of ``pred`` to ``true``, smallest RMS mm to ``true`` turned).

    The true points of the pose composed with a turn (Q, c)
    (:func:`dltpose.pose.icp_starts.turned_starts`: R' = R Q, t' = t + R (c - Q c)) are
    R'^T (x - t') = Q^T (q - c) + c for each camera point x = R q + t; a half-turn is its own
    inverse (Q^T = Q), so they are the true points turned by (Q, c)."""
    d0 = rms_distance_mm(pred, true)
    best = min((rms_distance_mm(pred, turn_points(true, (np.asarray(Q).T, c))) for Q, c in turns), default=math.inf)
    return bool(best < d0), d0, float(best)


def rotation_angles_deg(R: np.ndarray, Rs: np.ndarray) -> np.ndarray:
    """(S,) angles (deg, [0, 180]) between R (3, 3) and each of Rs (S, 3, 3), from the chord as
    :func:`dltpose.geometry.rotations.rotation_angle_deg`."""
    chord = np.linalg.norm((np.asarray(Rs, dtype=np.float64) - np.asarray(R, dtype=np.float64)).reshape(-1, 9), axis=1)
    return np.degrees(2.0 * np.arcsin(np.minimum(chord / (2.0 * math.sqrt(2.0)), 1.0)))


def pose_error(R_est: np.ndarray, t_est_mm: np.ndarray, R_gt: np.ndarray, t_gt_mm: np.ndarray,
               syms: np.ndarray | None = None) -> tuple[float, float]:
    """(rotation error deg, translation error mm) of the estimate (model -> camera) against the
    ground truth, symmetry-aware: over the GT poses equivalent under the symmetry transforms
    ``syms`` (S, 4, 4) (model frame, t mm; None: the identity only), R_gt R_s and
    t_gt + R_gt t_s, the one nearest in rotation is taken and both errors are measured to it."""
    R_gt = np.asarray(R_gt, dtype=np.float64)
    t_gt = np.asarray(t_gt_mm, dtype=np.float64).reshape(3)
    S = np.eye(4)[None] if syms is None or len(syms) == 0 else np.asarray(syms, dtype=np.float64)
    Rc = R_gt[None] @ S[:, :3, :3]
    tc = t_gt[None] + S[:, :3, 3] @ R_gt.T
    ang = rotation_angles_deg(R_est, Rc)
    k = int(np.argmin(ang))
    return float(ang[k]), float(np.linalg.norm(np.asarray(t_est_mm, dtype=np.float64).reshape(3) - tc[k]))


def backproject_pixels(pixels_rc: np.ndarray, depth_mm: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (P, 3) mm of the pixels (P, 2) (row, col) of an image at their depth
    ``depth_mm`` (H, W) (planar z, mm) with intrinsics ``K`` (3, 3) px, and the (P,) bool of those
    with depth > 0 (the others' points are 0)."""
    rc = np.asarray(pixels_rc, dtype=np.int64).reshape(-1, 2)
    K = np.asarray(K, dtype=np.float64)
    z = np.asarray(depth_mm, dtype=np.float64)[rc[:, 0], rc[:, 1]]
    ok = z > 0
    z = np.where(ok, z, 0.0)
    y = (rc[:, 0] - K[1, 2]) * z / K[1, 1]
    x = ((rc[:, 1] - K[0, 2]) * z - K[0, 1] * y) / K[0, 0]
    return np.stack([x, y, z], axis=1), ok


def to_object_frame(cam_pts_mm: np.ndarray, R: np.ndarray, t_mm: np.ndarray) -> np.ndarray:
    """(P, 3) object-frame points R^T (x - t) of camera points (P, 3) under the pose (R, t_mm)."""
    return (_pts(cam_pts_mm) - np.asarray(t_mm, dtype=np.float64).reshape(1, 3)) @ np.asarray(R, dtype=np.float64)
