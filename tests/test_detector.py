"""The detector: COCO targets, augmentation, Mask R-CNN builds, training CLI with exact resume,
the NaN guard, oracle detections and checkpoint round trips.

On the shared tiny split (conftest ``tiny_split``; its train_pbr: 2 scenes x 2 frames of 160 x
120 px). Training runs use ResNet-18 at min_size 96 with a 128-wide box head and 64 sampled RoIs
per image, one image per step, on one CPU thread (the test machine's two cores are shared: two
OpenMP threads competing with other processes run ~5x slower than one)."""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import run_module
from dltpose.bop import layout
from dltpose.bop.coco import rle_decode
from dltpose.bop.images import read_mask, read_rgb
from dltpose.bop.scene_gt import load_scene_gt, load_scene_gt_info
from dltpose.learn.checkpoint import (CheckpointError, NonFiniteLossError, check_finite, load_checkpoint, rng_state,
                                save_checkpoint, seed_everything, set_rng_state)
from dltpose.cli import run_cli
from dltpose.detector import Detection, Detector
from dltpose.detector.data import CocoDetectionDataset, counts_from_string, mask_box_xyxy
from dltpose.detector.model import build_maskrcnn, detector_checkpoint, detector_config
from dltpose.detector.oracle import oracle_detections
from dltpose.detector.train import lr_factor, main as train_main
from dltpose.errors import BopFormatError, DatasetNotFoundError, DltposeError

LOSSES = {"loss_classifier", "loss_box_reg", "loss_mask", "loss_objectness", "loss_rpn_box_reg"}


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def split_root(tiny_split) -> Path:
    """The shared tiny split; read only (tests that edit files work on a copy)."""
    return tiny_split


def scene0(root: Path) -> Path:
    return layout.scene_dir(root / "icbin" / "train_pbr", 0)


def scene_files(root: Path) -> dict[int, tuple[dict, dict]]:
    """{scene_id: (scene_gt, scene_gt_info)} of every train_pbr scene."""
    split = root / "icbin" / "train_pbr"
    return {sid: (load_scene_gt(layout.scene_gt_path(layout.scene_dir(split, sid))),
                  load_scene_gt_info(layout.scene_gt_info_path(layout.scene_dir(split, sid))))
            for sid in layout.scene_ids(split)}


def kept_gt_ids(infos: list, min_visib: float = 0.1) -> list[int]:
    """Indices of an image's instances that have visible pixels and ``visib_fract >= min_visib``."""
    return [g for g, i in enumerate(infos) if i.px_count_visib > 0 and i.visib_fract >= min_visib]


def annotated_images(root: Path, min_visib: float = 0.1) -> list[tuple[int, int]]:
    """(scene_id, im_id) of every train_pbr image with at least one kept instance, in order."""
    return [(sid, im) for sid, (_, info) in sorted(scene_files(root).items()) for im in sorted(info)
            if kept_gt_ids(info[im], min_visib)]


def coco_of(scene: Path) -> dict:
    return json.loads(layout.scene_gt_coco_path(scene).read_text())


def edge_box(xywh) -> list[float]:
    x, y, w, h = xywh
    return [x, y, x + w, y + h]


# ----------------------------------------------------------------------------------------------
# Data


