"""The SAC agent (networks, optimisers, the update), adapted from CleanRL's `sac_continuous_action.py`.

As in the paper (Appendix "Policy training"): actor and critics with 3 hidden layers of 400 units, Adam,
CleanRL's defaults otherwise (gamma 0.99, tau 0.005, batch 256, 5000 random steps, policy lr 3e-4, Q lr 1e-3,
automatic entropy tuning, delayed actor updates every 2 steps with 2 updates each).

Differences from CleanRL that change speed, not the algorithm:
- the two Q networks are one batched ensemble (one bmm per layer instead of two matmuls);
- the actor loss reads the Q networks through detached weights, so its backward computes no Q weight grads;
- the entropy coefficient stays a tensor (no `.item()` host syncs in the update) and the alpha loss reuses
  the actor step's log-probabilities; targets are updated with one fused `lerp_` over all tensors;
- the replay buffer is one preallocated tensor on the training device, sampled with `torch.randint`; the
  transitions of a step (one per env) are staged on the host and copied in as one block (non-blocking,
  from pinned memory, on a GPU);
- what the run logs (losses, Q values, alpha) is kept as device tensors after each update (`last_stats`), and
  read on the host only every `log_every` steps (`vlcmodel.eval.sac.run`): no host syncs in the update;
- `update_mode`: "eager" (CPU and GPU), "compile" (`torch.compile` of the two losses) or "graph" (GPU: the
  whole update replayed as a CUDA graph with capturable Adam, `GraphedUpdate` at the end of this module).

Settings (and their defaults) are declared once, in `vlcmodel.eval.sac.config`; the run that drives the agent
(replay buffer, envs, evaluation, checkpoints) is `vlcmodel.eval.sac.run`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from vlcmodel.eval.sac.config import UPDATE_MODES, SACConfig

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def _linear_init(fan_in: int, *shape: int) -> torch.Tensor:
    bound = 1.0 / math.sqrt(fan_in)  # nn.Linear's default init (kaiming_uniform with a=sqrt(5))
    return torch.empty(*shape).uniform_(-bound, bound)


class QEnsemble(nn.Module):
    """E independent Q(s, a) MLPs evaluated together with batched matmuls."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, layers: int, members: int = 2) -> None:
        super().__init__()
        dims = [obs_dim + act_dim] + [hidden] * layers + [1]
        self.weights = nn.ParameterList(
            [nn.Parameter(_linear_init(i, members, i, o)) for i, o in zip(dims[:-1], dims[1:], strict=True)])
        self.biases = nn.ParameterList(
            [nn.Parameter(_linear_init(i, members, 1, o)) for i, o in zip(dims[:-1], dims[1:], strict=True)])
        self.members = members

    def forward(self, obs: torch.Tensor, act: torch.Tensor, detach: bool = False) -> torch.Tensor:
        """[B, obs], [B, act] -> [E, B]. `detach` reads the weights without recording grads for them."""
        x = torch.cat([obs, act], dim=-1).unsqueeze(0).expand(self.members, -1, -1)
        n = len(self.weights)
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if detach:
                w, b = w.detach(), b.detach()
            x = torch.baddbmm(b, x, w)
            if i < n - 1:
                x = F.relu(x)
        return x.squeeze(-1)


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy (CleanRL's parameterisation of log std)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, layers: int,
                 low: np.ndarray, high: np.ndarray) -> None:
        super().__init__()
        mods: list[nn.Module] = []
        d = obs_dim
        for _ in range(layers):
            mods += [nn.Linear(d, hidden), nn.ReLU()]
            d = hidden
        self.trunk = nn.Sequential(*mods)
        self.fc_mean = nn.Linear(hidden, act_dim)
        self.fc_logstd = nn.Linear(hidden, act_dim)
        self.register_buffer("action_scale", torch.tensor((high - low) / 2.0, dtype=torch.float32))
        self.register_buffer("action_bias", torch.tensor((high + low) / 2.0, dtype=torch.float32))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.trunk(obs)
        log_std = torch.tanh(self.fc_logstd(h))
        return self.fc_mean(h), LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        mean, log_std = self(obs)
        std = log_std.exp()
        x = mean + std * torch.randn_like(mean)
        y = torch.tanh(x)
        action = y * self.action_scale + self.action_bias
        log_prob = -0.5 * ((x - mean) / std).pow(2) - log_std - 0.5 * math.log(2 * math.pi)
        log_prob = log_prob - torch.log(self.action_scale * (1 - y.pow(2)) + 1e-6)
        return action, log_prob.sum(-1), torch.tanh(mean) * self.action_scale + self.action_bias

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic (mean) action, `sample`'s third output, without drawing noise."""
        mean, _ = self(obs)
        return torch.tanh(mean) * self.action_scale + self.action_bias


