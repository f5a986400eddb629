"""Train the Mask R-CNN detector on the generator's COCO annotations.

::

    python -m dltpose.detector.train --data DIR --dataset icbin [--split train_pbr] [--obj-ids 1,2]
        [--backbone resnet18] [--epochs 10] [--batch-size 2] [--optimizer sgd|adamw] [--lr LR]
        [--min-size 480] [--max-steps N] [--workers 2] [--seed 0] [--out runs/detector] [--resume]

Writes into ``OUT``: ``last.pt`` after every epoch (and when ``--max-steps`` stops the run),
``best.pt`` whenever the validation loss improves, TensorBoard events in ``OUT/tb``.

**Optimisation.** SGD with momentum 0.9 and weight decay 1e-4 at ``--lr`` 0.01 by default (the
torchvision reference recipe scaled to a small batch), or AdamW (``--optimizer adamw``, default
lr 1e-4, weight decay 1e-4). The learning rate rises linearly from 0.1% over the first
``--warmup-steps`` steps, then follows a cosine to 1% of ``--lr`` at the last step of
``--epochs``; gradients are clipped to norm ``--clip-grad``. ``--max-steps`` ends the run early
without changing that schedule, so a run split by ``--max-steps`` and ``--resume`` follows the
same curve as one uninterrupted run.

**Validation.** ``--val-fraction`` (default 0.1) of the data is held out: whole scenes (the last
ones by id) when the split has several, else the last images of the single scene (see
:func:`dltpose.learn.splits.split_images`, the rule the radial network uses too). The validation score is the mean Mask R-CNN training
loss (sum of its five terms) over the held-out images, computed without gradients, with batch
norms using their running statistics and the proposal sampling seeded, so it is deterministic
and does not touch the training random state. Without a validation set, ``best.pt`` is chosen
by the epoch's mean training loss.

**Resuming.** ``--resume`` continues ``OUT/last.pt``: model, optimizer, scheduler, random
generators, epoch and step within the epoch are restored, and the options are taken from the
checkpoint (``--epochs``, ``--workers``, ``--device`` may change; any other option given must
match; an earlier ``--max-steps`` does not carry over). The batches of an epoch come from a
generator seeded by ``(seed, epoch)`` and the augmentation from ``(seed, epoch, index)``, so on
the CPU a resumed run ends with exactly the weights of an uninterrupted one (with the same number
of threads). On a GPU some kernels, e.g. RoIAlign's backward, are not bit-deterministic.
"""
from __future__ import annotations

import argparse
import copy
import math
import time
from pathlib import Path
from typing import Any, Sequence

import torch
from torch.utils.data import DataLoader, Subset
from tqdm import tqdm

from dltpose.learn.checkpoint import CheckpointError, check_finite, rng_state, save_checkpoint, seed_everything, set_rng_state
from dltpose.cli import add_device_argument, check_output_dir, choose_device, note, run_cli
from dltpose.detector.data import CocoDetectionDataset, collate
from dltpose.detector.model import (BACKBONES, build_from_config, detector_checkpoint, detector_config,
                                    read_detector_checkpoint)
from dltpose.learn.splits import split_images
from dltpose.errors import DatasetNotFoundError, DltposeError

WARMUP_START = 1e-3           # first lr factor of the warm-up
COSINE_END = 1e-2             # lr factor at the last step

DEFAULTS: dict[str, Any] = {
    "data": None, "dataset": None, "split": "train_pbr", "obj_ids": None, "backbone": "resnet50",
    "pretrained_backbone": None, "epochs": 10, "batch_size": 2, "optimizer": "sgd", "lr": None,
    "weight_decay": 1e-4, "warmup_steps": 200, "clip_grad": 10.0, "min_size": 480, "max_size": 640,
    "rois_per_image": 512, "box_head_dim": 1024, "min_visib": 0.1, "augment": True, "val_fraction": 0.1,
    "max_steps": None, "workers": 2, "seed": 0, "device": None, "out": "runs/detector",
}
MAY_CHANGE_ON_RESUME = ("epochs", "max_steps", "workers", "device")
DEFAULT_LR = {"sgd": 0.01, "adamw": 1e-4}