def test_targets_equal_the_coco_rle_and_mask_visib_pngs(split_root):
    files = scene_files(split_root)
    ds = CocoDetectionDataset(split_root / "icbin", "train_pbr")
    assert ds.obj_ids == [1, 2] and ds.labels == {1: 1, 2: 2}
    keys = annotated_images(split_root)
    assert ds.keys() == keys and len({s for s, _ in keys}) == 2        # both scenes, images without instances dropped
    n_checked = 0
    for k in range(len(ds)):
        image, t = ds[k]
        sid, im = t["scene_id"], t["im_id"]
        assert (sid, im) == keys[k]
        scene = layout.scene_dir(split_root / "icbin" / "train_pbr", sid)
        (gt, info), coco = files[sid], coco_of(scene)
        assert image.dtype == torch.float32 and image.shape == (3, 120, 160)
        rgb = read_rgb(layout.image_path(scene, im))
        assert torch.equal(image, torch.from_numpy(rgb.transpose(2, 0, 1).astype(np.float32) / 255.0))
        expected = kept_gt_ids(info[im])
        assert t["gt_ids"].tolist() == expected and len(expected) > 0
        assert t["masks"].dtype == torch.uint8 and t["masks"].shape == (len(expected), 120, 160)
        assert t["boxes"].dtype == torch.float32 and t["labels"].dtype == torch.int64
        anns = [a for a in coco["annotations"] if a["image_id"] == im and not a["ignore"]]
        assert len(anns) == len(expected)
        for j, (g, a) in enumerate(zip(expected, anns)):
            m = t["masks"][j].numpy().astype(bool)
            assert np.array_equal(m, read_mask(layout.mask_path(scene, im, g, visib=True)))
            assert np.array_equal(m, rle_decode(a["segmentation"]))
            # Boxes: COCO [x, y, w, h] -> [x, y, x + w, y + h] (pixel edges).
            assert t["boxes"][j].tolist() == edge_box(a["bbox"]) == edge_box(info[im][g].bbox_visib)
            assert t["labels"][j].item() == gt[im][g].obj_id == a["category_id"]
            n_checked += 1
    assert n_checked > 20

    # Object subset: object 2 alone becomes class 1; lower visibility threshold keeps ignored ones.
    only2 = CocoDetectionDataset(split_root / "icbin", "train_pbr", obj_ids=[2])
    assert only2.labels == {2: 1}
    for k in range(len(only2)):
        _, t = only2[k]
        gt = files[t["scene_id"]][0]
        assert set(t["labels"].tolist()) == {1}
        assert all(gt[t["im_id"]][g].obj_id == 2 for g in t["gt_ids"].tolist())
    strict = CocoDetectionDataset(split_root / "icbin", "train_pbr", min_visib=0.6)
    assert strict.keys() == annotated_images(split_root, 0.6)
    for k in range(len(strict)):
        _, t = strict[k]
        info = files[t["scene_id"]][1]
        assert t["gt_ids"].tolist() == kept_gt_ids(info[t["im_id"]], 0.6)


def test_mask_box_is_pixel_edges():
    m = np.zeros((6, 8), bool)
    m[2, 3] = True
    assert mask_box_xyxy(m).tolist() == [3, 2, 4, 3]          # one pixel: a 1 x 1 box
    m[4, 6] = True
    assert mask_box_xyxy(m).tolist() == [3, 2, 7, 5]


def _compress(counts: list[int]) -> str:
    """COCO's compressed counts string, written independently of the decoder under test."""
    out = []
    for i, c in enumerate(counts):
        x = c - counts[i - 2] if i > 2 else c
        while True:
            group, x = x & 0x1F, x >> 5
            done = x == -1 if group & 0x10 else x == 0
            out.append(chr(48 + (group if done else group | 0x20)))
            if done:
                break
    return "".join(out)


def test_compressed_rle_strings_decode():
    assert counts_from_string("3") == [3]
    assert counts_from_string("T3") == [100]                     # 100 = 4 + 3 * 32, continuation bit on 'T'
    assert counts_from_string("124") == [1, 2, 4]                # the first three runs are stored as they are
    assert counts_from_string("1251") == [1, 2, 5, 3]            # the fourth as 3 - 2 (the run two before)
    assert counts_from_string("512O") == [5, 1, 2, 0]            # 0 - 1 = -1: 'O' = 48 + (-1 & 31), sign bit set
    assert counts_from_string("5:2M") == [5, 10, 2, 7]           # 7 - 10 = -3: 'M' = 48 + (-3 & 31)
    rng = np.random.default_rng(0)
    for _ in range(20):
        counts = rng.integers(0, 5000, size=rng.integers(1, 30)).tolist()
        assert counts_from_string(_compress(counts)) == counts
    with pytest.raises(ValueError, match="invalid character"):
        counts_from_string("3 ")


def copy_scene(split_root: Path, tmp_path: Path) -> Path:
    """``TMP/icbin`` with a copy of the train_pbr split (only), whose COCO files the test may edit."""
    dst = tmp_path / "icbin"
    shutil.copytree(split_root / "icbin" / "train_pbr", dst / "train_pbr")
    return dst


