"""Which samples go into one training batch: consecutive ones, or groups of a caption's successes and failures.

Why groups. The contrastive loss only learns "success, not failure" from failures that share a batch with
their task's successes. With 40 tasks and 16 videos a batch, a caption's failures are seldom there, so a
critic trained on random batches learns which task a video shows, not whether it succeeded (issue 10:
1-of-6 accuracy 42% on training tasks with random batches, 80% with grouped ones at the same step count).

`GroupedBatcher` keeps a bounded buffer of still-encoded items (metadata + a frame fetcher, nothing decoded)
keyed by their hard-negative group (the task in Meta-World; the scene `group` where a source has one, e.g.
VLMbench variations). As soon as `G` groups each hold `S` successes and `F` failures it emits a batch of
G x (S + F) items; the rest of the batch (batch_size - G(S+F)) is filled with the oldest buffered items.
When the buffer is full and fewer than G groups are ready (a dataset without failures, or a skewed shard
order) it emits the oldest items instead, so a dataset with no failures gets plain consecutive batches.

Both batchers are pure functions of the item order and their seed, so "the first N batches of a rank" is
reproducible: a resumed stream replays the batcher over the encoded items and decodes nothing it skips.
"""

from __future__ import annotations

from collections import OrderedDict, deque
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

Item = tuple[dict[str, Any], int, Any, int]  # (metadata, stored frame count, fetch(positions), epoch)

SAMPLERS = ("grouped", "random")


@dataclass(frozen=True)
class BatchSettings:
    """How the training stream composes its batches (`--batch-sampler`, `--group-successes`, ...)."""

    sampler: str = "grouped"  # grouped falls back to consecutive batches where no failures come; or "random"
    successes: int = 2  # S: captioned successes of a group per batch
    failures: int = 2  # F: failures (uncaptioned videos) of the same group per batch
    buffer: int = 256  # at most this many encoded items wait in the buffer
    group_key: str = "auto"  # metadata key of a hard-negative group; auto: "group" if present, else "task"

    def __post_init__(self) -> None:
        if self.sampler not in SAMPLERS:
            raise ValueError(f"batch sampler {self.sampler!r}: choose one of {', '.join(SAMPLERS)}")
        if self.successes < 1 or self.failures < 0:
            raise ValueError("a group needs at least one success and zero or more failures")

    @property
    def grouped(self) -> bool:
        return self.sampler == "grouped"


def consecutive_batches(items: Iterator[Item], batch_size: int) -> Iterator[list[Item]]:
    """Random batches: consecutive items of the (shuffled) stream; the last partial batch too."""
    batch: list[Item] = []
    for item in items:
        batch.append(item)
        if len(batch) == batch_size:
            yield batch
            batch = []
    if batch:
        yield batch


def is_success(meta: dict[str, Any]) -> bool:
    """A positive: a success that carries a caption (the trainer's definition, `caption_targets`)."""
    return bool(meta.get("success")) and bool(meta.get("caption"))


def group_of(meta: dict[str, Any], key: str = "auto") -> str:
    """The hard-negative group of an episode: its scene group where the source records one, else its task.

    A failure with no group of its own joins its task (Meta-World failures carry no caption and no group).
    """
    if key == "auto":
        group = meta.get("group")
        return f"group:{group}" if group not in (None, "") else f"task:{meta.get('task', '')}"
    return f"{key}:{meta.get(key, '')}"


class GroupedBatcher:
    """Streams batches of G groups x (S successes + F failures) out of a bounded buffer (module docstring)."""

    def __init__(self, batch_size: int, settings: BatchSettings, seed: int | list[int]) -> None:
        per_group = settings.successes + settings.failures
        if per_group > batch_size:
            raise ValueError(f"a group takes {per_group} items but the batch holds {batch_size}")
        self.batch_size = batch_size
        self.s, self.f = settings.successes, settings.failures
        self.g = batch_size // per_group
        self.capacity = max(settings.buffer, batch_size)
        self.key = settings.group_key
        self.rng = np.random.default_rng(seed)
        self._pos: dict[str, deque[int]] = {}
        self._neg: dict[str, deque[int]] = {}
        self._items: OrderedDict[int, Item] = OrderedDict()  # arrival order: the oldest first
        self._count = 0

    def __call__(self, items: Iterator[Item]) -> Iterator[list[Item]]:
        for item in items:
            self._add(item)
            while True:
                batch = self._grouped_batch()
                if batch is None and len(self._items) >= self.capacity:
                    batch = self._oldest(self.batch_size)
                if batch is None:
                    break
                yield batch
        while self._items:  # the stream ended (no repeat): everything left, groups first
            yield self._grouped_batch() or self._oldest(self.batch_size)

    def _add(self, item: Item) -> None:
        idx = self._count
        self._count += 1
        self._items[idx] = item
        meta = item[0]
        table = self._pos if is_success(meta) else self._neg
        table.setdefault(group_of(meta, self.key), deque()).append(idx)

    def _ready(self) -> list[str]:
        return sorted(g for g, pos in self._pos.items() if len(pos) >= self.s and len(self._neg.get(g, ())) >= self.f)

    def _take(self, queue: deque[int], n: int) -> list[int]:
        """n items of a group's queue, chosen at random (the rest keep their order)."""
        picks = sorted(self.rng.choice(len(queue), size=n, replace=False).tolist(), reverse=True) if n else []
        out = []
        for p in picks:
            out.append(queue[p])
            del queue[p]
        return out[::-1]

    def _grouped_batch(self) -> list[Item] | None:
        ready = self._ready()
        if len(ready) < self.g:
            return None
        chosen = [ready[i] for i in sorted(self.rng.choice(len(ready), size=self.g, replace=False).tolist())]
        idx: list[int] = []
        for group in chosen:
            idx += self._take(self._pos[group], self.s) + self._take(self._neg[group], self.f)
        batch = [self._pop(i) for i in idx]
        return batch + self._oldest(self.batch_size - len(batch))

    def _oldest(self, n: int) -> list[Item]:
        idx = list(self._items)[:n]
        for i in idx:
            meta = self._items[i][0]
            table = self._pos if is_success(meta) else self._neg
            table[group_of(meta, self.key)].remove(i)
        return [self._pop(i) for i in idx]

    def _pop(self, idx: int) -> Item:
        item = self._items.pop(idx)
        for table in (self._pos, self._neg):
            for group in [g for g, q in table.items() if not q]:
                del table[group]
        return item


def make_batches(items: Iterator[Item], batch_size: int, settings: BatchSettings | None,
                 seed: int | list[int]) -> Iterator[list[Item]]:
    """The batches of one stream (a rank's DataLoader worker) under `settings` (None: consecutive)."""
    if settings is None or not settings.grouped:
        return consecutive_batches(items, batch_size)
    return GroupedBatcher(batch_size, settings, seed)(items)
