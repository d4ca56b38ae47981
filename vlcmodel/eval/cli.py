"""`vlcmodel eval ...`: SAC with the critic as reward, the model-based 1-of-6 table, offline metrics, curves."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from vlcdata.core.errors import UserError, cli_errors
from vlcdata.core.fsutil import atomic_write_json, atomic_write_text
from vlcdata.core.owned import SIGNATURE, check_file_target, claim_dir, signed
from vlcdata.core.sampling import SHORT_HISTORY
from vlcdata.core.settings import from_settings, settings_command
from vlcmodel.eval.sac.config import RunConfig, SACConfig, check_run

EVAL_MARKER = ".vlcmodel-eval.json"  # eval sac --out: only an empty directory or one carrying it is written into

eval_app = typer.Typer(
    help="Evaluate a critic: as an RL reward (SAC on Meta-World), model-based ranking, offline metrics.",
    no_args_is_help=True,
)


def _device(name: str) -> str:
    from vlcmodel.model.device import resolve_device

    return str(resolve_device(name))


def _precision_of(model: Any) -> str:
    return "bf16" if getattr(model, "compute_dtype", None) is not None else "fp32"


def _with_precision(model: Any, precision: str) -> Any:
    """--precision on a loaded critic (`VideoLanguageCritic.set_precision`; auto: bf16 on CUDA)."""
    import torch

    from vlcmodel.model.device import resolve_precision

    resolved = resolve_precision(precision, getattr(model, "device", None) or torch.device("cpu"))
    return model.set_precision(resolved) if hasattr(model, "set_precision") else model


def _critic_dir(path: str | None) -> str:
    if not path:
        raise UserError("--critic DIR is required")
    if not (Path(path) / "config.json").is_file():
        raise UserError(f"--critic {path}: not a critic directory (no config.json; e.g. runs/x/best)")
    return path


def _load_critic(path: str | None, device: str):
    from vlcmodel.model.checkpoint import load_critic

    return load_critic(_critic_dir(path), device=device).eval()


def _image_size(path: str | None) -> int:
    """The input size of a critic, from its config (nothing is built)."""
    from vlcmodel.model.checkpoint import read_config
    from vlcmodel.model.critic import CriticConfig

    return CriticConfig.from_dict(read_config(_critic_dir(path))["critic"]).image_size


def _seeds(spec: str) -> list[int]:
    try:
        seeds = [int(s) for s in spec.split(",") if s.strip()]
    except ValueError:
        raise UserError(f"--seeds {spec!r}: give integers like 0,1,2") from None
    if not seeds:
        raise UserError("--seeds is empty")
    return seeds


def _run_seeds(out: Path, seeds: list[int], settings: dict[str, Any], sac_cfg: SACConfig, critic: str | None,
               resolution: int | None, device: Any, quiet: bool) -> None:
    """One SAC run per seed, one after another, each with its progress bar and last success rate."""
    from tqdm import tqdm

    from vlcmodel.eval.sac.run import train_run

    reward = settings["reward"]
    for seed in seeds:
        cfg = from_settings(RunConfig, settings, seed=seed, critic=critic, resolution=resolution or 224, sac=sac_cfg)
        bar = tqdm(total=cfg.steps, desc=f"{reward} seed {seed}", disable=quiet, unit="step", smoothing=0.05)

        def progress(done: int, total: int, info: dict, bar=bar) -> None:
            bar.n = done
            if done % 200 == 0 or done == total:
                bar.refresh()

        evals = train_run(cfg, out, device, progress=progress)
        bar.close()
        if not quiet and evals:
            last = evals[-1]
            print(f"{reward} seed {seed}: success {100 * last['success_rate']:.0f}% at step {last['step']}")


@eval_app.command("sac")
@cli_errors
@settings_command(RunConfig, SACConfig)
def sac(
    out: Path = typer.Option(..., "--out", help="Task directory; runs go to OUT/REWARD/seedK (resumable)."),
    seeds: str = typer.Option("0", "--seeds", help="Comma-separated seeds, run one after another."),
    device: str = typer.Option("auto", "--device", help="auto, cpu or cuda[:N]."),
    threads: int = typer.Option(None, "--threads", min=1, help="torch CPU threads."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
    **settings: Any,
) -> None:
    """Train SAC on one Meta-World task (39-d state) with a sparse, dense or critic reward; plot success curves.

    Writes OUT/REWARD/seedK/curve.json (evaluations) and metrics.jsonl (losses, Q values, alpha, steps/s) per
    seed, and OUT/summary.json + OUT/curves.png over every reward and seed found in OUT (mean and standard
    error; with dense runs present, the success of each reward at the step where dense first reaches 98%).
    A rerun resumes from the last checkpoint; finished seeds are skipped. --num-envs N steps N envs together
    (one policy call and one batched critic call per step; N=1 is the single-env run, bit for bit), with
    --updates-per-step updates per transition. Every setting's default is in vlcmodel/eval/sac/config.py.

    Examples:

      vlcmodel eval sac --task drawer-open-v3 --reward vlc --critic runs/mw40/best --seeds 0,1,2 --out evals/drawer

      vlcmodel eval sac --task drawer-open-v3 --reward sparse --steps 200000 --seeds 0,1,2 --out evals/drawer

      vlcmodel eval sac --task drawer-open-v3 --reward dense --steps 200000 --seeds 0,1,2 --out evals/drawer

      vlcmodel eval sac --task reach-v3 --reward vlc --critic runs/mw40/best --num-envs 8 --out evals/reach

      vlcmodel eval sac --task reach-v3 --reward dense --device cuda --num-envs 8 --update-mode graph --out evals/reach
    """
    import torch

    from vlcmodel.eval.sac.report import write_report

    reward, critic = settings["reward"], settings["critic"]
    dev = _device(device)
    sac_cfg = from_settings(SACConfig, settings)
    check_run(from_settings(RunConfig, settings, sac=sac_cfg, resolution=224), dev)
    if threads:
        torch.set_num_threads(threads)
    resolution = settings["resolution"]
    if reward == "vlc":
        resolution = resolution or _image_size(critic)
        critic = str(Path(critic).resolve())
    elif critic:
        raise UserError(f"--critic is only used with --reward vlc (got --reward {reward})")
    claim_dir(out, EVAL_MARKER, "vlcmodel", "evaluation directory")
    _run_seeds(out, _seeds(seeds), settings, sac_cfg, critic, resolution, torch.device(dev), quiet)
    summary = write_report(out, settings["task"])
    if summary["converged_step"] is not None:
        print(f"dense reaches 98% at step {summary['converged_step']}; success there:")
        for r, v in summary["success_at_converged"].items():
            print(f"  {r}: {100 * v['mean']:.1f} ± {100 * v['stderr']:.1f}")
    print(f"wrote {out / 'summary.json'} and {out / 'curves.png'}")


@eval_app.command("rank")
@cli_errors
def rank(
    critic: str = typer.Option(..., "--critic", help="Critic directory, e.g. runs/mw40/best."),
    tasks: str = typer.Option("mw10", "--tasks", help="A split of manifests/metaworld.json or task1,task2,..."),
    inits: int = typer.Option(50, "--inits", min=1, help="Scene initialisations per task."),
    failures: int = typer.Option(5, "--failures", min=1, help="Wrong-target runs per initialisation."),
    resolution: int = typer.Option(None, "--resolution", help="Render size (default: the critic's input size)."),
    max_steps: int = typer.Option(200, "--max-steps", min=2),
    seed: int = typer.Option(0, "--seed"),
    name: str = typer.Option("VLC", "--name", help="Row label of the table."),
    out: Path = typer.Option(None, "--out", help="Write the rows and mean as JSON here (+ .md table)."),
    device: str = typer.Option("auto", "--device"),
    precision: str = typer.Option("auto", "--precision", help="fp32, bf16 or auto (bf16 on CUDA, fp32 on the CPU)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """The paper's model-based experiment: accuracy of scoring the successful run highest out of 1 + 5.

    Per task and initialisation: the scripted expert's successful run vs. 5 runs of the expert driven to
    random wrong targets (object / goal positions). Prints one markdown table, tasks as columns and the mean
    last: the critic, the motion rule (the run whose last frame differs most from its first, on the same
    frames), chance, and for the paper's MW10 columns its reported VLC, RoboCLIP and LOReL rows.

    Examples:

      vlcmodel eval rank --critic runs/mw40/best --tasks mw10 --inits 50

      vlcmodel eval rank --critic runs/demo/critic/best --tasks reach-v3,faucet-open-v3 --inits 5 --out rank.json
    """
    from tqdm import tqdm

    from vlcmodel.eval.baselines import paper_rows
    from vlcmodel.eval.envs import resolve_tasks
    from vlcmodel.eval.rank import columns_for, evaluate_column, format_table, mean_accuracy

    model = _with_precision(_load_critic(critic, _device(device)), precision)
    if out is not None:
        check_file_target(out)
        check_file_target(out.with_suffix(".md"), partner=out)  # written as a pair with the JSON
    cols = columns_for(resolve_tasks(tasks))
    bar = tqdm(total=len(cols) * inits, desc="rank", disable=quiet, unit="init")
    pairs = [evaluate_column(model, c, inits=inits, resolution=resolution or model.image_size, max_steps=max_steps,
                             failures=failures, seed=seed, progress=bar) for c in cols]
    bar.close()
    rows, motion = [p[0] for p in pairs], [p[1] for p in pairs]
    chance = 1 / (1 + failures)
    paper = paper_rows([(c.task, c.mode, c.label) for c in cols]) if failures == 5 else None
    table = format_table(rows, motion, chance, paper, name)
    print(table)
    if out is not None:
        result = {"critic": critic, "inits": inits, "failures": failures, "rows": rows, "mean": mean_accuracy(rows),
                  "device": str(model.device), "precision": _precision_of(model),
                  "baselines": {"motion": {"rows": motion, "mean": mean_accuracy(motion)}, "chance": chance}}
        if paper is not None:
            result["paper"] = paper
        atomic_write_json(out, signed(result))
        atomic_write_text(out.with_suffix(".md"), table + "\n")


@eval_app.command("offline")
@cli_errors
def offline(
    critic: str = typer.Option(..., "--critic", help="Critic directory, e.g. runs/mw40/best."),
    shards: str = typer.Option(..., "--shards", help="Held-out shards, e.g. 'data/mw10/test-*.tar'."),
    out: Path = typer.Option(None, "--out", help="Write the metrics as JSON here."),
    limit: int = typer.Option(None, "--limit", min=1, help="At most this many episodes."),
    name: str = typer.Option("VLC", "--name", help="Column label of the critic in the table."),
    device: str = typer.Option("auto", "--device"),
    precision: str = typer.Option("auto", "--precision", help="fp32, bf16 or auto (bf16 on CUDA, fp32 on the CPU)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Offline metrics: success-vs-failure AUROC, caption retrieval R@1, monotonicity, group accuracy.

    Prints one markdown table with the critic, the motion rule (the video whose last frame differs most
    from its first, on the same 12 frames) and chance side by side. Failures are scored with the caption
    of a success of their group, else of their task, in the same shards (Meta-World episodes: else the
    catalog's); those left without a caption are left out and counted.

    Examples:

      vlcmodel eval offline --critic runs/mw40/best --shards 'data/mw10/test-*.tar'

      vlcmodel eval offline --critic runs/vlmbench/best --shards 'data/vlmbench/test-*.tar' --out offline.json
    """
    from tqdm import tqdm

    from vlcmodel.eval.offline import encode_episodes, format_table, offline_metrics
    from vlcmodel.reward.score import iter_shard_episodes

    model = _with_precision(_load_critic(critic, _device(device)), precision)
    bar = tqdm(desc="encode", disable=quiet, unit="episode")
    if out is not None:
        check_file_target(out)
    videos = encode_episodes(model, iter_shard_episodes(shards), limit=limit, progress=bar)
    bar.close()
    result = offline_metrics(model, videos)
    result["critic"], result["shards"] = critic, shards
    result["device"], result["precision"] = str(model.device), _precision_of(model)
    print(format_table(result, name))
    if out is not None:
        atomic_write_json(out, signed(result))


