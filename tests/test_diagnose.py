"""``python -m dltpose.analysis --run RUN --data DATA``: the diagnosis of a trained network beside an
untrained one, the per-crop mean radius and the oracle, and the error budget; and the error-
structure measures it uses, on hand-checkable cases."""
from __future__ import annotations

import contextlib
import io
import json
import math

import numpy as np
import pytest
import torch

from conftest import TINY_RUN_CROP, random_rotations
from dltpose.analysis.command import main as analysis_main
from dltpose.analysis.diagnose import (MAE_PER_SIGMA, PREDICTORS, interpolate, mean_radius_dm, noise_name, sigma_at,
                                       target_pixels)
from dltpose.analysis.structure import (pose_error, rigid_residual_mm, spread_ratio, turn_points, turned_fit)
from dltpose.bop.models_info import ContinuousSymmetry, ModelInfo
from dltpose.datasets.builtin_models import make_juice_carton
from dltpose.errors import DatasetNotFoundError
from dltpose.eval.errors import symmetry_transforms
from dltpose.geometry.rotations import rotation_about
from dltpose.geometry.shape import sample_surface
from dltpose.pose import umeyama
from dltpose.pose.icp_starts import half_turns

CROP = TINY_RUN_CROP
SIGMAS = (1.0, 20.0)


@pytest.fixture(scope="module")
def diagnosis(tiny_split, tiny_run, tmp_path_factory):
    """The command run once, end to end, with --json and --out (1 test image with 15 instances,
    error budget at 1 and 20 mm): (parsed stdout, output folder)."""
    out = tmp_path_factory.mktemp("diag_out")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = analysis_main(["--run", str(tiny_run), "--data", str(tiny_split), "--dataset", "icbin",
                              "--split", "test", "--max-images", "1", "--error-budget", "--sigmas", *map(str, SIGMAS),
                              "--json", "--out", str(out), "--device", "cpu"])
    assert code == 0
    return json.loads(buf.getvalue()), out


