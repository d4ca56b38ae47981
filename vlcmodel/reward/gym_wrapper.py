"""The critic's reward as a gymnasium wrapper of one environment (the only part of the reward that needs gymnasium)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from vlcmodel.reward.online import BatchedVLCReward, VectorReturnNormalizer


class VLCRewardWrapper(gym.Wrapper):
    """Replaces one environment's reward by w_vlc * normalised (S_t - S_1) + w_sparse * success.

    `render` returns the current camera frame (uint8 HxWx3); the wrapper calls it after reset and after
    every step. `info` gains `vlc_score` (raw S_t), `vlc_reward` (normalised shifted score) and
    `sparse_reward`. N envs stepped together use `BatchedVLCReward` directly (`vlcmodel.eval.sac.envs`).
    """

    def __init__(self, env: gym.Env, critic: Any, caption: str, render: Callable[[], np.ndarray], *,
                 w_vlc: float = 1.0, w_sparse: float = 50.0, gamma: float = 0.99, normalize: bool = True,
                 max_steps: int = 1024) -> None:
        super().__init__(env)
        self.reward = BatchedVLCReward(critic, caption, 1, w_vlc=w_vlc, w_sparse=w_sparse, gamma=gamma,
                                       normalize=normalize, max_steps=max_steps)
        self.render_frame = render

    @property
    def normalizer(self) -> VectorReturnNormalizer | None:
        return self.reward.normalizer

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self.reward.reset(self.render_frame()[None])
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, _env_reward, terminated, truncated, info = self.env.step(action)
        sparse = float(info.get("success", 0.0))
        reward, score, vlc = self.reward.step(self.render_frame()[None], np.array([sparse]), np.array([terminated]))
        info = dict(info, vlc_score=float(score[0]), vlc_reward=float(vlc[0]), sparse_reward=sparse)
        return obs, float(reward[0]), terminated, truncated, info
