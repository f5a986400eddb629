"""Train DLTPose's radial-map network on generated data.

    python -m dltpose.train --data DIR --dataset icbin [--split train_pbr] [--obj-ids 1,2 | --per-dataset]
        [--backbone resnet18] [--decoder-width W] [--min-visib 0.1] [--mix-images 8] [--epochs E] [--batch-size B] [--crop-size 128] [--lr 1e-3]
        [--val-fraction 0.1] [--workers K] [--seed S] [--max-steps N] [--pretrained FILE.pth]
        [--pseudo-symmetries auto|none|FILE.json] [--device auto|cpu|cuda] [--out RUN] [--resume]

DIR is the folder given to ``datagen.render --out``: it holds ``DIR/DATASET/SPLIT/...`` (BOP
layout + ``gt/IMID.exr``) with ``DIR/DATASET/{models,keypoints}``. One model per object by
default (``RUN/models/obj_OBJID/``), or one for the whole dataset with ``--per-dataset``
(``RUN/models/all/``). Each model folder holds ``last.pt`` (every epoch), ``best.pt`` (lowest
validation loss), ``model.json`` (what inference needs: network config, objects, keypoints in mm)
and ``tb/`` (TensorBoard: losses, learning rate, radial maps and the surface error of the points
the DLT makes from them).

Training (paper Sec. 4): Adam at ``--lr``, ReduceLROnPlateau (factor 0.1) on the validation loss;
loss λ1 L_R + λ2 L_C + λ3 L_P with (0.6, 0.2, 0.2) for asymmetric and pseudo-symmetric objects and
(1, 0, 0) for symmetric ones (``--weights`` and ``--symmetric-weights`` override). Validation:
the last ``--val-fraction`` of the scenes (at least one; with a single scene, that scene). The
epoch's sample order, the augmentation of each sample and torch's random state are all derived
from (seed, epoch), so ``--resume`` from ``last.pt`` gives the same weights as an uninterrupted
run. Multi-GPU / multi-node: launch with ``torchrun --nproc-per-node N -m dltpose.train ...``
(DistributedDataParallel; NCCL on GPUs, gloo on CPUs); rank 0 writes checkpoints and logs.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from dltpose.cli import note, run_cli
from dltpose.errors import DatasetNotFoundError, DltposeError

MODEL_JSON = "model.json"


@dataclass
class TrainConfig:
    data: str
    dataset: str = "icbin"
    split: str = "train_pbr"
    obj_ids: list[int] | None = None
    per_dataset: bool = False
    backbone: str = "resnet18"
    decoder_width: int | None = None          # None: the encoder's skip widths (see dltpose.network)
    epochs: int = 10
    batch_size: int = 8
    crop_size: int = 128
    lr: float = 1e-3
    patience: int = 3
    val_fraction: float = 0.1
    workers: int = 0
    seed: int = 0
    max_steps: int | None = None              # per epoch (quick runs and tests)
    pretrained: str | None = None
    pseudo_symmetries: str = "none"
    weights: list[float] = field(default_factory=lambda: [0.6, 0.2, 0.2])
    symmetric_weights: list[float] = field(default_factory=lambda: [1.0, 0.0, 0.0])
    n_bins: int = 10
    augment: bool = True
    min_visib: float = 0.1
    mix_images: int = 8                       # a batch mixes the instances of this many images
    device: str = "auto"
    out: str = "runs/dltpose"


# --- helpers ------------------------------------------------------------------------------------

def split_scenes(split_dir: Path, val_fraction: float) -> tuple[list[int], list[int]]:
    """(train, validation) scene ids: the last ceil(val_fraction * n) complete scenes validate."""
    from dltpose.dataset import complete_scenes
    ids = complete_scenes(split_dir)
    if not ids:
        raise DatasetNotFoundError(f"{split_dir}: no complete scenes (render some with python -m datagen.render)")
    if len(ids) == 1 or val_fraction <= 0:
        return ids, ids
    n_val = min(len(ids) - 1, max(1, math.ceil(val_fraction * len(ids))))
    return ids[:-n_val], ids[-n_val:]


def pseudo_symmetry_transforms(mode: str, dataset_dir: Path, specs: dict) -> dict[int, np.ndarray]:
    """Per object, (T, 4, 4) model-frame transforms (mm) that L_P may take the minimum over.

    ``none``: none (L_P then compares against the target itself). ``FILE.json``: ``{"OBJID":
    [[16 numbers row-wise], ...]}``. ``auto``: for objects without exact symmetries, the
    rotational symmetries that hold within 5 % of the diameter on average (a cup with a handle
    is pseudo-symmetric about its axis), continuous ones discretised into 12 steps."""
    out: dict[int, np.ndarray] = {}
    if mode == "none":
        return out
    if mode == "auto":
        from dltpose.bop.layout import model_path
        from dltpose.bop.models import load_model
        from dltpose.pose import rotation_from_axis_angle
        from dltpose.symmetry import detect_symmetries
        for obj_id, spec in specs.items():
            if spec.symmetric:
                continue
            sym = detect_symmetries(load_model(model_path(dataset_dir / "models", obj_id)), tol=0.05, peak_tol=1.0,
                                    diameter_mm=spec.info.diameter_mm)
            Ts = [np.asarray(T, dtype=np.float64) for T in sym.discrete]
            for c in sym.continuous:
                a = np.asarray(c.axis, dtype=np.float64) / np.linalg.norm(c.axis)
                for k in range(1, 12):
                    T = np.eye(4)
                    T[:3, :3] = rotation_from_axis_angle(a * (2 * np.pi * k / 12))
                    T[:3, 3] = c.offset_mm - T[:3, :3] @ c.offset_mm
                    Ts.append(T)
            if Ts:
                out[obj_id] = np.stack(Ts)
        return out
    path = Path(mode)
    from dltpose.bop.fileio import load_json
    from dltpose.errors import BopFormatError
    d = load_json(path)
    if not isinstance(d, dict):
        raise BopFormatError(path, None, 'expected {"OBJID": [[16 numbers], ...]}')
    for k, v in d.items():
        try:
            Ts = np.asarray(v, dtype=np.float64).reshape(-1, 4, 4)
        except (TypeError, ValueError):
            raise BopFormatError(path, f"'{k}'", "expected a list of 16-number lists (4x4 row-wise, mm)") from None
        out[int(k)] = Ts
    return out


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise DltposeError("--device cuda: no CUDA device is available")
    return torch.device(name)


@dataclass
class Dist:
    """This process's place in a torchrun launch (world 1 when run directly)."""
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device_name: str) -> tuple[Dist, torch.device]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist(), _device(device_name)
    import torch.distributed as td
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = _device(device_name)
    if dev.type == "cuda":
        torch.cuda.set_device(local)
        dev = torch.device("cuda", local)
    td.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    return Dist(td.get_rank(), td.get_world_size(), local), dev


