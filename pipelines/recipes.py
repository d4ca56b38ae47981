"""The recipes. Each is a generator of Steps over settings `s` (defaults below, `--set key=value` overrides).

- demo:     a few minutes on a 2-core CPU: small Meta-World set, tiny critic, offline metrics, 1-of-6 ranking,
            reward curves, a short SAC run with the critic as reward.
- mw50:     train on all 50 tasks; SAC with dense, sparse and VLC rewards on the tasks that the dense reward
            solves (>= 98% within the step budget, the paper's selection), 5 seeds.
- mw40:     train on MW40; offline metrics, the model-based table and SAC on the MW10 held-out tasks, 10 seeds.
- openx:    ingest Open X-Embodiment, train on a weighted mixture of its datasets (Octo's magic-soup weights),
            SAC on Meta-World with the Open X critic (cross-domain).
- vlmbench: ingest VLMbench, train, offline metrics with group (1-of-N) accuracy on its test split.
- mw40-cpu: MW40 -> MW10 on a 2-core CPU in about an hour: small-resolution data; the critic in ROOT/critic is
            a frozen packaged ImageNet tower (`tower`, encoded once by `vlcmodel embed`) with the temporal and text
            sides trained on its features; the from-scratch conv critic is a comparison row (ROOT/conv;
            `--set tower=` makes it the default again), `--set lorel=1` adds the LOReL objective; offline
            metrics and 1-of-6 ranking of each, ROOT/results.md (docs/critic-learning.md, issue 22).
- mw40-cpu-rl: SAC from Meta-World state on 3 MW40 training tasks with sparse, vlc (the mw40-cpu recipe's conv
            critic, the one docs/rl.md measured) and dense rewards, seeds in parallel on both cores;
            ROOT/rl/results.md + ROOT/rl/curves.png (docs/rl.md: how the tasks and the CPU budget were chosen).
"""

from __future__ import annotations

import hashlib
import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from pipelines.runner import Step, tool

VLCDATA, VLCMODEL = tool("vlcdata"), tool("vlcmodel")

