"""One process or torchrun/DDP: rank, world and device, collectives that carry gradients, and the replica check.

Devices. `--device auto` takes CUDA where there is one, else the CPU; `--device cpu` stays on the CPU (gloo)
even on a GPU machine; `--device cuda` insists on CUDA. Under torchrun every process of a node takes the GPU
`cuda:LOCAL_RANK`, so a node needs at least as many visible GPUs as processes: anything else stops with one
line that says so, instead of a CUDA error at `set_device`.

Timeouts. Every collective is bounded by `COLLECTIVE_TIMEOUT` (set at `init_process_group`). The longest
wait in training is for rank 0 while it writes a checkpoint or `best/` and finishes validation's metrics
(the validation videos themselves are encoded on every rank, `vlcmodel.train.validation`); both take seconds.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor, nn

from vlcdata.core.errors import UserError
from vlcmodel.model.device import resolve_device

COLLECTIVE_TIMEOUT = timedelta(minutes=30)
DEVICES = ("auto", "cpu", "cuda")


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    owns_group: bool = False  # this process group was started here (and is ended by `shutdown`)

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world > 1:
            dist.barrier()

    def shutdown(self) -> None:
        """End the process group this process started (torchrun's processes then exit cleanly)."""
        if self.owns_group and dist.is_initialized():
            dist.destroy_process_group()


def setup_distributed(device: str | None = "auto") -> Dist:
    """torchrun sets WORLD_SIZE/RANK/LOCAL_RANK: nccl on GPU, gloo on CPU; else one process."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist(device=resolve_device(device))
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    name = (device or "auto").strip()
    use_cuda = name.startswith("cuda") or (name == "auto" and torch.cuda.is_available())
    if name not in ("auto", "cpu") and not name.startswith("cuda"):
        raise UserError(f"unknown --device {name!r}; choose auto, cpu or cuda")
    if use_cuda:
        visible = torch.cuda.device_count() if torch.cuda.is_available() else 0
        local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(local + 1)))
        if visible < local_world:
            raise UserError(f"{local_world} processes on this node but {visible} visible CUDA device(s): start "
                            f"torchrun with --nproc-per-node {visible} or less, or train on the CPU with "
                            "--device cpu")
        torch.cuda.set_device(local)
    owns = not dist.is_initialized()
    if owns:
        dist.init_process_group("nccl" if use_cuda else "gloo", timeout=COLLECTIVE_TIMEOUT)
    return Dist(rank, world, local, torch.device(f"cuda:{local}" if use_cuda else "cpu"), owns)


class _GatherWithGrad(torch.autograd.Function):
    """all_gather along dim 0 whose backward sums every rank's gradient and returns this rank's slice.

    Every rank computes the same global loss from the gathered tensor, and DDP averages the parameter
    gradients over ranks; the sum here times that average is exactly the one-process gradient.
    (An all_reduce, not a reduce_scatter: gloo has none.)
    """

    @staticmethod
    def forward(ctx: Any, local: Tensor) -> Tensor:
        world, rank = dist.get_world_size(), dist.get_rank()
        parts = [torch.empty_like(local) for _ in range(world)]
        dist.all_gather(parts, local.contiguous())
        ctx.rank, ctx.size = rank, local.shape[0]
        return torch.cat(parts, 0)

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> Tensor:
        grad = grad.contiguous().clone()
        dist.all_reduce(grad)
        return grad[ctx.rank * ctx.size:(ctx.rank + 1) * ctx.size]


def gather_with_grad(local: Tensor) -> Tensor:
    """Concatenate every rank's `local` (same shape on every rank) along dim 0, differentiably."""
    if not dist.is_initialized() or dist.get_world_size() == 1:
        return local
    return _GatherWithGrad.apply(local)


def gather_objects(obj: Any, world: int) -> list[Any]:
    """Every rank's `obj`, in rank order (one process: [obj])."""
    if world <= 1:
        return [obj]
    out: list[Any] = [None] * world
    dist.all_gather_object(out, obj)
    return out


def replica_difference(critic: nn.Module) -> float:
    """Largest |parameter difference| between any rank and rank 0 (0.0 when DDP kept replicas in sync)."""
    worst = torch.zeros((), device=critic.logit_scale.device)
    for p in critic.parameters():
        ref = p.detach().clone()
        dist.broadcast(ref, 0)
        worst = torch.maximum(worst, (p.detach() - ref).abs().max())
    dist.all_reduce(worst, op=dist.ReduceOp.MAX)
    return float(worst)
