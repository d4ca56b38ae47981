"""Frame-index policies shared by every source, the trainer, the scorer and the evaluators.

Three policies:
- `storage_indices`: which original steps a source keeps (K uniformly spaced, first and last kept;
  episodes shorter than K repeat steps so every sample of a dataset has the same K members).
- `eval_indices`: the critic's 12 frames at evaluation (linspace over the stored frames).
- `train_indices`: the critic's 12 frames at training (one random frame from each of 12 equal intervals).

Videos with fewer frames than requested are padded by repeating their last frame; the returned
mask is False at padded positions so losses and scores can ignore them. They count the DISTINCT stored
frames (`distinct_positions`: short episodes store repeated steps).

The training streams' order is seeded here too: `sample_seed` (one per sample, epoch and seed) and
`shuffle_buffer` (webdataset's shuffle stage), so every format's stream shuffles alike.
"""

from __future__ import annotations

import hashlib
import itertools
import random
from collections.abc import Iterable, Iterator
from typing import Any, TypeVar

import numpy as np

T = TypeVar("T")

NUM_FRAMES = 12
DEFAULT_STORED_FRAMES = 48


def storage_indices(num_steps: int, k: int = DEFAULT_STORED_FRAMES) -> np.ndarray:
    """K step indices, uniformly spaced, always including 0 and num_steps - 1.

    For num_steps >= k the indices are distinct; for shorter episodes steps repeat.
    """
    if num_steps < 1 or k < 1:
        raise ValueError(f"need num_steps >= 1 and k >= 1, got {num_steps}, {k}")
    if k == 1:
        return np.array([num_steps - 1], dtype=np.int64)
    return np.round(np.linspace(0, num_steps - 1, k)).astype(np.int64)


def _pad(indices: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    mask = np.zeros(n, dtype=bool)
    mask[: len(indices)] = True
    padded = np.concatenate([indices, np.full(n - len(indices), indices[-1], dtype=np.int64)])
    return padded, mask


def eval_indices(num_frames: int, n: int = NUM_FRAMES) -> tuple[np.ndarray, np.ndarray]:
    """n indices by linspace over [0, num_frames - 1] and a validity mask (all True unless padded)."""
    if num_frames < 1:
        raise ValueError("a video needs at least one frame")
    if num_frames < n:
        return _pad(np.arange(num_frames, dtype=np.int64), n)
    return np.round(np.linspace(0, num_frames - 1, n)).astype(np.int64), np.ones(n, dtype=bool)


def train_indices(
    num_frames: int, n: int = NUM_FRAMES, rng: np.random.Generator | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """One random index from each of n equal intervals of [0, num_frames), and a validity mask."""
    if num_frames < 1:
        raise ValueError("a video needs at least one frame")
    if num_frames < n:
        return _pad(np.arange(num_frames, dtype=np.int64), n)
    rng = rng if rng is not None else np.random.default_rng()
    edges = np.floor(np.linspace(0, num_frames, n + 1)).astype(np.int64)
    return rng.integers(edges[:-1], edges[1:]), np.ones(n, dtype=bool)


SHORT_HISTORIES = ("pad", "repeat")
SHORT_HISTORY = "repeat"  # the default of every scorer and command (pad: the runs made before; docs/rl.md)


def check_short_history(value: str) -> None:
    """One `error:` line for a --short-history outside SHORT_HISTORIES."""
    from vlcdata.core.errors import UserError

    if value not in SHORT_HISTORIES:
        raise UserError(f"--short-history {value!r}: choose one of {', '.join(SHORT_HISTORIES)}")


def history_indices(num_seen: int, n: int = NUM_FRAMES, short: str = SHORT_HISTORY) -> tuple[np.ndarray, np.ndarray]:
    """Frames the RL reward scores after `num_seen` steps: linspace over the history so far.

    A history shorter than n frames is either padded (`pad`: the critic scores it at position num_seen - 1,
    a position that in training always meant "this far into the episode", so the score ramps with t alone)
    or stretched by repeating frames (`repeat`: n valid positions, rounded linspace with repeats, scored at
    the last position like every longer history; docs/rl.md, "the early ramp")."""
    if short not in SHORT_HISTORIES:
        raise ValueError(f"short history {short!r}: choose one of {', '.join(SHORT_HISTORIES)}")
    if short == "repeat" and 1 <= num_seen < n:
        return np.round(np.linspace(0, num_seen - 1, n)).astype(np.int64), np.ones(n, dtype=bool)
    return eval_indices(num_seen, n)


def distinct_positions(meta: dict[str, Any], num_stored: int) -> np.ndarray:
    """Stored positions that hold distinct original steps (short episodes store repeated steps)."""
    steps = meta.get("frame_steps")
    if not steps or len(steps) != num_stored:
        return np.arange(num_stored, dtype=np.int64)
    _, first = np.unique(np.asarray(steps, dtype=np.int64), return_index=True)
    return np.sort(first).astype(np.int64)


def eval_positions(meta: dict[str, Any], num_stored: int, n: int = NUM_FRAMES) -> tuple[np.ndarray, np.ndarray]:
    """(stored positions [n], mask [n]) a stored episode is evaluated at: `eval_indices` over its distinct frames
    (padded positions repeat the last one and are False in the mask)."""
    distinct = distinct_positions(meta, num_stored)
    idx, mask = eval_indices(len(distinct), n)
    return distinct[idx], mask


def sample_seed(seed: int, epoch: int, key: str) -> int:
    digest = hashlib.blake2b(f"{seed}/{epoch}/{key}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & 0x7FFFFFFF


def shuffle_buffer(items: Iterable[T], size: int, initial: int, seed: int) -> Iterator[T]:
    """Items in a seeded random order, holding at most `size` of them.

    The buffer starts giving items out once it holds `initial` (at most `size`); until it is full, two
    items are read for each one given out; each one given out is a seeded random pick (random.Random).
    These are the semantics of webdataset's `shuffle` stage, so a run's sample order is the one it was.
    """
    rng = random.Random(seed)
    initial = min(initial, size)
    buf: list[T] = []

    def pick() -> T:
        k = rng.randint(0, len(buf) - 1)
        buf[k], buf[-1] = buf[-1], buf[k]
        return buf.pop()

    stream = iter(items)
    for item in stream:
        buf.append(item)
        if len(buf) < size:
            buf.extend(itertools.islice(stream, 1))
        if len(buf) >= initial:
            yield pick()
    while buf:
        yield pick()