def test_compressed_segmentations_ignored_annotations_and_empty_images(split_root, tmp_path):
    ddir = copy_scene(split_root, tmp_path)
    scene = layout.scene_dir(ddir / "train_pbr", 0)
    reference = CocoDetectionDataset(split_root / "icbin", "train_pbr")
    coco = coco_of(scene)
    for a in coco["annotations"]:
        a["segmentation"]["counts"] = _compress(a["segmentation"]["counts"])
        if a["image_id"] == 1:
            a["ignore"] = True                                     # image 1 is left without annotations
    layout.scene_gt_coco_path(scene).write_text(json.dumps(coco))
    ds = CocoDetectionDataset(ddir, "train_pbr")
    assert (0, 1) in reference.keys()
    assert ds.keys() == [key for key in reference.keys() if key != (0, 1)]
    for k, key in enumerate(ds.keys()):
        (_, t), (_, r) = ds[k], reference[reference.keys().index(key)]
        assert torch.equal(t["masks"], r["masks"]) and torch.equal(t["boxes"], r["boxes"])

    # Bad input names the file and the field.
    coco["annotations"][0]["segmentation"]["size"] = [119, 160]
    layout.scene_gt_coco_path(scene).write_text(json.dumps(coco))
    with pytest.raises(BopFormatError, match=r"scene_gt_coco\.json: annotations\[0\], 'segmentation', 'size'"):
        CocoDetectionDataset(ddir, "train_pbr")
    coco["annotations"][0]["segmentation"]["size"] = [120, 160]
    coco["annotations"][0]["category_id"] = 3 - coco["annotations"][0]["category_id"]
    layout.scene_gt_coco_path(scene).write_text(json.dumps(coco))
    with pytest.raises(BopFormatError, match=r"annotations\[0\], 'category_id'.*scene_gt\.json order"):
        CocoDetectionDataset(ddir, "train_pbr")
    with pytest.raises(DatasetNotFoundError, match=r"object\(s\) \[7\] are not categories"):
        CocoDetectionDataset(split_root / "icbin", "train_pbr", obj_ids=[2, 7])
    with pytest.raises(DatasetNotFoundError, match="no such split"):
        CocoDetectionDataset(ddir, "test")


def test_an_official_split_without_coco_files_is_read_from_its_masks(split_root, tmp_path):
    """BOP's train_pbr form (JPEG images) without scene_gt_coco.json: the same samples as the COCO
    files give, the masks read from mask_visib."""
    from conftest import official_train_pbr
    reference = CocoDetectionDataset(split_root / "icbin", "train_pbr")
    d = official_train_pbr(split_root / "icbin", tmp_path / "bop" / "icbin")
    assert not list(d.rglob("scene_gt_coco.json")) and list(d.rglob("rgb/*.jpg"))
    ds = CocoDetectionDataset(d, "train_pbr")
    assert ds.keys() == reference.keys() and ds.obj_ids == reference.obj_ids
    for k in range(len(ds)):
        (img, t), (img_ref, r) = ds[k], reference[k]
        assert torch.equal(t["masks"], r["masks"]) and torch.equal(t["boxes"], r["boxes"])
        assert torch.equal(t["labels"], r["labels"]) and torch.equal(t["gt_ids"], r["gt_ids"])
        assert img.shape == img_ref.shape and (img - img_ref).abs().mean() < 0.02      # JPEG against PNG


