"""DLT surface estimation: exact on noise-free data, the three methods agree, torch = numpy,
refinement averages noise, degenerate keypoints are refused with their conditioning."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dltpose.datasets.builtin_models import make_juice_carton
from dltpose.pose.dlt import DegenerateKeypointsError, check_keypoints, solve_dlt
from dltpose.geometry.shape import sample_surface

K4 = np.array([[80.0, 0.0, 0.0], [-80.0, 10.0, 5.0], [0.0, 90.0, -10.0], [5.0, -10.0, 95.0]])


def radii_of(p: np.ndarray, k: np.ndarray) -> np.ndarray:
    return np.linalg.norm(p[:, None, :] - k[None, :, :], axis=2)


def test_hand_checkable_point():
    # Keypoints on the axes at 100 mm and the origin's antipode: p = (10, 20, 30) by hand.
    k = np.array([[100.0, 0, 0], [0, 100.0, 0], [0, 0, 100.0], [-100.0, -100.0, -100.0]])
    p = np.array([[10.0, 20.0, 30.0]])
    r = np.array([[np.sqrt(90 ** 2 + 20 ** 2 + 30 ** 2), np.sqrt(10 ** 2 + 80 ** 2 + 30 ** 2),
                   np.sqrt(10 ** 2 + 20 ** 2 + 70 ** 2), np.sqrt(110 ** 2 + 120 ** 2 + 130 ** 2)]])
    for m in ("svd", "linear", "refined"):
        assert np.allclose(solve_dlt(r, k, m), p, atol=1e-9)


@pytest.mark.parametrize("nk", [4, 6])
def test_noise_free_methods_agree_and_are_exact(rng, nk):
    k = np.vstack([K4, rng.normal(size=(nk - 4, 3)) * 60])
    p = sample_surface(make_juice_carton(), 5000, seed=1)
    r = radii_of(p, k)
    svd = solve_dlt(r, k, "svd")
    lin = solve_dlt(r, k, "linear")
    ref = solve_dlt(r, k, "refined")
    assert np.abs(svd - p).max() < 1e-6
    assert np.abs(lin - svd).max() < 1e-6                   # issue target: linear = svd within 1e-6 mm
    assert np.abs(ref - svd).max() < 1e-5                   # refined = svd within 1e-5 mm


def test_float32_keeps_dtype_and_accuracy(rng):
    p = rng.normal(size=(1000, 3)) * 40
    r = radii_of(p, K4).astype(np.float32)
    for m in ("linear", "refined"):
        q = solve_dlt(r, K4, m)
        assert q.dtype == np.float32 and np.abs(q - p).max() < 2e-3


def test_torch_matches_numpy_without_leaving_torch(rng):
    p = rng.normal(size=(2000, 3)) * 40
    r = radii_of(p, K4) + rng.normal(size=(2000, 4))
    for m in ("svd", "linear", "refined"):
        ref = solve_dlt(r, K4, m)
        out = solve_dlt(torch.from_numpy(r), torch.from_numpy(K4), m)
        assert isinstance(out, torch.Tensor) and out.dtype == torch.float64
        assert np.allclose(out.numpy(), ref, atol=1e-7)
        out32 = solve_dlt(torch.from_numpy(r).float(), K4, m)
        assert out32.dtype == torch.float32 and np.allclose(out32.numpy(), ref, atol=5e-3)


def test_refinement_averages_radial_noise():
    """4 surface (FPS) keypoints on a 100 mm object, 1 and 2 mm radial noise: the refined median
    surface error is at most 0.6 x the SVD's (the linear forms pass the noise through unaveraged,
    amplified by r / spread). Optimised keypoints are better still (see bench.dlt)."""
    from dltpose.geometry.keypoints import fps_keypoints

    mesh = make_juice_carton()
    mesh.vertices = mesh.vertices * (100.0 / 151.948)      # the carton scaled to a 100 mm diameter
    p = sample_surface(mesh, 20000, seed=3)
    k = fps_keypoints(mesh, 4).keypoints
    for sigma in (1.0, 2.0):
        r = radii_of(p, k) + np.random.default_rng(4).normal(size=(len(p), 4)) * sigma
        err = {m: np.median(np.linalg.norm(solve_dlt(r, k, m) - p, axis=1)) for m in ("svd", "linear", "refined")}
        assert np.isclose(err["svd"], err["linear"], rtol=1e-6)   # exactly determined: the same solution
        assert err["refined"] <= 0.6 * err["svd"]


@pytest.mark.parametrize("k", [
    np.array([[0, 0, 0], [100, 0, 0], [0, 100, 0], [100, 100, 0.0]]),          # coplanar
    np.array([[0, 0, 0], [100, 0, 0], [0, 100, 0], [100, 100, 0.01]]),         # nearly coplanar
    np.array([[0, 0, 0], [100, 0, 0], [0, 100, 0.0]]),                          # too few
])
def test_degenerate_keypoints_raise_with_conditioning(k):
    with pytest.raises(DegenerateKeypointsError) as ei:
        solve_dlt(np.ones((3, len(k))), k)
    msg = str(ei.value)
    assert ("coplanar" in msg and "ratio" in msg) or "at least 4" in msg


def test_shape_errors():
    with pytest.raises(ValueError, match=r"radii must be \(P, 4\)"):
        solve_dlt(np.ones((10, 5)), K4)
    with pytest.raises(ValueError, match="method must be one of"):
        solve_dlt(np.ones((10, 4)), K4, "qr")
    check_keypoints(K4)
