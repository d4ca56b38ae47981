"""`python -m pipelines.results_table --root ROOT`: ROOT/results.md from the JSON the evaluation steps wrote.

It only arranges numbers: every value comes from `vlcmodel eval rank --out` / `vlcmodel eval offline --out`
files (the critic's, the motion rule's under "baselines", the paper's under "paper") or from the
trainer's own files (steps, training time). A missing file shows as "-", so a partial run still gets a table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from vlcdata.core.fsutil import atomic_write_text

# the paper's MW10 1-of-6 means (Table "Model-based experiment"), shown when rank.json carries no "paper" rows
PAPER_MW10 = {"VLC": 0.80, "RoboCLIP": 0.46, "LOReL": 0.36}
# issue 10's MW40 AUROC, issue 22's 1-of-6 targets (and: MW10 AUROC above the motion rule's)
TARGETS = {"mw40_auroc": 0.95, "mw40_rank": 0.95, "mw10_rank": 0.60}
DEFAULT_ROW, CONV_ROW, LOREL_ROW = "VLC (this recipe's critic)", "VLC, conv from scratch", "LOReL objective, conv"


def _load(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _pct(x: Any) -> str:
    return "-" if x is None else f"{100 * float(x):.1f}"


def _auc(x: Any) -> str:
    return "-" if x is None else f"{float(x):.3f}"


def _get(doc: dict[str, Any] | None, *keys: str) -> Any:
    for k in keys:
        if not isinstance(doc, dict):
            return None
        doc = doc.get(k)
    return doc


def _train_seconds(run: Path) -> float | None:
    """The trainer's own count of training wall time (summed over resumes), from its last logged row."""
    try:
        rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x.strip()]
    except (OSError, ValueError):
        return None
    seconds = [r["train_seconds"] for r in rows if "train_seconds" in r]
    return seconds[-1] if seconds else None


def _train_config(run: Path) -> dict[str, Any]:
    """The trainer's settings, from its newest checkpoint (trainer_state.json holds them)."""
    states = sorted((run / "checkpoints").glob("step-*/trainer_state.json"))
    if not states:
        return {}
    return _get(_load(states[-1]), "config") or {}


def _training(run: Path) -> str:
    best = _load(run / "best" / "config.json") or {}
    critic = best.get("critic", {})
    parts = [f"`--clip {critic['clip']}`"] if critic.get("clip") else []
    args = _train_config(run)
    if args.get("features"):  # trained on stored features: the tower itself did not train
        parts.append("tower frozen (trained on its stored features)")
    if critic.get("text_tower"):
        parts.append(f"text tower `{critic['text_tower']}`" + (" frozen" if args.get("freeze_text") else ""))
    if critic.get("fusion"):
        parts.append(f"{critic['fusion']} fusion")
    if args.get("ranking"):
        parts.append(f"{args['ranking']} ranking, alpha {args.get('alpha')}")
    if best.get("step") is not None:
        parts.append(f"best at step {best['step']}")
    seconds = _train_seconds(run)
    if seconds is not None:
        parts.append(f"{seconds / 60:.1f} min of training")
    return ", ".join(parts) or "-"