class RankSlice(torch.utils.data.Sampler):
    """This rank's share of another sampler's order: every world-th index, padded (repeating the
    first ones) so that every rank runs the same number of steps, as DDP requires."""

    def __init__(self, sampler, rank: int, world: int):
        self.sampler, self.rank, self.world = sampler, rank, world

    def set_epoch(self, epoch: int) -> None:
        self.sampler.set_epoch(epoch)

    def __len__(self) -> int:
        return math.ceil(len(self.sampler) / self.world)

    def __iter__(self):
        order = list(self.sampler)
        n = len(self) * self.world
        order += order[:n - len(order)]
        return iter(order[self.rank::self.world])


def _epoch_seed(seed: int, epoch: int) -> int:
    return int(np.random.SeedSequence([seed, epoch, 7]).generate_state(1)[0])


# --- one model ----------------------------------------------------------------------------------

def _tables(specs: dict, obj_ids: list[int], cfg: TrainConfig, pseudo: dict[int, np.ndarray]):
    """Per object index: loss weights (n, 3) and NOCS affines (n, T, 3, 4) of L_P."""
    from dltpose.losses import LossWeights, nocs_affines_from_rotations, stack_affines
    w = torch.stack([LossWeights.for_object(specs[o].symmetric, cfg.weights, cfg.symmetric_weights).as_tensor()
                     for o in obj_ids])
    aff = []
    for o in obj_ids:
        Ts = pseudo.get(o, np.zeros((0, 4, 4)))
        aff.append(nocs_affines_from_rotations(Ts, specs[o].info.min_mm, specs[o].info.size_mm))
    return w, stack_affines(aff)


