"""Training throughput of DLTPose's network: samples/s of one optimisation step (forward,
backward, Adam) per backbone and crop size, and of the real training loop feeding it.

    python -m bench.train [--json] [--backbones resnet18,resnet34] [--crops 64,128] [--batch 8]
        [--decoder-widths default,16] [--precisions fp32,bf16] [--steps 5] [--preset tiny]
        [--data DIR [--dataset icbin] [--loop-backbones resnet18-w0.5,...]] [--threads N]

The network is the pipeline preset's (``--preset``, default ``tiny``: ``assets/pipelines/NAME.yaml``'s
``train`` block read through ``pipelines.config``): its input encoding (``xyz``: 6 channels,
:func:`dltpose.learn.inputs.input_channels`), head and keypoint count; with ``--data``, its object
count too (``per_dataset``: every object of the dataset; one otherwise). Rows (``what``):

* ``compute step``, one per ``--backbones`` x ``--crops`` x ``--decoder-widths`` x ``--precisions``
  (default: the preset's ``train.precision``; :mod:`dltpose.learn.precision`) at ``--batch``:
  the step on random tensors of the real input's shape (the compute alone), through the loss and
  optimiser step of :mod:`dltpose.train.loop` (its ``_loss``, Adam). Without ``--data``: one object.
* with ``--data DIR`` (a folder written by ``datagen.render --out``, holding ``DATASET/train_pbr``),
  for the preset's network, crop, decoder width, precision and batch (and each ``--loop-backbones`` backbone
  in its place):

  - ``preset compute step``: as above, measured beside the loop;
  - ``preset training loop``: what ``dltpose.train`` runs per step on that data: the preset's
    training scenes (``val_fraction``), the same InstanceDataset (augmentation, ``min_visib``,
    frame cache, window store filled as from the second epoch on), ImageGroupedSampler
    (``mix_images``), DataLoader (``workers``), loss tables
    (``dltpose.train.loop._tables``), ``_loss``, finiteness check and Adam step; its
    ``loop_over_compute`` is its samples/s over the compute step's;
  - ``preset data only``: the same DataLoader without the network (the data path's rate).

  The JSON's top-level ``loop_over_compute`` is that of the preset's own backbone.

Every row has its own network (and dataset). The rows are timed round-robin,
one step of each in turn, so that they all see the same machine load (with DataLoader ``workers``
> 0, which would load ahead meanwhile, the loop and data rows are timed alone, one after the
other); two warm-up rounds are excluded, then ``--steps`` rounds are timed. ``step_s`` is the median
step; ``samples_per_s`` is, for every row, the samples over the total time of its timed steps
(what a run of those steps takes: frames are decoded in bursts, once per image group, which a
median would miss), so that ``loop_over_compute`` compares two rates of the same kind. Torch uses
all cores unless ``--threads`` says otherwise; on a shared machine compare rows of one run
(ratios), not absolute figures (and note that torch's threads wait for each other: with another
process on the cores, two threads can be slower than one).

    python -m bench.train --data /tmp/benchdata --backbones resnet18,resnet18-w0.5 --crops 64
        --batch 16 --decoder-widths 16 --steps 10 --json
    {"benchmark": ..., "machine": {...}, "threads": 2, "preset": "tiny", "input": "xyz",
     "loop_over_compute": 0.93, "dataset": "icbin", "instances": ..., "train_scenes": [...], "workers": 0,
     "mix_images": 8, "rows": [{"what": "compute step", "backbone": "resnet18", "crop": 64,
     "decoder_width": "16", "precision": "fp32", "batch": 16, "in_channels": 6, "n_objects": 2, "step_s": ..., "samples_per_s": ...,
     "device": "cpu"}, ..., {"what": "preset training loop", ..., "loop_over_compute": 0.93}, ...]}
"""
from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch

from bench.report import emit, parser

WARMUP = 2


@dataclass
class Network:
    """What the benchmarked network and its batches look like, besides the backbone."""
    n_keypoints: int
    n_objects: int
    in_channels: int
    head: str
    diameters_mm: list[float]
    weights: torch.Tensor          # (n_objects, 3) loss weights per object index
    affines: torch.Tensor          # (n_objects, T, 3, 4) L_P's NOCS affines
    twins: dict | None = None

    def config(self, backbone: str, decoder_width: int | None) -> dict[str, Any]:
        """The network config, as dltpose.train.loop.train_model builds it."""
        cfg = {"n_keypoints": self.n_keypoints, "backbone": backbone, "n_objects": self.n_objects,
               "decoder_width": decoder_width, "in_channels": self.in_channels}
        if self.head != "radial":
            cfg.update(head=self.head, diameters_mm=self.diameters_mm)
        return cfg


