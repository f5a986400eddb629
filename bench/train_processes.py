"""CPU training throughput: one process using every core against data-parallel processes.

    python -m bench.train_processes [--json] [--crop 64] [--batch 16] [--decoder-width 16] [--steps 8]
        [--procs 2]

Rows, side by side in one run (the machine is shared: compare ratios, not absolute figures):

* ``1 proc x N threads``: one optimisation step (forward, backward, Adam) of the per-dataset
  ResNet-18 network (6-channel xyz input, 2 objects) on a batch of ``--batch`` random crops, torch
  using all N cores;
* ``P procs x 1 thread, DDP``: P processes under ``torch.distributed`` (gloo on localhost), each
  with one thread and ``--batch / P`` samples, gradients all-reduced every step: what
  ``torchrun --nproc-per-node P -m dltpose.train --batch-size B/P`` does (the pipeline's
  ``train.nproc_per_node``). Same samples per step, so samples/s compare directly.

Times are the median step after two warm-up steps.
"""
from __future__ import annotations

import os
import tempfile
import time

import torch
import torch.multiprocessing as mp

from bench.report import emit, parser


def _net(width: int):
    from dltpose.learn.network import RadialNet
    torch.manual_seed(0)
    return RadialNet(4, "resnet18", n_objects=2, in_channels=6, decoder_width=width)


def _steps(net, opt, batch: int, crop: int, steps: int, sync=None) -> list[float]:
    x = torch.rand(batch, 6, crop, crop)
    oi = torch.arange(batch) % 2
    target = torch.rand(batch, 4, crop, crop)
    times = []
    for _ in range(steps + 2):
        if sync:
            sync()
        t0 = time.perf_counter()
        loss = (net(x, oi)["radial"] - target).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if sync:
            sync()
        times.append(time.perf_counter() - t0)
    rest = sorted(times[2:])
    return [rest[len(rest) // 2]]


def _ddp_worker(rank: int, world: int, init: str, batch: int, crop: int, width: int, steps: int, out) -> None:
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel as DDP
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    net = DDP(_net(width))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    t = _steps(net, opt, batch // world, crop, steps, sync=dist.barrier)
    if rank == 0:
        out.put(t[0])
    dist.destroy_process_group()


def main(argv=None) -> int:
    ap = parser(__doc__)
    ap.add_argument("--crop", type=int, default=64)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--decoder-width", type=int, default=16)
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--procs", type=int, default=2)
    a = ap.parse_args(argv)
    cores = os.cpu_count() or 1
    rows = []
    torch.set_num_threads(cores)
    net = _net(a.decoder_width)
    t1 = _steps(net, torch.optim.Adam(net.parameters(), lr=1e-3), a.batch, a.crop, a.steps)[0]
    rows.append({"setup": f"1 proc x {cores} threads", "s_per_step": round(t1, 3), "samples_s": round(a.batch / t1, 1),
                 "speedup": 1.0})
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    with tempfile.TemporaryDirectory() as tmp:
        init = f"file://{os.path.join(tmp, 'rendezvous')}"
        ps = [ctx.Process(target=_ddp_worker, args=(r, a.procs, init, a.batch, a.crop, a.decoder_width, a.steps, q))
              for r in range(a.procs)]
        for p in ps:
            p.start()
        tp = q.get()
        for p in ps:
            p.join()
    rows.append({"setup": f"{a.procs} procs x 1 thread, DDP", "s_per_step": round(tp, 3),
                 "samples_s": round(a.batch / tp, 1), "speedup": round(t1 / tp, 2)})
    emit(f"training step, ResNet-18 decoder width {a.decoder_width}, crop {a.crop}, {a.batch} samples per step in all",
         ["setup", "s_per_step", "samples_s", "speedup"], rows, a.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