def _forward(model, batch, device, n_objects: int):
    x = batch["input"].to(device, non_blocking=True)
    idx = batch["obj_index"].to(device) if n_objects > 1 else None
    return model(x, idx)


def _loss(model, batch, device, n_objects, weights, affines, n_bins):
    from dltpose.losses import total_loss
    pred = _forward(model, batch, device, n_objects)
    oi = batch["obj_index"]
    tgt = {k: batch[k].to(device, non_blocking=True) for k in ("radial", "nocs", "target_mask")}
    loss, parts = total_loss(pred, tgt, weights[oi].to(device), affines[oi].to(device), n_bins=n_bins)
    return loss, parts, pred


def surface_error_image(pred_dm: torch.Tensor, target_dm: torch.Tensor, mask: torch.Tensor,
                        keypoints_mm: np.ndarray) -> np.ndarray:
    """(S, S) float32: distance (mm) between the DLT points of the predicted and of the target
    radial maps of one sample (pred/target (N_k, S, S) dm, mask (1, S, S)); 0 off the mask."""
    from dltpose.dlt import solve_dlt
    m = mask[0].detach().cpu().numpy() > 0.5
    out = np.zeros(m.shape, dtype=np.float32)
    if m.sum() == 0:
        return out
    p = pred_dm.detach().cpu().numpy()[:, m].T.astype(np.float64) * 100.0
    t = target_dm.detach().cpu().numpy()[:, m].T.astype(np.float64) * 100.0
    out[m] = np.linalg.norm(solve_dlt(p, keypoints_mm) - solve_dlt(t, keypoints_mm), axis=1)
    return out


def _validate(model, loader, device, n_objects, weights, affines, n_bins, dist: Dist) -> float:
    model.eval()
    total, count = 0.0, 0
    with torch.no_grad():
        for batch in loader:
            loss, _, _ = _loss(model, batch, device, n_objects, weights, affines, n_bins)
            b = int(batch["input"].shape[0])
            total += float(loss) * b
            count += b
    if dist.world > 1:
        import torch.distributed as td
        t = torch.tensor([total, count], dtype=torch.float64, device=device)
        td.all_reduce(t)
        total, count = float(t[0]), int(t[1])
    return total / max(count, 1)


