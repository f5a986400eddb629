"""Where this training process stands in a torchrun launch, and its share of the samples.

``torchrun --nproc-per-node N -m dltpose.train ...`` starts N processes with ``WORLD_SIZE``,
``RANK`` and ``LOCAL_RANK`` set; each one joins the process group (NCCL on GPUs, gloo on CPUs) and
trains on every N-th sample of the shared order. Run directly, the world is one process.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass

import torch

from dltpose.cli import choose_device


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
        return Dist(), choose_device(device_name)
    import torch.distributed as td
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = choose_device(device_name)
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