def test_flip_augmentation_flips_masks_and_boxes_together(split_root):
    plain = CocoDetectionDataset(split_root / "icbin", "train_pbr")
    aug = CocoDetectionDataset(split_root / "icbin", "train_pbr", augment=True, seed=5)
    img0, t0 = plain[1]
    flipped_seen = kept_seen = False
    for epoch in range(12):
        aug.set_epoch(epoch)
        img, t = aug[1]
        assert torch.equal(t["labels"], t0["labels"]) and torch.equal(t["gt_ids"], t0["gt_ids"])
        assert not torch.equal(img, img0) and 0.0 <= img.min() and img.max() <= 1.0   # colour jitter
        if torch.equal(t["masks"], t0["masks"]):
            kept_seen = True
            assert torch.equal(t["boxes"], t0["boxes"])
        else:
            flipped_seen = True
            assert torch.equal(t["masks"], t0["masks"].flip(-1))
            x1, y1, x2, y2 = t0["boxes"].unbind(1)
            assert torch.equal(t["boxes"], torch.stack([160 - x2, y1, 160 - x1, y2], 1))
            # The image is flipped with its masks: its per-column brightness profile mirrors.
            a, b = img.mean(dim=(0, 1)), img0.flip(-1).mean(dim=(0, 1))
            assert np.corrcoef(a.numpy(), b.numpy())[0, 1] > 0.9
        for m, box in zip(t["masks"].numpy(), t["boxes"].numpy()):
            assert box.tolist() == mask_box_xyxy(m.astype(bool)).tolist()
    assert flipped_seen and kept_seen
    # Deterministic: same seed, epoch and index give the same sample; another seed does not.
    aug.set_epoch(3)
    again = CocoDetectionDataset(split_root / "icbin", "train_pbr", augment=True, seed=5)
    again.set_epoch(3)
    assert torch.equal(aug[1][0], again[1][0])
    other = CocoDetectionDataset(split_root / "icbin", "train_pbr", augment=True, seed=6)
    other.set_epoch(3)
    assert not torch.equal(aug[1][0], other[1][0])


# ----------------------------------------------------------------------------------------------
# Model


def _toy_target(h: int, w: int) -> dict:
    masks = torch.zeros(2, h, w, dtype=torch.uint8)
    masks[0, 10:40, 20:60] = 1
    masks[1, 50:80, 70:110] = 1
    return {"boxes": torch.tensor([[20.0, 10.0, 60.0, 40.0], [70.0, 50.0, 110.0, 80.0]]),
            "labels": torch.tensor([1, 2]), "masks": masks}


def test_maskrcnn_train_mode_losses_and_eval_mode_masks_at_image_size():
    torch.manual_seed(0)
    model = build_maskrcnn(2, "resnet18", min_size=64, max_size=128, box_head_dim=64, box_detections_per_img=10)
    assert model.roi_heads.box_predictor.cls_score.out_features == 3          # 2 objects + background
    assert model.roi_heads.box_head.fc7.out_features == 64
    assert model.roi_heads.mask_predictor.mask_fcn_logits.out_channels == 3
    model.train()
    image = torch.rand(3, 90, 120)
    losses = model([image], [_toy_target(90, 120)])
    assert set(losses) == LOSSES
    assert all(v.ndim == 0 and torch.isfinite(v) for v in losses.values())
    sum(losses.values()).backward()
    assert model.backbone.body.conv1.weight.grad is not None                 # trained from scratch: all layers
    model.eval()
    with torch.no_grad():
        (pred,) = model([image])
    n = len(pred["scores"])
    assert n > 0 and pred["masks"].shape == (n, 1, 90, 120) and pred["boxes"].shape == (n, 4)
    assert set(pred["labels"].tolist()) <= {1, 2}

    mob = build_maskrcnn(1, "mobilenet_v3", min_size=64, max_size=128, box_detections_per_img=10).eval()
    with torch.no_grad():
        (pred,) = mob([image])
    assert pred["masks"].shape[1:] == (1, 90, 120)
    with pytest.raises(DltposeError, match="unknown detector backbone 'resnet7'"):
        build_maskrcnn(2, "resnet7")


def test_pretrained_backbone_from_a_local_file(tmp_path):
    import torchvision
    torch.manual_seed(1)
    clf = torchvision.models.resnet18(weights=None)
    path = tmp_path / "resnet18.pth"
    torch.save(clf.state_dict(), path)
    model = build_maskrcnn(2, "resnet18", min_size=64, max_size=128, pretrained_backbone=path)
    assert torch.equal(model.backbone.body.conv1.weight, clf.conv1.weight)
    assert torch.equal(model.backbone.body.layer4[1].bn2.running_var, clf.layer4[1].bn2.running_var)
    body = model.backbone.body
    assert not body.conv1.weight.requires_grad and body.layer4[0].conv1.weight.requires_grad  # 3 of 5 stages train
    cfg = detector_config(2, "resnet18", 64, 128, path)
    assert cfg["frozen_bn"] and cfg["trainable_layers"] == 3
    torch.save({"conv1.weight": torch.zeros(3)}, tmp_path / "bad.pth")
    with pytest.raises(CheckpointError, match=r"bad\.pth: not resnet18 backbone weights"):
        build_maskrcnn(2, "resnet18", pretrained_backbone=tmp_path / "bad.pth")
    with pytest.raises(CheckpointError, match="not found"):
        build_maskrcnn(2, "resnet18", pretrained_backbone=tmp_path / "missing.pth")