def train_model(cfg: TrainConfig, name: str, obj_ids: list[int], dist: Dist, device: torch.device,
                resume: bool) -> dict:
    """Train one network for ``obj_ids`` into ``cfg.out/models/name``; returns a summary."""
    from torch.utils.data import DataLoader
    from tqdm import tqdm

    from dltpose.augment import AugmentConfig
    from dltpose.checkpoint import check_finite, load_checkpoint, rng_state, save_checkpoint, set_rng_state
    from dltpose.dataset import ImageGroupedSampler, InstanceDataset
    from dltpose.network import build_network, count_parameters, network_config

    dataset_dir = Path(cfg.data) / cfg.dataset
    out = Path(cfg.out) / "models" / name
    train_scenes, val_scenes = split_scenes(dataset_dir / cfg.split, cfg.val_fraction)
    train_ds = InstanceDataset(dataset_dir, cfg.split, obj_ids, crop_size=cfg.crop_size, min_visib=cfg.min_visib,
                               augment=AugmentConfig() if cfg.augment else None, seed=cfg.seed, scene_ids=train_scenes,
                               cache_frames=max(4, cfg.mix_images))
    val_ds = InstanceDataset(dataset_dir, cfg.split, obj_ids, crop_size=cfg.crop_size, min_visib=cfg.min_visib,
                             augment=None, seed=cfg.seed, scene_ids=val_scenes)
    specs = train_ds.specs
    pseudo = pseudo_symmetry_transforms(cfg.pseudo_symmetries, dataset_dir, specs)
    weights, affines = _tables(specs, obj_ids, cfg, pseudo)

    torch.manual_seed(cfg.seed)
    net_cfg = {"n_keypoints": train_ds.num_keypoints, "backbone": cfg.backbone, "n_objects": len(obj_ids),
               "decoder_width": cfg.decoder_width}
    model = build_network({**net_cfg, "pretrained": cfg.pretrained} if cfg.pretrained else net_cfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=0.1, patience=cfg.patience)
    start_epoch, best, history, step = 0, math.inf, [], 0
    last = out / "last.pt"
    if resume and last.is_file():
        ck = load_checkpoint(last, map_location=device)
        if ck.get("kind") != "dltpose-radialnet" or ck.get("obj_ids") != obj_ids:
            raise DltposeError(f"{last}: not a checkpoint of this model (objects {ck.get('obj_ids')}, want {obj_ids})")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        start_epoch, best, history, step = ck["epoch"] + 1, ck["best_val"], ck["history"], ck["step"]
        set_rng_state(ck["rng"])
        if dist.main:
            note(f"{name}: resuming from {last} after epoch {ck['epoch'] + 1}")
    elif resume and dist.main:
        note(f"{name}: --resume but no {last}: starting from scratch")
    if dist.world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model) if device.type == "cuda" else model
        ddp = DDP(model, device_ids=[device.index] if device.type == "cuda" else None)
    else:
        ddp = model
    core = ddp.module if dist.world > 1 else ddp

    tb = None
    if dist.main:
        out.mkdir(parents=True, exist_ok=True)
        from torch.utils.tensorboard import SummaryWriter
        tb = SummaryWriter(str(out / "tb"))
        meta = {"kind": "dltpose-radialnet", "name": name, "dataset": cfg.dataset, "obj_ids": obj_ids,
                "network": network_config(core), "crop_size": cfg.crop_size, "pad": train_ds.pad,
                "objects": {str(o): {"keypoints_mm": specs[o].keypoints.tolist(), "pairs": [list(p) for p in specs[o].pairs],
                                     "symmetric": specs[o].symmetric, "diameter_mm": specs[o].info.diameter_mm}
                            for o in obj_ids},
                "parameters": count_parameters(core), "train_scenes": train_scenes, "val_scenes": val_scenes,
                "config": asdict(cfg)}
        from dltpose.bop.fileio import write_text_atomic
        write_text_atomic(out / MODEL_JSON, json.dumps(meta, indent=1) + "\n")

    sampler = RankSlice(ImageGroupedSampler(train_ds, shuffle=True, seed=cfg.seed, images_per_group=cfg.mix_images),
                        dist.rank, dist.world)
    val_sampler = RankSlice(ImageGroupedSampler(val_ds, shuffle=False), dist.rank, dist.world)
    loader_kw = dict(batch_size=cfg.batch_size, num_workers=cfg.workers, pin_memory=device.type == "cuda",
                     persistent_workers=False)
    n_obj = len(obj_ids)
    for epoch in range(start_epoch, cfg.epochs):
        torch.manual_seed(_epoch_seed(cfg.seed, epoch))
        sampler.set_epoch(epoch)
        train_ds.set_epoch(epoch)
        loader = DataLoader(train_ds, sampler=sampler, **loader_kw)
        steps = len(loader) if cfg.max_steps is None else min(len(loader), cfg.max_steps)
        ddp.train()
        bar = tqdm(total=steps, desc=f"{name} epoch {epoch + 1}/{cfg.epochs}", unit="step", file=sys.stderr,
                   disable=None if dist.main else True)
        t0, seen, run_loss = time.perf_counter(), 0, 0.0
        for i, batch in enumerate(loader):
            if i >= steps:
                break
            loss, parts, _ = _loss(ddp, batch, device, n_obj, weights, affines, cfg.n_bins)
            check_finite(loss, step, "training loss", hint="lower --lr or check the data")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            seen += int(batch["input"].shape[0]) * dist.world
            lv = float(loss.detach())
            run_loss += (lv - run_loss) / (i + 1)             # the epoch's mean training loss
            if tb is not None:
                tb.add_scalar("train/total", lv, step)
                for k in ("radial", "nocs", "pseudo_symmetric"):
                    tb.add_scalar(f"train/{k}", float(parts[k]), step)
            bar.set_postfix(loss=f"{lv:.4f}", mean=f"{run_loss:.4f}", samples_s=f"{seen / (time.perf_counter() - t0):.1f}")
            bar.update(1)
        bar.close()
        val_loader = DataLoader(val_ds, sampler=val_sampler, **{**loader_kw, "num_workers": 0})
        val = _validate(ddp, val_loader, device, n_obj, weights, affines, cfg.n_bins, dist)
        check_finite(val, step, "validation loss")
        sched.step(val)
        improved = val < best
        best = min(best, val)
        lr = opt.param_groups[0]["lr"]
        history.append({"epoch": epoch + 1, "train_loss": run_loss, "val_loss": val, "lr": lr, "step": step,
                        "seconds": time.perf_counter() - t0})
        if dist.main:
            tb.add_scalar("val/total", val, step)
            tb.add_scalar("train/lr", lr, step)
            _log_images(tb, core, val_ds, device, n_obj, step)
            state = {"kind": "dltpose-radialnet", "obj_ids": obj_ids, "network": network_config(core),
                     "model": core.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                     "epoch": epoch, "step": step, "best_val": best, "history": history, "rng": rng_state(),
                     "crop_size": cfg.crop_size}
            save_checkpoint(last, state)
            if improved:
                save_checkpoint(out / "best.pt", state)
            note(f"{name} epoch {epoch + 1}/{cfg.epochs}: train {run_loss:.4f}, val {val:.4f}, lr {lr:.1e}"
                 + (" (best)" if improved else ""))
    if tb is not None:
        tb.close()
    return {"name": name, "obj_ids": obj_ids, "best_val": best, "epochs": cfg.epochs, "history": history,
            "dir": str(out)}


