"""One SAC run on a Meta-World task: environment interaction, periodic evaluation, checkpoint/resume.

CleanRL-shaped: each iteration steps the N training envs once (`vlcmodel.eval.sac.envs`; N = 1 is the
single-env loop, bit for bit), adds their N transitions to the replay buffer, then runs the updates owed
(`updates_per_step` per transition once past `learning_starts`), each on a fresh replay batch.

Layout of OUT (one task; several rewards and seeds side by side, so the summary can compare them):
  OUT/{reward}/seed{k}/curve.json        evaluations so far: [{step, success_rate, episodes}], + config
  OUT/{reward}/seed{k}/checkpoint/       agent.safetensors, buffer.npy, state.json (resume point)
  OUT/{reward}/seed{k}/metrics.jsonl     losses, Q values, alpha, steps/s every `log_every` steps
  OUT/{reward}/seed{k}/done.json         written last, when the run reached its step count

The pieces, top to bottom: the replay buffer, the checkpoint, the metrics log, the evaluator, the loop.
The agent is `vlcmodel.eval.sac.agent`, the training envs and their reward `vlcmodel.eval.sac.envs`.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vlcdata.core.errors import UserError
from vlcdata.core.fsutil import atomic_write_json, atomic_write_text, staged_dir
from vlcmodel.eval.envs import SceneEnv
from vlcmodel.eval.sac.agent import SACAgent
from vlcmodel.eval.sac.config import REWARDS, RunConfig, SACConfig, check_run
from vlcmodel.eval.sac.envs import TrainEnvs

__all__ = ["REWARDS", "Evaluator", "RunConfig", "SACConfig", "TrainEnvs", "run_dir", "train_run", "updates_due"]

METRICS_FILE = "metrics.jsonl"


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


# -- OUT/{reward}/seed{k}/metrics.jsonl --
# `OUT/{reward}/seed{k}/metrics.jsonl`: SAC losses, Q values, alpha and steps/s as the run goes.
#
# One JSON line every `log_every` environment steps once updates have started (CleanRL logs the same
# quantities every 100 steps). The values are read from the agent's device tensors of the latest update
# (`SACAgent.last_stats`) only here, so the update itself never waits for the host. A resumed run first
# drops the lines after its checkpoint, so the file reads like one uninterrupted run (steps/s aside).


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """The rows of a metrics file; a torn last line (a run killed mid-write) is left out."""
    if not Path(path).is_file():
        return []
    rows = []
    for line in Path(path).read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return rows


class MetricsLog:
    """Appends one row per `write`; opened at `start_step`, it keeps only the rows up to that step."""

    def __init__(self, path: Path, start_step: int) -> None:
        self.path = Path(path)
        kept = [r for r in read_metrics(self.path) if r["step"] <= start_step]
        atomic_write_text(self.path, "".join(json.dumps(r) + "\n" for r in kept))
        self._last_step, self._last_time = start_step, time.perf_counter()

    def write(self, step: int, stats: dict[str, Any], **extra: Any) -> dict[str, Any]:
        """Log the agent's latest update stats (tensors: one host sync here) at environment step `step`."""
        import torch

        now = time.perf_counter()
        names = sorted(stats)
        parts = [stats[n].detach().float().reshape(-1) for n in names]
        values = torch.cat(parts).cpu().tolist() if parts else []  # the one transfer to the host
        row: dict[str, Any] = {"step": step}
        for name, part in zip(names, parts, strict=True):
            row[name], values = (values[0] if part.numel() == 1 else values[:part.numel()]), values[part.numel():]
        row.update(extra)
        row["steps_per_s"] = round((step - self._last_step) / max(now - self._last_time, 1e-9), 2)
        self._last_step, self._last_time = step, now
        with open(self.path, "a") as fh:
            fh.write(json.dumps(row) + "\n")
        return row


class Evaluator:
    """Deterministic policy on a fixed list of scene initialisations; envs stepped in lockstep (one batched
    actor call per step). No rendering: success comes from the simulator."""

    def __init__(self, cfg: RunConfig, parallel: int = 10) -> None:
        self.cfg = cfg
        self.parallel = max(1, min(parallel, cfg.eval_episodes))
        self.envs = [SceneEnv(cfg.task, cfg.seed) for _ in range(self.parallel)]
        self.scenes = np.random.default_rng(10_000 + cfg.seed).integers(
            self.envs[0].num_scenes, size=cfg.eval_episodes)

    def __call__(self, agent: SACAgent) -> float:
        successes = 0
        for start in range(0, self.cfg.eval_episodes, self.parallel):
            chunk = self.scenes[start:start + self.parallel]
            envs = self.envs[: len(chunk)]
            obs = np.stack([e.reset(int(s)) for e, s in zip(envs, chunk, strict=True)])
            done = np.zeros(len(chunk), dtype=bool)
            for _ in range(self.cfg.episode_steps):
                actions = agent.act(obs, deterministic=True)
                for i, e in enumerate(envs):
                    o, _r, _te, _tr, info = e.env.step(actions[i])
                    obs[i] = o
                    done[i] |= bool(info.get("success", 0.0))
                if done.all():
                    break
            successes += int(done.sum())
        return successes / self.cfg.eval_episodes


