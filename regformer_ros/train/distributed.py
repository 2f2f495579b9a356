"""DistributedDataParallel plumbing: process group setup, reductions, gathering."""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, List, Sequence, Tuple

import torch
import torch.distributed as dist

from ..registration.registrar import resolve_device
from .config import TrainError

@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    local_world: int = 1
    initialised_here: bool = False

    @property
    def enabled(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed(device: str) -> Tuple[Dist, torch.device]:
    """Read torchrun's env vars; init the process group (nccl on CUDA, gloo on CPU)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist(), resolve_device(device)
    d = Dist(rank=int(os.environ.get("RANK", "0")), world=world,
              local_rank=int(os.environ.get("LOCAL_RANK", "0")),
              local_world=int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
    dev = resolve_device(device)
    if dev.type == "cuda":
        if torch.cuda.device_count() < d.local_world:
            raise TrainError(f"{d.local_world} processes on this node but only "
                             f"{torch.cuda.device_count()} CUDA devices")
        dev = torch.device("cuda", d.local_rank)
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
        d.initialised_here = True
    return d, dev


def all_reduce(d: Dist, values: Sequence[float], device: torch.device, mean: bool = False
                ) -> List[float]:
    """Element-wise max over ranks (or the mean with ``mean=True``); identity on one process."""
    if not d.enabled:
        return list(values)
    t = torch.tensor(list(values), dtype=torch.float64, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM if mean else dist.ReduceOp.MAX)
    return (t / d.world if mean else t).tolist()


def gather_objects(d: Dist, obj: Any) -> List[Any]:
    if not d.enabled:
        return [obj]
    out: List[Any] = [None] * d.world
    dist.all_gather_object(out, obj)
    return out