def load_train_preset(name: str) -> tuple[dict[str, Any], int]:
    """(the preset's ``train`` block, its ``assets.num_keypoints``)."""
    from pipelines.config import load_preset
    cfg = load_preset(name)
    return dict(cfg["train"]), int(cfg["assets"]["num_keypoints"])


def train_config(train: dict[str, Any], data: Path, dataset: str, device: str):
    """A :class:`dltpose.train.loop.TrainConfig` from a preset's train block (random init: no
    ``pretrained``)."""
    from dltpose.learn.augment import AugmentConfig
    from dltpose.train.loop import TrainConfig
    names = {f.name for f in fields(TrainConfig)}
    kw = {k: v for k, v in train.items() if k in names and k != "pretrained"}
    kw["augment_set"] = AugmentConfig.parse_settings(train.get("augment_set", ""))
    return TrainConfig(data=str(data), dataset=dataset, device=device, **kw)


def random_network(train: dict[str, Any], n_keypoints: int) -> Network:
    """The preset's network for random inputs: one object, the default loss weights, no pseudo-symmetries."""
    from dltpose.learn.inputs import input_channels
    from dltpose.learn.losses import LossWeights
    return Network(n_keypoints, 1, input_channels(train["input"]), train["head"], [100.0],
                   LossWeights.for_object(False).as_tensor()[None], torch.eye(3, 4).repeat(1, 1, 1, 1))


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _model(net: Network, backbone: str, decoder_width: int | None, device: torch.device, lr: float = 1e-3):
    from dltpose.learn.network import build_network
    from dltpose.learn.precision import place_model
    torch.manual_seed(0)
    model = place_model(build_network(net.config(backbone, decoder_width)), device)
    model.train()
    return model, torch.optim.Adam(model.parameters(), lr=lr)


def _step(model, opt, batch, device, net: Network, n_bins: int, step: int, precision: str) -> None:
    """One optimisation step as dltpose.train.loop takes it (its _loss at ``precision``, the
    finiteness check, Adam)."""
    from dltpose.learn.checkpoint import check_finite
    from dltpose.train.loop import _loss
    loss, _, _ = _loss(model, batch, device, net.n_objects, net.weights, net.affines, n_bins, net.twins, precision)
    check_finite(loss, step, "training loss")
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    float(loss.detach())


def compute_step(net: Network, backbone: str, crop: int, batch: int, decoder_width: int | None,
                 device: torch.device, precision: str, n_bins: int = 10) -> tuple[Callable[[], int], dict[str, Any]]:
    """(one step on random tensors of the real batch's shapes, returning its samples; the row's fields)."""
    model, opt = _model(net, backbone, decoder_width, device)
    g = torch.Generator().manual_seed(0)
    b = {"input": torch.rand(batch, net.in_channels, crop, crop, generator=g),
         "obj_index": torch.randint(0, net.n_objects, (batch,), generator=g),
         "radial": torch.rand(batch, net.n_keypoints, crop, crop, generator=g),
         "nocs": torch.rand(batch, 3, crop, crop, generator=g),
         "target_mask": (torch.rand(batch, 1, crop, crop, generator=g) > 0.5).float()}
    b = {k: v if k == "obj_index" else v.to(device) for k, v in b.items()}     # indices stay on the CPU, as batches
    count = itertools.count()

    def step() -> int:
        _step(model, opt, b, device, net, n_bins, next(count), precision)
        return batch

    return step, {"what": "compute step", "backbone": backbone, "crop": crop, "decoder_width": _dw(decoder_width),
                  "precision": precision, "batch": batch, "in_channels": int(b["input"].shape[1]), "n_objects": net.n_objects}


def _dw(decoder_width: int | None) -> str:
    return "default" if decoder_width is None else str(decoder_width)


