"""Soft Actor-Critic on Meta-World state observations, adapted from CleanRL's `sac_continuous_action.py`.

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
  read on the host only every `log_every` steps (`vlcmodel.eval.sac_metrics`): no host syncs in the update;
- `update_mode`: "eager" (CPU and GPU), "compile" (`torch.compile` of the two losses) or "graph" (GPU: the
  whole update replayed as a CUDA graph with capturable Adam, `vlcmodel.eval.sac_graph`).

Settings (and their defaults) are declared once, in `vlcmodel.eval.sac_config`.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from vlcdata.core.fsutil import atomic_write_json, staged_dir
from vlcmodel.eval.sac_config import UPDATE_MODES, SACConfig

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
            from vlcmodel.eval.sac_graph import GraphedUpdate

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


class ReplayBuffer:
    """Transitions as rows of one preallocated tensor: [obs | action | reward | next_obs | done].

    `add_batch` builds a step's rows (one per env) on the host and copies them in as one block: straight into
    the storage on the CPU; on a GPU from a pinned staging tensor with a non-blocking copy, which the CUDA
    stream orders before the next `sample` (no host sync; the caching host allocator keeps the staging
    memory until the copy is done).
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, device: torch.device | str = "cpu",
                 initial: int = 65_536) -> None:
        self.capacity, self.obs_dim, self.act_dim = capacity, obs_dim, act_dim
        self.width = 2 * obs_dim + act_dim + 2
        self.data = torch.zeros(min(capacity, initial), self.width, dtype=torch.float32, device=device)
        self.pos = 0
        self.size = 0

    def _reserve(self, rows: int) -> None:
        """Storage grows by doubling up to `capacity` (small runs never allocate the full million rows)."""
        if rows > len(self.data):
            grown = torch.zeros(min(self.capacity, max(rows, 2 * len(self.data))), self.width,
                                dtype=self.data.dtype, device=self.data.device)
            grown[: self.size] = self.data[: self.size]
            self.data = grown

    def add(self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray, done: bool) -> None:
        """One transition."""
        self.add_batch(np.asarray(obs)[None], np.asarray(action)[None], np.array([reward], dtype=np.float64),
                       np.asarray(next_obs)[None], np.array([done]))

    def add_batch(self, obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray, next_obs: np.ndarray,
                  dones: np.ndarray) -> None:
        """K transitions (rows in this order): obs [K, O], actions [K, A], rewards [K], next_obs [K, O], dones [K]."""
        k = len(obs)
        if k > self.capacity:
            raise ValueError(f"{k} transitions > buffer capacity {self.capacity}")
        on_gpu = self.data.device.type == "cuda"
        staged = torch.empty(k, self.width, dtype=torch.float32, pin_memory=on_gpu)
        rows = staged.numpy()  # numpy casts float64 -> float32 like a scalar assignment (round to nearest)
        o, a = self.obs_dim, self.act_dim
        rows[:, :o] = obs
        rows[:, o:o + a] = actions
        rows[:, o + a] = rewards
        rows[:, o + a + 1:2 * o + a + 1] = next_obs
        rows[:, -1] = dones
        self._reserve(min(self.pos + k, self.capacity))
        first = min(k, self.capacity - self.pos)  # rows before the ring wraps around
        self.data[self.pos:self.pos + first].copy_(staged[:first], non_blocking=on_gpu)
        if first < k:
            self.data[: k - first].copy_(staged[first:], non_blocking=on_gpu)
        self.pos = (self.pos + k) % self.capacity
        self.size = min(self.size + k, self.capacity)

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> tuple[torch.Tensor, ...]:
        idx = torch.randint(0, self.size, (batch_size,), device=self.data.device, generator=generator)
        rows = self.data[idx]
        o, a = self.obs_dim, self.act_dim
        return (rows[:, :o], rows[:, o:o + a], rows[:, o + a], rows[:, o + a + 1:2 * o + a + 1], rows[:, -1])

    def save(self, path: Path) -> None:
        np.save(path, self.data[: self.size].cpu().numpy(), allow_pickle=False)

    def load(self, path: Path, pos: int) -> None:
        arr = np.load(path, allow_pickle=False)
        self._reserve(len(arr))
        self.data[: len(arr)] = torch.from_numpy(arr).to(self.data.device)
        self.size = len(arr)
        self.pos = pos


@dataclass
class RunState:
    """Everything besides tensors that a resumed run needs (JSON)."""

    step: int = 0
    episodes: int = 0
    evaluations: list[dict[str, Any]] = field(default_factory=list)
    np_rng: dict[str, Any] = field(default_factory=dict)
    normalizer: dict[str, Any] | None = None  # per-env lists (a single-env run of before: floats)
    buffer_pos: int = 0


def save_checkpoint(ckpt_dir: Path, agent: SACAgent, buffer: ReplayBuffer, state: RunState,
                    config: dict[str, Any]) -> None:
    """Write agent.safetensors + buffer.npy + state.json into a fresh dir, then swap it in (no torn state)."""
    from safetensors.torch import save_file

    tensors = agent.state_tensors()
    tensors["torch_rng"] = torch.get_rng_state()
    if torch.cuda.is_available():
        tensors["cuda_rng"] = torch.cuda.get_rng_state()
    with staged_dir(ckpt_dir) as tmp:
        save_file(tensors, str(tmp / "agent.safetensors"))
        buffer.save(tmp / "buffer.npy")
        atomic_write_json(tmp / "state.json", {"config": config, **asdict(state)})


def load_checkpoint(ckpt_dir: Path, agent: SACAgent, buffer: ReplayBuffer) -> tuple[RunState, dict[str, Any]]:
    from safetensors.torch import load_file

    raw = json.loads((ckpt_dir / "state.json").read_text())
    config = raw.pop("config")
    state = RunState(**raw)
    tensors = load_file(str(ckpt_dir / "agent.safetensors"))
    torch.set_rng_state(tensors.pop("torch_rng"))
    cuda_rng = tensors.pop("cuda_rng", None)
    if cuda_rng is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state(cuda_rng)
    agent.load_state_tensors({k: v.to(agent.device) for k, v in tensors.items()})
    buffer.load(ckpt_dir / "buffer.npy", state.buffer_pos)
    return state, config
