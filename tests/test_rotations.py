"""dltpose.geometry.rotations against hand-checkable rotations."""
from __future__ import annotations

import numpy as np

from dltpose.geometry.rotations import (axis_angle, orthonormalise, rotation_about, rotation_angle_deg,
                                        rotation_from_axis_angle, rotations_from_axis_angles)

RZ90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])     # x -> y, y -> -x


def test_quarter_turn_about_z_maps_x_to_y():
    assert np.allclose(rotation_from_axis_angle([0.0, 0.0, np.pi / 2]), RZ90, atol=1e-15)
    assert np.allclose(rotation_about([0.0, 0.0, 5.0], np.pi / 2), RZ90, atol=1e-15)   # axis length ignored
    assert np.allclose(rotation_about([0.0, 0.0, 1.0], -np.pi / 2), RZ90.T, atol=1e-15)


def test_half_turn_about_the_diagonal_permutes_nothing_and_flips_sign():
    # 180 deg about (1, 1, 0)/sqrt 2: x <-> y, z -> -z.
    want = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    assert np.allclose(rotation_about([1.0, 1.0, 0.0], np.pi), want, atol=1e-15)


def test_batched_equals_single_and_zero_is_identity():
    w = np.array([[0.0, 0.0, 0.0], [0.3, -0.2, 0.1], [0.0, 0.0, np.pi / 2]])
    Rs = rotations_from_axis_angles(w)
    assert np.array_equal(Rs[0], np.eye(3))
    for k in range(3):
        assert np.array_equal(Rs[k], rotation_from_axis_angle(w[k]))


def test_axis_angle_inverts_axis_angle_to_matrix():
    a = np.array([2.0, -1.0, 2.0]) / 3.0
    axis, angle = axis_angle(rotation_about(a, 2.5))
    assert np.isclose(angle, 2.5) and np.allclose(axis, a)
    assert axis_angle(np.eye(3))[1] == 0.0


def test_rotation_angle_is_accurate_for_tiny_and_large_angles():
    assert np.isclose(rotation_angle_deg(RZ90, np.eye(3)), 90.0)
    assert np.isclose(rotation_angle_deg(rotation_about([1, 0, 0], np.pi), np.eye(3)), 180.0)
    tiny = 1e-8                                   # rad; arccos of the trace loses it entirely
    got = rotation_angle_deg(rotation_about([0, 1, 0], tiny), np.eye(3))
    assert abs(got - np.degrees(tiny)) < 1e-6 * np.degrees(tiny)
    c = (np.trace(rotation_about([0, 1, 0], tiny)) - 1.0) / 2.0
    assert np.arccos(min(c, 1.0)) == 0.0          # why the chord form is used


def test_orthonormalise_returns_the_nearest_proper_rotation():
    noisy = RZ90 + 1e-3 * np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 0.5]])
    R = orthonormalise(noisy)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-14) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(R, RZ90, atol=2e-3)
    mirror = np.diag([1.0, 1.0, -1.0])
    assert np.isclose(np.linalg.det(orthonormalise(mirror)), 1.0)
