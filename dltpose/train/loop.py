"""The training loop of the radial-map network(s): one network per object or one for the
dataset, Adam with ReduceLROnPlateau on the validation loss (or a cosine decay), a float32 or
bfloat16 training step (:mod:`dltpose.learn.precision`), checkpoints and the model card after
every epoch, TensorBoard logs, exact resume (the sample order, augmentation and torch's random
state derive from (seed, epoch)). The command is :mod:`dltpose.train.command`."""
from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from dltpose import runs
from dltpose.cli import note
from dltpose.errors import DatasetNotFoundError, DltposeError
from dltpose.learn.augment import AugmentConfig
from dltpose.learn.checkpoint import check_finite, load_checkpoint, rng_state, save_checkpoint, set_rng_state
from dltpose.learn.inputs import input_channels
from dltpose.learn.losses import LossWeights, nocs_affines_from_rotations, stack_affines, total_loss
from dltpose.learn.model_card import KIND, ModelCard, ObjectCard
from dltpose.learn.network import build_network, count_parameters, network_config
from dltpose.learn.precision import (channels_last, check_precision, cpu_has_bf16, place_model, resolve_precision,
                                     step_autocast)
from dltpose.learn.samples import (ImageGroupedSampler, InstanceDataset, check_split_files, collate_batch,
                                   complete_scenes, load_object_specs)
from dltpose.learn.splits import split_scene_ids
from dltpose.pose.dlt import solve_dlt
from dltpose.train.curve import CurveRecorder, ValidationCrops
from dltpose.train.distributed import Dist, RankSlice, init_distributed
from dltpose.train.pseudo_symmetries import pseudo_symmetry_transforms


@dataclass
class TrainConfig:
    data: str
    dataset: str = "icbin"
    split: str = "train_pbr"
    obj_ids: list[int] | None = None
    per_dataset: bool = False
    backbone: str = "resnet18"
    decoder_width: int | None = None          # None: the encoder's skip widths (see dltpose.learn.network)
    epochs: int = 10
    batch_size: int = 8
    crop_size: int = 128
    input: str = "xyz"                        # the network input encoding (dltpose.learn.inputs)
    head: str = "radial"                      # "radial" (the paper's) or "offsets" (dltpose.learn.network)
    lr: float = 1e-3
    patience: int = 3
    val_fraction: float = 0.1
    workers: int = 0
    seed: int = 0
    max_steps: int | None = None              # per epoch (quick runs and tests)
    pretrained: str | None = None
    pseudo_symmetries: str = "none"
    radial_twins: bool = False                # L_R takes the minimum over the pseudo-symmetries too
    schedule: str = "plateau"                 # "plateau" (ReduceLROnPlateau) or "cosine" (per step, to 0)
    precision: str = "fp32"                   # "fp32", "bf16" or "auto" (dltpose.learn.precision)
    weights: list[float] = field(default_factory=lambda: [0.6, 0.2, 0.2])
    symmetric_weights: list[float] = field(default_factory=lambda: [1.0, 0.0, 0.0])
    n_bins: int = 10
    augment: bool = True
    augment_set: dict[str, float] = field(default_factory=dict)   # AugmentConfig fields that differ from its defaults
    min_visib: float = 0.1
    mix_images: int = 8                       # a batch mixes the instances of this many images
    check_files: bool = True                  # read every frame's file structure before training
    curve_every: int | None = None            # a learning-curve point every this many samples (dltpose.train.curve)
    store_mb: float = 2048.0                  # per dataset: windows kept decoded (dltpose.learn.samples; bytes unchanged)
    device: str = "auto"
    out: str = "runs/dltpose"


def split_scenes(split_dir: Path, val_fraction: float) -> tuple[list[int], list[int]]:
    """(train, validation) ids of the complete scenes by :func:`dltpose.learn.splits.split_scene_ids`;
    a single scene (or ``val_fraction`` 0) validates on the training scenes themselves."""
    ids = complete_scenes(split_dir)
    if not ids:
        raise DatasetNotFoundError(f"{split_dir}: no complete scenes (render some with python -m datagen.render)")
    train_ids, val_ids = split_scene_ids(ids, val_fraction)
    return train_ids, val_ids or train_ids


def training_dataset(cfg: TrainConfig, obj_ids: list[int], scene_ids: list[int], train: bool) -> InstanceDataset:
    """The InstanceDataset of ``scene_ids`` as training reads it: with ``train``, augmented (when
    ``cfg.augment``, with ``cfg.augment_set``'s strengths) with a frame cache that holds a batch's images; else the validation crops.
    Either keeps up to ``cfg.store_mb`` MiB of decoded windows (the same bytes, read once)."""
    extra = dict(augment=AugmentConfig.from_dict(cfg.augment_set) if cfg.augment else None,
                 cache_frames=max(4, cfg.mix_images)) if train \
        else dict(augment=None)
    return InstanceDataset(Path(cfg.data) / cfg.dataset, cfg.split, obj_ids, crop_size=cfg.crop_size,
                           min_visib=cfg.min_visib, seed=cfg.seed, scene_ids=scene_ids, input_mode=cfg.input,
                           store_mb=cfg.store_mb, **extra)