class LoopData:
    """The training data as :func:`dltpose.train.loop.train_model` builds it for its first network
    (the whole dataset's with ``per_dataset``, else the first object's): the training scenes'
    InstanceDataset, the image-grouped sampler, the DataLoader's arguments and the loss tables."""

    def __init__(self, cfg, device: torch.device):
        from dltpose.learn.inputs import input_channels
        from dltpose.learn.samples import load_object_specs
        from dltpose.train.loop import _tables, split_scenes
        from dltpose.train.pseudo_symmetries import pseudo_symmetry_transforms
        self.cfg, self.device = cfg, device
        self.dataset_dir = Path(cfg.data) / cfg.dataset
        obj_ids = sorted(load_object_specs(self.dataset_dir, cfg.obj_ids))
        self.obj_ids = obj_ids if cfg.per_dataset else obj_ids[:1]
        self.train_scenes, _ = split_scenes(self.dataset_dir / cfg.split, cfg.val_fraction)
        ds = self.dataset()
        specs = ds.specs
        pseudo = pseudo_symmetry_transforms(cfg.pseudo_symmetries, self.dataset_dir, specs)
        weights, affines, twins = _tables(specs, self.obj_ids, cfg, pseudo)
        self.net = Network(ds.num_keypoints, len(self.obj_ids), input_channels(cfg.input), cfg.head,
                           [float(specs[o].info.diameter_mm) for o in self.obj_ids], weights, affines, twins)
        self.instances = len(ds)

    def dataset(self):
        from dltpose.train.loop import training_dataset
        return training_dataset(self.cfg, self.obj_ids, self.train_scenes, train=True)

    def batches(self) -> Iterator[dict]:
        """Training batches, epoch after epoch, from a fresh dataset whose window store was filled
        first, as it is from a training's second epoch (up to ``store_mb``)."""
        from torch.utils.data import DataLoader

        from dltpose.learn.samples import ImageGroupedSampler
        from dltpose.train.distributed import RankSlice
        from dltpose.train.loop import _epoch_seed, loader_kwargs
        c = self.cfg
        ds = self.dataset()
        for i in range(len(ds)):
            ds.window(i)
        sampler = RankSlice(ImageGroupedSampler(ds, shuffle=True, seed=c.seed, images_per_group=c.mix_images), 0, 1)
        kw = loader_kwargs(c, self.device)
        epoch = 0
        while True:
            torch.manual_seed(_epoch_seed(c.seed, epoch))
            sampler.set_epoch(epoch)
            ds.set_epoch(epoch)
            yield from DataLoader(ds, sampler=sampler, **kw)
            epoch += 1


def loop_step(data: LoopData, backbone: str | None) -> tuple[Callable[[], int], dict[str, Any]]:
    """(one step of the training loop with ``backbone``, or with None of the DataLoader alone,
    returning its samples; the row's fields)."""
    c, device = data.cfg, data.device
    model = opt = None
    if backbone is not None:
        model, opt = _model(data.net, backbone, c.decoder_width, device, c.lr)
    it = data.batches()
    count = itertools.count()
    row = {"what": "preset training loop" if backbone is not None else "preset data only", "crop": c.crop_size,
           "precision": c.precision if backbone is not None else None, "batch": c.batch_size, "in_channels": None, "n_objects": data.net.n_objects}

    def step() -> int:
        batch = next(it)
        row["in_channels"] = int(batch["input"].shape[1])
        if model is not None:
            _step(model, opt, batch, device, data.net, c.n_bins, next(count), c.precision)
        return int(batch["input"].shape[0])

    if backbone is not None:
        row.update(backbone=backbone, decoder_width=_dw(c.decoder_width))
    return step, row


def measure(steppers: list[Callable[[], int]], steps: int, device: torch.device) -> list[tuple[list[float], int]]:
    """Round-robin: ``WARMUP`` untimed rounds, then ``steps`` timed ones, each calling every stepper
    once, so that every row sees the same machine load. Per stepper: (step seconds, samples timed)."""
    times: list[list[float]] = [[] for _ in steppers]
    samples = [0] * len(steppers)
    for i in range(steps + WARMUP):
        for k, fn in enumerate(steppers):
            _sync(device)
            t0 = time.perf_counter()
            n = fn()
            _sync(device)
            if i >= WARMUP:
                times[k].append(time.perf_counter() - t0)
                samples[k] += n
    return list(zip(times, samples))


