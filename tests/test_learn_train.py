"""DLTPose training and inference on the shared tiny generated split (conftest ``tiny_split``):
checkpoints and logs, resume equal to an uninterrupted run, the loss going down, the NaN guard,
torchrun DDP on CPU (gloo), the pose stage recovering the ground truth from exact radial maps, and
inference writing a BOP CSV that the evaluation scores."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import REPO, run_module

COMMON = ["--dataset", "icbin", "--backbone", "resnet18", "--decoder-width", "16", "--batch-size", "4",
          "--crop-size", "64", "--obj-ids", "2"]


@pytest.fixture
def data(tiny_split) -> Path:
    """The shared tiny split (train_pbr and test, 2 scenes x 2 frames each); read only: every run
    writes into its own ``--out``."""
    return tiny_split


def train(data: Path, out: Path, *extra: str, env: dict | None = None):
    return run_module("dltpose.train", "--data", str(data), *COMMON, "--out", str(out), *extra, env=env)


def weights(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)["model"]


def test_training_writes_checkpoints_logs_and_resumes_exactly(data, tmp_path):
    r = train(data, tmp_path / "full", "--epochs", "3", "--max-steps", "2")
    assert r.returncode == 0, r.stderr[-3000:]
    m = tmp_path / "full" / "models" / "obj_000002"
    for f in ("last.pt", "best.pt", "model.json"):
        assert (m / f).is_file(), f
    assert list((m / "tb").glob("events.out.tfevents.*"))
    meta = json.loads((m / "model.json").read_text())
    assert meta["obj_ids"] == [2] and len(meta["objects"]["2"]["keypoints_mm"]) == meta["network"]["n_keypoints"]
    assert "best validation loss" in r.stdout

    # SIGKILL once epoch 1's checkpoint is written: the kill lands mid-run (killed by the signal,
    # a checkpoint of epoch 1 or 2 of 3), and --resume continues from it to the same weights
    cmd = [sys.executable, "-m", "dltpose.train", "--data", str(data), *COMMON, "--out", str(tmp_path / "split"),
           "--epochs", "3", "--max-steps", "2"]
    env = {k: v for k, v in os.environ.items() if k != "BOP_PATH"}
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ck = tmp_path / "split" / "models" / "obj_000002" / "last.pt"
    t0 = time.time()
    while not ck.is_file() and proc.poll() is None and time.time() - t0 < 300:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL
    done = torch.load(ck, weights_only=True)["epoch"]
    assert done in (0, 1)                                       # epoch 3 never finished
    r2 = train(data, tmp_path / "split", "--epochs", "3", "--max-steps", "2", "--resume")
    assert r2.returncode == 0 and f"resuming from {ck} after epoch {done + 1}" in r2.stderr, r2.stderr[-3000:]
    a, b = weights(m / "last.pt"), weights(tmp_path / "split" / "models" / "obj_000002" / "last.pt")
    assert a.keys() == b.keys()
    # Equal in almost every run; once (in a full-suite run, not reproduced alone) the weights
    # differed. CPU kernels may round differently with memory alignment; a resume bug (another
    # sample order or state) moves weights by far more than this tolerance after a step.
    for k in a:
        if a[k].is_floating_point():
            diff = float((a[k] - b[k]).abs().max())
            assert torch.allclose(a[k], b[k], rtol=1e-4, atol=1e-6), (k, diff)
        else:
            assert torch.equal(a[k], b[k]), k
    ha = torch.load(m / "last.pt", weights_only=True)["history"]
    hb = torch.load(tmp_path / "split" / "models" / "obj_000002" / "last.pt", weights_only=True)["history"]
    assert [h["val_loss"] for h in ha] == pytest.approx([h["val_loss"] for h in hb], rel=1e-5)


def test_loss_goes_down_on_a_tiny_split(tmp_path, data):
    from dltpose.train import TrainConfig, train as run
    # The best-visible instances only, so that 30 steps revisit each of them several times.
    cfg = TrainConfig(data=str(data), obj_ids=[2], epochs=15, batch_size=4, crop_size=64, max_steps=3,
                      decoder_width=16, min_visib=0.85, augment=False, val_fraction=0.0, out=str(tmp_path / "r"),
                      lr=1e-3, patience=100)
    h = run(cfg)[0]["history"]
    train_losses = [x["train_loss"] for x in h]
    assert train_losses[-1] < 0.7 * train_losses[0], train_losses          # measured: 0.61x
    # the best epoch's (the checkpoint's): batch-4 BatchNorm statistics make single epochs noisy
    assert min(x["val_loss"] for x in h) < 0.75 * h[0]["val_loss"], [x["val_loss"] for x in h]   # 0.66x


def test_nan_guard_stops_with_one_clear_line(data, tmp_path):
    r = train(data, tmp_path / "nan", "--epochs", "1", "--max-steps", "4", "--lr", "1e30", "--no-augment")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "training diverged" in r.stderr and "step" in r.stderr


def test_torchrun_ddp_on_cpu_with_two_processes(data, tmp_path):
    env = dict(os.environ)
    env.pop("BOP_PATH", None)
    env["OMP_NUM_THREADS"] = "1"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", "-m", "dltpose.train",
           "--data", str(data), *COMMON, "--out", str(tmp_path / "ddp"), "--epochs", "1", "--max-steps", "2",
           "--device", "cpu"]
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    ck = torch.load(tmp_path / "ddp" / "models" / "obj_000002" / "last.pt", weights_only=True)
    assert ck["step"] == 2 and np.isfinite(ck["best_val"])
    assert r.stdout.count("trained obj_000002") == 1          # rank 0 reports, once


def exact_pose_stage(data: Path, obj_id: int, n: int = 3):
    """Up to n samples of ``obj_id`` with >= 150 target pixels, each with the pose stage (DLT +
    RANSAC + ICP) run on its exact radial targets: yields (sample, (R, t, ratio, R0, t0, ...)). At least one is required."""
    from dltpose.learn.crop import CropInfo, backproject_crop
    from dltpose.learn.samples import InstanceDataset
    from dltpose.infer import load_surfaces, pose_from_radial
    ds = InstanceDataset(data / "icbin", "train_pbr", [obj_id], crop_size=64)
    surf = load_surfaces(data / "icbin" / "models", [obj_id])
    spec = ds.specs[obj_id]
    done = 0
    for i in range(len(ds)):
        s = ds[i]
        m = s["target_mask"][0].numpy() > 0.5
        if m.sum() < 150:
            continue
        depth = s["depth_mm"][0].numpy()
        info = CropInfo(s["src_rows"].numpy(), s["src_cols"].numpy(), np.zeros(4), s["K_crop"].numpy(), 64)
        cam = backproject_crop(depth, info, s["K"].numpy().astype(np.float64))
        radial = s["radial"].numpy()
        tm = dict.fromkeys(("dlt", "ransac", "icp"), 0.0)
        yield s, pose_from_radial(radial, m & (depth > 0), cam, spec.keypoints, spec.info.diameter_mm,
                                  surf[obj_id], True, 0, tm)
        done += 1
        if done == n:
            break
    assert done >= 1


def test_pose_stage_recovers_the_ground_truth_from_exact_radial_maps(data):
    """Radial targets (exact, from the EXR) through DLT + RANSAC + ICP give the GT pose."""
    from dltpose.geometry.rotations import rotation_angle_deg
    for s, (R, t, *_) in exact_pose_stage(data, 2):
        R_gt, t_gt = s["R_gt"].numpy().astype(np.float64), s["t_gt_mm"].numpy().astype(np.float64)
        assert np.linalg.norm(t - t_gt) < 2.0 and rotation_angle_deg(R, R_gt) < 1.0


def test_pose_stage_on_the_cups_canonical_targets_gives_an_equivalent_pose(data):
    """The cup's exact targets (canonical pose, continuous symmetry about z) through DLT + RANSAC
    + ICP give the canonical pose, which differs from the GT pose by a turn about the cup's axis
    only: same axis in the camera, same translation."""
    from dltpose.geometry.rotations import rotation_angle_deg
    for s, (R, t, _, R0, t0, *_) in exact_pose_stage(data, 1):
        R_c = s["R_target"].numpy().astype(np.float64)
        R_gt, t_gt = s["R_gt"].numpy().astype(np.float64), s["t_gt_mm"].numpy().astype(np.float64)
        # RANSAC-Umeyama on the DLT's points: the canonical pose itself
        assert rotation_angle_deg(R0, R_c) < 1.0 and np.linalg.norm(t0 - t_gt) < 2.0
        # ICP may slide about the axis (the cup is the same there): same axis, same translation
        for Rx, tx in ((R0, t0), (R, t)):
            assert np.degrees(np.arccos(np.clip((Rx @ [0, 0, 1]) @ (R_gt @ [0, 0, 1]), -1, 1))) < 1.5
            assert np.linalg.norm(tx - t_gt) < 2.0


def test_inference_writes_a_bop_csv_that_the_evaluation_scores(data, tmp_path):
    r = train(data, tmp_path / "run", "--epochs", "1", "--max-steps", "2")
    assert r.returncode == 0, r.stderr[-3000:]
    csv = tmp_path / "res" / "dltpose_icbin-test.csv"
    r = run_module("dltpose.infer", "--run", str(tmp_path / "run"), "--data", str(data), "--split", "test",
                   "--oracle-masks", "--also-without-icp", "--overlays", str(tmp_path / "ov"), "--out", str(csv))
    assert r.returncode == 0, r.stderr[-3000:]
    from dltpose.bop.results import load_results
    ests = load_results(csv, known_obj_ids=[1, 2])
    assert ests and {e.obj_id for e in ests} == {2}
    assert (tmp_path / "res" / "dltpose-noicp_icbin-test.csv").is_file()
    assert list((tmp_path / "ov").glob("*.png"))
    r = run_module("dltpose.eval", "--results", str(csv), "--bop-path", str(data))
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((tmp_path / "res" / "dltpose_icbin-test_eval" / "scores.json").read_text())
    assert 0.0 <= s["AR"] <= 1.0


def test_training_options_reach_the_card_and_inference(data, tmp_path, capsys):
    """--input minmax (the paper's), and the offsets head on the xyzrel input with the twin minimum,
    the cosine schedule and the bf16 step: the model card records them, the cosine ends at 0, and
    inference reads them back."""
    r = train(data, tmp_path / "paper", "--epochs", "1", "--max-steps", "1", "--input", "minmax", "--precision", "auto")
    assert r.returncode == 0, r.stderr[-3000:]
    card = json.loads((tmp_path / "paper" / "models" / "obj_000002" / "model.json").read_text())
    assert card["input"] == "minmax" and card["network"]["in_channels"] == 4 and "head" not in card["network"]
    from dltpose.learn.precision import resolve_precision
    assert card["config"]["precision"] == resolve_precision("auto", torch.device("cpu")) != "auto"   # the one used

    r = train(data, tmp_path / "off", "--epochs", "2", "--max-steps", "2", "--head", "offsets", "--radial-twins",
              "--pseudo-symmetries", "auto", "--schedule", "cosine", "--input", "xyzrel",
              "--precision", "bf16")
    assert r.returncode == 0, r.stderr[-3000:]
    m = tmp_path / "off" / "models" / "obj_000002"
    card = json.loads((m / "model.json").read_text())
    assert card["input"] == "xyzrel" and card["network"]["in_channels"] == 9 and card["network"]["head"] == "offsets"
    assert card["network"]["diameters_mm"] == [card["objects"]["2"]["diameter_mm"]]
    assert card["config"]["precision"] == "bf16"
    hist = torch.load(m / "last.pt", map_location="cpu", weights_only=False)["history"]
    assert [h["lr"] for h in hist] == [pytest.approx(0.5e-3), 0.0]      # half a cosine over 2 x 2 steps
    csv = tmp_path / "res" / "dltpose_icbin-test.csv"
    r = run_module("dltpose.infer", "--run", str(tmp_path / "off"), "--data", str(data), "--split", "test",
                   "--oracle-masks", "--out", str(csv))
    assert r.returncode == 0, r.stderr[-3000:]
    from dltpose.bop.results import load_results
    assert {e.obj_id for e in load_results(csv, known_obj_ids=[1, 2])} == {2}

    from dltpose.train.command import main as train_main     # argument errors: in this process
    for extra, message in ((["--head", "offsets", "--input", "minmax"], "needs --input xyz"),
                           (["--radial-twins"], "--pseudo-symmetries"),
                           (["--augment-set", "p_colr=1"], "unknown key(s) 'p_colr'"),
                           (["--augment-set", "hue_deg=4", "--no-augment"], "give one of them"),
                           (["--precision", "fp16"], "invalid choice: 'fp16'")):
        with pytest.raises(SystemExit) as e:
            train_main(["--data", str(data), *COMMON, "--out", str(tmp_path / "bad"), "--epochs", "1", *extra])
        assert e.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_augment_set_changes_the_training_samples_augmentation(data):
    """--augment-set's fields reach the training dataset's augmenter: with every probability 0 a
    training sample is the unaugmented crop (the validation dataset's), with the defaults it is not."""
    from dltpose.learn.augment import AugmentConfig
    from dltpose.train.command import parse_args
    from dltpose.train.loop import training_dataset
    off = [f"{k}=0" for k in vars(AugmentConfig()) if k.startswith("p_")]
    cfg, _ = parse_args(["--data", str(data), *COMMON, "--augment-set", *off])
    assert cfg.augment and cfg.augment_set == {k.split("=")[0]: 0.0 for k in off}
    plain = training_dataset(cfg, [2], [0], train=False)[0]
    quiet = training_dataset(cfg, [2], [0], train=True)[0]
    default, _ = parse_args(["--data", str(data), *COMMON])
    jittered = training_dataset(default, [2], [0], train=True)[0]
    assert all(torch.equal(quiet[k], plain[k]) for k in ("input", "radial", "mask"))
    assert not torch.equal(jittered["input"], plain["input"])


def test_a_slim_backbone_trains_and_inference_rebuilds_it(data, tmp_path, capsys):
    """--backbone resnet10-w0.25: the checkpoint and the model card record it, and inference's
    loading path rebuilds the same network; --pretrained and an unknown name are argument errors."""
    r = train(data, tmp_path / "slim", "--epochs", "1", "--max-steps", "1", "--backbone", "resnet10-w0.25")
    assert r.returncode == 0, r.stderr[-3000:]
    m = tmp_path / "slim" / "models" / "obj_000002"
    card = json.loads((m / "model.json").read_text())
    assert card["network"]["backbone"] == "resnet10-w0.25" and card["config"]["backbone"] == "resnet10-w0.25"
    ck = torch.load(m / "last.pt", map_location="cpu", weights_only=True)
    assert ck["network"]["backbone"] == "resnet10-w0.25"
    assert ck["model"]["encoder.layer4.0.conv1.weight"].shape[0] == 128           # 512 x 0.25
    from dltpose.infer.models import load_pose_models
    from dltpose.learn.network import SlimResNet, network_config
    net = load_pose_models(tmp_path / "slim", torch.device("cpu"))[2].net
    assert isinstance(net.encoder, SlimResNet) and network_config(net) == ck["network"]
    assert all(torch.equal(v, ck["model"][k]) for k, v in net.state_dict().items())

    from dltpose.train.command import main as train_main
    for extra, message in ((["--backbone", "resnet18-w0.5", "--pretrained", str(tmp_path / "r18.pth")],
                            "torchvision backbones"), (["--backbone", "resnet18-w0.3"], "invalid choice")):
        with pytest.raises(SystemExit) as e:
            train_main(["--data", str(data), *COMMON, "--out", str(tmp_path / "bad"), "--epochs", "1", *extra])
        assert e.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