def _epoch_seed(seed: int, epoch: int) -> int:
    return int(np.random.SeedSequence([seed, epoch, 7]).generate_state(1)[0])


class _Cosine:
    """LR factor of step k of ``total``: half a cosine from 1 to 0 (a class, so the scheduler's
    state_dict pickles it)."""

    def __init__(self, total: int):
        self.total = int(total)

    def __call__(self, k: int) -> float:
        return 0.5 * (1.0 + math.cos(math.pi * min(k, self.total) / self.total))


# --- one model ----------------------------------------------------------------------------------

def _tables(specs: dict, obj_ids: list[int], cfg: TrainConfig, pseudo: dict[int, np.ndarray]):
    """Per object index: loss weights (n, 3), NOCS affines (n, T, 3, 4) of L_P, and the tables of
    L_R's twin minimum (``losses.total_loss``'s ``twins``, indexed by object) or None."""
    w = torch.stack([LossWeights.for_object(specs[o].symmetric, cfg.weights, cfg.symmetric_weights).as_tensor()
                     for o in obj_ids])
    aff = []
    for o in obj_ids:
        Ts = pseudo.get(o, np.zeros((0, 4, 4)))
        aff.append(nocs_affines_from_rotations(Ts, specs[o].info.min_mm, specs[o].info.size_mm))
    twins = None
    if cfg.radial_twins:
        # Symmetric objects keep plain L_R: their targets already come from the canonical
        # symmetric pose, and their twins are the symmetry group's, not pseudo-symmetries.
        twins = {"use": torch.tensor([o in pseudo and len(pseudo[o]) > 0 and not specs[o].symmetric for o in obj_ids]),
                 "box_min_mm": torch.tensor(np.stack([specs[o].info.min_mm for o in obj_ids]), dtype=torch.float32),
                 "box_size_mm": torch.tensor(np.stack([specs[o].info.size_mm for o in obj_ids]), dtype=torch.float32),
                 "keypoints_mm": torch.tensor(np.stack([specs[o].keypoints for o in obj_ids]), dtype=torch.float32)}
    return w, stack_affines(aff), twins


def loader_kwargs(cfg: TrainConfig, device: torch.device) -> dict:
    """The DataLoader arguments of training batches: the InstanceDataset makes each batch at once
    (:func:`dltpose.learn.samples.collate_batch`)."""
    return dict(batch_size=cfg.batch_size, num_workers=cfg.workers, pin_memory=device.type == "cuda",
                persistent_workers=False, collate_fn=collate_batch)


def _forward(model, batch, device, n_objects: int, precision: str = "fp32"):
    x = channels_last(batch["input"].to(device, non_blocking=True), device)
    idx = batch["obj_index"].to(device) if n_objects > 1 else None
    with step_autocast(device, precision):
        return model(x, idx)


def _loss(model, batch, device, n_objects, weights, affines, n_bins, twins=None, precision: str = "fp32"):
    pred = _forward(model, batch, device, n_objects, precision)
    oi = batch["obj_index"]
    tgt = {k: batch[k].to(device, non_blocking=True) for k in ("radial", "nocs", "target_mask")}
    tw = None if twins is None else {k: v[oi].to(device) for k, v in twins.items()}
    loss, parts = total_loss(pred, tgt, weights[oi].to(device), affines[oi].to(device), n_bins=n_bins, twins=tw)
    return loss, parts, pred


def surface_error_image(pred_dm: torch.Tensor, target_dm: torch.Tensor, mask: torch.Tensor,
                        keypoints_mm: np.ndarray) -> np.ndarray:
    """(S, S) float32: distance (mm) between the DLT points of the predicted and of the target
    radial maps of one sample (pred/target (N_k, S, S) dm, mask (1, S, S)); 0 off the mask."""
    m = mask[0].detach().cpu().numpy() > 0.5
    out = np.zeros(m.shape, dtype=np.float32)
    if m.sum() == 0:
        return out
    p = pred_dm.detach().cpu().numpy()[:, m].T.astype(np.float64) * 100.0
    t = target_dm.detach().cpu().numpy()[:, m].T.astype(np.float64) * 100.0
    out[m] = np.linalg.norm(solve_dlt(p, keypoints_mm) - solve_dlt(t, keypoints_mm), axis=1)
    return out


