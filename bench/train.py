"""Training throughput of DLTPose's network: samples/s of one optimisation step (forward,
backward, Adam) per backbone and crop size, and of the data pipeline feeding it.

    python -m bench.train [--json] [--backbones resnet18,resnet34] [--crops 64,128] [--batch 8]
        [--decoder-widths default,16] [--steps 5] [--data DIR]

Steps run on random inputs of the network's shape (the compute alone); with ``--data DIR`` (a
folder written by ``datagen.render --out``, IC-BIN) the InstanceDataset's samples/s is measured
too (crop 128, augmentation on, image-grouped order as training uses it). Times are the median of
``--steps`` steps after one warm-up step; torch uses all cores.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from bench.report import emit, parser


def step_time(backbone: str, crop: int, batch: int, decoder_width: int | None, steps: int, device: str) -> float:
    from dltpose.learn.losses import total_loss
    from dltpose.learn.network import RadialNet
    torch.manual_seed(0)
    net = RadialNet(4, backbone, decoder_width=decoder_width).to(device)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    b = {"input": torch.rand(batch, 4, crop, crop, device=device),
         "radial": torch.rand(batch, 4, crop, crop, device=device),
         "nocs": torch.rand(batch, 3, crop, crop, device=device),
         "target_mask": (torch.rand(batch, 1, crop, crop, device=device) > 0.5).float()}
    w = torch.tensor([0.6, 0.2, 0.2], device=device)
    times = []
    for i in range(steps + 1):
        if device == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        loss, _ = total_loss(net(b["input"]), b, w)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if device == "cuda":
            torch.cuda.synchronize()
        if i:
            times.append(time.perf_counter() - t0)
    return float(np.median(times))


def data_rate(data: Path, n: int = 200) -> float:
    from dltpose.learn.augment import AugmentConfig
    from dltpose.learn.samples import ImageGroupedSampler, InstanceDataset
    ds = InstanceDataset(data / "icbin", "train_pbr", crop_size=128, augment=AugmentConfig(), seed=0)
    order = list(ImageGroupedSampler(ds, seed=0))[:n]
    t0 = time.perf_counter()
    for i in order:
        ds[i]
    return len(order) / (time.perf_counter() - t0)


def main() -> None:
    ap = parser(__doc__.split("\n\n")[0])
    ap.add_argument("--backbones", default="resnet18,resnet34")
    ap.add_argument("--crops", default="64,128")
    ap.add_argument("--decoder-widths", default="default,16")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--data", type=Path)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = ap.parse_args()
    rows = []
    for bb in args.backbones.split(","):
        for crop in (int(c) for c in args.crops.split(",")):
            for dw in args.decoder_widths.split(","):
                w = None if dw == "default" else int(dw)
                t = step_time(bb, crop, args.batch, w, args.steps, args.device)
                rows.append({"what": "train step", "backbone": bb, "crop": crop, "decoder_width": dw,
                             "batch": args.batch, "step_s": t, "samples_per_s": args.batch / t, "device": args.device})
    if args.data is not None:
        rows.append({"what": "InstanceDataset", "crop": 128, "samples_per_s": data_rate(args.data), "device": "cpu"})
    emit("DLTPose training throughput", ["what", "backbone", "crop", "decoder_width", "batch", "step_s",
                                          "samples_per_s", "device"], rows, args.json, threads=torch.get_num_threads())


if __name__ == "__main__":
    main()
