"""The critic as an RL reward: incremental scoring equals from-scratch scoring; normalisation; the wrapper."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from numerics import assert_fp32_close, critic_reductions

from vlcmodel.model.checkpoint import build_critic
from vlcmodel.reward.gym_wrapper import VLCRewardWrapper
from vlcmodel.reward.online import EpisodeScorer, ReturnNormalizer, score_video_from_scratch


@pytest.fixture(scope="module")
def critic():
    torch.manual_seed(0)
    critic = build_critic("tiny", image_size=32).eval()
    torch.nn.init.normal_(critic.head.weight, std=1.0)  # a new critic's score head is zero: make scores vary
    return critic


def _frames(n: int, size: int = 40, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, size=(n, size, size, 3), dtype=np.uint8)


@pytest.mark.numerics
def test_incremental_scores_equal_from_scratch(critic):
    frames = _frames(30)
    scorer = EpisodeScorer(critic, "Open the drawer", max_steps=4)  # small buffer: exercises growth too
    incremental = [scorer.add_frame(f) for f in frames]
    scratch = [score_video_from_scratch(critic, "Open the drawer", frames[: t + 1]) for t in range(len(frames))]
    # cached frame features + a re-run temporal pass vs everything from scratch: two fp32 summation orders
    assert_fp32_close(incremental, scratch, **critic_reductions(critic))
    # the history really matters: scores change as frames arrive, and padding (t < 12) is handled
    assert len(set(np.round(incremental, 6))) > 10


def test_normalizer_matches_hand_computation():
    gamma, eps = 0.9, 1e-8
    rewards = [1.0, -2.0, 0.5, 3.0]
    terminated = [False, True, False, False]
    norm = ReturnNormalizer(gamma, eps)
    got = [norm(r, d) for r, d in zip(rewards, terminated, strict=True)]
    # by hand: discounted returns, then the running (count-weighted) variance starting at var 1, count 1e-4
    returns, ret = [], 0.0
    for r, d in zip(rewards, terminated, strict=True):
        ret = ret * gamma * (1 - d) + r
        returns.append(ret)
    expected = []
    for t, r in enumerate(rewards):
        seen = np.array(returns[: t + 1])
        count = 1e-4 + len(seen)
        mean = seen.sum() / count  # prior mean 0 with weight 1e-4
        var = (1e-4 * 1.0 + ((seen - mean) ** 2).sum() + 1e-4 * mean**2) / count
        expected.append(r / np.sqrt(var + eps))
    np.testing.assert_allclose(got, expected, rtol=1e-9)


def test_normalizer_matches_gymnasium():
    from gymnasium.wrappers.utils import RunningMeanStd

    rms, disc = RunningMeanStd(shape=()), np.array([0.0])
    norm = ReturnNormalizer(0.99)
    rng = np.random.default_rng(1)
    for _ in range(50):
        r, d = float(rng.normal()), bool(rng.random() < 0.1)
        disc = disc * 0.99 * (1 - d) + r
        rms.update(disc)
        assert norm(r, d) == pytest.approx(r / np.sqrt(rms.var + 1e-8), rel=1e-9)


class _ToyEnv(gym.Env):
    """A tiny env with images: the frame brightens each step, success from step 3."""

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(-1, 1, (2,))
        self.action_space = gym.spaces.Box(-1, 1, (1,))
        self.t = 0

    def reset(self, **kwargs):
        self.t = 0
        return np.zeros(2, np.float32), {}

    def step(self, action):
        self.t += 1
        return np.zeros(2, np.float32), 0.0, False, False, {"success": float(self.t >= 3)}

    def frame(self):
        return np.full((40, 40, 3), 20 * self.t, dtype=np.uint8)


@pytest.mark.numerics
def test_wrapper_shifts_normalises_and_adds_sparse(critic):
    toy = _ToyEnv()
    env = VLCRewardWrapper(toy, critic, "Reach a goal", toy.frame, w_vlc=1.0, w_sparse=50.0)
    env.reset()
    out = [env.step(np.zeros(1)) for _ in range(6)]
    infos = [o[4] for o in out]
    rewards = [o[1] for o in out]
    assert infos[0]["vlc_reward"] == 0.0 and rewards[0] == 0.0  # r_1 = 0
    frames = np.stack([np.full((40, 40, 3), 20 * t, dtype=np.uint8) for t in range(7)])
    raw = [score_video_from_scratch(critic, "Reach a goal", frames[: t + 2]) for t in range(6)]
    assert_fp32_close([i["vlc_score"] for i in infos], raw, **critic_reductions(critic))
    norm = ReturnNormalizer(0.99)
    expected = [norm(s - raw[0]) + 50.0 * float(t + 1 >= 3) for t, s in enumerate(raw)]
    # the normaliser divides the score's offset by the running std: the scores' error (at their scale) over that
    # std; the 50 of the success steps is exact. 1 / std = normalised / offset, read off the largest offset.
    offsets = np.array(raw) - raw[0]
    normalised = np.array(expected) - 50.0 * (np.arange(1, 7) >= 3)
    k = int(np.abs(offsets).argmax())
    scale = float(np.abs(raw).max()) * abs(normalised[k] / offsets[k])
    assert_fp32_close(rewards, expected, **critic_reductions(critic), scale=scale)


@pytest.mark.numerics
def test_batched_scorer_equals_one_scorer_per_env(critic):
    """N envs with their own captions, resetting at different times: each env's scores are the ones a
    scorer of its own gives (one encoder call and one temporal call per step for all of them)."""
    from vlcmodel.reward.online import BatchedEpisodeScorer

    captions = ["Open the drawer", "Close the drawer", "Open the drawer"]
    frames = _frames(3 * 20, seed=3).reshape(20, 3, 40, 40, 3)
    batched = BatchedEpisodeScorer(critic, captions, 3, max_steps=2)  # small buffer: exercises growth too
    singles = [EpisodeScorer(critic, c, max_steps=2) for c in captions]
    got, want = [], []
    for t in range(20):
        if t == 7:  # env 1 starts a new episode; the others go on
            batched.reset([1])
            singles[1].reset()
        got.append(batched.add_frames(frames[t]))
        want.append([s.add_frame(frames[t, i]) for i, s in enumerate(singles)])
    # one batched encoder + temporal call vs one call per env: other GEMM shapes, other summation orders
    assert_fp32_close(got, want, **critic_reductions(critic))
    assert batched.num_seen.tolist() == [20, 13, 20]
    # a subset of envs: only their videos grow
    batched.add_frames(frames[0, :1], envs=[2])
    assert batched.num_seen.tolist() == [20, 13, 21]
    assert_fp32_close(batched.score_histories([2]), [singles[2].add_frame(frames[0, 0])],
                      **critic_reductions(critic), scale=float(np.abs(want).max()))


@pytest.mark.numerics
def test_vector_normalizer_equals_one_normalizer_per_env():
    from vlcmodel.reward.online import VectorReturnNormalizer

    rng = np.random.default_rng(2)
    vec, singles = VectorReturnNormalizer(3, 0.99), [ReturnNormalizer(0.99) for _ in range(3)]
    for _ in range(40):
        r, d = rng.normal(size=3), rng.random(3) < 0.1
        got = vec(r, d)
        assert got.tolist() == [n(float(ri), bool(di)) for n, ri, di in zip(singles, r, d, strict=True)]  # exact
    assert vec.state_dict()["var"] == [n.state_dict()["var"] for n in singles]
    restored = VectorReturnNormalizer(3, 0.99)
    restored.load_state_dict(vec.state_dict())
    assert restored(np.ones(3), np.zeros(3, bool)).tolist() == vec(np.ones(3), np.zeros(3, bool)).tolist()
    with pytest.raises(ValueError, match="3 envs"):
        VectorReturnNormalizer(2).load_state_dict(vec.state_dict())


@pytest.mark.numerics
def test_batched_reward_equals_one_wrapper_per_env(critic):
    """`BatchedVLCReward` over 2 envs gives each env what the single-env wrapper gives it."""
    from vlcmodel.reward.online import BatchedVLCReward

    class Brighter(_ToyEnv):
        def frame(self):
            return np.full((40, 40, 3), 20 * self.t + 7, dtype=np.uint8)

    toys = [_ToyEnv(), Brighter()]  # the two videos differ
    wrappers = [VLCRewardWrapper(t, critic, "Reach a goal", t.frame) for t in toys]
    for w in wrappers:
        w.reset()
    batched = BatchedVLCReward(critic, "Reach a goal", 2)
    batched.reset(np.stack([t.frame() for t in toys]))
    for _ in range(6):
        out = [w.step(np.zeros(1)) for w in wrappers]
        success = np.array([o[4]["sparse_reward"] for o in out])
        rewards, scores, _ = batched.step(np.stack([t.frame() for t in toys]), success, np.zeros(2, bool))
        # batched vs one wrapper per env: scores at the critic's fp32 bound; rewards are their offsets over the
        # running std (one normaliser per env, the same in both), so at the same bound over that std
        want_scores = [o[4]["vlc_score"] for o in out]
        assert_fp32_close(scores, want_scores, **critic_reductions(critic))
        std = np.sqrt(batched.normalizer.var + batched.normalizer.epsilon).min()
        assert_fp32_close(rewards, [o[1] for o in out], **critic_reductions(critic),
                          scale=float(np.abs(want_scores).max()) / std)
    assert out[0][4]["vlc_score"] != pytest.approx(out[1][4]["vlc_score"], abs=1e-4)
    assert rewards[0] != pytest.approx(rewards[1], abs=1e-4)


@pytest.mark.gpu
def test_batched_scorer_on_cuda_equals_cpu(critic):
    """uint8 frames go to the GPU (pinned, non-blocking) and are normalised there: same scores as on the CPU."""
    import copy

    from vlcmodel.reward.online import BatchedEpisodeScorer

    gpu_critic = copy.deepcopy(critic).cuda()
    frames = _frames(2 * 15, seed=4).reshape(15, 2, 40, 40, 3)
    cpu = BatchedEpisodeScorer(critic, "Open the drawer", 2)
    gpu = BatchedEpisodeScorer(gpu_critic, "Open the drawer", 2)
    for t in range(15):
        np.testing.assert_allclose(gpu.add_frames(frames[t]), cpu.add_frames(frames[t]), rtol=1e-3, atol=1e-4)
