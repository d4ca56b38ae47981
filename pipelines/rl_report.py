"""`python -m pipelines.rl_report --out ROOT/rl --tasks a,b --settings JSON`: results.md + curves.png of the SAC runs.

It only arranges numbers: every value comes from the runs' own `curve.json` files
(ROOT/rl/sac/TASK/REWARD/seedK/curve.json, written by `vlcmodel eval sac`). The table follows the paper's
(Table "mw50": tasks as rows, the rewards as columns, success rate in % as mean ± standard error over seeds)
at the step budget, then the steps at which each reward's mean success first reached 50%. A run still going
shows as "-" at the budget, so a partial run still gets a table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from vlcdata.core.fsutil import atomic_write_json, atomic_write_text

REWARDS = ("sparse", "vlc", "dense")  # the paper's column order, the upper reference last
HALF = 0.5

# the paper's settings (Appendix "Policy training" + CleanRL defaults), to state every difference
PAPER = {"hidden": 400, "layers": 3, "batch_size": 256, "learning_starts": 5000, "updates_per_step": 1.0,
         "episode_steps": 500, "eval_every": 20000, "eval_episodes": 50, "num_envs": 1}
PAPER_TEXT = {"steps": "until dense converges (>= 98%), at most 800k per task",
              "seeds": "5 (MW50) / 10 (MW40)"}


def curves_of(task_dir: Path) -> dict[str, dict[str, Any]]:
    """{reward: mean/stderr curve over seeds} for one task's runs (the steps every seed reached)."""
    from vlcmodel.eval.sac.report import aggregate, load_curves

    return {reward: aggregate(runs) for reward, runs in load_curves(task_dir).items()}


def at_budget(curve: dict[str, Any] | None, steps: int) -> tuple[float, float, int] | None:
    """(mean, stderr, seeds) at the step budget, when every seed found has reached it."""
    if curve is None or steps not in curve["steps"]:
        return None
    i = curve["steps"].index(steps)
    return curve["mean"][i], curve["stderr"][i], len(curve["seeds"])


def first_half(curve: dict[str, Any] | None) -> int | None:
    """The first evaluation step where the mean success over seeds is >= 50%."""
    if curve is None:
        return None
    return next((s for s, m in zip(curve["steps"], curve["mean"], strict=True) if m >= HALF), None)


def _cell(v: tuple[float, float, int] | None) -> str:
    return "-" if v is None else f"{100 * v[0]:.0f} ± {100 * v[1]:.0f}"


def differences(settings: dict[str, Any]) -> list[str]:
    """Every way these runs' settings differ from the paper's, one line each."""
    out = [f"steps per run: {settings['steps']} (paper: {PAPER_TEXT['steps']})",
           f"seeds: {len(settings['seeds'])} (paper: {PAPER_TEXT['seeds']})"]
    names = {"hidden": "hidden units", "layers": "hidden layers", "batch_size": "replay batch",
             "learning_starts": "random steps first", "updates_per_step": "updates per env step",
             "episode_steps": "episode length", "eval_every": "evaluate every",
             "eval_episodes": "episodes per evaluation",
             "num_envs": "training envs stepped together"}
    for key, paper in PAPER.items():
        if key in settings and settings[key] != paper:
            out.append(f"{names[key]}: {settings[key]} (paper: {paper})")
    out.append(f"critic: {settings.get('critic', '?')} (paper: CLIP ViT-B/32 based, trained on 40 successes + "
               "32 failures per task at 224 px)")
    if settings.get("short_history", "pad") != "pad":
        out.append(f"critic histories under 12 frames: {settings['short_history']} "
                   "(this repo before: padded, scored at position t)")
    return out


