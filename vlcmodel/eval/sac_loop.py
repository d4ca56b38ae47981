"""One SAC run on a Meta-World task: environment interaction, periodic evaluation, checkpoint/resume.

CleanRL-shaped: each iteration steps the N training envs once (`vlcmodel.eval.sac_envs`; N = 1 is the
single-env loop, bit for bit), adds their N transitions to the replay buffer, then runs the updates owed
(`updates_per_step` per transition once past `learning_starts`), each on a fresh replay batch.

Layout of OUT (one task; several rewards and seeds side by side, so the summary can compare them):
  OUT/{reward}/seed{k}/curve.json        evaluations so far: [{step, success_rate, episodes}], + config
  OUT/{reward}/seed{k}/checkpoint/       agent.safetensors, buffer.npy, state.json (resume point)
  OUT/{reward}/seed{k}/metrics.jsonl     losses, Q values, alpha, steps/s every `log_every` steps
  OUT/{reward}/seed{k}/done.json         written last, when the run reached its step count
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vlcdata.core.errors import UserError
from vlcdata.core.fsutil import atomic_write_json
from vlcmodel.eval.envs import SceneEnv
from vlcmodel.eval.sac import ReplayBuffer, RunState, SACAgent, load_checkpoint, save_checkpoint
from vlcmodel.eval.sac_config import RunConfig, SACConfig
from vlcmodel.eval.sac_envs import TrainEnvs
from vlcmodel.eval.sac_metrics import METRICS_FILE, MetricsLog

__all__ = ["REWARDS", "Evaluator", "RunConfig", "SACConfig", "TrainEnvs", "run_dir", "train_run", "updates_due"]

REWARDS = ("sparse", "dense", "vlc")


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
    if cfg.steps % cfg.num_envs:
        raise UserError(f"--steps {cfg.steps} is not a multiple of --num-envs {cfg.num_envs}")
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