# ----------------------------------------------------------------------------------------------
# Shared training utilities


def test_check_finite_names_the_step_and_the_loss():
    check_finite(torch.tensor(1.5), 3, "loss_mask")
    check_finite(2.0, 3, "x")
    with pytest.raises(NonFiniteLossError, match=r"loss_mask is nan at step 7; lower --lr"):
        check_finite(torch.tensor(float("nan")), 7, "loss_mask", "lower --lr")
    with pytest.raises(NonFiniteLossError, match="the gradient norm is inf at step 2"):
        check_finite(float("inf"), 2, "the gradient norm")
    with pytest.raises(NonFiniteLossError, match="non-finite entries"):
        check_finite(torch.tensor([1.0, float("-inf")]), 1, "loss")
    assert issubclass(NonFiniteLossError, DltposeError)


def test_rng_state_round_trip_and_checkpoint_files(tmp_path):
    import random
    seed_everything(4)
    saved = rng_state()
    path = tmp_path / "sub" / "ck.pt"
    save_checkpoint(path, {"rng": saved, "w": torch.arange(3)})
    first = (random.random(), np.random.rand(), torch.rand(2))
    seed_everything(99)
    set_rng_state(load_checkpoint(path)["rng"])               # through the file (weights_only load)
    again = (random.random(), np.random.rand(), torch.rand(2))
    assert first[0] == again[0] and first[1] == again[1] and torch.equal(first[2], again[2])
    assert [p.name for p in path.parent.iterdir()] == ["ck.pt"]  # no temporary file left behind
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(path.read_bytes()[:200])
    with pytest.raises(CheckpointError, match=r"bad\.pt: not a readable checkpoint"):
        load_checkpoint(bad)


def test_lr_schedule_warms_up_then_decays():
    assert lr_factor(0, 10, 100) == pytest.approx(1e-3)
    assert lr_factor(10, 10, 100) == pytest.approx(1.0)
    assert lr_factor(100, 10, 100) == pytest.approx(1e-2)
    vals = [lr_factor(s, 10, 100) for s in range(101)]
    assert all(a <= b for a, b in zip(vals[:10], vals[1:11])) and all(a >= b for a, b in zip(vals[10:], vals[11:]))


# ----------------------------------------------------------------------------------------------
# Training CLI


def train_args(root: Path, out: Path, *extra: str) -> list[str]:
    return ["--data", str(root), "--dataset", "icbin", "--backbone", "resnet18", "--epochs", "2",
            "--batch-size", "1", "--min-size", "96", "--max-size", "160", "--rois-per-image", "64",
            "--box-head-dim", "128",
            "--workers", "0", "--seed", "7", "--val-fraction", "0.34", "--out", str(out), *extra]


def train_val_counts(root: Path, val_fraction: float = 0.34) -> tuple[int, int]:
    """(training, validation) image counts by the split rule: the last ``ceil(val_fraction *
    n_scenes)`` scenes validate (of two or more scenes), counted over the annotated images."""
    keys = annotated_images(root)
    scenes = sorted({s for s, _ in keys})
    assert len(scenes) >= 2
    held = set(scenes[-math.ceil(val_fraction * len(scenes)):])
    n_val = sum(s in held for s, _ in keys)
    return len(keys) - n_val, n_val


