"""Rotations, once for the whole project: axis-angle -> matrix, matrix -> axis-angle, the angle
between two rotations and the nearest proper rotation. Plain numpy on (3, 3) or batched
(..., 3, 3) arrays; angles in radians unless a name ends in ``_deg``.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation


def rotations_from_axis_angles(w: np.ndarray) -> np.ndarray:
    """(S, 3, 3) rotations of the axis-angle vectors w (S, 3), rad (Rodrigues' formula)."""
    w = np.asarray(w, dtype=np.float64)
    theta = np.linalg.norm(w, axis=1)
    K = np.zeros((len(w), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    small = theta < 1e-12
    th = np.where(small, 1.0, theta)
    a = np.where(small, 1.0, np.sin(th) / th)
    b = np.where(small, 0.0, (1.0 - np.cos(th)) / th ** 2)
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)


def rotation_from_axis_angle(w: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of the axis-angle vector w (3,) in radians."""
    return rotations_from_axis_angles(np.asarray(w, dtype=np.float64).reshape(1, 3))[0]


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` (radians, right-handed) about ``axis`` (3,), any length."""
    a = np.asarray(axis, dtype=np.float64)
    return rotation_from_axis_angle(a / np.linalg.norm(a) * float(angle))


def axis_angle(R: np.ndarray) -> tuple[np.ndarray, float]:
    """Unit axis (3,) and angle in [0, pi] of a rotation (the axis is arbitrary for the identity)."""
    rv = Rotation.from_matrix(R).as_rotvec()
    angle = float(np.linalg.norm(rv))
    if angle < 1e-12:
        return np.array([0.0, 0.0, 1.0]), 0.0
    return rv / angle, angle


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle (degrees, in [0, 180]) of the rotation between R_a and R_b (3, 3)."""
    # From the chord |R_a - R_b|_F = 2 sqrt(2) sin(angle / 2): unlike arccos of the trace it
    # stays accurate for tiny angles.
    chord = float(np.linalg.norm(np.asarray(R_a, dtype=np.float64) - np.asarray(R_b, dtype=np.float64)))
    return float(np.degrees(2.0 * np.arcsin(min(chord / (2.0 * math.sqrt(2.0)), 1.0))))


def orthonormalise(R: np.ndarray) -> np.ndarray:
    """Nearest proper rotations of R (..., 3, 3), to stop round-off from accumulating over many
    updates."""
    U, _, Vt = np.linalg.svd(R)
    flip = np.linalg.det(U) * np.linalg.det(Vt) < 0
    if np.any(flip):
        U = U.copy()
        U[flip, :, 2] *= -1.0
    return U @ Vt
