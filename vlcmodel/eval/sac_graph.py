"""The SAC update as CUDA graphs: about 200 kernel launches replayed by one `graph.replay()`.

Why: on a GPU the eager update of these small MLPs is launch-bound (each kernel is microseconds of work
behind tens of microseconds of Python and launch latency). A CUDA graph records the kernels of one update
once and replays them with one launch, never waiting for the host.

How (PyTorch's whole-network capture recipe): the batch is copied into static input tensors before each
replay; Adam runs with `capturable=True` (its step counts live on the device); the first updates run eager
on a side stream until every optimiser has its state (a graph must see the state tensors it will update);
then each kind of update — with or without the delayed actor/alpha steps, with or without the target update —
is captured the first time it is needed, each in its own memory pool, and replayed from then on. The
random draws of `Actor.sample` are graph-safe (PyTorch advances the generator's offset at every replay).

`capture=False` runs the same path (static inputs, per-kind stats, the same `update_step`) without CUDA:
the CPU tests check it equals the eager update bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

Kind = tuple[bool, bool]  # (actor step, target step)


class GraphedUpdate:
    """Replays `agent.update_step` as one CUDA graph per kind of update (see the module docstring)."""

    def __init__(self, agent: Any, *, capture: bool | None = None, warmup: int = 3) -> None:
        self.agent = agent
        self.capture = agent.device.type == "cuda" if capture is None else capture
        self.warmup = warmup
        self.static: tuple[torch.Tensor, ...] | None = None
        self.graphs: dict[Kind, tuple[Callable[[], None], dict[str, torch.Tensor]]] = {}
        self.calls = 0

    def _optimisers_ready(self) -> bool:
        agent = self.agent
        opts = [agent.q_opt, agent.actor_opt] + ([agent.alpha_opt] if agent.cfg.autotune else [])
        return all(len(opt.state) > 0 for opt in opts)

    def _eager(self, kind: Kind) -> None:
        """An ordinary update on the static inputs (on a side stream on CUDA, as capture warm-up needs)."""
        run = lambda: self.agent.update_step(*self.static, *kind, self.agent.last_stats)  # noqa: E731
        if not self.capture:
            run()
            return
        side = torch.cuda.Stream(device=self.agent.device)
        side.wait_stream(torch.cuda.current_stream(self.agent.device))
        with torch.cuda.stream(side):
            run()
        torch.cuda.current_stream(self.agent.device).wait_stream(side)

    def _record(self, kind: Kind) -> tuple[Callable[[], None], dict[str, torch.Tensor]]:
        """A replayable update of this kind and the (static) stats tensors it writes."""
        stats: dict[str, torch.Tensor] = {}
        if not self.capture:
            return (lambda: self.agent.update_step(*self.static, *kind, stats)), stats
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            self.agent.update_step(*self.static, *kind, stats)
        return graph.replay, stats

    def __call__(self, obs: torch.Tensor, act: torch.Tensor, rew: torch.Tensor, next_obs: torch.Tensor,
                 done: torch.Tensor, actor_step: bool, target_step: bool) -> None:
        inputs = (obs, act, rew, next_obs, done)
        if self.static is None:
            self.static = tuple(torch.empty_like(x) for x in inputs)
        for static, x in zip(self.static, inputs, strict=True):
            static.copy_(x, non_blocking=True)
        kind = (bool(actor_step), bool(target_step))
        if kind not in self.graphs and (self.calls < self.warmup or not self._optimisers_ready()):
            self._eager(kind)
        else:
            if kind not in self.graphs:
                self.graphs[kind] = self._record(kind)  # a capture runs nothing: the replay below does the update
            replay, stats = self.graphs[kind]
            replay()
            self.agent.last_stats.update(stats)
        self.calls += 1