def _log_images(tb, model, val_ds, device, n_obj, step) -> None:
    """TensorBoard images of the first validation sample: input RGB, radial channel 0 (prediction
    | target, dm) and the DLT surface error (mm, 0-20 mm scale)."""
    sample = val_ds[0]
    batch = {k: v[None] if isinstance(v, torch.Tensor) else v for k, v in sample.items()}
    model.eval()
    with torch.no_grad():
        pred = _forward(model, batch, device, n_obj)
    spec = val_ds.specs[int(sample["obj_id"])]
    m = sample["target_mask"]
    r_p, r_t = pred["radial"][0, 0].cpu(), sample["radial"][0]
    hi = float(max(r_t.max(), 1e-6))
    tb.add_image("val/input_rgb", sample["input"][:3].clamp(0, 1), step)
    tb.add_image("val/radial0_pred_target", (torch.cat([r_p * m[0], r_t], dim=1) / hi).clamp(0, 1)[None], step)
    err = surface_error_image(pred["radial"][0], sample["radial"], m, spec.keypoints)
    tb.add_image("val/surface_error_0_20mm", torch.from_numpy(np.clip(err / 20.0, 0, 1))[None], step)


# --- CLI ----------------------------------------------------------------------------------------

def _ids(s: str) -> list[int]:
    try:
        return sorted({int(x) for x in s.split(",") if x.strip()})
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated object ids, got {s!r}") from None


