"""The critic as an RL reward: incremental episode scoring, reward normalisation, a gymnasium wrapper.

Why incremental: the reference implementation re-encodes all 12 sampled frames with the CLIP image
encoder at every environment step. The image features of a frame never change, so we encode each new
frame once, keep the features of the whole episode, pick the 12-frame linspace of the history
(`vlcdata.sampling.history_indices`) and run only the temporal transformer.

Reward (paper, Appendix "Policy training"): r_t = S(v_1:t, c) - S(v_1:1, c) (so r_1 = 0), scaled by the
running standard deviation of the discounted return (gymnasium `NormalizeReward` semantics), combined as
w_vlc * r_t + w_sparse * success_t (defaults 1 and 50).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from vlcdata.core.sampling import NUM_FRAMES, history_indices
from vlcmodel.model import last_valid_index


def _score_at_last_valid(scores: torch.Tensor, mask: np.ndarray) -> float:
    """S(v_1:t, c) of one video: its per-position scores [1, n] read at the last unpadded position."""
    return float(scores[0, int(last_valid_index(torch.from_numpy(mask)[None])[0])])


class EpisodeScorer:
    """Scores a growing video against one caption, encoding each frame exactly once.

    `add_frame` takes one uint8 HxWx3 frame and returns S(v_1:t, c) for the history so far, computed on the
    linspace of `num_frames` frames of the history with the critic's temporal transformer.
    """

    def __init__(self, critic: Any, caption: str, *, num_frames: int = NUM_FRAMES, max_steps: int = 1024,
                 device: torch.device | str | None = None) -> None:
        from vlcmodel.preprocess import frames_to_pixels

        self.critic = critic
        self.num_frames = num_frames
        self.device = torch.device(device) if device is not None else next(critic.parameters()).device
        self._to_pixels = frames_to_pixels
        with torch.inference_mode():
            self.text = critic.encode_text([caption]).to(self.device)  # [1, D]
        self._dim = int(self.text.shape[-1])
        self._features = torch.empty(max_steps, self._dim, device=self.device, dtype=self.text.dtype)
        self.num_seen = 0

    def reset(self) -> None:
        self.num_seen = 0

    def _grow(self) -> None:
        bigger = torch.empty(2 * self._features.shape[0], self._dim, device=self.device, dtype=self._features.dtype)
        bigger[: self.num_seen] = self._features[: self.num_seen]
        self._features = bigger

    @torch.inference_mode()
    def encode(self, frame: np.ndarray) -> torch.Tensor:
        """Image features [D] of one uint8 HxWx3 frame."""
        pixels = self._to_pixels(frame[None], self.critic.image_size).to(self.device)  # [1, 3, S, S]
        return self.critic.encode_frames(pixels[None])[0, 0]

    @torch.inference_mode()
    def add_frame(self, frame: np.ndarray) -> float:
        if self.num_seen == self._features.shape[0]:
            self._grow()
        self._features[self.num_seen] = self.encode(frame)
        self.num_seen += 1
        return self.score_history()

    @torch.inference_mode()
    def score_history(self) -> float:
        """S(v_1:t, c) of the frames added so far (12-frame linspace, score at the last valid position)."""
        if self.num_seen == 0:
            raise ValueError("no frame added yet")
        idx, mask = history_indices(self.num_seen, self.num_frames)
        frames = self._features[torch.from_numpy(idx).to(self.device)][None]  # [1, n, D]
        mask_t = torch.from_numpy(mask).to(self.device)[None]
        return _score_at_last_valid(self.critic.score_features(self.text, frames, mask_t), mask)


@torch.inference_mode()
def score_video_from_scratch(critic: Any, caption: str, frames: np.ndarray, num_frames: int = NUM_FRAMES) -> float:
    """S(v_1:T, c) the way the reference implementation computes it: encode the 12 sampled frames now."""
    from vlcmodel.preprocess import frames_to_pixels

    device = next(critic.parameters()).device
    idx, mask = history_indices(len(frames), num_frames)
    pixels = frames_to_pixels(frames[idx], critic.image_size).to(device)[None]  # [1, n, 3, S, S]
    feats = critic.encode_frames(pixels)
    text = critic.encode_text([caption]).to(device)
    return _score_at_last_valid(critic.score_features(text, feats, torch.from_numpy(mask).to(device)[None]), mask)


class ReturnNormalizer:
    """Divides rewards by the running std of the discounted return (gymnasium `NormalizeReward` semantics).

    return_t = gamma * (1 - terminated) * return_{t-1} + r_t; the running mean/variance of return_t start at
    (0, 1) with count 1e-4 (parallel-variance update, one sample per step); reward / sqrt(var + eps).
    """

    def __init__(self, gamma: float = 0.99, epsilon: float = 1e-8) -> None:
        self.gamma = gamma
        self.epsilon = epsilon
        self.discounted = 0.0
        self.mean = 0.0
        self.var = 1.0
        self.count = 1e-4

    def __call__(self, reward: float, terminated: bool = False) -> float:
        self.discounted = self.discounted * self.gamma * (1.0 - float(terminated)) + float(reward)
        delta = self.discounted - self.mean
        total = self.count + 1.0
        self.mean += delta / total
        self.var = (self.var * self.count + delta * delta * self.count / total) / total
        self.count = total
        return float(reward) / float(np.sqrt(self.var + self.epsilon))

    def state_dict(self) -> dict[str, float]:
        return {"discounted": self.discounted, "mean": self.mean, "var": self.var, "count": self.count}

    def load_state_dict(self, state: dict[str, float]) -> None:
        for k in ("discounted", "mean", "var", "count"):
            setattr(self, k, float(state[k]))


class VLCRewardWrapper(gym.Wrapper):
    """Replaces the environment's reward by w_vlc * normalised (S_t - S_1) + w_sparse * success.

    `render` returns the current camera frame (uint8 HxWx3); the wrapper calls it after reset and after
    every step. The episode's video starts at the reset frame, so r_1 is the score after the first step
    minus itself = 0. `info` gains `vlc_score` (raw S_t), `vlc_reward` (normalised shifted score) and
    `sparse_reward`.
    """

    def __init__(self, env: gym.Env, critic: Any, caption: str, render: Callable[[], np.ndarray], *,
                 w_vlc: float = 1.0, w_sparse: float = 50.0, gamma: float = 0.99, normalize: bool = True,
                 max_steps: int = 1024) -> None:
        super().__init__(env)
        self.scorer = EpisodeScorer(critic, caption, max_steps=max_steps)
        self.render_frame = render
        self.w_vlc = w_vlc
        self.w_sparse = w_sparse
        self.normalizer = ReturnNormalizer(gamma) if normalize else None
        self._first_score: float | None = None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self.scorer.reset()
        self.scorer.add_frame(self.render_frame())
        self._first_score = None
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, _env_reward, terminated, truncated, info = self.env.step(action)
        score = self.scorer.add_frame(self.render_frame())
        if self._first_score is None:
            self._first_score = score
        shifted = score - self._first_score
        vlc = self.normalizer(shifted, terminated) if self.normalizer is not None else shifted
        sparse = float(info.get("success", 0.0))
        info = dict(info, vlc_score=score, vlc_reward=vlc, sparse_reward=sparse)
        return obs, self.w_vlc * vlc + self.w_sparse * sparse, terminated, truncated, info