def build_table(root: Path) -> str:
    """The markdown of ROOT/results.md."""
    runs = {DEFAULT_ROW: root, CONV_ROW: root / "conv", LOREL_ROW: root / "lorel"}
    docs = {name: {k: _load(base / f"{k}.json") for k in ("offline-mw40", "offline-mw10", "rank-mw40", "rank-mw10")}
            for name, base in runs.items()}
    vlc = docs[DEFAULT_ROW]
    # a comparison row whose steps did not run (e.g. `--set lorel=0`) is left out, not shown as "?" and "-"
    for name in list(runs)[1:]:
        if not (runs[name] / "critic").exists() and not any(docs[name].values()):
            del runs[name], docs[name]
    lines = ["# mw40-cpu: critics trained on MW40 on a CPU, ranked on MW40 and the held-out MW10", ""]
    lines.append("| critic | training |")
    lines.append("| --- | --- |")
    for name, base in runs.items():
        lines.append(f"| {name.split(' (')[0]} | {_training(base / 'critic')} |")
    lines += ["", "## 1-of-6: pick the successful run out of 6 from the same initial state", "",
              "Per task: one expert success against 5 runs of the expert driven to wrong targets (`vlcmodel eval "
              "rank`). MW40: the training tasks at initial states not in the training data; MW10: held-out tasks.",
              "", "| | MW40 tasks, new initial states | MW10 held-out tasks |", "| --- | ---: | ---: |"]
    for name, d in docs.items():
        lines.append(f"| {name} | {_pct(_get(d['rank-mw40'], 'mean'))} | {_pct(_get(d['rank-mw10'], 'mean'))} |")
    lines.append(f"| motion rule (last vs first frame) | {_pct(_get(vlc['rank-mw40'], 'baselines', 'motion', 'mean'))}"
                 f" | {_pct(_get(vlc['rank-mw10'], 'baselines', 'motion', 'mean'))} |")
    chance = _get(vlc["rank-mw10"], "baselines", "chance") or _get(vlc["rank-mw40"], "baselines", "chance")
    lines.append(f"| chance | {_pct(chance)} | {_pct(chance)} |")
    paper = _get(vlc["rank-mw10"], "paper", "rows")
    reported = {r["name"]: r["mean"] for r in paper} if paper else PAPER_MW10
    for name, mean in reported.items():
        lines.append(f"| paper: {name} (reported, pretrained CLIP, GPU) | - | {_pct(mean)} |")
    lines += ["", "## Offline: held-out episodes (success vs failure)", "",
              "| | MW40 val AUROC | MW10 test AUROC | MW40 val R@1 | MW10 test R@1 |",
              "| --- | ---: | ---: | ---: | ---: |"]
    for name, d in docs.items():
        lines.append(f"| {name} | {_auc(_get(d['offline-mw40'], 'auroc'))} | {_auc(_get(d['offline-mw10'], 'auroc'))}"
                     f" | {_pct(_get(d['offline-mw40'], 'retrieval_r1'))}"
                     f" | {_pct(_get(d['offline-mw10'], 'retrieval_r1'))} |")
    lines.append(f"| motion rule | {_auc(_get(vlc['offline-mw40'], 'baselines', 'motion', 'auroc'))}"
                 f" | {_auc(_get(vlc['offline-mw10'], 'baselines', 'motion', 'auroc'))} | - | - |")
    lines += ["", "## Targets (issues 10 and 22), this recipe's critic", "", "| target | measured | met |",
              "| --- | ---: | :---: |"]
    auroc, auroc10 = _get(vlc["offline-mw40"], "auroc"), _get(vlc["offline-mw10"], "auroc")
    motion_auroc10 = _get(vlc["offline-mw10"], "baselines", "motion", "auroc")
    rank40 = _get(vlc["rank-mw40"], "mean")
    rank10 = _get(vlc["rank-mw10"], "mean")
    motion10 = _get(vlc["rank-mw10"], "baselines", "motion", "mean")

    def met(value: Any, bound: Any, strictly: bool = False) -> str:
        """value >= bound (a target), or value > bound (strictly: above a baseline); "-" where one is missing."""
        if value is None or bound is None:
            return "-"
        return "yes" if (value > bound if strictly else value >= bound) else "no"

    lines.append(f"| MW40 held-out episodes AUROC >= {TARGETS['mw40_auroc']} | {_auc(auroc)} | "
                 f"{met(auroc, TARGETS['mw40_auroc'])} |")
    lines.append(f"| MW40 1-of-6 at new initial states >= {100 * TARGETS['mw40_rank']:.0f}% | {_pct(rank40)} | "
                 f"{met(rank40, TARGETS['mw40_rank'])} |")
    lines.append(f"| MW10 1-of-6 >= {100 * TARGETS['mw10_rank']:.0f}%, aiming for the paper's 80% | {_pct(rank10)} | "
                 f"{met(rank10, TARGETS['mw10_rank'])} |")
    lines.append(f"| MW10 1-of-6 above the motion rule ({_pct(motion10)}) | {_pct(rank10)} | "
                 f"{met(rank10, motion10, strictly=True)} |")
    lines.append(f"| MW10 test AUROC above the motion rule ({_auc(motion_auroc10)}) | {_auc(auroc10)} | "
                 f"{met(auroc10, motion_auroc10, strictly=True)} |")
    for key, title in (("rank-mw10", "MW10 per task"), ("rank-mw40", "MW40 per task")):
        md = root / f"{key}.md"
        if md.is_file():
            lines += ["", f"## {title} (VLC, `vlcmodel eval rank`)", "", md.read_text().strip()]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipelines.results_table", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", required=True, type=Path, help="the recipe's root directory")
    ap.add_argument("--inputs", default="", help="digest of the input files (lets the recipe runner skip a rerun)")
    args = ap.parse_args(argv)
    text = build_table(args.root)
    atomic_write_text(args.root / "results.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
