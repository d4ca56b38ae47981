"""Shared test set-up: headless MuJoCo, small synthetic episodes."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from vlcdata.core.episode import Episode, make_key  # noqa: E402
from vlcdata.sources.toy import write_toy_dataset  # noqa: E402


def write_toy_train_val(root, *, train: tuple[int, int], val: tuple[int, int], **options):
    """Toy `train/` and `val/` shards under root, (episodes, shards) each, seeds 0 and 1; returns root."""
    write_toy_dataset(root / "train", episodes=train[0], shards=train[1], seed=0, **options)
    write_toy_dataset(root / "val", split="val", episodes=val[0], shards=val[1], seed=1, **options)
    return root


def synthetic_episode(i: int, *, split: str = "train", success: bool = True, num_frames: int = 8,
                      size: int = 32, task: str = "reach-v3", caption: str | None = "Reach a goal") -> Episode:
    """An episode whose frames encode (episode, frame) in their colour: checkable after a round trip."""
    rng = np.random.default_rng(i)
    base = rng.integers(30, 200, size=3)
    frames = np.zeros((num_frames, size, size, 3), dtype=np.uint8)
    for t in range(num_frames):
        frames[t] = np.clip(base + 5 * t, 0, 255)
    return Episode(
        key=make_key("synthetic", "toy", split, i), source="synthetic", dataset="toy", split=split,
        caption=caption if success else None, success=success, task=task, frames=frames,
        frame_steps=list(range(0, 2 * num_frames, 2)), num_steps=2 * num_frames, fps=10.0,
        embodiment="none", camera="corner",
    )


class ListedUnits:
    """A test Source over a fixed list of units; subclasses say how to read one (`read_unit`)."""

    name = "test"

    def __init__(self, units: list) -> None:
        self.units = units

    def plan(self) -> list:
        return self.units


@pytest.fixture
def make_episode():
    return synthetic_episode


def pytest_terminal_summary(terminalreporter) -> None:
    """The fault campaigns' counts (tests/test_faults.py, tests/test_train_faults.py), when they ran: the numbers
    the issue asks to quote."""
    import sys

    for module, title in (("test_faults", "fault campaign"), ("test_train_faults", "fault campaign (train)")):
        faults = sys.modules.get(module)
        lines = faults.summary_lines() if faults else []
        if lines:
            terminalreporter.write_sep("-", title)
            for line in lines:
                terminalreporter.write_line(line)


@pytest.fixture
def one_thread():
    """Tiny matmuls: one torch thread avoids OpenMP spin contention on a busy 2-core machine."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