def _obj_ids(text: str) -> list[int]:
    try:
        ids = sorted({int(t) for t in text.split(",") if t.strip()})
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated object ids such as 1,2, got {text!r}") from None
    if not ids or min(ids) < 1:
        raise argparse.ArgumentTypeError(f"expected positive object ids, got {text!r}")
    return ids


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m dltpose.detector.train", description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    d = DEFAULTS
    p.add_argument("--data", type=str, help="the BOP root holding DATASET/ (required unless --resume)")
    p.add_argument("--dataset", type=str, help="dataset name, e.g. icbin (required unless --resume)")
    p.add_argument("--split", type=str, help=f"split folder (default {d['split']})")
    p.add_argument("--obj-ids", type=_obj_ids, help="objects to detect, e.g. 1,2 (default: every category)")
    p.add_argument("--backbone", choices=BACKBONES, help=f"default {d['backbone']}; resnet18/mobilenet_v3 for CPU")
    p.add_argument("--pretrained-backbone", type=str, help="local .pth of the backbone's ImageNet classifier")
    p.add_argument("--epochs", type=int, help=f"default {d['epochs']}")
    p.add_argument("--batch-size", type=int, help=f"images per step (default {d['batch_size']})")
    p.add_argument("--optimizer", choices=("sgd", "adamw"), help="sgd (momentum 0.9, default) or adamw")
    p.add_argument("--lr", type=float, help="peak learning rate (default 0.01 for sgd, 1e-4 for adamw)")
    p.add_argument("--weight-decay", type=float, help=f"default {d['weight_decay']}")
    p.add_argument("--warmup-steps", type=int, help=f"linear warm-up steps (default {d['warmup_steps']})")
    p.add_argument("--clip-grad", type=float, help=f"gradient norm clip, 0 = off (default {d['clip_grad']})")
    p.add_argument("--min-size", type=int, help=f"short image side inside the model, px (default {d['min_size']})")
    p.add_argument("--max-size", type=int, help=f"long side limit, px (default {d['max_size']})")
    p.add_argument("--rois-per-image", type=int, help="sampled proposals per image for the box and mask "
                   f"losses (default {d['rois_per_image']}, torchvision's; fewer is faster)")
    p.add_argument("--box-head-dim", type=int, help=f"width of the box head's two layers (default "
                   f"{d['box_head_dim']}, torchvision's; 256 for a lighter model)")
    p.add_argument("--min-visib", type=float, help=f"skip instances less visible (default {d['min_visib']})")
    p.add_argument("--augment", action=argparse.BooleanOptionalAction, help="flip + colour jitter (default on)")
    p.add_argument("--val-fraction", type=float, help=f"held-out fraction (default {d['val_fraction']}, 0 = none)")
    p.add_argument("--max-steps", type=int, help="stop after this many steps in all (schedule unchanged)")
    p.add_argument("--workers", type=int, help=f"data loading processes (default {d['workers']})")
    p.add_argument("--seed", type=int, help=f"default {d['seed']}")
    add_device_argument(p, default=None)
    p.add_argument("--out", type=str, help=f"run folder (default {d['out']})")
    p.add_argument("--resume", action="store_true", help="continue OUT/last.pt")
    return p


