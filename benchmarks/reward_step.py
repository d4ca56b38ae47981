"""Reward latency per environment step: incremental features vs re-encoding the 12 sampled frames each step.

Ours (`vlcmodel.reward.online.EpisodeScorer`): encode only the new frame, keep every frame's features, run the
temporal transformer on the 12-frame linspace of the history. Baseline (what the reference implementation
does): at every step, pick the same 12 frames of the history and push all 12 through the image encoder
again, then the temporal transformer. Same critic (random-weight ViT-B/32 shapes, CLIPConfig defaults),
same frames, one run; the scores of the two are checked to agree. Rendering is left out (equal in both).

`--batch B` scores B envs' histories per step the way `vlcmodel eval sac --num-envs B` does (one encoder call
for the B new frames, one temporal call for the B histories; `vlcmodel.reward.online.BatchedEpisodeScorer`), against
the baseline run once per env; times are per step of all B envs (latency) and per env step (throughput).
`--critic DIR` times a trained critic instead of `--clip`.

  python benchmarks/reward_step.py            # 30-step episode, CPU, a few minutes
  python benchmarks/reward_step.py --full     # a 200-step episode (the RL episode length)
  python benchmarks/reward_step.py --device cuda --batch 8 --full
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from bench_common import add_threads_option, apply_threads

from vlcmodel.model.checkpoint import build_critic, load_critic
from vlcmodel.reward.online import BatchedEpisodeScorer, score_video_from_scratch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--full", action="store_true")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--clip", default="vit-b32-random")
    ap.add_argument("--critic", default=None, help="a critic directory instead of --clip")
    ap.add_argument("--batch", type=int, default=1, help="envs scored together per step")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--precision", default="fp32", help="fp32 or bf16 (the critic's own autocast; head in fp32)")
    add_threads_option(ap)
    args = ap.parse_args()
    apply_threads(args)
    steps = args.steps or (200 if args.full else 30)
    if args.critic:
        critic = load_critic(args.critic, device=args.device).eval()
    else:
        critic = build_critic(args.clip).eval().to(args.device)
        torch.nn.init.normal_(critic.head.weight, std=0.05)  # a new head is zero: nonzero scores make the check real
    critic.set_precision(args.precision)
    caption, b, size = "Open the drawer", args.batch, critic.image_size
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(steps, b, size, size, 3), dtype=np.uint8)  # [step, env, ...]

    def sync() -> None:
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()

    # warm-up both paths
    warm = BatchedEpisodeScorer(critic, caption, b, max_steps=steps)
    for f in frames[:3]:
        warm.add_frames(f)
    score_video_from_scratch(critic, caption, frames[:3, 0])

    # interleaved per step (ours, then the baseline on the same histories) so both see the same machine load
    scorer = BatchedEpisodeScorer(critic, caption, b, max_steps=steps)
    ours, base, inc_scores, ref_scores = [], [], [], []
    for t in range(steps):
        sync()
        t0 = time.perf_counter()
        inc_scores.append(scorer.add_frames(frames[t]))
        sync()
        t1 = time.perf_counter()
        ref_scores.append([score_video_from_scratch(critic, caption, frames[: t + 1, e]) for e in range(b)])
        sync()
        ours.append(t1 - t0)
        base.append(time.perf_counter() - t1)
    err = float(np.max(np.abs(np.array(inc_scores) - np.array(ref_scores))))
    ms_ours, ms_base = 1000 * float(np.median(ours)), 1000 * float(np.median(base))
    name = args.critic or args.clip
    print(f"critic: {name} (image {size}px, embed {critic.config.embed_dim}), device {args.device}, "
          f"precision {args.precision}, "
          f"torch threads {torch.get_num_threads()}, episode of {steps} steps, {b} env(s) per step")
    print(f"incremental (encode the {b} new frame(s) + temporal transformer, one call each): {ms_ours:.2f} ms/step "
          f"(median; {ms_ours / b:.2f} ms per env step)")
    print(f"re-encode 12 frames every step (reference implementation, per env): {ms_base:.2f} ms/step "
          f"({ms_base / b:.2f} ms per env step)")
    print(f"max |score difference| between the two: {err:.2e}")
    print(f"ratio: {ms_base / ms_ours:.2f}")


if __name__ == "__main__":
    main()