DEFAULTS: dict[str, dict[str, Any]] = {
    "demo": {"root": "runs/demo", "tasks": "reach-v3,drawer-open-v3,button-press-topdown-v3", "successes": 8,
             "failures": 6, "resolution": 64, "frames": 16, "train_steps": 600, "batch_size": 8,
             # the tiny critic trains from random weights: lr 1e-3, not the 1e-4 meant for layers on pretrained
             # CLIP (measured on this demo set: val AUROC 0.89 at 600 steps with 1e-3, 0.44-0.56 with 1e-4)
             "train_lr": 1e-3,
             "sac_task": "reach-v3", "sac_steps": 1500, "rank_inits": 4, "curves_task": "drawer-open-v3",
             "workers": 2},
    "mw50": {"root": "runs/mw50", "data": "data/mw50", "clip": "openai/clip-vit-base-patch32", "train_steps": 20000,
             "batch_size": 64, "seeds": "0,1,2,3,4", "sac_steps": 800000, "tasks": "all", "workers": 8,
             "sac_tasks": ""},
    "mw40": {"root": "runs/mw40", "data": "data", "clip": "openai/clip-vit-base-patch32", "train_steps": 20000,
             "batch_size": 64, "seeds": "0,1,2,3,4,5,6,7,8,9", "sac_steps": 800000, "rank_inits": 50,
             "workers": 8, "sac_tasks": ""},
    "openx": {"root": "runs/openx", "data": "data/openx", "openx_dir": "/data/open_x", "datasets": "language",
              "clip": "openai/clip-vit-base-patch32", "train_steps": 200000, "batch_size": 64, "seeds": "0,1,2,3,4",
              "sac_steps": 800000, "sac_tasks": "", "dense_root": "runs/mw50", "workers": 8,
              "mixture_weights": "manifests/openx_mixture.yaml"},
    # measured on 2 shared cores (docs/critic-learning.md): the conv critic (the `conv` row), grouped batches,
    # relative ranking at alpha 1, MiniLM tuned at 1e-4 (text_lr_mult 0.1: better on held-out tasks than 1e-6);
    # 1500 steps took about 20 min of training; --threads 1 plus one data worker keeps both cores busy
    # without oversubscribing them. The default critic (`tower_*`, issue 22's levers): a frozen packaged tower,
    # at its 224 px input, late fusion, MiniLM frozen, the paper's absolute ranking at alpha 33, 400 steps.
    "mw40-cpu": {"root": "runs/mw40-cpu", "data": "", "successes": 8, "failures": 6, "test_successes": 4,
                 "test_failures": 4, "resolution": 64, "clip": "conv", "train_steps": 1500, "batch_size": 16,
                 "train_lr": 1e-3, "text_lr_mult": 0.1, "alpha": 1.0, "ranking": "relative", "val_every": 250,
                 "threads": 1, "workers": 1, "data_workers": 2,
                 "rank_inits_mw40": 3, "rank_inits_mw10": 10, "rank_seed": 1, "lorel": 0, "conv": 1,
                 "tower": "efficientnet-lite0", "tower_size": 224, "tower_fusion": "late", "tower_steps": 400,
                 "tower_warmup": 50, "tower_ranking": "absolute", "tower_alpha": 33.0},
    # SAC at CPU scale (docs/rl.md): the same settings for the three rewards; smaller networks and batch,
    # fewer random steps, half an update per step and 150-step episodes than the paper (all listed in results.md).
    # Probes at 12k steps (seed 0): dense reached 50% on handle-press, 0-10% on door-lock and reach-wall (and 0%
    # on button-press-topdown, dropped), sparse 10%, 10%, 0%: 40k steps is the estimate for dense to get there,
    # ~6 core-hours for 3 tasks x 3 rewards x 3 seeds unloaded (not yet run in full)
    "mw40-cpu-rl": {"root": "runs/mw40-cpu", "critic": "",
                    "tasks": "handle-press-v3,door-lock-v3,reach-wall-v3",
                    "seeds": "0,1,2", "steps": 24000, "rewards": "sparse,vlc,dense", "hidden": 256, "layers": 2,
                    "batch_size": 128, "learning_starts": 1000, "updates_per_step": 0.5, "episode_steps": 150,
                    "eval_every": 4000, "eval_episodes": 10, "checkpoint_every": 4000, "num_envs": 1,
                    "short_history": "repeat", "jobs": 2, "threads": 1},
    "vlmbench": {"root": "runs/vlmbench", "data": "data/vlmbench", "vlmbench_root": "/data/vlmbench",
                 "clip": "openai/clip-vit-base-patch32", "train_steps": 20000, "batch_size": 64, "workers": 8},
}


def _seeds(s: dict[str, Any]) -> list[str]:
    return [x for x in str(s["seeds"]).split(",") if x]


def _solved_by_dense(root: Path, tasks: list[str]) -> list[str]:
    """Tasks whose dense-reward SAC runs reached >= 98% mean success (their summary.json says where)."""
    solved = []
    for task in tasks:
        path = root / "sac" / task / "summary.json"
        if path.is_file() and json.loads(path.read_text()).get("converged_step") is not None:
            solved.append(task)
    return solved


def _sac(s: dict[str, Any], root: Path, task: str, reward: str, critic: Path | None, seeds: str,
         steps: int | None = None, out_root: Path | None = None) -> Step:
    argv = VLCMODEL + ["eval", "sac", "--task", task, "--reward", reward, "--steps", str(steps or s["sac_steps"]),
                       "--seeds", seeds, "--out", str((out_root or root) / "sac" / task), "--quiet"]
    if critic is not None:
        argv += ["--critic", str(critic)]
    return Step(f"sac/{task}/{reward}", argv)


def _train(s: dict[str, Any], root: Path, shards: str, val: str | None, extra: list[str] | None = None) -> Step:
    argv = VLCMODEL + ["train", "--shards", shards, "--out", str(root / "critic"), "--clip", str(s["clip"]),
                       "--steps", str(s["train_steps"]), "--batch-size", str(s["batch_size"]), "--resume",
                       "--quiet"]
    if val:
        argv += ["--val-shards", val]
    return Step("train", argv + (extra or []))


