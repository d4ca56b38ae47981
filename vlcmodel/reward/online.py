"""The critic as an RL reward: incremental episode scoring of N envs at once, reward normalisation (the gymnasium
wrapper is `vlcmodel.reward.gym_wrapper`: this module does not import gymnasium).

Why incremental: the reference implementation re-encodes all 12 sampled frames with the CLIP image
encoder at every environment step. The image features of a frame never change, so we encode each new
frame once, keep the features of the whole episode, pick the 12-frame linspace of the history
(`vlcdata.core.sampling.history_indices`) and run only the temporal transformer.

Why batched: with N envs stepped together, the N new frames go through the image encoder as one batch
and the N histories through the temporal transformer as one batch, so a GPU sees one call per step
instead of N batch-1 calls. Frames travel to the critic's device as uint8 (4x less than float pixels)
and are normalised there.

Reward (paper, Appendix "Policy training"): r_t = S(v_1:t, c) - S(v_1:1, c) (so r_1 = 0), scaled by the
running standard deviation of the discounted return (gymnasium `NormalizeReward` semantics, one
normaliser per env), combined as w_vlc * r_t + w_sparse * success_t (defaults 1 and 50).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from vlcdata.core.sampling import NUM_FRAMES, SHORT_HISTORY, history_indices
from vlcmodel.model.critic import last_valid_index
from vlcmodel.model.preprocess import pixels_from_uint8, resize_crop_uint8


def frames_on_device(frames: np.ndarray, image_size: int, device: torch.device) -> torch.Tensor:
    """uint8 [K, H, W, 3] frames -> CLIP-normalised float [K, 3, S, S] on `device` (copied as uint8)."""
    frames = torch.from_numpy(np.ascontiguousarray(resize_crop_uint8(frames, image_size)))
    if device.type == "cuda":
        frames = frames.pin_memory().to(device, non_blocking=True)
    else:
        frames = frames.to(device)
    return pixels_from_uint8(frames)


class BatchedEpisodeScorer:
    """Scores N growing videos (one per env), each against its caption, encoding each frame exactly once.

    `add_frames` takes the new uint8 HxWx3 frame of some envs and returns S(v_1:t, c) of their histories,
    computed on the linspace of `num_frames` frames of each history with the critic's temporal transformer:
    one image-encoder call for all the new frames, one temporal call for all the histories.
    """

    def __init__(self, critic: Any, captions: str | Sequence[str], num_envs: int = 1, *,
                 num_frames: int = NUM_FRAMES, max_steps: int = 1024, device: torch.device | str | None = None,
                 short_history: str = SHORT_HISTORY) -> None:
        self.critic = critic
        self.short_history = short_history
        self.num_envs = int(num_envs)
        self.num_frames = num_frames
        self.device = torch.device(device) if device is not None else next(critic.parameters()).device
        captions = [captions] * self.num_envs if isinstance(captions, str) else list(captions)
        if len(captions) != self.num_envs:
            raise ValueError(f"{len(captions)} captions for {self.num_envs} envs")
        unique = sorted(set(captions))
        with torch.inference_mode():
            feats = critic.encode_text(unique).to(self.device)  # [U, D]
        self.text = feats[torch.tensor([unique.index(c) for c in captions], device=self.device)]  # [N, D]
        self._dim = int(self.text.shape[-1])
        self._features = torch.empty(self.num_envs, max_steps, self._dim, device=self.device, dtype=self.text.dtype)
        self.num_seen = np.zeros(self.num_envs, dtype=np.int64)
        self._all = np.arange(self.num_envs)
        self._history: tuple[torch.Tensor, torch.Tensor] | None = None  # [T + 1, n] indices and masks, on device

    def _history_table(self) -> tuple[torch.Tensor, torch.Tensor]:
        """`history_indices(t)` for every t the feature store can hold, on the device (built once per size)."""
        size = self._features.shape[1]
        if self._history is None or self._history[0].shape[0] != size + 1:
            picked = [history_indices(max(t, 1), self.num_frames, self.short_history) for t in range(size + 1)]
            self._history = (torch.from_numpy(np.stack([p[0] for p in picked])).to(self.device),
                             torch.from_numpy(np.stack([p[1] for p in picked])).to(self.device))
        return self._history

    def _lockstep(self, envs: np.ndarray) -> int | None:
        """The common history length when `envs` are all envs and all have seen as many frames (else None)."""
        seen = self.num_seen
        if len(envs) == self.num_envs and (envs == self._all).all() and (seen == seen[0]).all():
            return int(seen[0])
        return None

    def _envs(self, envs: Sequence[int] | np.ndarray | None) -> np.ndarray:
        return self._all if envs is None else np.asarray(envs, dtype=np.int64).reshape(-1)

    def reset(self, envs: Sequence[int] | np.ndarray | None = None) -> None:
        self.num_seen[self._envs(envs)] = 0

    def _grow(self) -> None:
        old = self._features
        bigger = torch.empty(self.num_envs, 2 * old.shape[1], self._dim, device=self.device, dtype=old.dtype)
        bigger[:, : old.shape[1]] = old
        self._features = bigger

    @torch.inference_mode()
    def encode(self, frames: np.ndarray) -> torch.Tensor:
        """Image features [K, D] of uint8 [K, H, W, 3] frames, in one encoder call."""
        pixels = frames_on_device(frames, self.critic.image_size, self.device)  # [K, 3, S, S]
        return self.critic.encode_frames(pixels[:, None])[:, 0]

    @torch.inference_mode()
    def add_frames(self, frames: np.ndarray, envs: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
        """Append frame k to env envs[k]'s video (all envs when None); their scores S(v_1:t, c), float64 [K]."""
        envs = self._envs(envs)
        if len(frames) != len(envs):
            raise ValueError(f"{len(frames)} frames for {len(envs)} envs")
        while int(self.num_seen[envs].max()) >= self._features.shape[1]:
            self._grow()
        feats = self.encode(frames)
        t = self._lockstep(envs)
        if t is not None:  # every env at the same step: plain indexing, no index tensors to copy to the device
            self._features[:, t] = feats
        else:
            rows = torch.from_numpy(envs).to(self.device)
            cols = torch.from_numpy(self.num_seen[envs]).to(self.device)
            self._features[rows, cols] = feats
        self.num_seen[envs] += 1
        return self.score_histories(envs)

    @torch.inference_mode()
    def score_histories(self, envs: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
        """S(v_1:t, c) of the frames each env has added (12-frame linspace, score at the last valid position)."""
        envs = self._envs(envs)
        if (self.num_seen[envs] == 0).any():
            raise ValueError("no frame added yet")
        table_idx, table_mask = self._history_table()
        t = self._lockstep(envs)
        if t is not None:  # every env at the same step: one row of the table, no index tensors to copy
            idx, mask = table_idx[t], table_mask[t][None].expand(len(envs), -1)  # [n], [K, n]
            frames, text = self._features[:, idx], self.text  # [K, n, D], [K, D]
        else:
            rows = torch.from_numpy(envs).to(self.device)
            steps = torch.from_numpy(self.num_seen[envs]).to(self.device)
            idx, mask = table_idx[steps], table_mask[steps]  # [K, n]
            frames, text = self._features[rows[:, None], idx], self.text[rows]
        scores = self.critic.score_features(text, frames, mask)  # [K, n]
        last = last_valid_index(mask)
        picked_scores = scores[torch.arange(len(envs), device=scores.device), last]
        return picked_scores.float().cpu().numpy().astype(np.float64)  # the one transfer to the host per step


class EpisodeScorer:
    """One growing video against one caption (a `BatchedEpisodeScorer` of one env); `add_frame` -> S(v_1:t, c)."""

    def __init__(self, critic: Any, caption: str, *, num_frames: int = NUM_FRAMES, max_steps: int = 1024,
                 device: torch.device | str | None = None, short_history: str = SHORT_HISTORY) -> None:
        self.batched = BatchedEpisodeScorer(critic, caption, 1, num_frames=num_frames, max_steps=max_steps,
                                            device=device, short_history=short_history)
        self.critic, self.device, self.text = critic, self.batched.device, self.batched.text

    @property
    def num_seen(self) -> int:
        return int(self.batched.num_seen[0])

    def reset(self) -> None:
        self.batched.reset()

    def encode(self, frame: np.ndarray) -> torch.Tensor:
        """Image features [D] of one uint8 HxWx3 frame."""
        return self.batched.encode(frame[None])[0]

    def add_frame(self, frame: np.ndarray) -> float:
        return float(self.batched.add_frames(frame[None])[0])

    def score_history(self) -> float:
        """S(v_1:t, c) of the frames added so far (12-frame linspace, score at the last valid position)."""
        return float(self.batched.score_histories()[0])


@torch.inference_mode()
def score_video_from_scratch(critic: Any, caption: str, frames: np.ndarray, num_frames: int = NUM_FRAMES,
                             short_history: str = SHORT_HISTORY) -> float:
    """S(v_1:T, c) the way the reference implementation computes it: encode the 12 sampled frames now."""
    from vlcmodel.model.preprocess import frames_to_pixels

    device = next(critic.parameters()).device
    idx, mask = history_indices(len(frames), num_frames, short_history)
    pixels = frames_to_pixels(frames[idx], critic.image_size).to(device)[None]  # [1, n, 3, S, S]
    feats = critic.encode_frames(pixels)
    text = critic.encode_text([caption]).to(device)
    scores = critic.score_features(text, feats, torch.from_numpy(mask).to(device)[None])
    return float(scores[0, int(last_valid_index(torch.from_numpy(mask)[None])[0])])


class VectorReturnNormalizer:
    """Per env, divides rewards by the running std of that env's discounted return (gymnasium `NormalizeReward`).

    return_t = gamma * (1 - terminated) * return_{t-1} + r_t; the running mean/variance of return_t start at
    (0, 1) with count 1e-4 (parallel-variance update, one sample per step); reward / sqrt(var + eps). Float64
    numpy arithmetic in the same order as the scalar formulas, so each env's values equal `ReturnNormalizer`'s.
    """

    FIELDS = ("discounted", "mean", "var", "count")

    def __init__(self, num_envs: int = 1, gamma: float = 0.99, epsilon: float = 1e-8) -> None:
        self.gamma = gamma
        self.epsilon = epsilon
        self.discounted = np.zeros(num_envs)
        self.mean = np.zeros(num_envs)
        self.var = np.ones(num_envs)
        self.count = np.full(num_envs, 1e-4)

    def __call__(self, rewards: np.ndarray, terminated: np.ndarray) -> np.ndarray:
        rewards = np.asarray(rewards, dtype=np.float64)
        self.discounted = self.discounted * self.gamma * (1.0 - np.asarray(terminated, dtype=np.float64)) + rewards
        delta = self.discounted - self.mean
        total = self.count + 1.0
        self.mean = self.mean + delta / total
        self.var = (self.var * self.count + delta * delta * self.count / total) / total
        self.count = total
        return rewards / np.sqrt(self.var + self.epsilon)

    def state_dict(self) -> dict[str, list[float]]:
        return {k: getattr(self, k).tolist() for k in self.FIELDS}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Per-env lists, or one env's floats (a checkpoint of a single-env run)."""
        for k in self.FIELDS:
            value = np.asarray(state[k], dtype=np.float64).reshape(-1)
            if value.shape != self.discounted.shape:
                raise ValueError(f"normaliser state for {value.size} envs, this run has {self.discounted.size}")
            setattr(self, k, value.copy())


class ReturnNormalizer:
    """One env's `VectorReturnNormalizer`, on Python floats."""

    def __init__(self, gamma: float = 0.99, epsilon: float = 1e-8) -> None:
        self.vector = VectorReturnNormalizer(1, gamma, epsilon)
        self.gamma, self.epsilon = gamma, epsilon

    def __call__(self, reward: float, terminated: bool = False) -> float:
        return float(self.vector(np.array([reward], dtype=np.float64), np.array([terminated]))[0])

    def state_dict(self) -> dict[str, float]:
        return {k: float(v[0]) for k, v in self.vector.state_dict().items()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.vector.load_state_dict(state)


class BatchedVLCReward:
    """The critic reward of N envs: w_vlc * normalised (S_t - S_1) + w_sparse * success, one critic call per step.

    Each env's video starts at its reset frame (`reset`), so its r_1 is the score after its first step minus
    itself = 0. `step` returns the rewards [N] and the raw scores S_t and normalised shifted scores [N].
    """

    def __init__(self, critic: Any, captions: str | Sequence[str], num_envs: int = 1, *, w_vlc: float = 1.0,
                 w_sparse: float = 50.0, gamma: float = 0.99, normalize: bool = True, max_steps: int = 1024,
                 short_history: str = SHORT_HISTORY) -> None:
        self.scorer = BatchedEpisodeScorer(critic, captions, num_envs, max_steps=max_steps,
                                           short_history=short_history)
        self.w_vlc, self.w_sparse = w_vlc, w_sparse
        self.normalizer = VectorReturnNormalizer(num_envs, gamma) if normalize else None
        self._first = np.full(num_envs, np.nan)

    def reset(self, frames: np.ndarray, envs: Sequence[int] | np.ndarray | None = None) -> None:
        """Start new videos at these reset frames (of `envs`, default all)."""
        envs = self.scorer._envs(envs)
        self.scorer.reset(envs)
        self.scorer.add_frames(frames, envs)
        self._first[envs] = np.nan

    def step(self, frames: np.ndarray, success: np.ndarray,
             terminated: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every env's frame after its step -> (rewards, raw scores S_t, normalised S_t - S_1), float64 [N]."""
        scores = self.scorer.add_frames(frames)
        fresh = np.isnan(self._first)
        self._first[fresh] = scores[fresh]
        shifted = scores - self._first
        vlc = self.normalizer(shifted, terminated) if self.normalizer is not None else shifted
        sparse = np.asarray(success, dtype=np.float64)
        return self.w_vlc * vlc + self.w_sparse * sparse, scores, vlc