def resolve_config(ns: argparse.Namespace, stored: dict[str, Any] | None) -> dict[str, Any]:
    """The run's options: defaults overridden by the command line, or, when resuming, the stored
    options with only :data:`MAY_CHANGE_ON_RESUME` overridable."""
    given = {k: v for k, v in vars(ns).items() if v is not None and k != "resume"}
    if stored is None:
        cfg = {**DEFAULTS, **given}
        for key in ("data", "dataset"):
            if cfg[key] is None:
                raise DltposeError(f"--{key} is required (unless --resume)")
        if cfg["lr"] is None:
            cfg["lr"] = DEFAULT_LR[cfg["optimizer"]]
        cfg["data"] = str(Path(cfg["data"]).expanduser().resolve())
        for key in ("epochs", "batch_size"):
            if cfg[key] < 1:
                raise DltposeError(f"--{key.replace('_', '-')} must be >= 1, got {cfg[key]}")
        if cfg["max_steps"] is not None and cfg["max_steps"] < 1:
            raise DltposeError(f"--max-steps must be >= 1, got {cfg['max_steps']}")
        if not 0.0 <= cfg["val_fraction"] < 1.0:
            raise DltposeError(f"--val-fraction must be in [0, 1), got {cfg['val_fraction']}")
        return cfg
    cfg = dict(stored)
    cfg["max_steps"] = None                 # a stop of the earlier run does not carry over
    for key, value in given.items():
        if key == "out":
            continue
        if key == "data":
            value = str(Path(value).expanduser().resolve())
        if key in MAY_CHANGE_ON_RESUME:
            cfg[key] = value
        elif cfg.get(key) != value:
            raise DltposeError(f"--{key.replace('_', '-')} {value} differs from the run being resumed "
                               f"({cfg.get(key)}); leave it out or start a new --out")
    return cfg


