"""A toy video-caption dataset whose success is visible: a block pushed towards a target, or not.

For tests, CPU demos and benchmarks where simulation would be too slow: each task moves a block from
the centre towards one side; a success reaches the target marked on that side, a failure stalls on
the way or drifts elsewhere. Written through the real pipeline and WebDataset writer.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vlcdata.core.episode import Episode, make_key
from vlcdata.pipeline.units import UnitWriter, WorkUnit

TASKS = {
    "push-left": ("Push the block to the left target", (0, -1)),
    "push-right": ("Push the block to the right target", (0, 1)),
    "push-up": ("Push the block to the top target", (-1, 0)),
    "push-down": ("Push the block to the bottom target", (1, 0)),
}


def toy_episode(index: int, task: str, success: bool, split: str, *, num_steps: int = 40, stored: int = 16,
                size: int = 64, seed: int = 0) -> Episode:
    """One toy episode (deterministic in its arguments)."""
    caption, (dy, dx) = TASKS[task]
    rng = np.random.default_rng([seed, index, int(success)])
    c = size // 2
    reach = size // 2 - size // 8
    b, g = size // 10, size // 8  # half-sizes of block and target
    if success:
        end = np.array([c + dy * reach, c + dx * reach], dtype=float)
    elif rng.random() < 0.5:  # stall halfway
        end = np.array([c + dy * reach * rng.uniform(0.1, 0.5), c + dx * reach * rng.uniform(0.1, 0.5)])
    else:  # drift in another direction
        others = [d for t, (_, d) in TASKS.items() if t != task]
        oy, ox = others[rng.integers(len(others))]
        end = np.array([c + oy * reach * 0.8, c + ox * reach * 0.8])
    start = np.array([c, c], dtype=float) + rng.uniform(-3, 3, size=2)
    background = rng.integers(40, 90, size=3)
    steps = np.round(np.linspace(0, num_steps - 1, stored)).astype(int)
    frames = np.empty((stored, size, size, 3), dtype=np.uint8)
    ty, tx = c + dy * reach, c + dx * reach
    for i, s in enumerate(steps):
        f = np.empty((size, size, 3), dtype=np.uint8)
        f[:] = background
        f[max(ty - g, 0):ty + g, max(tx - g, 0):tx + g] = (40, 200, 40)  # target
        p = start + (end - start) * min(1.0, s / (0.8 * (num_steps - 1)))
        y, x = int(round(p[0])), int(round(p[1]))
        f[max(y - b, 0):y + b, max(x - b, 0):x + b] = (220, 60, 60)  # block
        frames[i] = f
    return Episode(
        key=make_key("toy", "push", split, f"{task}-{index:05d}-{'s' if success else 'f'}"), source="toy",
        dataset="push", split=split, caption=caption if success else None, success=success, task=task,
        frames=frames, frame_steps=steps.tolist(), num_steps=num_steps, fps=10.0, embodiment="none", camera="top",
    )


@dataclass(frozen=True)
class ToySource:
    """`episodes` toy episodes of one split in `shards` units; every other round of tasks fails (if failures)."""

    split: str = "train"
    episodes: int = 32
    shards: int = 4
    tasks: tuple[str, ...] = tuple(TASKS)
    failures: bool = True
    num_steps: int = 40
    stored: int = 16
    size: int = 64
    seed: int = 0
    name: str = "toy"

    def plan(self) -> list[WorkUnit]:
        per = -(-self.episodes // self.shards)
        return [WorkUnit(u, f"{self.split}-{u}", {
            "first": u * per, "count": min(per, self.episodes - u * per), "tasks": list(self.tasks),
            "split": self.split, "failures": int(self.failures), "num_steps": self.num_steps,
            "stored": self.stored, "size": self.size, "seed": self.seed})
            for u in range(self.shards) if u * per < self.episodes]

    def read_unit(self, unit: WorkUnit, writer: UnitWriter) -> None:
        p = unit.payload
        for i in range(p["first"], p["first"] + p["count"]):
            task = p["tasks"][i % len(p["tasks"])]
            writer.add(toy_episode(i, task, success=(i // len(p["tasks"])) % 2 == 0 or p["failures"] == 0,
                                   split=p["split"], num_steps=p["num_steps"], stored=p["stored"], size=p["size"],
                                   seed=p["seed"]))


def write_toy_dataset(out: str | Path, *, split: str = "train", episodes: int = 32, shards: int = 4,
                      tasks: list[str] | None = None, failures: bool = True, num_steps: int = 40, stored: int = 16,
                      size: int = 64, seed: int = 0, quiet: bool = True) -> list[Path]:
    """Write `episodes` toy episodes (half failures unless failures=False) into `shards` shards; return them."""
    from vlcdata.pipeline.job import DatasetJob, frame_info, write_dataset

    tasks = list(tasks or TASKS)
    source = ToySource(split=split, episodes=episodes, shards=shards, tasks=tuple(tasks), failures=failures,
                       num_steps=num_steps, stored=stored, size=size, seed=seed)
    fingerprint = {"toy": 1, "split": split, "episodes": episodes, "shards": shards, "tasks": tasks,
                   "failures": failures, "num_steps": num_steps, "stored": stored, "size": size, "seed": seed}
    write_dataset(DatasetJob(out_dir=Path(out), source=source, units=source.plan(), fingerprint=fingerprint,
                             command="vlcdata.sources.toy.write_toy_dataset", workers=0, quiet=quiet,
                             frame_info=frame_info(stored, size)))
    return sorted(Path(out).glob(f"{split}-*.tar"))
