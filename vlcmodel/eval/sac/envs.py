"""The SAC training envs: N Meta-World envs stepped together, with the chosen reward.

Where the time goes: a step is a physics step (~0.3 ms), a render (~12 ms for Meta-World's 68k-triangle
Sawyer in software GL, whatever the frame size) and the critic. The critic is what batching N envs saves
(one image-encoder call for the N new frames and one temporal call for the N histories,
`vlcmodel.reward.online.BatchedVLCReward`, always in this process, next to the critic). Physics and rendering run
either here (`InProcessScenes`, the default: no processes to start, no copies; all renderers share the
process's one GL context) or in a gymnasium `AsyncVectorEnv`, one process per env (`WorkerScenes`,
`--async-envs`): that overlaps the renders on several cores, which pays on a machine with a free core per
env; on a shared 2-core one it swung from 0.4x to 1.7x of one env with the load, in process from 1.1x to
1.5x (README, "Evaluation"). Both give identical runs.

Episodes are `episode_steps` long and Meta-World never terminates, so the envs stay in lockstep: they all
reset together, which is where the run checkpoints. Each env draws its scene from the run's generator at
every reset, env 0 first, so one env draws exactly what the single-env loop drew.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import torch

from vlcdata.core.errors import UserError
from vlcmodel.eval.envs import NUM_SCENES, RenderedSceneEnv, SceneEnv, caption_for, frame_renderer
from vlcmodel.eval.sac.config import RunConfig

Frames = np.ndarray | None  # uint8 [K, S, S, 3] when the reward needs frames


class InProcessScenes:
    """N `SceneEnv`s (and their renderers) stepped one after another in this process."""

    def __init__(self, task: str, seed: int, num_envs: int, resolution: int | None) -> None:
        self.scene_envs = [SceneEnv(task, seed) for _ in range(num_envs)]
        self.renders = [frame_renderer(se.env, resolution) for se in self.scene_envs] if resolution else []
        self.action_space = self.scene_envs[0].env.action_space
        self.obs_dim = int(self.scene_envs[0].env.observation_space.shape[0])

    def _frames(self, envs: np.ndarray) -> Frames:
        return np.stack([self.renders[i]() for i in envs]) if self.renders else None

    def reset(self, envs: np.ndarray, scenes: np.ndarray) -> tuple[np.ndarray, Frames]:
        obs = np.stack([self.scene_envs[i].reset(int(s)) for i, s in zip(envs, scenes, strict=True)])
        return obs, self._frames(envs)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, Frames]:
        n = len(self.scene_envs)
        obs, rewards, terminated, success = [], np.empty(n), np.zeros(n, dtype=bool), np.zeros(n)
        for i, se in enumerate(self.scene_envs):
            o, r, term, _trunc, info = se.env.step(actions[i])
            obs.append(o)
            rewards[i], terminated[i], success[i] = r, term, float(info.get("success", 0.0))
        return np.stack(obs), rewards, terminated, success, self._frames(np.arange(n))

    def close(self) -> None:
        pass


class WorkerScenes:
    """The same N envs in a gymnasium `AsyncVectorEnv` (one spawned process per env; frames in shared memory)."""

    def __init__(self, task: str, seed: int, num_envs: int, resolution: int | None) -> None:
        import gymnasium as gym

        make = functools.partial(RenderedSceneEnv, task, seed, resolution)
        self.vec = gym.vector.AsyncVectorEnv([make] * num_envs, shared_memory=True, context="spawn",
                                             autoreset_mode=gym.vector.AutoresetMode.DISABLED)
        self.num_envs, self.rendered = num_envs, bool(resolution)
        self.action_space = self.vec.single_action_space
        space = self.vec.single_observation_space
        self.obs_dim = int((space["state"] if self.rendered else space).shape[0])
        self.scenes = np.zeros(num_envs, dtype=np.int64)

    def _split(self, obs: Any) -> tuple[np.ndarray, Frames]:
        return (obs["state"], obs["frame"]) if self.rendered else (obs, None)

    def reset(self, envs: np.ndarray, scenes: np.ndarray) -> tuple[np.ndarray, Frames]:
        self.scenes[envs] = scenes
        self.vec.set_attr("scene", [int(s) for s in self.scenes])
        mask = np.zeros(self.num_envs, dtype=bool)
        mask[envs] = True
        obs, frames = self._split(self.vec.reset(options={"reset_mask": mask})[0])
        return obs[envs], None if frames is None else frames[envs]

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, Frames]:
        obs, rewards, terminated, _truncated, info = self.vec.step(actions)
        state, frames = self._split(obs)
        return state, np.asarray(rewards, dtype=np.float64), np.asarray(terminated), \
            np.asarray(info["success"], dtype=np.float64), frames

    def close(self) -> None:
        self.vec.close()


class TrainEnvs:
    """`cfg.num_envs` training envs: scene sampled per episode, `cfg.episode_steps`-step episodes, the reward."""

    def __init__(self, cfg: RunConfig, rng: np.random.Generator, device: torch.device) -> None:
        self.cfg = cfg
        self.rng = rng
        self.num_envs = cfg.num_envs
        self.reward: Any = None
        vlc = cfg.reward == "vlc"
        if vlc and not cfg.critic:
            raise UserError("--reward vlc needs --critic DIR")
        backend = WorkerScenes if cfg.async_envs else InProcessScenes
        self.scenes = backend(cfg.task, cfg.seed, self.num_envs, cfg.resolution if vlc else None)
        self.num_scenes = NUM_SCENES
        if vlc:
            from vlcmodel.model.checkpoint import load_critic
            from vlcmodel.model.device import resolve_precision
            from vlcmodel.reward.online import BatchedVLCReward

            critic = load_critic(cfg.critic, device=str(device)).eval()
            critic.set_precision(resolve_precision(cfg.precision, critic.device))
            caption = cfg.caption or caption_for(cfg.task)
            self.reward = BatchedVLCReward(critic, caption, self.num_envs, w_vlc=cfg.w_vlc, w_sparse=cfg.w_sparse,
                                           gamma=cfg.sac.gamma, max_steps=cfg.episode_steps + 1,
                                           short_history=cfg.short_history)
        self.action_space = self.scenes.action_space
        self.obs_dim = self.scenes.obs_dim
        self.t = np.zeros(self.num_envs, dtype=np.int64)

    @property
    def normalizer(self) -> Any:
        """The per-env reward normaliser of the vlc reward (None for the others)."""
        return self.reward.normalizer if self.reward is not None else None

    def reset(self, envs: np.ndarray | None = None) -> np.ndarray:
        """Start new episodes in `envs` (default all), each on a freshly drawn scene; their observations [K, O]."""
        envs = np.arange(self.num_envs) if envs is None else np.asarray(envs, dtype=np.int64)
        scenes = np.array([int(self.rng.integers(self.num_scenes)) for _ in envs], dtype=np.int64)
        obs, frames = self.scenes.reset(envs, scenes)
        if self.reward is not None:
            self.reward.reset(frames, envs)
        self.t[envs] = 0
        return obs

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Step every env with its action [N, A] -> obs [N, O], rewards, terminated, truncated, success [N]."""
        obs, env_rewards, terminated, success, frames = self.scenes.step(actions)
        if self.reward is not None:
            rewards = self.reward.step(frames, success, terminated)[0]
        elif self.cfg.reward == "sparse":
            rewards = self.cfg.w_sparse * success
        else:
            rewards = env_rewards
        self.t += 1
        return obs, rewards, terminated, self.t >= self.cfg.episode_steps, success

    def close(self) -> None:
        self.scenes.close()

    def __enter__(self) -> TrainEnvs:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
