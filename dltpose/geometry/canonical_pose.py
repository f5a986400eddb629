"""Canonical ground-truth poses for objects with a continuous symmetry, so that dense targets are
a function of what the camera sees.

An object that is invariant to any rotation about an axis (BOP ``symmetries_continuous``: unit
``axis`` and a point ``offset`` on it, model frame, mm) looks the same under every pose
``T . S(phi)``, where ``S(phi)`` rotates the model by ``phi`` about that axis. Its radial and NOCS
maps do not: computed from the recorded pose they depend on ``phi``, which no image shows, so a
network trained on them can only learn their average over ``phi``, and the DLT of averaged
distances is no surface point at all. The paper's keypoint ordering (``dltpose.geometry.keypoints``) fixes
discrete symmetries only.

We therefore train on one representative of the equivalence class: the ``phi`` that puts the
camera centre, expressed in the model frame, in the fixed half-plane spanned by the axis and a
reference direction ``u`` perpendicular to it (on the ``+u`` side). Two recorded poses that differ
by a rotation about the axis give the same canonical pose, hence the same targets. The DLT then
recovers points in the canonical frame and the estimated pose is the canonical one, which is
equivalent to the recorded pose under the symmetry, as BOP's symmetric errors (MSSD, MSPD, VSD,
ADI) require.

``u`` is the model-frame basis vector least aligned with the axis, made perpendicular to it
(for the z axis: +x). With several continuous symmetries (a sphere) only the first is used.

Frames: poses map model -> camera, ``R`` (3, 3), ``t_mm`` (3,) mm, OpenCV camera (centre at the
origin).
"""
from __future__ import annotations

import numpy as np

from dltpose.bop.models_info import ModelInfo
from dltpose.geometry.rotations import rotation_about


def reference_direction(axis: np.ndarray) -> np.ndarray:
    """Unit vector (3,) perpendicular to ``axis``: the basis vector least aligned with it,
    with its component along the axis removed (lowest index on ties)."""
    a = _unit(axis)
    e = np.eye(3)[int(np.argmin(np.abs(a)))]
    u = e - (e @ a) * a
    return u / np.linalg.norm(u)


def canonical_angle(R: np.ndarray, t_mm: np.ndarray, axis: np.ndarray, offset_mm: np.ndarray) -> float:
    """The rotation ``phi`` (rad) about the symmetry axis that takes the recorded pose to the
    canonical one (see the module docstring); 0 when the camera centre lies on the axis."""
    a = _unit(axis)
    R = np.asarray(R, dtype=np.float64)
    c = -R.T @ np.asarray(t_mm, dtype=np.float64).reshape(3)          # camera centre, model frame
    d = c - np.asarray(offset_mm, dtype=np.float64).reshape(3)
    d_perp = d - (d @ a) * a
    if np.linalg.norm(d_perp) < 1e-9 * max(1.0, np.linalg.norm(d)):
        return 0.0
    u = reference_direction(a)
    # signed angle from u to d_perp about a
    return float(np.arctan2(np.cross(u, d_perp) @ a, u @ d_perp))


def canonical_pose(R: np.ndarray, t_mm: np.ndarray, axis: np.ndarray, offset_mm: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(R', t'_mm): the recorded pose composed with the symmetry ``S(phi)``, ``phi`` from
    :func:`canonical_angle`. ``S(phi)`` maps a model point p to ``Q (p - o) + o`` (Q the rotation,
    o the offset); the returned pose maps p to ``R S(phi) p + t``, so ``R' = R Q`` and
    ``t' = t + R (o - Q o)``. The model occupies exactly the same camera-frame surface under both."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t_mm, dtype=np.float64).reshape(3)
    o = np.asarray(offset_mm, dtype=np.float64).reshape(3)
    Q = rotation_about(axis, canonical_angle(R, t, axis, o))
    return R @ Q, t + R @ (o - Q @ o)


def target_pose(info: ModelInfo, R: np.ndarray, t_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pose an object's dense targets are computed in: :func:`canonical_pose` about the first
    continuous symmetry that ``info`` (models_info) lists, else (R, t_mm) itself (float64)."""
    if info.symmetries_continuous:
        s = info.symmetries_continuous[0]
        return canonical_pose(R, t_mm, s.axis, s.offset_mm)
    return np.asarray(R, dtype=np.float64), np.asarray(t_mm, dtype=np.float64)


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(3)
    n = np.linalg.norm(v)
    if not n > 0:
        raise ValueError(f"symmetry axis must be non-zero, got {v.tolist()}")
    return v / n