def test_the_command_runs_end_to_end_with_every_predictor_per_object(diagnosis):
    doc, out = diagnosis
    assert doc["images"] == 1 and doc["oracle_masks"] is True
    assert sorted(doc["objects"]) == ["1", "2"]                 # the cup and the carton
    for o, b in doc["objects"].items():
        assert b["instances"] > 0
        assert set(b["predictors"]) == set(PREDICTORS)
        for name, p in b["predictors"].items():
            assert p["instances"] == b["instances"], (o, name)      # the same instances for every predictor
            assert len(p["radial_mae_mm"]) == 4                     # one MAE per keypoint channel
            assert {"p10", "p25", "p50", "p75", "p90"} <= set(p["surface_error_mm"])
            for k in ("ransac_success", "rotation_error_deg_p50", "translation_error_mm_p50", "AR", "AR_noicp"):
                assert p[k] is not None, (o, name, k)
            assert 0.0 <= p["AR"] <= 1.0 and 0.0 <= p["AR_noicp"] <= 1.0
    # written: the document, a CSV per predictor (with and without ICP), their scores, the plot
    saved = json.loads((out / "diagnosis.json").read_text())
    assert saved["objects"] == doc["objects"]
    for name in PREDICTORS:
        for method in (name, f"{name}-noicp"):
            assert (out / "results" / f"{method}_icbin-test.csv").is_file(), method
            s = json.loads((out / "eval" / method / "scores.json").read_text())
            for o in ("1", "2"):
                key = "AR" if method == name else "AR_noicp"
                assert s["per_object"][o]["AR"] == pytest.approx(doc["objects"][o]["predictors"][name][key])
    png = (out / "error_budget.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000


def test_the_oracle_row_is_the_upper_bound(diagnosis):
    doc, _ = diagnosis
    for o, b in doc["objects"].items():
        p = b["predictors"]["oracle"]
        assert max(p["radial_mae_mm"]) < 0.01, o
        assert p["surface_error_mm"]["p50"] < 1.0 and p["surface_error_mm"]["p90"] < 2.0, o
        assert p["ransac_success"] == 1.0, o
        assert p["AR_noicp"] >= 0.99, o
        assert p["rotation_error_deg_p50"] < 1.0 and p["translation_error_mm_p50"] < 2.0, o
        assert p["rigid_residual_mm_p50"] < 0.5 and p["spread_ratio_p50"] == pytest.approx(1.0, abs=0.01), o
        assert p["turned_better"] == 0.0, o
        # the constant maps of the mean radius collapse every crop to one point
        m = b["predictors"]["mean-radius"]
        assert m["spread_ratio_p50"] < 1e-6 and m["ransac_success"] == 0.0, o


def _sample(ds, scene_id, im_id, gt_id):
    i = next(k for k, r in enumerate(ds.refs) if (r.scene_id, r.im_id, r.gt_id) == (scene_id, im_id, gt_id))
    return ds[i]


def test_mean_radius_and_network_mae_equal_an_independent_computation(diagnosis, tiny_split, tiny_run):
    """The training samples of the same instances (same crop, the targets training uses): the mean
    absolute deviation of each target channel from its per-crop mean is the mean-radius MAE; the
    run's network applied to the sample's input gives the network's MAE."""
    from dltpose.infer.models import load_pose_models
    from dltpose.learn.samples import InstanceDataset
    doc, _ = diagnosis
    net = load_pose_models(tiny_run, torch.device("cpu"))
    ds = InstanceDataset(tiny_split / "icbin", "test", crop_size=CROP, augment=None, input_mode=net[1].input_mode)
    for o in ("1", "2"):
        rows = doc["objects"][o]["predictors"]["mean-radius"]["per_instance"]
        abs_sum, n = np.zeros(4), 0
        for r in rows:
            s = _sample(ds, r["scene_id"], r["im_id"], r["gt_id"])
            m = s["target_mask"][0].numpy() > 0.5
            t = s["radial"].numpy()[:, m].astype(np.float64) * 100.0          # mm
            dev = np.abs(t - t.mean(axis=1, keepdims=True))
            assert r["radial_mae_mm"] == pytest.approx(dev.mean(), abs=1e-3)
            abs_sum += dev.sum(axis=1)
            n += int(m.sum())
        got = doc["objects"][o]["predictors"]["mean-radius"]["radial_mae_mm"]
        assert np.allclose(got, abs_sum / n, atol=1e-3), (got, abs_sum / n)
        assert min(got) > 1.0                                   # a real deviation, not a trivially zero one
        # the network's first instance, from the sample's input
        r = doc["objects"][o]["predictors"]["network"]["per_instance"][0]
        s = _sample(ds, r["scene_id"], r["im_id"], r["gt_id"])
        pm = net[int(o)]
        with torch.no_grad():
            pred = pm.net(s["input"][None], torch.tensor([pm.obj_index(int(o))]))["radial"][0].numpy()
        m = s["target_mask"][0].numpy() > 0.5
        want = np.abs(pred[:, m] - s["radial"].numpy()[:, m]).mean() * 100.0
        assert r["radial_mae_mm"] == pytest.approx(want, rel=1e-4)


def test_error_budget_falls_with_noise_and_places_the_network(diagnosis):
    doc, _ = diagnosis
    eb = doc["error_budget"]
    assert eb["sigmas_mm"] == list(SIGMAS)
    for o, b in eb["objects"].items():
        rows = b["rows"]
        assert list(rows) == ["oracle", noise_name(1.0), noise_name(20.0), "network"]
        a1, a20 = rows[noise_name(1.0)]["AR_noicp"], rows[noise_name(20.0)]["AR_noicp"]
        assert a1 >= 0.9 and a1 >= a20, (o, a1, a20)
        for s in SIGMAS:      # Gaussian noise of sigma has a mean absolute value of 0.80 sigma
            assert rows[noise_name(s)]["radial_mae_mm_mean"] == pytest.approx(MAE_PER_SIGMA * s, rel=0.1)
        net = doc["objects"][o]["predictors"]["network"]
        assert rows["network"]["AR_noicp"] == net["AR_noicp"]
        assert b["network_sigma_same_mae_mm"] == pytest.approx(net["radial_mae_mm_mean"] / MAE_PER_SIGMA)


def test_the_table_and_bad_input(tiny_split, tiny_run, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        analysis_main(["--run", str(tiny_run)])
    assert e.value.code == 2 and "--data" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        analysis_main(["--data", str(tiny_split), "--json"])
    assert e.value.code == 2 and "--run" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        analysis_main(["--run", str(tiny_run), "--data", str(tiny_split), "--sigmas", "5"])
    assert e.value.code == 2 and "--error-budget" in capsys.readouterr().err
    with pytest.raises(DatasetNotFoundError, match="nosuch"):
        analysis_main(["--run", str(tiny_run), "--data", str(tiny_split), "--split", "nosuch"])
    with pytest.raises(DatasetNotFoundError, match="no trained models"):
        analysis_main(["--run", str(tmp_path), "--data", str(tiny_split)])


def test_the_printed_tables(diagnosis):
    from dltpose.analysis.diagnose import format_diagnosis
    doc, _ = diagnosis
    text = format_diagnosis(doc)
    for name in (*PREDICTORS, noise_name(1.0), noise_name(20.0)):
        assert f"\n{name} " in text, name
    assert "obj 1: " in text and "obj 2: " in text and "error budget" in text and "network equivalent" in text


# --- the error's structure, by hand -------------------------------------------------------------

def _carton_points(n: int = 600) -> np.ndarray:
    return sample_surface(make_juice_carton(), n, seed=3)


def test_a_rigid_motion_leaves_no_rigid_residual_but_a_large_pose_error(rng):
    q = _carton_points()                                       # true object points (mm)
    R_gt, t_gt = random_rotations(rng, 1)[0], np.array([20.0, -10.0, 800.0])
    cam = q @ R_gt.T + t_gt
    assert rigid_residual_mm(q, q) < 1e-9                      # the oracle's points
    # a prediction that is the truth turned 60 degrees about x and shifted 30 mm
    M, d = rotation_about(np.array([1.0, 0, 0]), math.radians(60.0)), np.array([30.0, 0, 0])
    moved = q @ M.T + d
    assert rigid_residual_mm(moved, q) < 1e-6 and spread_ratio(moved, q) == pytest.approx(1.0)
    R, t = umeyama(moved, cam)                                 # the pose those points give
    rot, trans = pose_error(R, t, R_gt, t_gt)
    assert rot == pytest.approx(60.0, abs=1e-6) and trans > 20.0
    # noise is not rigid: its residual is about its RMS (3 mm per axis -> 5.2 mm)
    noisy = q + rng.normal(scale=3.0, size=q.shape)
    assert 4.5 < rigid_residual_mm(noisy, q) < 5.5


def test_spread_ratio_of_points_scaled_about_their_centroid():
    q = _carton_points()
    c = q.mean(axis=0)
    half = c + 0.5 * (q - c)
    assert spread_ratio(half, q) == pytest.approx(0.5, abs=1e-12)
    assert spread_ratio(half + [5.0, 0, 0], q) == pytest.approx(0.5, abs=1e-12)   # a shift changes nothing
    assert rigid_residual_mm(half, q) > 10.0                                         # a collapse is not rigid
    assert spread_ratio(np.repeat(c[None], len(q), axis=0), q) < 1e-12                # constant maps
    # constant points: the best rigid fit puts them at the centroid, leaving the true spread
    spread = np.sqrt(np.mean(np.sum((q - c) ** 2, axis=1)))
    assert rigid_residual_mm(np.repeat(c[None] + 7.0, len(q), axis=0), q) == pytest.approx(spread, rel=1e-9)


def test_a_half_turned_prediction_fits_the_turned_pose_better():
    q = _carton_points()
    turns = half_turns(sample_surface(make_juice_carton(), 4000, seed=0), None)
    assert len(turns) == 3                                     # the box axes of the carton
    better, d0, d1 = turned_fit(q, q, turns)
    assert not better and d0 == 0.0 and d1 > 10.0
    turned = turn_points(q, turns[0])
    better, d0, d1 = turned_fit(turned, q, turns)
    assert better and d1 < 1e-9 and d0 > 10.0
    # the pose composed with the turn (dltpose.pose.icp_starts.turned_starts) explains those points
    from dltpose.pose.icp_starts import turned_starts
    R, t = np.eye(3), np.array([0, 0, 700.0])
    (R2, t2), = turned_starts(R, t, [turns[0]])
    cam = q @ R.T + t
    assert np.allclose((cam - t2) @ R2, turned, atol=1e-9)


def test_pose_error_is_symmetry_aware(rng):
    info = ModelInfo(100.0, np.zeros(3), np.ones(3),
                     symmetries_continuous=[ContinuousSymmetry(np.array([0, 0, 1.0]), np.zeros(3))])
    R, t = random_rotations(rng, 1)[0], np.array([0, 0, 800.0])
    Rz = rotation_about(np.array([0, 0, 1.0]), math.radians(77.0))
    assert pose_error(R @ Rz, t, R, t)[0] == pytest.approx(77.0, abs=1e-6)
    rot, trans = pose_error(R @ Rz, t + [3.0, 4.0, 0], R, t, symmetry_transforms(info, 0.001))
    assert rot < 0.03 and trans == pytest.approx(5.0)


def test_sigma_equivalents_by_hand():
    s, ar = [0.0, 5.0, 10.0, 20.0], [1.0, 1.0, 0.8, 0.4]
    assert sigma_at(0.6, s, ar) == pytest.approx(15.0)
    assert sigma_at(1.0, s, ar) == 0.0
    assert sigma_at(0.1, s, ar) is None                        # below the whole sweep
    assert interpolate(15.0, s, ar) == pytest.approx(0.6) and interpolate(25.0, s, ar) is None
    t = np.zeros((2, 3, 3), np.float32)
    t[:, 1, 1:] = [[1.0, 3.0], [2.0, 2.0]]
    assert target_pixels(t).sum() == 2 and np.allclose(mean_radius_dm(t), [2.0, 2.0])
