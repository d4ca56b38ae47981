"""Where and how the critic computes: --device auto|cpu|cuda[:N] (`resolve_device`, for every command), and
--precision fp32|bf16|auto: which autocast the critic's forward passes run under (train, score, eval).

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


def resolve_device(name: str | None) -> torch.device:
    """--device auto|cpu|cuda|cuda:N for one process -> a torch.device (a clear error where CUDA is missing)."""
    name = (name or "auto").strip()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise UserError(f"--device {name}: no CUDA device here (use --device cpu)")
        dev = torch.device(name)
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise UserError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s) visible")
        return dev
    if name == "cpu":
        return torch.device("cpu")
    raise UserError(f"unknown --device {name!r}; choose auto, cpu, cuda or cuda:N")