def demo(s: dict[str, Any]) -> Iterator[Step]:
    root = Path(s["root"])
    data, critic = root / "data", root / "critic" / "best"
    yield Step("data", VLCDATA + ["generate", "metaworld", "--tasks", s["tasks"], "--successes", str(s["successes"]),
                                  "--failures", str(s["failures"]), "--resolution", str(s["resolution"]),
                                  "--frames", str(s["frames"]), "--val-fraction", "0.25", "--workers",
                                  str(s["workers"]), "--out", str(data), "--quiet"])
    yield Step("validate", VLCDATA + ["validate", str(data), "--quiet"])
    yield Step("summary", VLCDATA + ["stats", str(data)])
    yield Step("train", VLCMODEL + ["train", "--shards", str(data / "train-*.tar"), "--out", str(root / "critic"),
                                    "--clip", "tiny", "--image-size", str(s["resolution"]),
                                    "--steps", str(s["train_steps"]), "--batch-size", str(s["batch_size"]),
                                    "--lr", str(s["train_lr"]), "--val-shards", str(data / "val-*.tar"),
                                    "--val-every", "100", "--workers", "0", "--save-every", "100", "--resume",
                                    "--quiet"])
    yield Step("offline", VLCMODEL + ["eval", "offline", "--critic", str(critic), "--shards", str(data / "val-*.tar"),
                                      "--out", str(root / "offline.json"), "--quiet"])
    yield Step("rank", VLCMODEL + ["eval", "rank", "--critic", str(critic), "--tasks", s["tasks"],
                                   "--inits", str(s["rank_inits"]), "--out", str(root / "rank.json"), "--quiet"])
    yield Step("curves", VLCMODEL + ["eval", "curves", "--critic", str(critic), "--task", s["curves_task"],
                                     "--out", str(root / "curves.png")])
    yield Step("sac", VLCMODEL + ["eval", "sac", "--task", s["sac_task"], "--reward", "vlc", "--critic", str(critic),
                                  "--steps", str(s["sac_steps"]), "--learning-starts", "500", "--batch-size", "64",
                                  "--eval-every", "500", "--eval-episodes", "5", "--checkpoint-every", "500",
                                  "--episode-steps", "100", "--out", str(root / "sac"), "--quiet"])


def mw50(s: dict[str, Any]) -> Iterator[Step]:
    root, data = Path(s["root"]), Path(s["data"])
    yield Step("data", VLCDATA + ["generate", "metaworld", "--tasks", s["tasks"], "--successes", "40",
                                  "--failures", "32", "--noise", "0.7", "--workers", str(s["workers"]),
                                  "--out", str(data), "--quiet"])
    yield _train(s, root, str(data / "train-*.tar"), str(data / "val-*.tar"))
    from vlcmodel.eval.envs import resolve_tasks

    candidates = resolve_tasks(s["sac_tasks"]) if s["sac_tasks"] else resolve_tasks("mw50")
    seeds = ",".join(_seeds(s))
    for task in candidates:
        yield _sac(s, root, task, "dense", None, seeds)
    for task in _solved_by_dense(root, candidates) if not s["sac_tasks"] else candidates:
        yield _sac(s, root, task, "sparse", None, seeds)
        yield _sac(s, root, task, "vlc", root / "critic" / "best", seeds)


def mw40(s: dict[str, Any]) -> Iterator[Step]:
    root, data = Path(s["root"]), Path(s["data"])
    yield Step("data-mw40", VLCDATA + ["generate", "metaworld", "--split", "mw40", "--successes", "40",
                                       "--failures", "32", "--noise", "0.7", "--workers", str(s["workers"]),
                                       "--out", str(data / "mw40"), "--quiet"])
    yield Step("data-mw10", VLCDATA + ["generate", "metaworld", "--split", "mw10", "--split-name", "test",
                                       "--successes", "10", "--failures", "10", "--noise", "0.7", "--workers",
                                       str(s["workers"]), "--out", str(data / "mw10"), "--quiet"])
    yield _train(s, root, str(data / "mw40" / "train-*.tar"), str(data / "mw40" / "val-*.tar"))
    critic = root / "critic" / "best"
    yield Step("offline", VLCMODEL + ["eval", "offline", "--critic", str(critic), "--shards",
                                      str(data / "mw10" / "test-*.tar"), "--out", str(root / "offline.json"),
                                      "--quiet"])
    yield Step("rank", VLCMODEL + ["eval", "rank", "--critic", str(critic), "--tasks", "mw10", "--inits",
                                   str(s["rank_inits"]), "--out", str(root / "rank.json"), "--quiet"])
    from vlcmodel.eval.envs import resolve_tasks

    candidates = resolve_tasks(s["sac_tasks"] or "mw10")
    seeds = ",".join(_seeds(s))
    for task in candidates:
        yield _sac(s, root, task, "dense", None, seeds)
    for task in _solved_by_dense(root, candidates) if not s["sac_tasks"] else candidates:
        yield _sac(s, root, task, "sparse", None, seeds)
        yield _sac(s, root, task, "vlc", critic, seeds)


