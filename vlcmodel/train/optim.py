"""AdamW parameter groups, the learning-rate schedule, and the optimizer state as tensors + JSON (no pickle)."""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor, nn

from vlcmodel.model.critic import VideoLanguageCritic
from vlcmodel.train.config import TrainConfig


def param_groups(critic: VideoLanguageCritic, cfg: TrainConfig) -> list[dict[str, Any]]:
    """Four groups: (pretrained backbone | new layers) x (weight decay | none for biases, norms, embeddings)."""
    pretrained = critic.pretrained_parameters()
    groups: dict[tuple[bool, bool], list[nn.Parameter]] = {}
    for name, p in critic.named_parameters():
        if not p.requires_grad:
            continue
        no_decay = p.ndim < 2 or "embedding" in name
        groups.setdefault((id(p) in pretrained, no_decay), []).append(p)
    out = []
    for (pre, no_decay), params in sorted(groups.items()):
        lr = cfg.lr * (cfg.clip_lr_mult if pre else 1.0)
        out.append({"params": params, "lr": lr, "base_lr": lr, "weight_decay": 0.0 if no_decay else cfg.weight_decay,
                    "name": f"{'pretrained' if pre else 'new'}/{'no_decay' if no_decay else 'decay'}"})
    return out


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Linear warm-up to 1, then cosine to 0 (a pure function of the step: nothing to pickle)."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, Tensor], dict[str, Any]]:
    sd = opt.state_dict()
    tensors: dict[str, Tensor] = {}
    scalars: dict[str, Any] = {}
    for pid, state in sd["state"].items():
        for k, v in state.items():
            if isinstance(v, Tensor):
                tensors[f"state.{pid}.{k}"] = v.detach().cpu().contiguous()
            else:
                scalars[f"{pid}.{k}"] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def load_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, Tensor], meta: dict[str, Any]) -> None:
    state: dict[int, dict[str, Any]] = {}
    for name, t in tensors.items():
        if name.startswith("state."):
            _, pid, k = name.split(".", 2)
            state.setdefault(int(pid), {})[k] = t
    for key, v in meta["scalars"].items():
        pid, k = key.split(".", 1)
        state.setdefault(int(pid), {})[k] = v
    groups = meta["param_groups"]
    for g in groups:
        if "betas" in g:
            g["betas"] = tuple(g["betas"])
    opt.load_state_dict({"state": state, "param_groups": groups})