def _adam(params: Any, lr: float, capturable: bool = False) -> torch.optim.Adam:
    """Adam with the fused kernel (one kernel for all tensors) where this torch has it for the device;
    `capturable` keeps its step counts on the device so a CUDA graph can replay `step()`."""
    params = list(params)
    extra = {"capturable": True} if capturable else {}
    try:
        return torch.optim.Adam(params, lr=lr, fused=True, **extra)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(params, lr=lr, **extra)


class SACAgent:
    """Networks, optimisers and the update step; `state_tensors`/`load_state_tensors` for safetensors."""

    def __init__(self, obs_dim: int, act_dim: int, low: np.ndarray, high: np.ndarray, cfg: SACConfig,
                 device: torch.device | str = "cpu") -> None:
        if cfg.update_mode not in UPDATE_MODES:
            raise ValueError(f"update_mode {cfg.update_mode!r}: choose one of {', '.join(UPDATE_MODES)}")
        self.cfg = cfg
        self.device = torch.device(device)
        graph = cfg.update_mode == "graph"
        if graph and self.device.type != "cuda":
            raise ValueError("update_mode 'graph' needs a CUDA device (CUDA graphs); use eager on the CPU")
        self.actor = Actor(obs_dim, act_dim, cfg.hidden, cfg.layers, low, high).to(self.device)
        self.qf = QEnsemble(obs_dim, act_dim, cfg.hidden, cfg.layers).to(self.device)
        self.qf_target = QEnsemble(obs_dim, act_dim, cfg.hidden, cfg.layers).to(self.device)
        self.qf_target.load_state_dict(self.qf.state_dict())
        self.qf_target.requires_grad_(False)
        self.q_opt = _adam(self.qf.parameters(), cfg.q_lr, graph)
        self.actor_opt = _adam(self.actor.parameters(), cfg.policy_lr, graph)
        self.target_entropy = -float(act_dim)
        self.log_alpha = torch.zeros(1, device=self.device, requires_grad=cfg.autotune)
        if not cfg.autotune:
            self.log_alpha.data.fill_(math.log(cfg.alpha))
        self.alpha_opt = _adam([self.log_alpha], cfg.q_lr, graph)
        self._q_params = list(self.qf.parameters())
        self._target_params = list(self.qf_target.parameters())
        self.last_stats: dict[str, torch.Tensor] = {}  # device tensors of the latest update, read when logging
        self._q_loss_fn = self._q_loss
        self._actor_loss_fn = self._actor_loss
        if cfg.update_mode == "compile":
            self._q_loss_fn = torch.compile(self._q_loss)
            self._actor_loss_fn = torch.compile(self._actor_loss)
        self._graphed: Any = None
        self._reset_graphs()

    def _reset_graphs(self) -> None:
        """(Re)build the CUDA-graph runner: graphs hold the addresses of the optimiser state they captured."""
        if self.cfg.update_mode == "graph":
            self._graphed = GraphedUpdate(self)

    # -- losses (pure tensor code, optionally compiled) --
    def _q_loss(self, obs: torch.Tensor, act: torch.Tensor, rew: torch.Tensor, next_obs: torch.Tensor,
                done: torch.Tensor, alpha: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The summed TD loss of the ensemble, and each member's mean Q value [E] (for the log)."""
        with torch.no_grad():
            next_a, next_logp, _ = self.actor.sample(next_obs)
            q_next = self.qf_target(next_obs, next_a).min(0).values - alpha * next_logp
            target = rew + (1.0 - done) * self.cfg.gamma * q_next
        q = self.qf(obs, act)
        return (q - target.unsqueeze(0)).pow(2).mean(1).sum(), q.detach().mean(1)

    def _actor_loss(self, obs: torch.Tensor, alpha: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pi, logp, _ = self.actor.sample(obs)
        q_pi = self.qf(obs, pi, detach=True).min(0).values
        return (alpha * logp - q_pi).mean(), logp.detach()

    def update(self, obs: torch.Tensor, act: torch.Tensor, rew: torch.Tensor, next_obs: torch.Tensor,
               done: torch.Tensor, global_step: int) -> None:
        """One CleanRL training iteration at `global_step` (Q step; delayed actor/alpha steps; target update)."""
        actor_step = global_step % self.cfg.policy_frequency == 0
        target_step = global_step % self.cfg.target_network_frequency == 0
        if self._graphed is not None:
            self._graphed(obs, act, rew, next_obs, done, actor_step, target_step)
        else:
            self.update_step(obs, act, rew, next_obs, done, actor_step, target_step, self.last_stats)

    def update_step(self, obs: torch.Tensor, act: torch.Tensor, rew: torch.Tensor, next_obs: torch.Tensor,
                    done: torch.Tensor, actor_step: bool, target_step: bool, stats: dict[str, torch.Tensor]) -> None:
        """The tensor work of one update (what a CUDA graph captures): no host syncs, stats into `stats`."""
        cfg = self.cfg
        alpha = self.log_alpha.detach().exp()
        q_loss, stats["q_values"] = self._q_loss_fn(obs, act, rew, next_obs, done, alpha)
        self.q_opt.zero_grad(set_to_none=True)
        q_loss.backward()
        self.q_opt.step()
        stats["q_loss"] = q_loss.detach()
        if actor_step:
            for _ in range(cfg.policy_frequency):
                actor_loss, logp = self._actor_loss_fn(obs, alpha)
                self.actor_opt.zero_grad(set_to_none=True)
                actor_loss.backward()
                self.actor_opt.step()
                stats["actor_loss"] = actor_loss.detach()
                if cfg.autotune:
                    alpha_loss = (-self.log_alpha.exp() * (logp + self.target_entropy)).mean()
                    self.alpha_opt.zero_grad(set_to_none=True)
                    alpha_loss.backward()
                    self.alpha_opt.step()
                    alpha = self.log_alpha.detach().exp()
                    stats["alpha_loss"] = alpha_loss.detach()
        stats["alpha"] = alpha
        if target_step:
            with torch.no_grad():
                torch._foreach_lerp_(self._target_params, self._q_params, cfg.tau)

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        x = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        single = x.ndim == 1
        x = x[None] if single else x
        if deterministic:  # the mean action draws no noise: an evaluation leaves the training RNG where it was,
            out = self.actor.mode(x)  # so a run cut where it evaluated resumes exactly as it would have gone on
        else:
            out = self.actor.sample(x)[0]
        out = out.cpu().numpy()
        return out[0] if single else out

    # -- checkpointing: flat tensor dicts (safetensors) --
    def state_tensors(self) -> dict[str, torch.Tensor]:
        out: dict[str, torch.Tensor] = {}
        for name, mod in (("actor", self.actor), ("qf", self.qf), ("qf_target", self.qf_target)):
            for k, v in mod.state_dict().items():
                out[f"{name}.{k}"] = v.detach().cpu().contiguous()
        out["log_alpha"] = self.log_alpha.detach().cpu().clone()
        for name, opt in (("q_opt", self.q_opt), ("actor_opt", self.actor_opt), ("alpha_opt", self.alpha_opt)):
            for idx, st in opt.state_dict()["state"].items():
                for k, v in st.items():
                    out[f"{name}.{idx}.{k}"] = torch.as_tensor(v).detach().cpu().clone().reshape(-1) \
                        if k == "step" else v.detach().cpu().contiguous()
        return out

    def load_state_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        for name, mod in (("actor", self.actor), ("qf", self.qf), ("qf_target", self.qf_target)):
            prefix = f"{name}."
            mod.load_state_dict({k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)})
        self.log_alpha.data.copy_(tensors["log_alpha"].to(self.device))
        for name, opt in (("q_opt", self.q_opt), ("actor_opt", self.actor_opt), ("alpha_opt", self.alpha_opt)):
            sd = opt.state_dict()
            state: dict[int, dict[str, torch.Tensor]] = {}
            for key, v in tensors.items():
                if key.startswith(f"{name}."):
                    _, idx, k = key.split(".", 2)
                    state.setdefault(int(idx), {})[k] = v.reshape(()) if k == "step" else v
            sd["state"] = state
            opt.load_state_dict(sd)
        self._reset_graphs()  # the optimisers' state tensors are new: graphs must be captured again


# -- the update as CUDA graphs --
# The SAC update as CUDA graphs: about 200 kernel launches replayed by one `graph.replay()`.
#
# Why: on a GPU the eager update of these small MLPs is launch-bound (each kernel is microseconds of work
# behind tens of microseconds of Python and launch latency). A CUDA graph records the kernels of one update
# once and replays them with one launch, never waiting for the host.
#
# How (PyTorch's whole-network capture recipe): the batch is copied into static input tensors before each
# replay; Adam runs with `capturable=True` (its step counts live on the device); the first updates run eager
# on a side stream until every optimiser has its state (a graph must see the state tensors it will update);
# then each kind of update — with or without the delayed actor/alpha steps, with or without the target update —
# is captured the first time it is needed, each in its own memory pool, and replayed from then on. The
# random draws of `Actor.sample` are graph-safe (PyTorch advances the generator's offset at every replay).
#
# `capture=False` runs the same path (static inputs, per-kind stats, the same `update_step`) without CUDA:
# the CPU tests check it equals the eager update bit for bit.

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