def openx(s: dict[str, Any]) -> Iterator[Step]:
    root, data = Path(s["root"]), Path(s["data"])
    yield Step("data", VLCDATA + ["ingest", "openx", "--data-dir", s["openx_dir"], "--datasets", s["datasets"],
                                  "--workers", str(s["workers"]), "--out", str(data), "--quiet"])
    # the datasets are mixed by Octo's magic-soup weights (manifests/openx_mixture.yaml), not by their sizes
    mixture = root / "mixture.yaml"
    yield Step("mixture", [sys.executable, "-m", "pipelines.openx_mixture", "--data", str(data),
                           "--weights", str(s["mixture_weights"]), "--out", str(mixture)])
    train = _train(s, root, str(data / "train-*.tar"), None)
    shards_at = train.argv.index("--shards")
    yield Step("train", train.argv[:shards_at] + ["--mixture", str(mixture)] + train.argv[shards_at + 2:])
    from vlcmodel.eval.envs import resolve_tasks

    # the tasks the dense reward solves, from the mw50 recipe's dense runs (or --set sac_tasks=...)
    dense_root = Path(s["dense_root"])
    tasks = resolve_tasks(s["sac_tasks"]) if s["sac_tasks"] else _solved_by_dense(dense_root, resolve_tasks("mw50"))
    if not tasks:
        print("[openx] no dense-solved tasks known yet: run `python -m pipelines mw50` first or --set sac_tasks=...")
    for task in tasks:
        yield _sac(s, root, task, "vlc", root / "critic" / "best", ",".join(_seeds(s)))


def vlmbench(s: dict[str, Any]) -> Iterator[Step]:
    root, data = Path(s["root"]), Path(s["data"])
    yield Step("data", VLCDATA + ["ingest", "vlmbench", "--root", s["vlmbench_root"], "--workers",
                                  str(s["workers"]), "--out", str(data), "--quiet"])
    yield _train(s, root, str(data / "train-*.tar"), str(data / "val-*.tar"))
    yield Step("offline", VLCMODEL + ["eval", "offline", "--critic", str(root / "critic" / "best"), "--shards",
                                      str(data / "test-*.tar"), "--out", str(root / "offline.json"), "--quiet"])


def _cpu_train(s: dict[str, Any], name: str, data: Path, out: Path, extra: list[str]) -> Step:
    return Step(name, VLCMODEL + ["train", "--shards", str(data / "mw40" / "train-*.tar"),
                                  "--val-shards", str(data / "mw40" / "val-*.tar"), "--out", str(out),
                                  "--clip", str(s["clip"]), "--text-tower", "minilm",
                                  "--image-size", str(s["resolution"]), "--steps", str(s["train_steps"]),
                                  "--batch-size", str(s["batch_size"]), "--lr", str(s["train_lr"]),
                                  "--clip-lr-mult", str(s["text_lr_mult"]),  # MiniLM tuned at lr x this
                                  "--threads", str(s["threads"]), "--workers", str(s["workers"]),
                                  "--val-every", str(s["val_every"]), "--save-every", str(s["val_every"]),
                                  "--resume", "--quiet"] + extra)


def _cpu_data_dir(s: dict[str, Any]) -> Path:
    """Where the mw40-cpu data live: `data` when set, else ROOT/data (mw40-cpu-rl reads the same)."""
    return Path(s["data"]) if s["data"] else Path(s["root"]) / "data"


