"""--precision fp32|bf16|auto: which autocast the critic's forward passes run under (train, score, eval).

bf16 autocasts the encoders and the temporal blocks; the critic keeps `final_norm` and the score head in
fp32 either way (`VideoLanguageCritic._head`). "auto" is bf16 on CUDA and fp32 on the CPU, where bf16
matrix work is slow on most processors.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext

import torch

from vlcdata.core.errors import UserError

PRECISIONS = ("auto", "fp32", "bf16")


def resolve_precision(name: str | None, device: torch.device) -> str:
    """'auto' -> 'bf16' on CUDA, else 'fp32'; anything else is checked and returned."""
    name = (name or "auto").strip().lower()
    if name not in PRECISIONS:
        raise UserError(f"unknown --precision {name!r}; choose {', '.join(PRECISIONS)}")
    if name == "auto":
        return "bf16" if device.type == "cuda" else "fp32"
    return name


def autocast_for(precision: str, device: torch.device) -> Callable[[], AbstractContextManager]:
    """A factory of the context that the forward passes run under (a fresh one per use)."""
    if precision == "bf16":
        return lambda: torch.autocast(device.type, dtype=torch.bfloat16)
    return nullcontext