# ----------------------------------------------------------------------------------------------


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Learning-rate multiplier at optimizer step ``step`` (0-based): linear warm-up from
    :data:`WARMUP_START` over ``warmup`` steps, then a cosine from 1 to :data:`COSINE_END` at ``total``."""
    warmup = min(warmup, total)
    if step < warmup:
        return WARMUP_START + (1.0 - WARMUP_START) * step / warmup
    t = min(1.0, (step - warmup) / max(1, total - warmup))
    return COSINE_END + (1.0 - COSINE_END) * 0.5 * (1.0 + math.cos(math.pi * t))


def make_optimizer(model: torch.nn.Module, cfg: dict[str, Any]) -> torch.optim.Optimizer:
    params = [p for p in model.parameters() if p.requires_grad]
    if cfg["optimizer"] == "sgd":
        return torch.optim.SGD(params, lr=cfg["lr"], momentum=0.9, weight_decay=cfg["weight_decay"])
    return torch.optim.AdamW(params, lr=cfg["lr"], weight_decay=cfg["weight_decay"])


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int) -> list[list[int]]:
    """The shuffled batches of sample indices of one epoch (a function of seed and epoch only)."""
    g = torch.Generator().manual_seed(int(seed) * 100_003 + int(epoch))
    order = torch.randperm(n, generator=g).tolist()
    return [order[i:i + batch_size] for i in range(0, n, batch_size)]


def _to(device: torch.device, images: list, targets: list) -> tuple[list, list]:
    images = [im.to(device) for im in images]
    targets = [{k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in t.items()} for t in targets]
    return images, targets


def validation_loss(model: torch.nn.Module, loader: DataLoader, device: torch.device, seed: int) -> float:
    """Mean over images of the summed Mask R-CNN losses, deterministic and side-effect free
    (batch norms on running statistics, proposal sampling under a forked, seeded generator)."""
    was_training = model.training
    model.train()
    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    for m in bns:
        m.eval()
    total, n = 0.0, 0
    devices = list(range(torch.cuda.device_count())) if torch.cuda.is_available() else []
    try:
        with torch.random.fork_rng(devices=devices), torch.no_grad():
            torch.manual_seed(seed)
            for images, targets in loader:
                images, targets = _to(device, images, targets)
                losses = model(images, targets)
                total += float(sum(losses.values())) * len(images)
                n += len(images)
    finally:
        model.train(was_training)
    return total / max(n, 1)


def _loader(ds, batches: list[list[int]], workers: int, seed: int) -> DataLoader:
    # A private generator: creating the iterator must not draw from the global torch generator,
    # or a run resumed mid-epoch would diverge from an uninterrupted one.
    return DataLoader(ds, batch_sampler=batches, collate_fn=collate, num_workers=workers,
                      generator=torch.Generator().manual_seed(seed))


def _datasets(cfg: dict[str, Any]) -> tuple[CocoDetectionDataset, Subset, Subset | None]:
    ddir = Path(cfg["data"]) / cfg["dataset"]
    if not ddir.is_dir():
        raise DatasetNotFoundError(f"{ddir}: no such dataset folder (--data {cfg['data']} --dataset {cfg['dataset']})")
    full = CocoDetectionDataset(ddir, cfg["split"], obj_ids=cfg["obj_ids"], min_visib=cfg["min_visib"],
                                augment=cfg["augment"], seed=cfg["seed"])
    tr, va = split_images(full.keys(), cfg["val_fraction"])
    plain = copy.copy(full)
    plain.augment = False
    return full, Subset(full, tr), (Subset(plain, va) if va else None)


def train(cfg: dict[str, Any], out: Path, resume: dict[str, Any] | None) -> dict[str, Any]:
    """Run (or continue) the training described by ``cfg``; returns a summary dict."""
    from torch.utils.tensorboard import SummaryWriter   # slow import, only when training

    device = choose_device(cfg["device"])
    full, train_ds, val_ds = _datasets(cfg)
    n_train = len(train_ds)
    seed_everything(cfg["seed"])
    mcfg = detector_config(len(full.obj_ids), cfg["backbone"], cfg["min_size"], cfg["max_size"],
                           cfg["pretrained_backbone"], obj_ids=full.obj_ids,
                           box_head_dim=cfg["box_head_dim"], box_batch_size_per_image=cfg["rois_per_image"])
    model = build_from_config(mcfg, None if resume else cfg["pretrained_backbone"]).to(device)
    optimizer = make_optimizer(model, cfg)
    steps_per_epoch = math.ceil(n_train / cfg["batch_size"])
    total = cfg["epochs"] * steps_per_epoch
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, cfg["warmup_steps"], total))
    epoch, in_epoch, step = 0, 0, 0
    best = {"score": math.inf, "epoch": None, "what": "val_loss" if val_ds else "train_loss"}
    acc = {"loss": 0.0, "images": 0}
    if resume is not None:
        if resume["detector_config"] != mcfg:
            raise DltposeError(f"{out / 'last.pt'}: the data now give a different detector "
                               f"(objects {full.obj_ids}) than the run being resumed")
        model.load_state_dict(resume["model"])
        optimizer.load_state_dict(resume["optimizer"])
        scheduler.load_state_dict(resume["scheduler"])
        epoch, in_epoch, step = resume["epoch"], resume["step_in_epoch"], resume["step"]
        best, acc = resume["best"], resume["epoch_accumulator"]
        set_rng_state(resume["rng"])
    hint = f"lower --lr (now {cfg['lr']:g}) or check the data"
    tb = SummaryWriter(str(out / "tb"), purge_step=step if resume is not None else None)
    t_start, images_seen, last_loss, stopped = time.perf_counter(), 0, math.nan, False
    note(f"training {cfg['backbone']} Mask R-CNN on {device}: {len(full.obj_ids)} objects {full.obj_ids}, "
         f"{n_train} training / {len(val_ds) if val_ds else 0} validation images, {steps_per_epoch} steps per epoch")

    def state(ep: int, k: int) -> dict[str, Any]:
        return detector_checkpoint(model, mcfg, {
            "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(), "rng": rng_state(),
            "epoch": ep, "step_in_epoch": k, "step": step, "best": dict(best), "epoch_accumulator": dict(acc),
            "train_config": cfg})

    try:
        while epoch < cfg["epochs"] and not stopped:
            full.set_epoch(epoch)
            batches = epoch_batches(n_train, cfg["batch_size"], cfg["seed"], epoch)
            loader = _loader(train_ds, batches[in_epoch:], cfg["workers"], cfg["seed"])
            bar = tqdm(total=len(batches), initial=in_epoch, desc=f"epoch {epoch + 1}/{cfg['epochs']}", unit="step",
                       dynamic_ncols=True, leave=False)
            t_epoch, seen_epoch = time.perf_counter(), 0
            model.train()
            for images, targets in loader:
                images, targets = _to(device, images, targets)
                losses = model(images, targets)
                for name, value in losses.items():
                    check_finite(value, step + 1, name, hint)
                loss = sum(losses.values())
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if cfg["clip_grad"]:
                    norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg["clip_grad"])
                    check_finite(norm, step + 1, "the gradient norm", hint)
                optimizer.step()
                scheduler.step()
                step += 1
                in_epoch += 1
                last_loss = float(loss.detach())
                acc["loss"] += last_loss * len(images)
                acc["images"] += len(images)
                images_seen += len(images)
                seen_epoch += len(images)
                rate = seen_epoch / max(time.perf_counter() - t_epoch, 1e-9)
                tb.add_scalar("train/loss", last_loss, step)
                for name, value in losses.items():
                    tb.add_scalar(f"train/{name}", float(value.detach()), step)
                tb.add_scalar("train/lr", optimizer.param_groups[0]["lr"], step)
                tb.add_scalar("train/images_per_s", rate, step)
                bar.update(1)
                bar.set_postfix(loss=f"{last_loss:.3f}", img_s=f"{rate:.2f}")
                if cfg["max_steps"] is not None and step >= cfg["max_steps"]:
                    stopped = True
                    break
            bar.close()
            if in_epoch < len(batches):                       # stopped inside the epoch
                save_checkpoint(out / "last.pt", state(epoch, in_epoch))
                break
            train_mean = acc["loss"] / max(acc["images"], 1)
            tb.add_scalar("epoch/train_loss", train_mean, epoch + 1)
            score = train_mean
            if val_ds is not None:
                vb = [list(range(i, min(i + cfg["batch_size"], len(val_ds)))) for i in range(0, len(val_ds),
                                                                                           cfg["batch_size"])]
                score = validation_loss(model, _loader(val_ds, vb, cfg["workers"], cfg["seed"]), device,
                                        cfg["seed"])
                check_finite(score, step, "the validation loss", hint)
                tb.add_scalar("epoch/val_loss", score, epoch + 1)
            if score < best["score"]:
                best = {"score": score, "epoch": epoch + 1, "what": best["what"]}
                save_checkpoint(out / "best.pt", detector_checkpoint(model, mcfg, {"epoch": epoch + 1, "step": step,
                                                                          "best": dict(best)}))
            epoch, in_epoch, acc = epoch + 1, 0, {"loss": 0.0, "images": 0}
            save_checkpoint(out / "last.pt", state(epoch, 0))
            tb.flush()
    finally:
        tb.close()
    seconds = time.perf_counter() - t_start
    return {"epochs_done": epoch, "step": step, "stopped_early": stopped and epoch < cfg["epochs"],
            "seconds": seconds, "images_per_s": images_seen / max(seconds, 1e-9), "last_loss": last_loss,
            "best": best, "n_train": n_train, "n_val": len(val_ds) if val_ds else 0}


def main(argv: Sequence[str] | None = None) -> int:
    ns = parser().parse_args(argv)
    out = check_output_dir(Path(ns.out or DEFAULTS["out"]).expanduser())
    last = out / "last.pt"
    resume = None
    if ns.resume:
        if not last.is_file():
            raise CheckpointError(last, "no checkpoint to resume (--resume needs OUT/last.pt)")
        resume = read_detector_checkpoint(last)
        if "train_config" not in resume:
            raise CheckpointError(last, "holds no training state (a best.pt copied over?)")
        cfg = resolve_config(ns, resume["train_config"])
    else:
        if last.exists():
            raise DltposeError(f"{out} already holds a run (last.pt); pass --resume to continue it or "
                               "choose another --out")
        cfg = resolve_config(ns, None)
    out.mkdir(parents=True, exist_ok=True)
    s = train(cfg, out, resume)
    b = s["best"]
    best_txt = (f"best {b['what'].replace('_', ' ')} {b['score']:.4f} (epoch {b['epoch']}) -> {out / 'best.pt'}"
                if b["epoch"] is not None else "no best.pt yet")
    status = "stopped at --max-steps" if s["stopped_early"] else "done"
    print(f"detector {status}: {cfg['backbone']}, {s['n_train']} train / {s['n_val']} val images, "
          f"epoch {s['epochs_done']}/{cfg['epochs']}, step {s['step']}, {s['seconds']:.1f} s "
          f"({s['images_per_s']:.2f} images/s), last loss {s['last_loss']:.4f}, {best_txt}", flush=True)
    return 0


if __name__ == "__main__":
    run_cli(main)