def parse_args(argv: Sequence[str] | None) -> tuple[TrainConfig, bool]:
    ap = argparse.ArgumentParser(prog="python -m dltpose.train", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="the folder given to datagen.render --out (holds DATASET/SPLIT)")
    ap.add_argument("--dataset", default="icbin")
    ap.add_argument("--split", default="train_pbr")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--obj-ids", type=_ids, help="objects to train (default: all of models_info)")
    g.add_argument("--per-dataset", action="store_true", help="one network for all objects instead of one each")
    ap.add_argument("--backbone", default="resnet18", choices=("resnet18", "resnet34", "resnet50", "resnet101", "resnet152"))
    ap.add_argument("--decoder-width", type=int, help="decoder width w: stages of 8w, 4w, 2w, w, w channels "
                    "(default: the encoder's skip widths; 16 is a fast CPU setting)")
    ap.add_argument("--min-visib", type=float, default=0.1, help="train on instances at least this visible")
    ap.add_argument("--mix-images", type=int, default=8, help="batches mix the instances of this many images at a "
                    "time, each frame still decoded once per epoch (1: one image's instances per batch)")
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--crop-size", type=int, default=128, help="network input side, px (multiple of 32)")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--patience", type=int, default=3, help="ReduceLROnPlateau patience, epochs")
    ap.add_argument("--val-fraction", type=float, default=0.1, help="fraction of scenes held out for validation")
    ap.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-steps", type=int, help="at most this many steps per epoch")
    ap.add_argument("--pretrained", help="local torchvision ResNet state_dict (.pth) for the encoder")
    ap.add_argument("--pseudo-symmetries", default="none", help="none (default), auto, or a JSON file (see docs)")
    ap.add_argument("--weights", type=float, nargs=3, default=[0.6, 0.2, 0.2], metavar=("L1", "L2", "L3"))
    ap.add_argument("--symmetric-weights", type=float, nargs=3, default=[1.0, 0.0, 0.0], metavar=("L1", "L2", "L3"))
    ap.add_argument("--no-augment", action="store_true")
    ap.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    ap.add_argument("--out", default="runs/dltpose", help="run folder (default runs/dltpose)")
    ap.add_argument("--resume", action="store_true", help="continue from each model's last.pt")
    a = ap.parse_args(argv)
    if a.epochs < 1 or a.batch_size < 1 or a.crop_size % 32 or a.crop_size < 32 or a.mix_images < 1:
        ap.error("--epochs, --batch-size and --mix-images must be >= 1 and --crop-size a positive multiple of 32")
    cfg = TrainConfig(data=a.data, dataset=a.dataset, split=a.split, obj_ids=a.obj_ids, per_dataset=a.per_dataset,
                      backbone=a.backbone, decoder_width=a.decoder_width, min_visib=a.min_visib, mix_images=a.mix_images, epochs=a.epochs, batch_size=a.batch_size, crop_size=a.crop_size, lr=a.lr,
                      patience=a.patience, val_fraction=a.val_fraction, workers=a.workers, seed=a.seed,
                      max_steps=a.max_steps, pretrained=a.pretrained, pseudo_symmetries=a.pseudo_symmetries,
                      weights=list(a.weights), symmetric_weights=list(a.symmetric_weights), augment=not a.no_augment,
                      device=a.device, out=a.out)
    return cfg, a.resume


def train(cfg: TrainConfig, resume: bool = False) -> list[dict]:
    """Train every model the config asks for; returns their summaries."""
    from dltpose.dataset import load_object_specs
    dataset_dir = Path(cfg.data) / cfg.dataset
    if not (dataset_dir / cfg.split).is_dir():
        raise DatasetNotFoundError(f"{dataset_dir / cfg.split} not found: --data is the folder given to "
                                   f"datagen.render --out, holding {cfg.dataset}/{cfg.split}/")
    obj_ids = sorted(load_object_specs(dataset_dir, cfg.obj_ids))
    dist, device = init_distributed(cfg.device)
    jobs = [("all", obj_ids)] if cfg.per_dataset else [(f"obj_{o:06d}", [o]) for o in obj_ids]
    out = []
    try:
        for name, ids in jobs:
            out.append(train_model(cfg, name, ids, dist, device, resume))
    finally:
        if dist.world > 1:
            import torch.distributed as td
            td.destroy_process_group()
    return out


def main(argv: Sequence[str] | None = None) -> int:
    cfg, resume = parse_args(argv)
    t0 = time.perf_counter()
    res = train(cfg, resume)
    if int(os.environ.get("RANK", "0")) == 0:
        for r in res:
            print(f"trained {r['name']} (objects {r['obj_ids']}): best validation loss {r['best_val']:.4f}; "
                  f"checkpoints in {r['dir']}")
        print(f"done in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    run_cli(main)
