"""Surface-accuracy analysis and the pose errors it uses, on hand-checkable cases."""
from __future__ import annotations

import numpy as np

from conftest import random_rotations
from dltpose.analysis import noise_sweep, percentile_table, plot_noise_sweep, plot_surface_error, surface_errors
from dltpose.bop.models_info import ContinuousSymmetry, ModelInfo
from dltpose.datasets.builtin_models import make_coffee_cup, make_juice_carton
from dltpose.eval.errors import mspd, mssd, symmetry_transforms
from dltpose.geometry.shape import sample_surface

K = np.array([[1000.0, 0, 320], [0, 1000.0, 240], [0, 0, 1]])


def test_percentiles_by_hand():
    e = np.arange(1, 101, dtype=float)                     # 1 ... 100 mm
    t = percentile_table(e)
    assert t["p50"] == 50.5 and t["p100"] == 100 and t["p10"] == 10.9
    assert t["below_10mm"] == 9 and t["count"] == 100 and t["fraction_below_10mm"] == 0.09
    assert np.allclose(surface_errors([[0, 0, 0], [1, 1, 1]], [[3, 4, 0], [1, 1, 1]]), [5, 0])


def test_mssd_mspd_by_hand():
    pts = np.array([[0, 0, 0], [50.0, 0, 0], [0, 50.0, 0]])
    R, t = np.eye(3), np.array([0, 0, 1000.0])
    assert mssd(R, t, R, t, pts) == 0 and mspd(R, t, R, t, K, pts) == 0
    assert np.isclose(mssd(R, t + [3, 4, 0], R, t, pts), 5.0)
    assert np.isclose(mspd(R, t + [1, 0, 0], R, t, K, pts), 1.0)   # 1 mm at 1 m with f = 1000 px


def test_symmetries_make_the_twin_pose_correct(rng):
    cup = make_coffee_cup()
    pts = sample_surface(cup, 2000, seed=0)
    info = ModelInfo(100.0, np.zeros(3), np.ones(3), symmetries_continuous=[ContinuousSymmetry(np.array([0, 0, 1.0]), np.zeros(3))])
    syms = symmetry_transforms(info)
    assert len(syms) == 315 and np.allclose(syms[0], np.eye(4))   # BOP: ceil(pi / 0.01) steps, i = 0 first
    R = random_rotations(rng, 1)[0]
    t = np.array([0, 0, 800.0])
    Rz = syms[37][:3, :3]                                 # a rotation about the cup's axis
    assert mssd(R @ Rz, t, R, t, pts) > 10                # seen as wrong without symmetries
    assert mssd(R @ Rz, t, R, t, pts, syms) < 1e-6        # exactly right with them
    assert mspd(R @ Rz, t, R, t, K, pts, syms) < 1e-6


def test_noise_sweep_grows_with_sigma_and_plots(tmp_path, rng):
    pts = sample_surface(make_juice_carton(), 800, seed=1)
    R, t = random_rotations(rng, 1)[0], np.array([10.0, 0, 900])
    rows = noise_sweep(pts, R, t, K, sigmas_mm=(0.0, 2.0, 10.0), trials=2)
    assert rows[0]["mssd_mm"] < 1e-6 and rows[0]["mspd_px"] < 1e-6
    assert rows[0]["mssd_mm"] < rows[1]["mssd_mm"] < rows[2]["mssd_mm"]
    a = plot_noise_sweep(rows, tmp_path / "s1.png")
    b = plot_surface_error({"refined": rng.gamma(2, 2, 500), "svd": rng.gamma(2, 4, 500)}, tmp_path / "f5.png")
    for p in (a, b):
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
