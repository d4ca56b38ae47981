"""One SAC run on a Meta-World task: environment interaction, periodic evaluation, checkpoint/resume.

Layout of OUT (one task; several rewards and seeds side by side, so the summary can compare them):
  OUT/{reward}/seed{k}/curve.json        evaluations so far: [{step, success_rate, episodes}], + config
  OUT/{reward}/seed{k}/checkpoint/       agent.safetensors, buffer.npy, state.json (resume point)
  OUT/{reward}/seed{k}/metrics.jsonl     losses, Q values, alpha, steps/s every `log_every` steps
  OUT/{reward}/seed{k}/done.json         written last, when the run reached its step count
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vlcdata.core.errors import UserError
from vlcdata.core.fsutil import atomic_write_json
from vlcmodel.eval.envs import SceneEnv, caption_for, frame_renderer
from vlcmodel.eval.sac import ReplayBuffer, RunState, SACAgent, load_checkpoint, save_checkpoint
from vlcmodel.eval.sac_config import RunConfig, SACConfig
from vlcmodel.eval.sac_metrics import METRICS_FILE, MetricsLog

__all__ = ["REWARDS", "Evaluator", "RunConfig", "SACConfig", "TrainEnv", "run_dir", "train_run"]

REWARDS = ("sparse", "dense", "vlc")


class TrainEnv:
    """The training environment: scene sampled per episode, 200-step episodes, the chosen reward."""

    def __init__(self, cfg: RunConfig, rng: np.random.Generator, device: torch.device) -> None:
        self.cfg = cfg
        self.rng = rng
        self.scene_env = SceneEnv(cfg.task, cfg.seed)
        self.env = self.scene_env.env
        self.wrapper = None
        if cfg.reward == "vlc":
            from vlcmodel.checkpoint import load_critic
            from vlcmodel.reward import VLCRewardWrapper

            if not cfg.critic:
                raise UserError("--reward vlc needs --critic DIR")
            critic = load_critic(cfg.critic, device=str(device)).eval()
            render = frame_renderer(self.env, cfg.resolution)
            caption = cfg.caption or caption_for(cfg.task)
            self.wrapper = VLCRewardWrapper(self.env, critic, caption, render, w_vlc=cfg.w_vlc,
                                            w_sparse=cfg.w_sparse, gamma=cfg.sac.gamma,
                                            max_steps=cfg.episode_steps + 1)
        self.t = 0

    def reset(self) -> np.ndarray:
        self.scene_env.set_scene(int(self.rng.integers(self.scene_env.num_scenes)))
        self.t = 0
        if self.wrapper is not None:
            obs, _ = self.wrapper.reset()
            return obs
        return self.scene_env.env.reset()[0]

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        target = self.wrapper if self.wrapper is not None else self.env
        obs, reward, terminated, _trunc, info = target.step(action)
        self.t += 1
        if self.cfg.reward == "sparse":
            reward = self.cfg.w_sparse * float(info.get("success", 0.0))
        return obs, float(reward), bool(terminated), self.t >= self.cfg.episode_steps, info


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


def train_run(cfg: RunConfig, out: Path, device: torch.device,
              progress: Callable[[int, int, dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Train (or resume) one seed; returns its evaluations. Skips a run whose done.json covers cfg.steps."""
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
    env = TrainEnv(cfg, rng, device)
    evaluator = Evaluator(cfg)
    space = env.env.action_space
    obs_dim = int(env.env.observation_space.shape[0])
    act_dim = int(space.shape[0])
    agent = SACAgent(obs_dim, act_dim, space.low, space.high, cfg.sac, device)
    buffer = ReplayBuffer(cfg.sac.buffer_size, obs_dim, act_dim, device)
    state = RunState()
    if ckpt.exists():
        state, saved = load_checkpoint(ckpt, agent, buffer)
        if saved != cfg.identity():
            raise UserError(f"{rdir} holds a run with other settings; use another --out")
        rng.bit_generator.state = state.np_rng
        if env.wrapper is not None and env.wrapper.normalizer is not None and state.normalizer:
            env.wrapper.normalizer.load_state_dict(state.normalizer)

    def write_curve() -> None:
        atomic_write_json(rdir / "curve.json", {"config": cfg.identity(), "evaluations": state.evaluations})

    metrics = MetricsLog(rdir / METRICS_FILE, state.step)
    action_rng = np.random.default_rng([cfg.seed, state.step])
    obs = env.reset()
    next_ckpt = (state.step // cfg.checkpoint_every + 1) * cfg.checkpoint_every
    for step in range(state.step, cfg.steps):
        if step < cfg.sac.learning_starts:
            action = action_rng.uniform(space.low, space.high).astype(np.float32)
        else:
            action = agent.act(obs)
        next_obs, reward, terminated, truncated, info = env.step(action)
        buffer.add(obs, action, reward, next_obs, terminated)
        obs = next_obs
        if step > cfg.sac.learning_starts:
            agent.update(*buffer.sample(cfg.sac.batch_size), global_step=step)
            if (step + 1) % cfg.log_every == 0:
                metrics.write(step + 1, agent.last_stats, episodes=state.episodes)
        if (step + 1) % cfg.eval_every == 0 or step + 1 == cfg.steps:
            if not state.evaluations or state.evaluations[-1]["step"] < step + 1:
                rate = evaluator(agent)
                state.evaluations.append({"step": step + 1, "success_rate": rate, "episodes": cfg.eval_episodes})
                write_curve()
        if terminated or truncated:
            state.episodes += 1
            state.step = step + 1
            if state.step >= next_ckpt or state.step == cfg.steps:
                state.np_rng = rng.bit_generator.state
                state.buffer_pos = buffer.pos
                if env.wrapper is not None and env.wrapper.normalizer is not None:
                    state.normalizer = env.wrapper.normalizer.state_dict()
                save_checkpoint(ckpt, agent, buffer, state, cfg.identity())
                next_ckpt = (state.step // cfg.checkpoint_every + 1) * cfg.checkpoint_every
            obs = env.reset()
        if progress is not None:
            progress(step + 1, cfg.steps, info)
    state.step = cfg.steps
    write_curve()
    atomic_write_json(done_file, {"config": cfg.identity(), "steps": cfg.steps, "evaluations": state.evaluations})
    return state.evaluations
