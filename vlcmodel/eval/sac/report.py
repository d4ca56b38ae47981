"""Success-rate curves over seeds (mean, standard error) and the paper's summary number.

Summary (paper, Table "mw50"): the success rate of each reward at the step count where the dense
(Meta-World hand-designed) reward's mean success first reaches >= 98%.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from vlcdata.core.fsutil import atomic_write_json

CONVERGED = 0.98


def load_curves(out: Path) -> dict[str, dict[int, list[tuple[int, float]]]]:
    """{reward: {seed: [(step, success_rate), ...]}} for every run under OUT."""
    runs: dict[str, dict[int, list[tuple[int, float]]]] = {}
    for path in sorted(out.glob("*/seed*/curve.json")):
        reward, seed = path.parent.parent.name, int(path.parent.name[4:])
        evals = json.loads(path.read_text())["evaluations"]
        if evals:
            runs.setdefault(reward, {})[seed] = [(e["step"], float(e["success_rate"])) for e in evals]
    return runs


def aggregate(runs: dict[int, list[tuple[int, float]]]) -> dict[str, list[float]]:
    """Mean and standard error over seeds at the steps every seed has reached."""
    common = sorted(set.intersection(*[{s for s, _ in c} for c in runs.values()]))
    table = np.array([[dict(c)[s] for s in common] for c in runs.values()])  # [seeds, steps]
    n = table.shape[0]
    se = table.std(axis=0, ddof=1) / np.sqrt(n) if n > 1 else np.zeros(len(common))
    return {"steps": [int(s) for s in common], "mean": table.mean(axis=0).tolist(), "stderr": se.tolist(),
            "seeds": sorted(runs)}


def summarize(out: Path) -> dict[str, Any]:
    curves = {reward: aggregate(r) for reward, r in load_curves(out).items()}
    summary: dict[str, Any] = {"curves": curves, "converged_step": None, "success_at_converged": {}}
    dense = curves.get("dense")
    if dense is not None:
        hits = [s for s, m in zip(dense["steps"], dense["mean"], strict=True) if m >= CONVERGED]
        if hits:
            step = hits[0]
            summary["converged_step"] = step
            for reward, c in curves.items():
                if step in c["steps"]:
                    i = c["steps"].index(step)
                    summary["success_at_converged"][reward] = {"mean": c["mean"][i], "stderr": c["stderr"][i]}
    return summary


def write_report(out: Path, task: str) -> dict[str, Any]:
    from vlcmodel.eval.plots import plot_success_curves

    summary = summarize(out)
    summary["task"] = task
    atomic_write_json(out / "summary.json", summary)
    if summary["curves"]:
        plot_success_curves(summary["curves"], out / "curves.png", title=task,
                            converged_step=summary["converged_step"])
    return summary