@eval_app.command("curves")
@cli_errors
def curves(
    critic: str = typer.Option(..., "--critic", help="Critic directory, e.g. runs/mw40/best."),
    task: str = typer.Option(..., "--task", help="Meta-World task, e.g. faucet-open-v3."),
    out: Path = typer.Option(..., "--out", help="PNG to write (a .json with the numbers goes next to it)."),
    failures: int = typer.Option(1, "--failures", min=0),
    resolution: int = typer.Option(None, "--resolution", help="Render size (default: the critic's input size)."),
    seed: int = typer.Option(0, "--seed"),
    device: str = typer.Option("auto", "--device"),
    precision: str = typer.Option("auto", "--precision", help="fp32, bf16 or auto (bf16 on CUDA, fp32 on the CPU)."),
    short_history: str = typer.Option(SHORT_HISTORY, "--short-history",
                                      help="Histories under 12 frames: repeat frames to 12, or pad (the runs made "
                                           "before: a ramp with t alone, docs/rl.md)."),
) -> None:
    """Reward over time of a successful and unsuccessful episode (offset so r_1 = 0, scaled to the success peak).

    Examples:

      vlcmodel eval curves --critic runs/mw40/best --task faucet-open-v3 --out curves.png

      vlcmodel eval curves --critic runs/demo/critic/best --task reach-v3 --failures 2 --out reach.png
    """
    from vlcdata.core.sampling import check_short_history
    from vlcmodel.eval.curves import reward_curves
    from vlcmodel.eval.envs import caption_for
    from vlcmodel.eval.plots import plot_reward_curves

    caption_for(task)
    check_short_history(short_history)
    check_file_target(out)
    check_file_target(out.with_suffix(".json"))
    model = _with_precision(_load_critic(critic, _device(device)), precision)
    episodes = reward_curves(model, task, resolution=resolution or model.image_size, failures=failures, seed=seed,
                             short_history=short_history)
    plot_reward_curves(episodes, out, title=f"{task}: {caption_for(task)}")
    atomic_write_json(out.with_suffix(".json"), {"tool": SIGNATURE, "task": task, "critic": critic,
                                                  "episodes": episodes, "short_history": short_history,
                                                  "device": str(model.device), "precision": _precision_of(model)})
    for ep in episodes:
        print(f"{ep['label']}: final reward {ep['normalized'][-1]:+.2f} (x success peak), {len(ep['rewards'])} steps")
    print(f"wrote {out}")