def _cpu_data(s: dict[str, Any], data: Path) -> Iterator[Step]:
    common = ["--noise", "0.7", "--resolution", str(s["resolution"]), "--workers", str(s["data_workers"]), "--quiet"]
    yield Step("data-mw40", VLCDATA + ["generate", "metaworld", "--split", "mw40", "--successes", str(s["successes"]),
                                       "--failures", str(s["failures"]), "--out", str(data / "mw40")] + common)
    yield Step("data-mw10", VLCDATA + ["generate", "metaworld", "--split", "mw10", "--split-name", "test",
                                       "--successes", str(s["test_successes"]), "--failures", str(s["test_failures"]),
                                       "--out", str(data / "mw10")] + common)


def _cpu_conv(s: dict[str, Any], root: Path) -> tuple[str, Path]:
    """Step-name prefix and directory of the from-scratch conv critic: the default (ROOT) without a tower, else
    the comparison row (ROOT/conv)."""
    return ("", root) if not s["tower"] else ("conv-", root / "conv")


def _cpu_conv_train(s: dict[str, Any], root: Path, data: Path) -> Step:
    prefix, base = _cpu_conv(s, root)
    return _cpu_train(s, f"{prefix}train", data, base / "critic", ["--alpha", str(s["alpha"]),
                                                                   "--ranking", str(s["ranking"])])


def _cpu_tower(s: dict[str, Any], root: Path, data: Path) -> Iterator[Step]:
    """The default critic: the tower encodes the MW40 training frames once (`vlcmodel embed`, frames resized to
    its input size), the temporal and text sides train on those features (MiniLM frozen, each caption encoded
    once), and the critic is evaluated on pixels like the conv one (rendered at the data's resolution, resized to
    the tower's)."""
    feats = root / "features"
    yield Step("embed", VLCMODEL + ["embed", "--shards", str(data / "mw40" / "train-*.tar"), "--clip",
                                    str(s["tower"]), "--image-size", str(s["tower_size"]), "--out", str(feats),
                                    "--quiet"])
    yield Step("train", VLCMODEL + ["train", "--features", str(feats), "--out", str(root / "critic"),
                                    "--text-tower", "minilm", "--freeze-text", "--steps", str(s["tower_steps"]),
                                    "--warmup", str(s["tower_warmup"]), "--batch-size", str(s["batch_size"]),
                                    "--lr", str(s["train_lr"]), "--alpha", str(s["tower_alpha"]),
                                    "--ranking", str(s["tower_ranking"]), "--fusion", str(s["tower_fusion"]),
                                    "--threads", str(s["threads"]), "--workers", str(s["workers"]),
                                    "--save-every", str(s["val_every"]), "--resume", "--quiet"])
    yield from _cpu_evals(s, "", root, root / "critic" / "best", data, resolution=int(s["resolution"]))


def _cpu_evals(s: dict[str, Any], prefix: str, base: Path, critic: Path, data: Path,
               resolution: int | None = None) -> Iterator[Step]:
    for split, shards in (("mw40", data / "mw40" / "val-*.tar"), ("mw10", data / "mw10" / "test-*.tar")):
        yield Step(f"{prefix}offline-{split}", VLCMODEL + ["eval", "offline", "--critic", str(critic), "--shards",
                                                           str(shards), "--out", str(base / f"offline-{split}.json"),
                                                           "--quiet"])
    for split in ("mw40", "mw10"):
        # --seed differs from the data's (0): the MW40 tasks are ranked from initial states never trained on
        yield Step(f"{prefix}rank-{split}", VLCMODEL + ["eval", "rank", "--critic", str(critic), "--tasks", split,
                                                        "--inits", str(s[f"rank_inits_{split}"]),
                                                        "--seed", str(s["rank_seed"]),
                                                        "--out", str(base / f"rank-{split}.json"), "--quiet"]
                   + (["--resolution", str(resolution)] if resolution else []))


def _digest(paths: list[Path]) -> str:
    h = hashlib.sha256()
    for p in paths:
        h.update(p.read_bytes() if p.is_file() else b"-")
    return h.hexdigest()[:16]


