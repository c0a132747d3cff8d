"""Data parallelism under ``torchrun`` (gloo on CPU, nccl on GPU) with the same entry point.

A window runs several forward/backward passes (one per TBPTT segment) with a state that
crosses them, and a segment may leave some parameters unused (W0 gets its gradient only
in the first segment). Instead of DDP's per-backward bucket hooks, the gradients a rank
accumulated over the whole window are summed across ranks once, in one flat all-reduce,
right before clipping and the optimizer step: the same synchronization DDP performs under
``no_sync()`` + a final synced backward, without depending on which parameters the last
segment touched. Parameters are broadcast from rank 0 at start, so every rank steps the
same model.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def resolve_device(name: str) -> torch.device:
    """``auto`` → cuda when available, else cpu; otherwise the named device."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} requested but CUDA is not available")
    return dev


def init_distributed(device: str = "auto") -> DistInfo:
    """Join the torchrun process group if ``WORLD_SIZE`` > 1 (env:// rendezvous)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    dev = resolve_device(device)
    if world <= 1:
        return DistInfo(device=dev)
    rank = int(os.environ["RANK"])
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if dev.type == "cuda":
        dev = torch.device("cuda", local_rank)
        torch.cuda.set_device(dev)
        backend = "nccl"
    else:
        backend = "gloo"
    if not dist.is_initialized():
        dist.init_process_group(backend=backend)
    return DistInfo(rank=rank, world_size=world, local_rank=local_rank, device=dev)


def shutdown(info: DistInfo) -> None:
    if info.enabled and dist.is_initialized():
        dist.destroy_process_group()


def broadcast_module(module: torch.nn.Module, info: DistInfo) -> None:
    """Copy rank 0's parameters and buffers to every rank."""
    if not info.enabled:
        return
    with torch.no_grad():
        for t in list(module.parameters()) + list(module.buffers()):
            dist.broadcast(t.data, src=0)


def all_reduce_sum(values: torch.Tensor, info: DistInfo) -> torch.Tensor:
    """Sum a tensor over ranks (identity in one process)."""
    if info.enabled:
        values = values.to(info.device)
        dist.all_reduce(values, op=dist.ReduceOp.SUM)
    return values


def all_reduce_grads(module: torch.nn.Module, info: DistInfo) -> None:
    """Sum every parameter's ``.grad`` over ranks.

    A parameter that no rank gave a gradient keeps ``grad = None`` (so AdamW skips it, as
    in one process); one that only some ranks touched counts as zero on the others.
    """
    if not info.enabled:
        return
    params = [p for p in module.parameters() if p.requires_grad]
    has = torch.tensor(
        [p.grad is not None for p in params], dtype=torch.float32, device=info.device
    )
    flat = torch.cat(
        [
            (p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1).to(torch.float32)
            for p in params
        ]
    )
    dist.all_reduce(has, op=dist.ReduceOp.SUM)
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    offset = 0
    for p, h in zip(params, has.tolist()):
        n = p.numel()
        g = flat[offset : offset + n].view_as(p).to(p.dtype)
        offset += n
        if h == 0:
            p.grad = None
        elif p.grad is None:
            p.grad = g.clone()
        else:
            p.grad.copy_(g)