def _validate(model, loader, device, n_objects, weights, affines, n_bins, dist: Dist, twins=None) -> float:
    model.eval()
    total, count = 0.0, 0
    with torch.no_grad():
        for batch in loader:
            loss, _, _ = _loss(model, batch, device, n_objects, weights, affines, n_bins, twins)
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
    dataset_dir = Path(cfg.data) / cfg.dataset
    out = runs.model_dir(cfg.out, name)
    train_scenes, val_scenes = split_scenes(dataset_dir / cfg.split, cfg.val_fraction)
    train_ds = training_dataset(cfg, obj_ids, train_scenes, train=True)
    val_ds = training_dataset(cfg, obj_ids, val_scenes, train=False)
    specs = train_ds.specs
    pseudo = pseudo_symmetry_transforms(cfg.pseudo_symmetries, dataset_dir, specs)
    weights, affines, twins = _tables(specs, obj_ids, cfg, pseudo)

    torch.manual_seed(cfg.seed)
    net_cfg = {"n_keypoints": train_ds.num_keypoints, "backbone": cfg.backbone, "n_objects": len(obj_ids),
               "decoder_width": cfg.decoder_width, "in_channels": input_channels(cfg.input)}
    if cfg.head != "radial":
        net_cfg.update(head=cfg.head, diameters_mm=[float(specs[o].info.diameter_mm) for o in obj_ids])
    model = place_model(build_network({**net_cfg, "pretrained": cfg.pretrained} if cfg.pretrained else net_cfg), device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sampler = RankSlice(ImageGroupedSampler(train_ds, shuffle=True, seed=cfg.seed, images_per_group=cfg.mix_images),
                        dist.rank, dist.world)
    steps_per_epoch = math.ceil(len(sampler) / cfg.batch_size)       # len(loader): batches of the rank's slice
    if cfg.max_steps is not None:
        steps_per_epoch = min(steps_per_epoch, cfg.max_steps)
    if cfg.schedule == "cosine":
        total_steps = max(1, steps_per_epoch * cfg.epochs)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, _Cosine(total_steps))
    else:
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=0.1, patience=cfg.patience)
    start_epoch, best, history, step = 0, math.inf, [], 0
    samples, train_seconds, curve_state = 0, 0.0, None
    last = runs.last_checkpoint(out)
    if resume and last.is_file():
        ck = load_checkpoint(last, map_location=device)
        if ck.get("kind") != KIND or ck.get("obj_ids") != obj_ids:
            raise DltposeError(f"{last}: not a checkpoint of this model (objects {ck.get('obj_ids')}, want {obj_ids})")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        start_epoch, best, history, step = ck["epoch"] + 1, ck["best_val"], ck["history"], ck["step"]
        samples = int(ck.get("samples", step * cfg.batch_size * dist.world))
        train_seconds, curve_state = float(ck.get("train_seconds", 0.0)), ck.get("curve")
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
        from torch.utils.tensorboard import SummaryWriter   # slow to import: only the writing rank needs it
        tb = SummaryWriter(str(out / "tb"))
        card = ModelCard(name=name, dataset=cfg.dataset, obj_ids=obj_ids, network=network_config(core),
                         crop_size=cfg.crop_size, pad=train_ds.pad, input=cfg.input,
                         objects={o: ObjectCard(specs[o].keypoints, list(specs[o].pairs), specs[o].symmetric,
                                                specs[o].info.diameter_mm) for o in obj_ids},
                         parameters=count_parameters(core), train_scenes=train_scenes, val_scenes=val_scenes,
                         config=asdict(cfg))
        card.save(runs.model_card_path(out))

    val_sampler = RankSlice(ImageGroupedSampler(val_ds, shuffle=False), dist.rank, dist.world)
    loader_kw = loader_kwargs(cfg, device)
    n_obj = len(obj_ids)
    curve = None
    if cfg.curve_every and dist.main:
        val_crops = ValidationCrops(DataLoader(val_ds, sampler=ImageGroupedSampler(val_ds, shuffle=False),
                                               batch_size=cfg.batch_size, collate_fn=collate_batch), obj_ids,
                                    [specs[o].keypoints for o in obj_ids])
        curve = CurveRecorder(out, cfg.curve_every, val_crops,
                              {"model": name, "obj_ids": obj_ids, "batch_size": cfg.batch_size, "world": dist.world,
                               "val_scenes": val_scenes, "config": asdict(cfg)},
                              **(curve_state or {}))
        if curve.due(samples):
            curve.record(core, device, samples=samples, step=step, train_seconds=train_seconds,
                         lr=opt.param_groups[0]["lr"], network=network_config(core))
    for epoch in range(start_epoch, cfg.epochs):
        torch.manual_seed(_epoch_seed(cfg.seed, epoch))
        sampler.set_epoch(epoch)
        train_ds.set_epoch(epoch)
        loader = DataLoader(train_ds, sampler=sampler, **loader_kw)
        steps = steps_per_epoch
        ddp.train()
        bar = tqdm(total=steps, desc=f"{name} epoch {epoch + 1}/{cfg.epochs}", unit="step", file=sys.stderr,
                   disable=None if dist.main else True)
        t0, seen, run_loss = time.perf_counter(), 0, 0.0
        t_mark = t0
        for i, batch in enumerate(loader):
            if i >= steps:
                break
            loss, parts, _ = _loss(ddp, batch, device, n_obj, weights, affines, cfg.n_bins, twins, cfg.precision)
            check_finite(loss, step, "training loss", hint="lower --lr or check the data")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if cfg.schedule == "cosine":
                sched.step()
            step += 1
            seen += int(batch["input"].shape[0]) * dist.world
            samples += int(batch["input"].shape[0]) * dist.world
            lv = float(loss.detach())
            now = time.perf_counter()
            train_seconds += now - t_mark
            t_mark = now
            if curve is not None:
                curve.add_loss(lv)
                if curve.due(samples):
                    curve.record(core, device, samples=samples, step=step, train_seconds=train_seconds,
                                 lr=opt.param_groups[0]["lr"], network=network_config(core))
                    t_mark = time.perf_counter()
            run_loss += (lv - run_loss) / (i + 1)             # the epoch's mean training loss
            if tb is not None:
                tb.add_scalar("train/total", lv, step)
                for k in ("radial", "nocs", "pseudo_symmetric"):
                    tb.add_scalar(f"train/{k}", float(parts[k]), step)
            bar.set_postfix(loss=f"{lv:.4f}", mean=f"{run_loss:.4f}", samples_s=f"{seen / (time.perf_counter() - t0):.1f}")
            bar.update(1)
        bar.close()
        val_loader = DataLoader(val_ds, sampler=val_sampler, **{**loader_kw, "num_workers": 0})
        val = _validate(ddp, val_loader, device, n_obj, weights, affines, cfg.n_bins, dist, twins)
        check_finite(val, step, "validation loss")
        if cfg.schedule != "cosine":
            sched.step(val)
        improved = val < best
        best = min(best, val)
        lr = opt.param_groups[0]["lr"]
        history.append({"epoch": epoch + 1, "train_loss": run_loss, "val_loss": val, "lr": lr, "step": step,
                        "seconds": time.perf_counter() - t0, "samples": samples, "train_seconds": train_seconds})
        if dist.main:
            tb.add_scalar("val/total", val, step)
            tb.add_scalar("train/lr", lr, step)
            _log_images(tb, core, val_ds, device, n_obj, step)
            state = {"kind": KIND, "obj_ids": obj_ids, "network": network_config(core),
                     "model": core.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                     "epoch": epoch, "step": step, "best_val": best, "history": history, "rng": rng_state(),
                     "crop_size": cfg.crop_size, "samples": samples, "train_seconds": train_seconds,
                     "curve": curve.state() if curve is not None else None}
            save_checkpoint(last, state)
            if improved:
                save_checkpoint(runs.best_checkpoint(out), state)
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


