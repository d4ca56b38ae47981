"""The SAC training envs: N Meta-World envs stepped together in this process, with the chosen reward.

Why in process and not a gymnasium vector env: a step is a physics step (~0.3 ms), a render (~12 ms for
Meta-World's 68k-triangle Sawyer in software GL, whatever the frame size) and the critic. The critic is
what batching N envs saves (one image-encoder call for the N new frames and one temporal call for the N
histories, `vlcmodel.reward.BatchedVLCReward`); rendering costs the same per env wherever it runs. A
gymnasium `AsyncVectorEnv` (a process per env) overlaps renders on several cores, but on a 2-core machine
it measured slower than this loop (README, "Evaluation"), and it needs one GL context per process anyway;
`SyncVectorEnv` is this loop plus autoreset bookkeeping. All renderers share the process's one GL context
(`vlcdata.sim.metaworld`).

Episodes are `episode_steps` long and Meta-World never terminates, so the envs stay in lockstep: they all
reset together, which is where the run checkpoints. Each env draws its scene from the run's generator at
every reset, env 0 first, so one env draws exactly what the single-env loop drew.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from vlcdata.core.errors import UserError
from vlcmodel.eval.envs import SceneEnv, caption_for, frame_renderer
from vlcmodel.eval.sac_config import RunConfig


class TrainEnvs:
    """`cfg.num_envs` training envs: scene sampled per episode, `cfg.episode_steps`-step episodes, the reward."""

    def __init__(self, cfg: RunConfig, rng: np.random.Generator, device: torch.device) -> None:
        self.cfg = cfg
        self.rng = rng
        self.num_envs = cfg.num_envs
        self.scene_envs = [SceneEnv(cfg.task, cfg.seed) for _ in range(self.num_envs)]
        self.envs = [se.env for se in self.scene_envs]
        self.reward: Any = None
        self.renders: list[Any] = []
        if cfg.reward == "vlc":
            from vlcmodel.checkpoint import load_critic
            from vlcmodel.reward import BatchedVLCReward

            if not cfg.critic:
                raise UserError("--reward vlc needs --critic DIR")
            critic = load_critic(cfg.critic, device=str(device)).eval()
            self.renders = [frame_renderer(env, cfg.resolution) for env in self.envs]
            caption = cfg.caption or caption_for(cfg.task)
            self.reward = BatchedVLCReward(critic, caption, self.num_envs, w_vlc=cfg.w_vlc, w_sparse=cfg.w_sparse,
                                           gamma=cfg.sac.gamma, max_steps=cfg.episode_steps + 1)
        self.t = np.zeros(self.num_envs, dtype=np.int64)

    @property
    def action_space(self) -> Any:
        return self.envs[0].action_space

    @property
    def obs_dim(self) -> int:
        return int(self.envs[0].observation_space.shape[0])

    @property
    def normalizer(self) -> Any:
        """The per-env reward normaliser of the vlc reward (None for the others)."""
        return self.reward.normalizer if self.reward is not None else None

    def _frames(self, envs: np.ndarray) -> np.ndarray:
        return np.stack([self.renders[i]() for i in envs])

    def reset(self, envs: np.ndarray | None = None) -> np.ndarray:
        """Start new episodes in `envs` (default all), each on a freshly drawn scene; their observations [K, O]."""
        envs = np.arange(self.num_envs) if envs is None else np.asarray(envs, dtype=np.int64)
        obs = []
        for i in envs:
            scene_env = self.scene_envs[i]
            scene_env.set_scene(int(self.rng.integers(scene_env.num_scenes)))
            obs.append(scene_env.env.reset()[0])
        if self.reward is not None:
            self.reward.reset(self._frames(envs), envs)
        self.t[envs] = 0
        return np.stack(obs)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Step every env with its action [N, A] -> obs [N, O], rewards, terminated, truncated, success [N]."""
        n = self.num_envs
        obs, env_rewards = [], np.empty(n)
        terminated, success = np.zeros(n, dtype=bool), np.zeros(n)
        for i, env in enumerate(self.envs):
            o, r, term, _trunc, info = env.step(actions[i])
            obs.append(o)
            env_rewards[i], terminated[i], success[i] = r, term, float(info.get("success", 0.0))
        if self.reward is not None:
            rewards = self.reward.step(self._frames(np.arange(n)), success, terminated)[0]
        elif self.cfg.reward == "sparse":
            rewards = self.cfg.w_sparse * success
        else:
            rewards = env_rewards
        self.t += 1
        return np.stack(obs), rewards, terminated, self.t >= self.cfg.episode_steps, success
