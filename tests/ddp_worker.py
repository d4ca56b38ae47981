"""One rank of the gathered-negatives check (tests/test_ddp.py): DDP over gloo on the CPU, half the global batch.

Writes this rank's loss and the (DDP-averaged) gradients of every parameter for each ranking mode.
"""

from __future__ import annotations

import os
import sys

import torch
import torch.distributed as dist
from torch import nn


def global_batch() -> dict:
    """8 videos, 4 frames, 32 px: captions shared across the two halves, failures, padded frames."""
    g = torch.Generator().manual_seed(3)
    pixels = torch.randn(8, 4, 3, 32, 32, generator=g)
    mask = torch.ones(8, 4, dtype=torch.bool)
    mask[1, 3:] = False
    mask[6, 2:] = False
    captions = ["open the drawer", "push the block", None, "open the drawer",
                "push the block", "close the door", "open the drawer", None]
    success = torch.tensor([True, True, False, False, True, True, True, False])
    return {"pixels": pixels, "mask": mask, "caption": captions, "success": success}


def make_objective(ranking: str) -> nn.Module:
    from vlcmodel.model.checkpoint import build_critic
    from vlcmodel.train.objective import Objective

    critic = build_critic("tiny", image_size=32, seed=0, max_frames=4).train()
    return Objective(critic, "vlc", alpha=5.0, ranking=ranking)


def run_rank(rank: int, world: int, out: str) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), LOCAL_WORLD_SIZE=str(world))
    from vlcmodel.train.distributed import setup_distributed

    d = setup_distributed("cpu")
    batch = global_batch()
    half = slice(rank * 4, rank * 4 + 4)
    results = {}
    for ranking in ("absolute", "relative"):
        objective = make_objective(ranking)
        model = nn.parallel.DistributedDataParallel(objective)
        res = model(batch["pixels"][half], batch["mask"][half], batch["caption"][half], batch["success"][half])
        res["loss"].backward()
        results[ranking] = {"loss": res["loss"].detach(), "ce": res["ce"], "rank": res["rank"],
                            "grads": {n: p.grad.clone() for n, p in objective.named_parameters() if p.grad is not None}}
    torch.save(results, os.path.join(out, f"rank{rank}.pt"))
    d.barrier()
    d.shutdown()
    assert not dist.is_initialized()


if __name__ == "__main__":
    run_rank(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3])
