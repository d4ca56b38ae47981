"""Figures: SAC success-rate curves and the qualitative reward-over-time figure. PNGs written atomically."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from vlcdata.core.fsutil import atomic_write_bytes  # noqa: E402
from vlcdata.core.owned import png_metadata  # noqa: E402


def _save(fig: Any, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight", metadata=png_metadata())  # a rerun may replace it
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def plot_success_curves(curves: dict[str, dict[str, list[float]]], path: Path, *, title: str = "",
                        converged_step: int | None = None) -> None:
    """Mean success rate over environment steps with a standard-error band, one line per reward."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for reward, c in sorted(curves.items()):
        steps, mean, se = c["steps"], c["mean"], c["stderr"]
        ax.plot(steps, mean, label=f"{reward} (n={len(c['seeds'])})")
        ax.fill_between(steps, [m - s for m, s in zip(mean, se, strict=True)],
                        [m + s for m, s in zip(mean, se, strict=True)], alpha=0.2)
    if converged_step is not None:
        ax.axvline(converged_step, linestyle="--", color="gray", label="dense >= 0.98")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.legend()
    _save(fig, path)


def plot_task_panels(per_task: dict[str, dict[str, dict[str, list[float]]]], path: Path, *,
                     order: tuple[str, ...] = ("sparse", "vlc", "dense"), title: str = "") -> None:
    """One panel per task: mean success over environment steps, a standard-error band per reward (same colour
    per reward in every panel)."""
    tasks = list(per_task)
    fig, axes = plt.subplots(1, max(1, len(tasks)), figsize=(4.5 * max(1, len(tasks)), 3.8), squeeze=False)
    colours = {r: f"C{i}" for i, r in enumerate(order)}
    for ax, task in zip(axes[0], tasks, strict=False):
        for reward in order:
            c = per_task[task].get(reward)
            if not c or not c["steps"]:
                continue
            steps, mean, se = c["steps"], c["mean"], c["stderr"]
            ax.plot(steps, mean, color=colours[reward], label=f"{reward} (n={len(c['seeds'])})")
            ax.fill_between(steps, [m - s for m, s in zip(mean, se, strict=True)],
                            [m + s for m, s in zip(mean, se, strict=True)], color=colours[reward], alpha=0.2)
        ax.set_title(task)
        ax.set_xlabel("environment steps")
        ax.set_ylim(-0.02, 1.02)
        ax.legend(fontsize=8)
    axes[0][0].set_ylabel("success rate")
    if title:
        fig.suptitle(title)
    _save(fig, path)


def plot_reward_curves(episodes: list[dict[str, Any]], path: Path, *, title: str = "") -> None:
    """Reward over time (offset so the first step is 0, divided by the success episode's peak) per episode."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for ep in episodes:
        style = "-" if ep["success"] else "--"
        ax.plot(range(1, len(ep["normalized"]) + 1), ep["normalized"], style, label=ep["label"])
    ax.axhline(0.0, color="gray", linewidth=0.5)
    ax.set_xlabel("time step")
    ax.set_ylabel("reward (offset, scaled to success peak)")
    ax.set_title(title)
    ax.legend()
    _save(fig, path)
