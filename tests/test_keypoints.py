"""Keypoint methods and the keypoints CLI."""
from __future__ import annotations

import json

import numpy as np

from conftest import run_module
from dltpose.datasets.builtin_models import ICBIN_PLAIN_MODELS_DIR, make_coffee_cup, make_juice_carton
from dltpose.pose.dlt import check_keypoints, solve_dlt
from dltpose.geometry.keypoints import (amplification, bbox_keypoints, fps_keypoints, load_keypoints, make_keypoints,
                                        symmetric_keypoints)
from dltpose.geometry.shape import oriented_bounding_box, sample_surface


def test_symmetric_keypoints_of_the_cup():
    cup = make_coffee_cup()
    ks = symmetric_keypoints(cup)
    k = ks.keypoints
    check_keypoints(k)                                        # non-coplanar: usable by the DLT
    box = oriented_bounding_box(cup.vertices)
    d = np.linalg.norm(k - box.center, axis=1)
    assert np.allclose(d, d[0])                               # equidistant from the OBB centre
    assert ks.pairs == [(0, 1), (2, 3)]
    # The two best mirror planes of a cup are the two through its axis (model z): the keypoints'
    # in-plane offsets are horizontal and the pairs are mirror images across those planes.
    assert sorted(ks.params["planes"]) == [1, 2] or abs(box.axes[2, 3 - sum(ks.params["planes"])]) > 0.99
    for i, j in ks.pairs:
        mid, diff = 0.5 * (k[i] + k[j]), k[i] - k[j]
        assert abs(diff[2]) < 1e-6 and np.allclose(mid[:2], box.center[:2], atol=1e-6)
    edges = np.linalg.norm(k[:, None] - k[None], axis=2)[np.triu_indices(4, 1)]
    assert np.allclose(edges, edges[0])                       # a regular tetrahedron


def test_optimized_beats_fps_and_bbox_on_dlt_error():
    carton = make_juice_carton()
    opt = make_keypoints(carton, "optimized")
    fps, box = make_keypoints(carton, "fps"), make_keypoints(carton, "bbox")
    assert opt.amplification < fps.amplification and opt.amplification < box.amplification
    # The measure itself: median refined-DLT surface error at 2 mm radial noise.
    p = sample_surface(carton, 20000, seed=9)
    rng = np.random.default_rng(10)
    noise = rng.normal(size=(len(p), 4)) * 2.0

    def err(ks):
        r = np.linalg.norm(p[:, None] - ks.keypoints[None], axis=2) + noise
        return np.median(np.linalg.norm(solve_dlt(r, ks.keypoints) - p, axis=1))

    assert err(opt) < err(fps) and err(opt) < err(box)
    assert abs(opt.amplification - amplification(carton, opt.keypoints)) < 1e-12


def test_fps_and_bbox_basics():
    carton = make_juice_carton()
    f = fps_keypoints(carton, 6)
    assert f.keypoints.shape == (6, 3)
    d = np.linalg.norm(f.keypoints[:, None] - f.keypoints[None], axis=2)[np.triu_indices(6, 1)]
    assert d.min() > 40                                       # spread out over a 60 x 60 x 136 carton
    b = bbox_keypoints(carton, 9)
    check_keypoints(b.keypoints[:4])
    assert np.allclose(b.keypoints[8], 0, atol=1e-6)          # the centre (bbox-centred model)
    assert np.allclose(np.sort(np.abs(b.keypoints[:8]), axis=0)[0], [30, 30, 68], atol=1e-3)


def test_keypoints_cli(tmp_path):
    r = run_module("dltpose.keypoints", "--models", str(ICBIN_PLAIN_MODELS_DIR), "--method", "auto", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    k1, k2 = load_keypoints(tmp_path / "obj_000001.json"), load_keypoints(tmp_path / "obj_000002.json")
    # the symmetric cup too: its targets use a canonical pose, so its keypoints need no pairs
    assert k1.method == "optimized" and not k1.pairs
    assert k2.method == "optimized" and not k2.pairs
    r = run_module("dltpose.keypoints", "--models", str(ICBIN_PLAIN_MODELS_DIR), "--method", "symmetric",
                   "--out", str(tmp_path / "alg1"))
    assert r.returncode == 0, r.stderr
    k1 = load_keypoints(tmp_path / "alg1" / "obj_000001.json")
    assert k1.method == "symmetric" and k1.pairs == [(0, 1), (2, 3)]
    raw = json.loads((tmp_path / "obj_000002.json").read_text())
    assert raw["units"] == "mm" and raw["frame"] == "object" and raw["params"]["seed"] == 0
    base = raw["params"]["baseline_amplification"]
    assert raw["amplification_gdop"] < base["fps"] and raw["amplification_gdop"] < base["bbox"]
    r = run_module("dltpose.keypoints", "--models", str(ICBIN_PLAIN_MODELS_DIR), "--method", "bbox", "--num", "3",
                   "--out", str(tmp_path))
    assert r.returncode == 2 and "at least 4" in r.stderr