def main() -> None:
    ap = parser(__doc__.split("\n\n")[0])
    ap.add_argument("--backbones", default="resnet18,resnet34", help="backbones of the compute-step table")
    ap.add_argument("--crops", default="64,128")
    ap.add_argument("--decoder-widths", default="default,16")
    ap.add_argument("--precisions", help="training-step precisions of the compute-step table, e.g. fp32,bf16 "
                    "(default: the preset's train.precision)")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--steps", type=int, default=5, help="timed steps per row (after two warm-up steps)")
    ap.add_argument("--preset", default="tiny", help="pipeline preset whose train block defines the network")
    ap.add_argument("--data", type=Path, help="a datagen.render --out folder: also the preset's training loop")
    ap.add_argument("--dataset", default="icbin", help="the dataset folder under --data")
    ap.add_argument("--loop-backbones", default="", help="with --data: the loop with these backbones too")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--threads", type=int, help="torch threads (default: torch's, one per core)")
    args = ap.parse_args()
    if args.steps < 1 or args.batch < 1 or (args.threads is not None and args.threads < 1):
        ap.error("--steps, --batch and --threads must be >= 1")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    from dltpose.learn.backbones import check_backbone
    backbones = [b for b in args.backbones.split(",") if b]
    loop_backbones = [b for b in args.loop_backbones.split(",") if b]
    for b in backbones + loop_backbones:
        try:
            check_backbone(b)
        except ValueError as exc:
            ap.error(str(exc))
    device = torch.device(args.device)
    train, n_keypoints = load_train_preset(args.preset)
    from dltpose.learn.precision import PRECISIONS, resolve_precision
    precisions = [p for p in (args.precisions or train["precision"]).split(",") if p]
    for p in precisions:
        if p not in PRECISIONS:
            ap.error(f"--precisions: unknown precision {p!r}; choose from {', '.join(PRECISIONS)}")
    precisions = list(dict.fromkeys(resolve_precision(p, device) for p in precisions))    # "auto" as training makes it
    train["precision"] = resolve_precision(train["precision"], device)
    data = None
    if args.data is not None:
        data = LoopData(train_config(train, args.data, args.dataset, args.device), device)
    net = data.net if data is not None else random_network(train, n_keypoints)

    table = [compute_step(net, bb, int(crop), args.batch, None if dw == "default" else int(dw), device, p)
             for bb in backbones for crop in args.crops.split(",") for dw in args.decoder_widths.split(",")
             for p in precisions]
    preset: list[tuple[Callable[[], int], dict[str, Any]]] = []
    loops: list[tuple[Callable[[], int], dict[str, Any]]] = []
    extra: dict[str, Any] = {"preset": args.preset, "input": train["input"]}
    if data is not None:
        c = data.cfg
        for bb in dict.fromkeys([c.backbone, *loop_backbones]):
            preset.append(compute_step(net, bb, c.crop_size, c.batch_size, c.decoder_width, device, c.precision,
                                       c.n_bins))
            preset[-1][1]["what"] = "preset compute step"
            loops.append(loop_step(data, bb))
        loops.append(loop_step(data, None))
    # DataLoader workers would load ahead while the other rows run: then the loop rows are timed alone.
    together = table + preset + (loops if data is not None and data.cfg.workers == 0 else [])
    timed = measure([fn for fn, _ in together], args.steps, device)
    if data is not None and data.cfg.workers > 0:
        together += loops
        timed += [measure([fn], args.steps, device)[0] for fn, _ in loops]
    rows = []
    for (_, row), (times, samples) in zip(together, timed):
        t = float(np.median(times))
        rate = samples / sum(times)
        rows.append({**row, "step_s": t, "samples_per_s": rate, "device": device.type})
    if data is not None:
        compute = {r["backbone"]: r["samples_per_s"] for r in rows if r["what"] == "preset compute step"}
        for r in rows:
            if r["what"] == "preset training loop":
                r["loop_over_compute"] = r["samples_per_s"] / compute[r["backbone"]]
        extra["loop_over_compute"] = next(r["loop_over_compute"] for r in rows if r["what"] == "preset training loop"
                                          and r["backbone"] == data.cfg.backbone)
        extra.update(dataset=args.dataset, instances=data.instances, train_scenes=data.train_scenes,
                     workers=data.cfg.workers, mix_images=data.cfg.mix_images)
    emit("DLTPose training throughput", ["what", "backbone", "crop", "decoder_width", "precision", "batch", "in_channels",
                                          "step_s", "samples_per_s", "loop_over_compute", "device"], rows, args.json,
         threads=torch.get_num_threads(), **extra)


if __name__ == "__main__":
    main()