def build(out: Path, tasks: list[str], settings: dict[str, Any]) -> dict[str, Any]:
    """results.json, results.md and curves.png under OUT; returns the results."""
    steps = int(settings["steps"])
    per_task = {t: curves_of(out / "sac" / t) for t in tasks}
    rows = []
    for task in tasks:
        c = per_task[task]
        rows.append({"task": task,
                     "at_budget": {r: at_budget(c.get(r), steps) for r in REWARDS},
                     "first_half": {r: first_half(c.get(r)) for r in REWARDS}})
    results = {"steps": steps, "settings": settings, "rows": rows, "curves": per_task}
    atomic_write_json(out / "results.json", results)
    atomic_write_text(out / "results.md", render(results, tasks))
    from vlcmodel.eval.plots import plot_task_panels

    plot_task_panels(per_task, out / "curves.png", order=REWARDS,
                     title=f"SAC success rate, mean ± s.e. over seeds ({steps} steps per run)")
    return results


def _mean_row(rows: list[dict[str, Any]], reward: str) -> str:
    vals = [r["at_budget"][reward] for r in rows]
    if not vals or any(v is None for v in vals):
        return "-"
    return f"{100 * sum(v[0] for v in vals) / len(vals):.0f}"


def render(results: dict[str, Any], tasks: list[str]) -> str:
    steps, rows, s = results["steps"], results["rows"], results["settings"]
    lines = [f"# SAC with the critic's reward vs sparse (and dense) on Meta-World, {steps} steps per run", "",
             f"Success rate (%) of the deterministic policy at {steps} environment steps, mean ± standard error "
             f"over seeds {','.join(map(str, s['seeds']))} ({s['eval_episodes']} evaluation episodes each); "
             "the paper's Table \"mw50\" layout, with dense (Meta-World's hand-designed reward) as the upper "
             "reference. `-`: not all seeds have reached the budget yet.", "",
             "| task | sparse only | VLC | dense |", "| --- | ---: | ---: | ---: |"]
    for r in rows:
        lines.append(f"| {r['task']} | " + " | ".join(_cell(r["at_budget"][k]) for k in REWARDS) + " |")
    lines.append("| mean | " + " | ".join(_mean_row(rows, k) for k in REWARDS) + " |")
    lines += ["", "Environment steps to the first evaluation with mean success >= 50% (`>N`: not reached within "
              "the budget); sparse / VLC is the sample-efficiency gain (the paper: up to 3x).", "",
              "| task | sparse only | VLC | dense | sparse / VLC |", "| --- | ---: | ---: | ---: | ---: |"]
    for r in rows:
        h = r["first_half"]
        cells = [str(h[k]) if h[k] is not None else f">{steps}" for k in REWARDS]
        if h["sparse"] is not None and h["vlc"] is not None:
            ratio = f"{h['sparse'] / h['vlc']:.1f}x"
        elif h["vlc"] is not None:
            ratio = f">{steps / h['vlc']:.1f}x"
        else:
            ratio = "-"
        lines.append(f"| {r['task']} | " + " | ".join(cells) + f" | {ratio} |")
    lines += ["", "Same settings for all three rewards. Differences from the paper's settings:", ""]
    lines += [f"- {d}" for d in differences(s)]
    lines += ["", "Rewards: sparse = 50 x success; VLC = 1 x normalised (S(v_1:t) - S(v_1:1)) + 50 x success "
              "(gymnasium NormalizeReward on the critic term); dense = Meta-World's reward. Curves: curves.png "
              "(one panel per task, a band of ± one standard error per reward).", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipelines.rl_report", description=__doc__)
    ap.add_argument("--out", required=True, type=Path, help="ROOT/rl (holds sac/TASK/REWARD/seedK)")
    ap.add_argument("--tasks", required=True)
    ap.add_argument("--settings", required=True, help="JSON of the SAC settings used (stated in the table)")
    ap.add_argument("--inputs", default="", help="digest of the inputs (makes a rerun rewrite only on change)")
    args = ap.parse_args(argv)
    tasks = [t for t in args.tasks.split(",") if t]
    build(args.out, tasks, json.loads(args.settings))
    print(f"wrote {args.out / 'results.md'} and {args.out / 'curves.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
