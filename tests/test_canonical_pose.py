"""Canonical poses for continuous symmetries: hand-checked cases and the properties that make the
targets a function of the view (invariance to the unseen turn, same surface, fixed half-plane)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dltpose.geometry.canonical_pose import canonical_angle, canonical_pose, reference_direction, target_pose


def Rz(deg: float) -> np.ndarray:
    return Rotation.from_euler("z", deg, degrees=True).as_matrix()


def test_by_hand_about_z():
    z, o = np.array([0.0, 0.0, 1.0]), np.zeros(3)
    assert np.allclose(reference_direction(z), [1, 0, 0])
    # camera centre (model frame) = -R^T t; on the +x side already: no turn
    R, t = canonical_pose(np.eye(3), np.array([-100.0, 0.0, 500.0]), z, o)
    assert np.allclose(R, np.eye(3)) and np.allclose(t, [-100, 0, 500])
    # on the +y side: a quarter turn about z, after which the centre is at (100, 0, -500)
    assert canonical_angle(np.eye(3), np.array([0.0, -100.0, 500.0]), z, o) == pytest.approx(np.pi / 2)
    R, t = canonical_pose(np.eye(3), np.array([0.0, -100.0, 500.0]), z, o)
    assert np.allclose(R, Rz(90)) and np.allclose(-R.T @ t, [100, 0, -500])
    # on the axis: nothing to fix
    assert canonical_angle(np.eye(3), np.array([0.0, 0.0, 500.0]), z, o) == 0.0
    assert np.allclose(reference_direction(np.array([1.0, 0.0, 0.0])), [0, 1, 0])
    with pytest.raises(ValueError, match="non-zero"):
        reference_direction(np.zeros(3))


@pytest.mark.parametrize("seed", range(5))
def test_invariant_to_the_turn_and_same_surface(seed):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    o = rng.uniform(-20, 20, 3)
    R = Rotation.random(random_state=seed).as_matrix()
    t = rng.uniform([-200, -200, 400], [200, 200, 900])
    Rc, tc = canonical_pose(R, t, axis, o)
    for phi in rng.uniform(0, 2 * np.pi, 4):
        Q = Rotation.from_rotvec(axis * phi).as_matrix()
        # the same surface: the model turned by phi about its axis, (R Q, t + R (o - Q o))
        R2, t2 = R @ Q, t + R @ (o - Q @ o)
        Rc2, tc2 = canonical_pose(R2, t2, axis, o)
        assert np.allclose(Rc2, Rc, atol=1e-9) and np.allclose(tc2, tc, atol=1e-6)
    # a symmetry of the model: points on the axis land where they did, R^T R' turns about the axis
    on_axis = o + np.outer([-50.0, 0.0, 80.0], axis)
    assert np.allclose(on_axis @ Rc.T + tc, on_axis @ R.T + t, atol=1e-6)
    assert np.allclose((R.T @ Rc) @ axis, axis, atol=1e-9)
    # the camera centre lies in the half-plane spanned by the axis and +u
    d = -Rc.T @ tc - o
    u = reference_direction(axis)
    assert abs(d @ np.cross(axis, u)) < 1e-6 and d @ u > 0


def test_target_pose_follows_models_info():
    from dltpose.bop.models_info import ContinuousSymmetry
    from dltpose.datasets.builtin_models import ICBIN_PLAIN_MODELS_DIR
    from dltpose.bop.models_info import load_models_info
    infos = load_models_info(ICBIN_PLAIN_MODELS_DIR / "models_info.json")
    R, t = Rotation.random(random_state=3).as_matrix(), np.array([20.0, -40.0, 700.0])
    Rc, tc = target_pose(infos[1], R, t)                      # the cup: continuous about z
    assert np.allclose(Rc, canonical_pose(R, t, np.array([0.0, 0.0, 1.0]), np.zeros(3))[0])
    assert np.allclose(tc, t)
    R2, t2 = target_pose(infos[2], R, t)                      # the carton: no symmetry
    assert np.array_equal(R2, R) and np.array_equal(t2, t)
    assert isinstance(infos[1].symmetries_continuous[0], ContinuousSymmetry)