@pytest.fixture(scope="module")
def uninterrupted(tiny_split, tmp_path_factory) -> Path:
    """``python -m dltpose.detector.train``: 2 epochs of 2 steps (2 training images, the last
    scene's held out)."""
    n_train, n_val = train_val_counts(tiny_split)
    assert n_train == 2 and n_val > 0                # the step counts here and in the resume test assume it
    out = tmp_path_factory.mktemp("run") / "detector"
    r = run_module("dltpose.detector.train", *train_args(tiny_split, out), env={"OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.count("\n") == 1 and r.stdout.startswith(
        f"detector done: resnet18, {n_train} train / {n_val} val images, epoch 2/2, step 4")
    return out


def same_tensors(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_cli_writes_checkpoints_and_tensorboard_events(uninterrupted):
    last = load_checkpoint(uninterrupted / "last.pt")
    assert last["epoch"] == 2 and last["step"] == 4 and last["step_in_epoch"] == 0
    assert last["detector_config"]["obj_ids"] == [1, 2] and last["detector_config"]["backbone"] == "resnet18"
    assert last["train_config"]["lr"] == 0.01 and last["train_config"]["optimizer"] == "sgd"
    best = load_checkpoint(uninterrupted / "best.pt")
    assert best["best"]["what"] == "val_loss" and best["best"]["epoch"] in (1, 2)
    assert last["best"] == best["best"] and np.isfinite(best["best"]["score"])
    events = list((uninterrupted / "tb").glob("events.out.tfevents.*"))
    assert events and events[0].stat().st_size > 0
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(str(uninterrupted / "tb"))
    acc.Reload()
    assert [e.step for e in acc.Scalars("train/loss")] == [1, 2, 3, 4]
    assert [e.step for e in acc.Scalars("epoch/val_loss")] == [1, 2]
    assert {"train/loss_mask", "train/lr", "train/images_per_s"} <= set(acc.Tags()["scalars"])


def test_resume_after_an_epoch_and_mid_epoch_equals_the_uninterrupted_run(split_root, uninterrupted, tmp_path):
    out = tmp_path / "detector"
    assert train_main(train_args(split_root, out, "--max-steps", "2")) == 0        # stops after epoch 1
    ck = load_checkpoint(out / "last.pt")
    assert (ck["epoch"], ck["step_in_epoch"], ck["step"]) == (1, 0, 2)
    assert train_main(["--resume", "--out", str(out), "--max-steps", "3"]) == 0    # stops inside epoch 2
    ck = load_checkpoint(out / "last.pt")
    assert (ck["epoch"], ck["step_in_epoch"], ck["step"]) == (1, 1, 3)
    assert train_main(["--resume", "--out", str(out)]) == 0
    got, want = load_checkpoint(out / "last.pt"), load_checkpoint(uninterrupted / "last.pt")
    assert got["step"] == want["step"] == 4
    same_tensors(got["model"], want["model"])
    assert got["optimizer"]["state"].keys() == want["optimizer"]["state"].keys()
    for k in want["optimizer"]["state"]:
        assert torch.equal(got["optimizer"]["state"][k]["momentum_buffer"],
                           want["optimizer"]["state"][k]["momentum_buffer"])
    assert got["scheduler"] == want["scheduler"] and got["best"] == want["best"]
    same_tensors(load_checkpoint(out / "best.pt")["model"], load_checkpoint(uninterrupted / "best.pt")["model"])

    # A changed option is refused; a fresh run into a used folder is refused.
    with pytest.raises(DltposeError, match="--lr 0.5 differs from the run being resumed"):
        train_main(["--resume", "--out", str(out), "--lr", "0.5"])
    with pytest.raises(DltposeError, match="already holds a run"):
        train_main(train_args(split_root, out))


def test_cli_errors_are_one_line(split_root, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        run_cli(train_main, ["--data", str(tmp_path), "--dataset", "icbin", "--out", str(tmp_path / "o")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "no such dataset folder" in err and "\n" not in err
    with pytest.raises(CheckpointError, match="no checkpoint to resume"):
        train_main(["--resume", "--out", str(tmp_path / "none")])


def test_diverging_training_stops_with_a_clear_error(split_root, tmp_path):
    args = train_args(split_root, tmp_path / "nan", "--lr", "1e9", "--warmup-steps", "0", "--epochs", "3")
    with pytest.raises(NonFiniteLossError, match=r"training diverged: .* at step [2-6]; lower --lr \(now 1e\+09\)"):
        train_main(args)


# ----------------------------------------------------------------------------------------------
# Detections


def test_oracle_detections_are_the_visible_masks(split_root):
    scene = scene0(split_root)
    gt, info = load_scene_gt(layout.scene_gt_path(scene)), load_scene_gt_info(layout.scene_gt_info_path(scene))
    coco = coco_of(scene)
    for im in (0, 1):
        dets = oracle_detections(scene, im, gt, info)
        anns = [a for a in coco["annotations"] if a["image_id"] == im]
        visible = [g for g, i in enumerate(info[im]) if i.px_count_visib > 0]
        by_gt = dict(zip(visible, anns))
        assert sorted(d.gt_id for d in dets) == [g for g in visible if info[im][g].visib_fract >= 0.1]
        assert [d.score for d in dets] == sorted((d.score for d in dets), reverse=True)
        for d in dets:
            assert isinstance(d, Detection) and d.mask.dtype == bool and d.mask.shape == (120, 160)
            assert np.array_equal(d.mask, rle_decode(by_gt[d.gt_id]["segmentation"]))
            assert d.score == info[im][d.gt_id].visib_fract and d.obj_id == gt[im][d.gt_id].obj_id
            assert d.box_xyxy.tolist() == edge_box(info[im][d.gt_id].bbox_visib)
        strict = oracle_detections(scene, im, min_visib=0.5)          # files read from the folder
        assert sorted(d.gt_id for d in strict) == [g for g in visible if info[im][g].visib_fract >= 0.5]
        assert 0 < len(strict) < len(dets)
    with pytest.raises(BopFormatError, match=r"scene_gt\.json: image 9: not in scene_gt\.json"):
        oracle_detections(scene, 9, gt, info)


def test_detector_load_round_trip_gives_identical_detections(split_root, tmp_path):
    torch.manual_seed(2)
    kw = {"box_head_dim": 128, "box_detections_per_img": 12}        # MaskRCNN kwargs are stored too
    model = build_maskrcnn(2, "resnet18", min_size=96, max_size=160, **kw).eval()
    cfg = detector_config(2, "resnet18", 96, 160, obj_ids=[5, 9], **kw)
    mem = Detector(model, [5, 9])
    path = tmp_path / "det.pt"
    save_checkpoint(path, detector_checkpoint(model, cfg))
    loaded = Detector.load(path)
    rgb = read_rgb(layout.image_path(scene0(split_root), 0))
    a, b = mem.detect(rgb, score_thresh=0.0), loaded.detect(rgb, score_thresh=0.0)
    assert 0 < len(a) == len(b) <= 12
    for x, y in zip(a, b):
        assert x.obj_id == y.obj_id and x.score == y.score
        assert np.array_equal(x.mask, y.mask) and np.array_equal(x.box_xyxy, y.box_xyxy)
    assert {d.obj_id for d in a} <= {5, 9}
    assert [d.score for d in a] == sorted((d.score for d in a), reverse=True)
    assert all(d.mask.shape == (120, 160) and d.mask.dtype == bool and d.mask.any() for d in a)
    # The threshold is applied before the mask head: the same detections, fewer masks computed.
    cut = a[len(a) // 2].score
    thr = loaded.detect(rgb, score_thresh=cut)
    above = [d for d in a if d.score >= cut]
    assert 0 < len(thr) == len(above) < len(a)
    for x, y in zip(thr, above):
        assert x.obj_id == y.obj_id and x.score == y.score and np.array_equal(x.box_xyxy, y.box_xyxy)
        assert (x.mask != y.mask).sum() <= 2                       # float rounding of a smaller conv batch
    (batched,) = loaded.detect_batch([rgb], score_thresh=0.0)
    assert [d.score for d in batched] == [d.score for d in b]
    with pytest.raises(DltposeError, match=r"expected an \(H, W, 3\) uint8 RGB image, got shape \(120, 160, 3\) float"):
        loaded.detect(rgb.astype(np.float32))
    torch.save({"kind": "something else"}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match=r"other\.pt: not a detector checkpoint"):
        Detector.load(tmp_path / "other.pt")
