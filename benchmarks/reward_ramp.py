"""The critic reward's early ramp: how much of S(v_1:t) - S(v_1:1) depends on t alone, pad vs repeat.

With fewer than 12 frames seen, `--short-history pad` scores the history at position t - 1 of the causal
temporal transformer, a position that in training always meant "(t - 1)/11 of the way through an
episode"; `repeat` stretches the history to 12 valid frames and scores it at the last position, like every
longer history. This script rolls random-action episodes (what SAC's first `learning_starts` steps see),
renders every step, and scores the same frames both ways:

- the mean over episodes of the shifted score per step (a curve that every episode shares is a reward
  for surviving t steps, whatever the policy does);
- `time_share`: the fraction of the variance of the per-step rewards over (episode, step) explained by
  the step alone (the mean curve);
- `normaliser_std`: the running std of the discounted return that gymnasium `NormalizeReward` divides by
  after these episodes (a larger one shrinks the content part of the reward).

  python benchmarks/reward_ramp.py --critic runs/mw40-cpu/critic/best --task handle-press-v3 --out docs/rl-ramp
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from bench_common import add_threads_option, apply_threads

from vlcmodel.eval.envs import SceneEnv, caption_for, frame_renderer
from vlcmodel.model.checkpoint import load_critic
from vlcmodel.reward.online import EpisodeScorer, VectorReturnNormalizer


def episodes_frames(task: str, episodes: int, steps: int, size: int, seed: int) -> list[np.ndarray]:
    scene_env = SceneEnv(task, seed)
    render = frame_renderer(scene_env.env, size)
    rng = np.random.default_rng(seed)
    space = scene_env.env.action_space
    out = []
    for k in range(episodes):
        scene_env.reset(k)
        frames = [render()]
        for _ in range(steps):
            scene_env.env.step(rng.uniform(space.low, space.high).astype(np.float32))
            frames.append(render())
        out.append(np.stack(frames))
    return out


def analyse(critic, caption: str, videos: list[np.ndarray], short: str, gamma: float = 0.99) -> dict:
    scorer = EpisodeScorer(critic, caption, max_steps=len(videos[0]) + 1, short_history=short)
    shifted = []
    for video in videos:
        scorer.reset()
        raw = [scorer.add_frame(f) for f in video]  # raw[0]: the reset frame; one reward per step after it
        shifted.append([r - raw[1] for r in raw[1:]])
    rewards = np.array(shifted)  # [episodes, steps]
    mean = rewards.mean(0)
    total = rewards.var()
    time_share = float(mean.var() / total) if total > 0 else 0.0
    norm = VectorReturnNormalizer(1, gamma)
    for row in rewards:
        for r in row:  # as in SAC here: episodes end by truncation, which does not reset the discounted sum
            norm(np.array([r]), np.array([False]))
    return {"mean": mean.tolist(), "per_episode": rewards.tolist(), "time_share": time_share,
            "ramp_at_11": float(mean[min(10, len(mean) - 1)]), "later_mean": float(mean[11:].mean()),
            "normaliser_std": float(np.sqrt(norm.var[0] + 1e-8)), "reward_std": float(np.sqrt(total))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--critic", required=True)
    ap.add_argument("--task", required=True)
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True, help="writes OUT.json and OUT.png")
    add_threads_option(ap)
    args = ap.parse_args()
    apply_threads(args)
    critic = load_critic(args.critic, device="cpu").eval()
    caption = caption_for(args.task)
    with torch.inference_mode():
        videos = episodes_frames(args.task, args.episodes, args.steps, critic.image_size, args.seed)
        result = {short: analyse(critic, caption, videos, short) for short in ("pad", "repeat")}
    doc = {"task": args.task, "critic": args.critic, "episodes": args.episodes, "steps": args.steps,
           "policy": "uniform random actions", **result}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(doc, indent=1) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for ax, short in zip(axes, ("pad", "repeat"), strict=True):
        r = result[short]
        for row in r["per_episode"]:
            ax.plot(range(1, len(row) + 1), row, color="gray", alpha=0.4, linewidth=0.8)
        ax.plot(range(1, len(r["mean"]) + 1), r["mean"], color="C0", linewidth=2, label="mean over episodes")
        ax.axvline(12, color="C3", linestyle=":", label="12 frames seen")
        ax.set_title(f"--short-history {short}: time share {r['time_share']:.2f}")
        ax.set_xlabel("step t")
        ax.legend(fontsize=8)
    axes[0].set_ylabel("S(v_1:t) - S(v_1:1), random actions")
    fig.suptitle(f"{args.task}: critic reward of {args.episodes} random-action episodes")
    fig.savefig(args.out.with_suffix(".png"), dpi=110, bbox_inches="tight")
    for short in ("pad", "repeat"):
        r = result[short]
        print(f"{short}: mean shifted score at t=11 {r['ramp_at_11']:+.4f}, after t=12 {r['later_mean']:+.4f}, "
              f"time share {r['time_share']:.3f}, reward std {r['reward_std']:.4f}, "
              f"normaliser std {r['normaliser_std']:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
