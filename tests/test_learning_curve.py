"""Learning curves (dltpose.train --curve-every, dltpose.analysis --curve): the figures on
hand-made crops, the points a short run writes, their snapshots, resume, and the scored curve's
baselines."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import run_module
from dltpose import runs
from dltpose.train.curve import ValidationCrops, crop_mean_radius

KEYPOINTS = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [0.0, 100.0, 0.0], [0.0, 0.0, 100.0]])


def _crop_batch(points_mm: np.ndarray, obj_index: list[int]) -> dict:
    """One batch of 2 crops of 2 x 2 px whose target radial maps are the exact distances (dm) of
    ``points_mm`` (2, 4, 3: crop, pixel) to KEYPOINTS; every pixel is a target pixel."""
    d = np.linalg.norm(points_mm[:, :, None, :] - KEYPOINTS[None, None], axis=-1) / 100.0   # (2, 4, N_k)
    radial = torch.tensor(d.transpose(0, 2, 1).reshape(2, 4, 2, 2), dtype=torch.float32)
    return {"input": torch.zeros(2, 6, 2, 2), "radial": radial, "target_mask": torch.ones(2, 1, 2, 2),
            "obj_index": torch.tensor(obj_index)}


def test_validation_figures_against_hand_computed_values():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-40, 40, size=(2, 4, 3))
    batch = _crop_batch(pts, [0, 1])
    val = ValidationCrops([batch], [7, 9], [KEYPOINTS, KEYPOINTS])

    class Shifted(torch.nn.Module):
        """Returns the targets plus 0.05 dm (5 mm) on every channel."""
        def forward(self, x, idx=None):
            return {"radial": batch["radial"] + 0.05}

    figs = val.network_figures(Shifted(), torch.device("cpu"))
    assert set(figs) == {"7", "9"}
    for f in figs.values():
        assert f["radial_mae_mm"] == pytest.approx(5.0, abs=1e-4) and f["pixels"] == 4
        assert f["surface_mm_p50"] > 0.1            # a uniform radial shift moves the DLT point

    class Exact(torch.nn.Module):
        def forward(self, x, idx=None):
            return {"radial": batch["radial"].clone()}

    for f in val.network_figures(Exact(), torch.device("cpu")).values():
        assert f["radial_mae_mm"] == pytest.approx(0.0, abs=1e-4) and f["surface_mm_p50"] < 1e-3

    # each crop's mean radius: per channel the mean over its 4 pixels; MAE by hand
    mr = val.mean_radius_figures()
    for i, o in enumerate(("7", "9")):
        d = batch["radial"][i].numpy().reshape(4, 4) * 100.0        # (N_k, pixels) mm
        want = np.abs(d - d.mean(axis=1, keepdims=True)).mean()
        assert mr[o]["radial_mae_mm"] == pytest.approx(want, rel=1e-5)


def test_crop_mean_radius_ignores_pixels_off_the_mask():
    r = torch.tensor([[[[1.0, 3.0], [100.0, 5.0]]]])              # (1, 1, 2, 2) dm
    m = torch.tensor([[[[1.0, 1.0], [0.0, 1.0]]]])
    assert torch.allclose(crop_mean_radius(r, m), torch.full((1, 1, 2, 2), 3.0))


@pytest.fixture(scope="module")
def curve_run(tiny_split, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("curve_run")
    r = run_module("dltpose.train", "--data", str(tiny_split), "--dataset", "icbin", "--per-dataset",
                   "--decoder-width", "8", "--crop-size", "32", "--batch-size", "4", "--epochs", "2",
                   "--max-steps", "3", "--val-fraction", "0", "--curve-every", "8", "--out", str(out))
    assert r.returncode == 0, r.stderr[-3000:]
    return out


def test_a_short_run_writes_points_every_n_samples_with_snapshots(curve_run):
    m = runs.model_dir(curve_run, "all")
    doc = json.loads(runs.curve_path(m).read_text())
    # 2 epochs x 3 steps x 4 samples = 24 samples; a point at 0 and then once 8 more samples are seen
    assert [p["samples"] for p in doc["points"]] == [0, 8, 16, 24]
    assert [p["step"] for p in doc["points"]] == [0, 2, 4, 6]
    assert doc["points"][0]["train_seconds"] == 0.0 and doc["points"][0]["train_loss"] is None
    secs = [p["train_seconds"] for p in doc["points"]]
    assert all(b > a for a, b in zip(secs, secs[1:]))
    for p in doc["points"]:
        assert (m / p["snapshot"]).is_file() and p["snapshot"] == f"curve/samples_{p['samples']:09d}.pt"
        for o in ("1", "2"):
            f = p["validation"][o]
            assert f["radial_mae_mm"] > 0 and f["surface_mm_p50"] > 0 and f["pixels"] > 0
    base = doc["baselines"]["mean-radius"]
    assert set(base) == {"1", "2"} and all(v["radial_mae_mm"] > 0 for v in base.values())

    # the point at 0 is the network training starts from: the seeded rebuild of the card's network
    from dltpose.learn.model_card import ModelCard
    from dltpose.learn.network import build_network
    card = ModelCard.load(runs.model_card_path(m))
    torch.manual_seed(0)
    fresh = build_network(dict(card.network)).state_dict()
    snap = torch.load(m / doc["points"][0]["snapshot"], weights_only=True)["model"]
    assert all(torch.equal(fresh[k], snap[k]) for k in fresh)
    last = torch.load(m / doc["points"][-1]["snapshot"], weights_only=True)["model"]
    assert not torch.equal(last["head.weight"], snap["head.weight"])


def test_resume_continues_the_same_curve(tiny_split, tmp_path):
    common = ["--data", str(tiny_split), "--dataset", "icbin", "--obj-ids", "2", "--decoder-width", "8",
              "--crop-size", "32", "--batch-size", "4", "--max-steps", "2", "--val-fraction", "0",
              "--curve-every", "8", "--out", str(tmp_path / "run")]
    assert run_module("dltpose.train", *common, "--epochs", "1").returncode == 0
    r = run_module("dltpose.train", *common, "--epochs", "3", "--resume")
    assert r.returncode == 0, r.stderr[-3000:]
    doc = json.loads(runs.curve_path(runs.model_dir(tmp_path / "run", "obj_000002")).read_text())
    assert [p["samples"] for p in doc["points"]] == [0, 8, 16, 24]


def test_curve_every_must_be_positive(tiny_split, tmp_path):
    r = run_module("dltpose.train", "--data", str(tiny_split), "--curve-every", "0", "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and "--curve-every must be >= 1" in r.stderr
    assert not (tmp_path / "x").exists()


def test_scored_curve_has_every_point_and_the_baselines(curve_run, tiny_split, tmp_path):
    r = run_module("dltpose.analysis", "--run", str(curve_run), "--data", str(tiny_split), "--split", "test",
                   "--curve", "--no-icp", "--max-images", "1", "--out", str(tmp_path / "c"), "--device", "cpu")
    assert r.returncode == 0, r.stderr[-3000:]
    doc = json.loads((tmp_path / "c" / "curve.json").read_text())
    assert [p["samples"] for p in doc["points"]] == [0, 8, 16, 24]
    assert (tmp_path / "c" / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the point at 0 is the untrained network: the same maps, so the same figures
    for o, b in doc["baselines"]["untrained"]["objects"].items():
        p0 = doc["points"][0]["objects"][o]
        assert p0["radial_mae_mm"] == pytest.approx(b["radial_mae_mm"], rel=1e-6)
        assert p0["AR_noicp"] == pytest.approx(b["AR_noicp"])
        assert p0["AR"] is None                                 # --no-icp
        assert doc["baselines"]["oracle"]["objects"][o]["radial_mae_mm"] == pytest.approx(0.0, abs=1e-6)
        assert doc["baselines"]["oracle"]["objects"][o]["AR_noicp"] > 0.9
    assert "samples" in r.stdout and "mean-radius" in r.stdout


def test_validation_curves_of_two_runs_in_one_picture(curve_run, tmp_path):
    out = tmp_path / "both.png"
    r = run_module("dltpose.analysis.curve", str(curve_run), str(curve_run), "--labels", "a,b", "--out", str(out))
    assert r.returncode == 0, r.stderr[-3000:]
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    r = run_module("dltpose.analysis.curve", str(curve_run), "--labels", "a,b", "--out", str(out))
    assert r.returncode == 2 and "--labels names 2 runs, 1 given" in r.stderr


def test_the_colour_coded_rung_learns_well_below_the_mean_radius(render_split, tmp_path):
    """The ladder's sanity rung (each vertex coloured by its NOCS coordinate): any working
    training loop (real data path, augmentation included) must beat each crop's mean radius on
    held-out scenes within a few thousand samples. 4 scenes x 6 frames at 160 x 120, the last
    scene validates; about 4,000 samples of a slim network."""
    data = render_split(("train_pbr", 4), dataset="icbinnocs", scenes=4, frames=6)
    r = run_module("dltpose.train", "--data", str(data), "--dataset", "icbinnocs", "--per-dataset",
                   "--backbone", "resnet10-w0.25", "--decoder-width", "8", "--crop-size", "32", "--batch-size", "16",
                   "--epochs", "16", "--max-steps", "17", "--val-fraction", "0.25", "--curve-every", "2000",
                   "--out", str(tmp_path / "run"), "--device", "cpu")
    assert r.returncode == 0, r.stderr[-3000:]
    doc = json.loads(runs.curve_path(runs.model_dir(tmp_path / "run", "all")).read_text())
    assert doc["points"][-1]["samples"] >= 4000
    base = doc["baselines"]["mean-radius"]
    first, last = doc["points"][0]["validation"], doc["points"][-1]["validation"]
    for o in ("1", "2"):
        assert first[o]["radial_mae_mm"] > base[o]["radial_mae_mm"]          # untrained: worse than the baseline
        assert last[o]["radial_mae_mm"] < 0.7 * base[o]["radial_mae_mm"], (o, last[o], base[o])
        assert last[o]["surface_mm_p50"] < 0.7 * base[o]["surface_mm_p50"], (o, last[o], base[o])
