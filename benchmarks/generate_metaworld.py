"""Stored frames per second: the Meta-World generator against the naive way, same tasks, seeds and K.

Ours (`vlcdata.sources.metaworld.generate_episode`): simulate without rendering, keep the physics state of
each step, restore and render only the K storage steps, fast render settings, one GL context.
Naive: the env's own renderer (`render_mode="rgb_array"`, shipped quality: multisampling, shadows,
reflections), one render per step during the rollout, then keep the same K steps.

The naive side replays only the seeds the generator accepted (it is spared the rejected draws), so the
ratio is a lower bound. Neither side includes JPEG/tar writing (the same sink serves both).

    .venv/bin/python benchmarks/generate_metaworld.py            # 3 tasks, 1 success + 1 failure each
    .venv/bin/python benchmarks/generate_metaworld.py --full     # the 10 MW10 tasks, 2 + 2 each
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from metaworld.env_dict import ALL_V3_ENVIRONMENTS  # noqa: E402

from vlcdata.core.sampling import storage_indices  # noqa: E402
from vlcdata.sim import metaworld as sim  # noqa: E402
from vlcdata.sources import metaworld as mw  # noqa: E402
from vlcdata.sources.settings import MetaWorldSettings  # noqa: E402


def ours(tasks: list[str], per_kind: int, frames: int, size: int) -> tuple[int, float, list[dict]]:
    cfg = MetaWorldSettings(seed=0, noise=0.7, expert_max_steps=500, failure_steps=200, success_tail=5, max_draws=50,
                            frames=frames)
    stored, made = 0, []
    t0 = time.perf_counter()
    for task in tasks:
        env, renderer = mw._worker_env(task, "corner", size, False)
        for kind in ("success", "failure"):
            for slot in range(per_kind):
                episode, reason = mw.generate_episode(task, kind, slot, "train", cfg, env, renderer)
                if episode is None:
                    print(f"  ours: {task} {kind} slot {slot}: {reason}")
                    continue
                stored += episode.num_frames
                made.append({"task": task, "kind": kind, "slot": slot, "num_steps": episode.num_steps,
                             **{k: episode.extra[k] for k in ("seed", "attempt", "noise")}})
    return stored, time.perf_counter() - t0, made


def naive(made: list[dict], frames: int, size: int) -> tuple[int, float, int]:
    envs: dict[str, object] = {}  # kept alive: a garbage-collected render env breaks the next one's GL context
    stored, black = 0, 0
    t0 = time.perf_counter()
    for ep in made:
        task = ep["task"]
        if task not in envs:
            envs[task] = ALL_V3_ENVIRONMENTS[task](render_mode="rgb_array", camera_name="corner",
                                                   width=size, height=size)
        env = envs[task]
        env.set_task(sim.seeded_task(env, task, ep["seed"]))
        _, rng = mw.draw_seeds(0, task, ep["kind"], ep["slot"], ep["attempt"])
        policy = sim.expert_policy(task)
        obs, _ = env.reset()
        video = [env.render()[::-1, ::-1]]
        for _ in range(ep["num_steps"] - 1):
            action = policy.get_action(obs)
            explore, random_action = rng.random(), rng.uniform(-1.0, 1.0, size=4)
            if explore < ep["noise"]:
                action = random_action
            obs, *_ = env.step(action)
            video.append(env.render()[::-1, ::-1])
        kept = np.stack([video[i] for i in storage_indices(len(video), frames)])
        black += int(sum(not f.any() for f in kept))
        stored += len(kept)
    return stored, time.perf_counter() - t0, black


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--full", action="store_true", help="MW10 tasks, 2 successes + 2 failures each")
    parser.add_argument("--tasks", default="reach-v3,door-open-v3,drawer-open-v3")
    parser.add_argument("--per-kind", type=int, default=1, help="episodes per task and kind")
    parser.add_argument("--frames", type=int, default=48)
    parser.add_argument("--resolution", type=int, default=224)
    args = parser.parse_args()
    tasks = sim.resolve_tasks(None, "mw10") if args.full else sim.resolve_tasks(args.tasks, None)
    per_kind = 2 if args.full else args.per_kind
    print(f"tasks {','.join(tasks)}; {per_kind} success + {per_kind} failure each; K={args.frames}; "
          f"{args.resolution}px; corner camera; one process")
    n_ours, t_ours, made = ours(tasks, per_kind, args.frames, args.resolution)
    steps = sum(e["num_steps"] for e in made)
    print(f"ours : {len(made)} episodes, {steps} simulated steps, {n_ours} stored frames in {t_ours:.1f} s "
          f"= {n_ours / t_ours:.1f} stored frames/s")
    n_naive, t_naive, black = naive(made, args.frames, args.resolution)
    print(f"naive: {len(made)} episodes, {steps} rendered steps, {n_naive} stored frames in {t_naive:.1f} s "
          f"= {n_naive / t_naive:.1f} stored frames/s" + (f" ({black} black frames)" if black else ""))
    print(f"ratio: {(n_ours / t_ours) / (n_naive / t_naive):.2f}")


if __name__ == "__main__":
    main()