def mw40_cpu(s: dict[str, Any]) -> Iterator[Step]:
    root, data = Path(s["root"]), _cpu_data_dir(s)
    yield from _cpu_data(s, data)
    if s["tower"]:
        yield from _cpu_tower(s, root, data)
    prefix, base = _cpu_conv(s, root)
    if not s["tower"] or int(s["conv"]):
        yield _cpu_conv_train(s, root, data)
        yield from _cpu_evals(s, prefix, base, base / "critic" / "best", data)
    if int(s["lorel"]):
        yield _cpu_train(s, "train-lorel", data, root / "lorel" / "critic", ["--objective", "lorel"])
        yield from _cpu_evals(s, "lorel-", root / "lorel", root / "lorel" / "critic" / "best", data)
    inputs = [base / f"{k}.json" for base in (root, root / "conv", root / "lorel")
              for k in ("offline-mw40", "offline-mw10", "rank-mw40", "rank-mw10")]
    # the digest of its inputs is part of the command: a rerun rewrites the table only when an input changed
    yield Step("table", [sys.executable, "-m", "pipelines.results_table", "--root", str(root),
                         "--inputs", _digest(inputs)])


RL_SAC_KEYS = ("steps", "hidden", "layers", "batch_size", "learning_starts", "updates_per_step", "episode_steps",
               "eval_every", "eval_episodes", "checkpoint_every", "num_envs")


def rl_sac_argv(s: dict[str, Any], task: str, reward: str, seed: str, out: Path, critic: Path) -> list[str]:
    """One seed's `vlcmodel eval sac` of the mw40-cpu-rl recipe: the same SAC settings for every reward."""
    argv = VLCMODEL + ["eval", "sac", "--task", task, "--reward", reward, "--seeds", seed, "--out", str(out),
                       "--threads", str(s["threads"]), "--quiet"]
    for key in RL_SAC_KEYS:
        argv += ["--" + key.replace("_", "-"), str(s[key])]
    # the critic's own settings go to the vlc runs only (they do not change the state-reward runs)
    return argv + (["--critic", str(critic), "--short-history", str(s["short_history"])] if reward == "vlc" else [])


def mw40_cpu_rl(s: dict[str, Any]) -> Iterator[Step]:
    root = Path(s["root"])
    if s["critic"]:
        critic = Path(s["critic"])
    else:  # the mw40-cpu recipe's conv critic in the same ROOT (the one docs/rl.md measured), trained first; the
        # steps are the mw40-cpu recipe's own, so a ROOT where that recipe ran skips them
        cpu = dict(DEFAULTS["mw40-cpu"], root=str(root))
        data = _cpu_data_dir(cpu)
        yield from _cpu_data(cpu, data)
        yield _cpu_conv_train(cpu, root, data)
        critic = _cpu_conv(cpu, root)[1] / "critic" / "best"
    from vlcmodel.eval.envs import resolve_tasks

    tasks, rewards, out = resolve_tasks(s["tasks"]), [r for r in str(s["rewards"]).split(",") if r], root / "rl"
    # seed by seed, so a recipe cut short has every (task, reward) for the same first seeds; within a seed the
    # slow runs (vlc renders every step) start first, so the last ones running are the short ones
    runs = [(t, r, k) for k in _seeds(s) for r in sorted(rewards, key=lambda r: r != "vlc") for t in tasks]
    commands = [rl_sac_argv(s, t, r, k, out / "sac" / t, critic) for t, r, k in runs]
    yield Step("rl-sac", [sys.executable, "-m", "pipelines.parallel", "--jobs", str(s["jobs"]),
                          "--commands", json.dumps(commands)])
    curves = sorted((out / "sac").glob("*/*/seed*/curve.json"))
    settings = {k: s[k] for k in RL_SAC_KEYS} | {"seeds": _seeds(s), "rewards": rewards, "critic": str(critic),
                                                 "short_history": s["short_history"]}
    yield Step("rl-report", [sys.executable, "-m", "pipelines.rl_report", "--out", str(out), "--tasks",
                             ",".join(tasks), "--settings", json.dumps(settings, sort_keys=True),
                             "--inputs", _digest(curves)])


RECIPES = {"demo": demo, "mw50": mw50, "mw40": mw40, "openx": openx, "vlmbench": vlmbench, "mw40-cpu": mw40_cpu,
           "mw40-cpu-rl": mw40_cpu_rl}
