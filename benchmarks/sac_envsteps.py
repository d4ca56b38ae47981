"""SAC collection env steps/s with the vlc reward: N envs stepped together vs one env, same critic, same run.

Collection is what `vlcmodel eval sac` does per transition besides updating: a Meta-World physics step, a
render of the corner camera and the critic reward (`vlcmodel.eval.sac.envs.TrainEnvs`, the product code;
random actions, as in the run's first `learning_starts` steps). Ours: `--num-envs N` (default 8) envs in
lockstep, one batched critic call per step. Baseline: the same with one env (the single-env loop). Rounds
alternate the two and each side keeps its best round (robust to load on a shared machine). Also printed:
the cost of each part per env step (where the time goes) and, with `--async-envs`, the same N envs in a
gymnasium AsyncVectorEnv; then the full loop with updates (`train_run`, `--updates-per-step` per transition,
steps/s from its metrics.jsonl, best of the rounds too).

Critic: `--critic DIR` (a trained one), else `--clip NAME` built with random weights (default `tiny` with the
MiniLM text tower at 64 px, the stand-in for the MW40 CPU recipe's critic; `vit-b32-random --image-size 224`
for ViT-B/32 shapes).

  python benchmarks/sac_envsteps.py                                    # a few minutes on 2 CPU cores
  python benchmarks/sac_envsteps.py --clip vit-b32-random --image-size 224 --steps 48 --no-full-loop
  python benchmarks/sac_envsteps.py --critic runs/mw40/best --device cuda --async-envs --full
Last line: `ratio: <N envs collection steps/s / 1 env collection steps/s>`.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from bench_common import add_threads_option, apply_threads

from vlcmodel.eval.sac.config import RunConfig, SACConfig
from vlcmodel.eval.sac.envs import TrainEnvs
from vlcmodel.eval.sac.run import read_metrics, train_run
from vlcmodel.model.checkpoint import build_critic, load_critic, save_critic


def run_config(args: argparse.Namespace, critic_dir: str, num_envs: int, **kw) -> RunConfig:
    base = dict(task=args.task, reward="vlc", critic=critic_dir, resolution=args.resolution, num_envs=num_envs,
                episode_steps=args.episode_steps, seed=0)
    base.update(kw)
    return RunConfig(**base)


def collect(envs: TrainEnvs, transitions: int, rng: np.random.Generator) -> float:
    """Collection env steps/s over `transitions` (all envs; an episode end resets every env, as in the run)."""
    n, act = envs.num_envs, envs.action_space
    envs.reset()
    envs.step(rng.uniform(act.low, act.high, (n, act.shape[0])).astype(np.float32))  # warm-up
    t0 = time.perf_counter()
    for _ in range(transitions // n):
        _obs, _r, _term, truncated, _s = envs.step(rng.uniform(act.low, act.high, (n, act.shape[0])).astype(np.float32))
        if truncated.all():
            envs.reset()
    return (transitions // n) * n / (time.perf_counter() - t0)


def parts_ms(all_envs: list[TrainEnvs], repeats: int, rng: np.random.Generator) -> list[dict[str, float]]:
    """Median ms per env step of physics, rendering and the critic reward (in-process envs), measured apart;
    the env sets take turns at every repeat so they see the same machine load."""
    times = [{"physics": [], "render": [], "reward": []} for _ in all_envs]
    for envs in all_envs:
        envs.reset()
    for _ in range(repeats):
        for envs, out in zip(all_envs, times, strict=True):
            n, act, scenes = envs.num_envs, envs.action_space, envs.scenes
            actions = rng.uniform(act.low, act.high, (n, act.shape[0])).astype(np.float32)
            t0 = time.perf_counter()
            for i, se in enumerate(scenes.scene_envs):
                se.env.step(actions[i])
            t1 = time.perf_counter()
            frames = scenes._frames(np.arange(n))
            t2 = time.perf_counter()
            envs.reward.step(frames, np.zeros(n), np.zeros(n, bool))
            t3 = time.perf_counter()
            for k, seconds in zip(out, (t1 - t0, t2 - t1, t3 - t2), strict=True):
                out[k].append(1000 * seconds / n)
    return [{k: statistics.median(v) for k, v in out.items()} for out in times]


def full_loop(args: argparse.Namespace, critic_dir: str, num_envs: int, out: Path) -> float:
    """Env steps/s of a fresh `train_run` past learning_starts (median of its metrics.jsonl rows)."""
    import shutil

    n = num_envs
    shutil.rmtree(out / f"n{n}", ignore_errors=True)
    steps = max(args.loop_steps, args.loop_learning_starts + 24 * n) // n * n  # rows past the warm-up to time
    sac = SACConfig(learning_starts=args.loop_learning_starts, updates_per_step=args.updates_per_step,
                    update_mode=args.update_mode)
    cfg = run_config(args, critic_dir, n, steps=steps, eval_every=10 * steps, eval_episodes=1,
                     checkpoint_every=10 * steps, log_every=4 * n, sac=sac)
    train_run(cfg, out / f"n{n}", torch.device(args.device))
    rows = read_metrics(out / f"n{n}" / "vlc" / "seed0" / "metrics.jsonl")[1:]  # the first spans the warm-up
    return statistics.median(r["steps_per_s"] for r in rows)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--full", action="store_true", help="more steps per measurement")
    ap.add_argument("--critic", default=None, help="a critic directory (default: --clip with random weights)")
    ap.add_argument("--clip", default="tiny", help="random-weight critic without --critic: tiny, vit-b32-random")
    ap.add_argument("--image-size", type=int, default=64, help="input size of the built critic")
    ap.add_argument("--text-tower", default="minilm", help="text tower of the built critic ('none': CLIP's)")
    ap.add_argument("--num-envs", type=int, default=8)
    ap.add_argument("--steps", type=int, default=None, help="transitions per collection measurement")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--task", default="drawer-open-v3")
    ap.add_argument("--episode-steps", type=int, default=200)
    ap.add_argument("--async-envs", action="store_true", help="also measure the N envs as a gymnasium AsyncVectorEnv")
    ap.add_argument("--no-full-loop", dest="full_loop", action="store_false")
    ap.add_argument("--loop-steps", type=int, default=None, help="transitions of each full-loop run")
    ap.add_argument("--loop-learning-starts", type=int, default=64)
    ap.add_argument("--updates-per-step", type=float, default=1.0)
    ap.add_argument("--update-mode", default="eager", help="eager, compile or graph (CUDA)")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    add_threads_option(ap)
    args = ap.parse_args()
    apply_threads(args)
    n = args.num_envs
    steps = args.steps or (4 * n * 20 if args.full else 2 * n * 10)
    args.loop_steps = args.loop_steps or (1024 if args.full else 256)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if args.critic:
            critic_dir = str(Path(args.critic).resolve())
            name = args.critic
        else:
            tower = None if args.text_tower == "none" else args.text_tower
            critic = build_critic(args.clip, text_tower=tower, image_size=args.image_size)
            torch.nn.init.normal_(critic.head.weight, std=0.05)  # a new head is zero: make the scores vary
            save_critic(critic, tmp / "critic")
            critic_dir, name = str(tmp / "critic"), f"{args.clip} (random weights, text tower {args.text_tower})"
        image_size = load_critic(critic_dir).image_size
        args.resolution = image_size
        rng = np.random.default_rng(0)
        one = TrainEnvs(run_config(args, critic_dir, 1), np.random.default_rng(0), torch.device(args.device))
        many = TrainEnvs(run_config(args, critic_dir, n), np.random.default_rng(0), torch.device(args.device))
        workers = TrainEnvs(run_config(args, critic_dir, n, async_envs=True), np.random.default_rng(0),
                            torch.device(args.device)) if args.async_envs else None
        best = {"1": 0.0, str(n): 0.0, f"{n} async": 0.0}
        for rnd in range(args.rounds):  # interleaved rounds, best of each
            got = {"1": collect(one, steps, rng), str(n): collect(many, steps, rng)}
            if workers is not None:
                got[f"{n} async"] = collect(workers, steps, rng)
            print(f"round {rnd}: " + ", ".join(f"N={k} {v:.1f} steps/s" for k, v in got.items()), flush=True)
            best = {k: max(best[k], got.get(k, 0.0)) for k in best}
        p1, pn = parts_ms([one, many], 20, rng)
        one.close(), many.close()
        if workers is not None:
            workers.close()
        print(f"critic: {name}, {image_size} px, device {args.device}; torch threads {torch.get_num_threads()}; "
              f"task {args.task}; {steps} transitions per measurement, best of {args.rounds} rounds")
        for label, parts in (("N=1", p1), (f"N={n}", pn)):
            print(f"  ms per env step at {label}: " + ", ".join(f"{k} {v:.2f}" for k, v in parts.items()))
        if workers is not None:
            print(f"collection, N={n} as a gymnasium AsyncVectorEnv (a process per env): {best[f'{n} async']:.1f} "
                  f"env steps/s ({best[f'{n} async'] / best['1']:.2f}x N=1)")
        if args.full_loop:  # interleaved rounds, best of each, as for collection
            loop1 = loopn = 0.0
            for _ in range(args.rounds):
                loop1 = max(loop1, full_loop(args, critic_dir, 1, tmp))
                loopn = max(loopn, full_loop(args, critic_dir, n, tmp))
            print(f"full loop with updates ({args.updates_per_step:g} per transition, {args.update_mode}, batch 256, "
                  f"3x400 MLPs): N=1 {loop1:.1f}, N={n} {loopn:.1f} env steps/s ({loopn / loop1:.2f}x)")
        print(f"collection (env step + render + vlc reward): N=1 {best['1']:.1f} env steps/s, N={n} "
              f"{best[str(n)]:.1f} env steps/s")
        print(f"ratio: {best[str(n)] / best['1']:.2f}")


if __name__ == "__main__":
    main()
