"""Device and (optional) distributed context: one process on CPU or one GPU, or several
processes under torchrun (WORLD_SIZE > 1: nccl on GPUs, gloo on CPU). Only rank 0 writes files."""

from __future__ import annotations

import os
import random
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as tdist


@dataclass
class Context:
    rank: int
    world: int
    local_rank: int
    device: torch.device

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world > 1

    def log(self, *args, **kwargs) -> None:
        if self.main:
            print(*args, **kwargs, flush=True)

    def barrier(self) -> None:
        if self.distributed:
            tdist.barrier()

    def broadcast(self, obj):
        """rank 0's `obj` on every rank."""
        if not self.distributed:
            return obj
        box = [obj]
        tdist.broadcast_object_list(box, src=0)
        return box[0]

    def sync_buffers(self, model: torch.nn.Module) -> None:
        """rank 0's buffers (BatchNorm running statistics) on every rank, so that every rank
        evaluates, keeps and exports the same model."""
        if self.distributed:
            for b in model.buffers():
                tdist.broadcast(b, src=0)

    def gather_rows(self, t: torch.Tensor, n_total: int) -> torch.Tensor:
        """Concatenates equal-sized per-rank chunks [k, ...] in rank order and keeps n_total rows."""
        if not self.distributed:
            return t[:n_total]
        parts = [torch.empty_like(t) for _ in range(self.world)]
        tdist.all_gather(parts, t.contiguous())
        return torch.cat(parts)[:n_total]

    def close(self) -> None:
        if self.distributed and tdist.is_initialized():
            tdist.destroy_process_group()


def setup(device: str = "auto", threads: int | None = None) -> Context:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(world)))
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise RuntimeError("--device cuda, but torch sees no CUDA device")
        dev = torch.device("cuda", local_rank if world > 1 else (torch.device(device).index or 0))
        torch.cuda.set_device(dev)
    else:
        dev = torch.device("cpu")
    n = threads or max(1, (os.cpu_count() or 1) // max(1, local_world))
    torch.set_num_threads(n)
    if world > 1 and not tdist.is_initialized():
        tdist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
    return Context(rank, world, local_rank, dev)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    if torch.cuda.is_available():
        torch.cuda.manual_seed_all(seed)