def train(cfg: TrainConfig, resume: bool = False) -> list[dict]:
    """Train every model the config asks for; returns their summaries."""
    dataset_dir = Path(cfg.data) / cfg.dataset
    if not (dataset_dir / cfg.split).is_dir():
        raise DatasetNotFoundError(f"{dataset_dir / cfg.split} not found: --data is the folder given to "
                                   f"datagen.render --out, holding {cfg.dataset}/{cfg.split}/")
    check_precision(cfg.precision)
    obj_ids = sorted(load_object_specs(dataset_dir, cfg.obj_ids))
    if cfg.check_files:
        # A corrupt frame stops the run here, with its name, not when an epoch reaches it and
        # after the run folder was made (every rank checks, so that none waits for a failed one).
        check_split_files(dataset_dir / cfg.split, progress=int(os.environ.get("RANK", "0")) == 0)
    dist, device = init_distributed(cfg.device)
    cfg = replace(cfg, precision=resolve_precision(cfg.precision, device))     # the model card records the one used
    if cfg.precision == "bf16" and device.type == "cpu" and dist.main and not cpu_has_bf16():
        note("--precision bf16: this CPU has no bfloat16 instructions (AVX512-BF16 or AMX), so the step runs "
             "emulated and slower than fp32; use --precision fp32 here")
    jobs = ([(runs.model_name(obj_ids, True), obj_ids)] if cfg.per_dataset
            else [(runs.model_name([o], False), [o]) for o in obj_ids])
    out = []
    try:
        for name, ids in jobs:
            out.append(train_model(cfg, name, ids, dist, device, resume))
    finally:
        if dist.world > 1:
            import torch.distributed as td
            td.destroy_process_group()
    return out