def run_dir(out: Path, reward: str, seed: int) -> Path:
    return out / reward / f"seed{seed}"


def updates_due(transitions: int, cfg: SACConfig) -> int:
    """Updates a run owes after this many transitions: `updates_per_step` for each one past `learning_starts`
    (the single-env loop updated after every step past it)."""
    past = transitions - 1 - cfg.learning_starts
    return math.floor(past * cfg.updates_per_step) if past > 0 else 0


def _crossed(before: int, after: int, every: int) -> bool:
    """Did the step count pass a multiple of `every` in (before, after]?"""
    return after // every > before // every


def train_run(cfg: RunConfig, out: Path, device: torch.device,
              progress: Callable[[int, int, dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Train (or resume) one seed; returns its evaluations. Skips a run whose done.json covers cfg.steps."""
    check_run(cfg, str(device))
    rdir = run_dir(out, cfg.reward, cfg.seed)
    ckpt = rdir / "checkpoint"
    done_file = rdir / "done.json"
    if done_file.exists():
        done = json.loads(done_file.read_text())
        if done["config"] != cfg.identity():
            raise UserError(f"{rdir} holds a run with other settings; use another --out")
        if done["steps"] >= cfg.steps:
            return [e for e in done["evaluations"] if e["step"] <= cfg.steps]

    np.random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    with TrainEnvs(cfg, rng, device) as envs:
        evaluator = Evaluator(cfg)
        space = envs.action_space
        obs_dim, act_dim, n = envs.obs_dim, int(space.shape[0]), cfg.num_envs
        agent = SACAgent(obs_dim, act_dim, space.low, space.high, cfg.sac, device)
        buffer = ReplayBuffer(cfg.sac.buffer_size, obs_dim, act_dim, device)
        state = RunState()
        if ckpt.exists():
            state, saved = load_checkpoint(ckpt, agent, buffer)
            if saved != cfg.identity():
                raise UserError(f"{rdir} holds a run with other settings; use another --out")
            rng.bit_generator.state = state.np_rng
            if envs.normalizer is not None and state.normalizer:
                envs.normalizer.load_state_dict(state.normalizer)

        def write_curve() -> None:
            atomic_write_json(rdir / "curve.json", {"config": cfg.identity(), "evaluations": state.evaluations})

        metrics = MetricsLog(rdir / METRICS_FILE, state.step)
        action_rng = np.random.default_rng([cfg.seed, state.step])
        obs = envs.reset()
        next_ckpt = (state.step // cfg.checkpoint_every + 1) * cfg.checkpoint_every
        step, updates = state.step, updates_due(state.step, cfg.sac)
        while step < cfg.steps:
            if step < cfg.sac.learning_starts:
                actions = action_rng.uniform(space.low, space.high, size=(n, act_dim)).astype(np.float32)
            else:
                actions = agent.act(obs)
            next_obs, rewards, terminated, truncated, success = envs.step(actions)
            buffer.add_batch(obs, actions, rewards, next_obs, terminated)
            obs = next_obs
            before, step = step, step + n
            for _ in range(updates_due(step, cfg.sac) - updates):
                agent.update(*buffer.sample(cfg.sac.batch_size), global_step=cfg.sac.learning_starts + 1 + updates)
                updates += 1
            if step - 1 > cfg.sac.learning_starts and _crossed(before, step, cfg.log_every) and agent.last_stats:
                metrics.write(step, agent.last_stats, episodes=state.episodes)
            if _crossed(before, step, cfg.eval_every) or step == cfg.steps:
                if not state.evaluations or state.evaluations[-1]["step"] < step:
                    rate = evaluator(agent)
                    state.evaluations.append({"step": step, "success_rate": rate, "episodes": cfg.eval_episodes})
                    write_curve()
            ended = terminated | truncated
            if ended.all():  # the envs' episodes end together (Meta-World never terminates): the resume point
                state.episodes += n
                state.step = step
                if state.step >= next_ckpt or state.step == cfg.steps:
                    state.np_rng = rng.bit_generator.state
                    state.buffer_pos = buffer.pos
                    if envs.normalizer is not None:
                        state.normalizer = envs.normalizer.state_dict()
                    save_checkpoint(ckpt, agent, buffer, state, cfg.identity())
                    next_ckpt = (state.step // cfg.checkpoint_every + 1) * cfg.checkpoint_every
                obs = envs.reset()
            elif ended.any():
                state.episodes += int(ended.sum())
                obs[ended] = envs.reset(np.flatnonzero(ended))
            if progress is not None:
                progress(step, cfg.steps, {"success": float(success.mean())})
    state.step = cfg.steps
    write_curve()
    atomic_write_json(done_file, {"config": cfg.identity(), "steps": cfg.steps, "evaluations": state.evaluations})
    # a run resumed from a checkpoint past a smaller budget reports the budget's evaluations, as a done run does
    return [e for e in state.evaluations if e["step"] <= cfg.steps]
