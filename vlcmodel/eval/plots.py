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
